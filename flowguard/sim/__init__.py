"""The gated generator in a closed loop: asynchronous generation ahead of a 50 Hz controller.

``flowguard demo --sim`` runs here. A :class:`~flowguard.sim.producer_process.ProcessGateProducer`
(its own process, the default) or a :class:`~flowguard.sim.producer.GateProducer` thread steps the
Gate and fills a bounded buffer of approved segments; the
:class:`~flowguard.sim.loop.ControlLoop` takes one frame per 20 ms of simulated time
and hands it to a tracker (given by import string, like the generator); when the
buffer runs dry it plays a :class:`~flowguard.sim.hold.DecelerationHold` and counts
a deadline miss. :mod:`~flowguard.sim.video` renders the recorded session offscreen.

Nothing here imports ``examples/``; heavy imports (mujoco, PIL, imageio) are lazy.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "ControlLoop": "flowguard.sim.loop",
    "SimResult": "flowguard.sim.loop",
    "RealTimeClock": "flowguard.sim.clock",
    "VirtualClock": "flowguard.sim.clock",
    "GateProducer": "flowguard.sim.producer",
    "PlannedSegment": "flowguard.sim.producer",
    "ProcessGateProducer": "flowguard.sim.producer_process",
    "GuardedFactory": "flowguard.sim.producer_process",
    "DecelerationHold": "flowguard.sim.hold",
    "load_tracker": "flowguard.sim.tracking",
    "RenderBackendError": "flowguard.sim.errors",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'flowguard.sim' has no attribute {name!r}")
