"""Every default of the Gate, in one place.

Constructors (:class:`~flowguard.InstabilityMonitor`, :class:`~flowguard.fallback.StandFallback`,
...) and the typed config sections of :mod:`flowguard.config` read these names; nothing else
spells the numbers out. Units in the names (``_MS``, ``_S``) or the comment.
"""

from __future__ import annotations

# Stage 1 (semantic)
ENCODER = "minilm"
MAX_PROMPT_CHARS = 1000
"""Longest prompt (characters) the Gate encodes; longer ones are rejected before any encoding or caching."""
EMBEDDING_CACHE = 256
"""Prompts whose embeddings a session keeps (streaming repeats one prompt at every step)."""

# Stage 2 (instability)
TAU_STAB = 5.0
"""The paper's threshold on R; it belongs to the model (fit yours with ``flowguard evaluate stage2``)."""
NUM_PROBES = 16
METHOD = "auto"
PROBE_TIME = 0.0
INSTABILITY_SEED = 0
MONITOR_HISTORY = 10000
"""Readings an InstabilityMonitor keeps (bounded, so memory stays flat)."""

# Stage 3 (kinematic)
ROBOT = "g1"
COLLISION = "spheres"
CHECKS = ("position", "velocity", "acceleration", "self_collision")

# Fallback
FALLBACK_PROMPT = "stand"
INTERPOLATION_FRAMES = 25
MAX_INTERPOLATION_FRAMES = 100_000
"""Upper bound on ``interpolation_frames`` (2000 s at 50 fps): a typo must not exhaust memory."""
LIMIT_FRACTION = 0.5
AFTER_REJECTION = "await"
"""After a non-semantic rejection: "await" a new command (the paper) or "retry" it."""
RETRY_AFTER_STEPS = 1

# Budgets
GENERATOR_BUDGET_FACTOR = 1.0
"""Default generator budget = this x the motion time of one step (future_frames / fps)."""

# Generator
GENERATOR_SEED = 0

# Segments
FPS_RTOL = 1e-9
"""Relative tolerance under which two frame rates are the same stream rate (one value everywhere)."""

# Closed loop (flowguard.sim)
SIM_GIL_SWITCH_INTERVAL_S = 0.0005
"""``sys.setswitchinterval`` while the 50 Hz loop runs (Python's default is 0.005 s). The
controller and the Gate's producer thread share one interpreter: each time the controller
comes back from MuJoCo or the QP it must re-take the GIL, and with the default a busy
producer may keep it up to 5 ms every time, several times per 20 ms tick."""
