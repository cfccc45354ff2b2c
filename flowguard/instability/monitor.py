"""Streaming Stage 2: :class:`InstabilityMonitor`, the probe hook the Gate hands to a generator."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from .. import defaults
from ..errors import ConfigError, InputValidationError
from .backends import _is_torch
from .estimator import DirectionalSensitivity
from .methods import _short


@dataclass(frozen=True)
class InstabilityReading:
    """Stage 2's measurement for one generation step.

    Attributes:
        R: max over the batch of R (``inf`` when non-finite or on error, NaN when not probed).
        g_mean: mean sensitivity g-bar of the row with the largest R.
        u: ODE time at which the field was probed (NaN when not probed).
        probed: False when the generator never called the hook at ``u >= probe_time``.
        nonfinite: True when z, v or an evaluation held NaN/inf.
        triggered: ``R > tau_stab`` or nonfinite or error (False when not probed: the Gate
            must check ``probed`` and fail closed on it).
        error: the measurement's own failure as text, or None.
        reason: one line for logs.
        latency_ms: wall time of the measurement, ms (includes a first-call calibration).
        method: the method used, or None.
        num_evals: velocity evaluations per batch row.
        step: index of the generation step in this monitor's session.
    """

    R: float
    g_mean: float
    u: float
    probed: bool
    nonfinite: bool
    triggered: bool
    error: Optional[str]
    reason: str
    latency_ms: float
    method: Optional[str]
    num_evals: int
    step: int = 0


class StepProbe:
    """The probe hook of one generation step: readings belong to the call that made them.

    :meth:`InstabilityMonitor.begin_step` hands out a new one per step and closes the one
    before; a call on a closed probe (a generator abandoned after a timeout that probes
    late, or a thread that outlives ``sample``) is counted in ``late_calls`` and never
    measured, so it cannot become a later step's R. A call never raises into the generator.

    A probe can also be *sealed* (:meth:`seal`): it takes no more hook calls, but a reading
    still computing elsewhere (the concurrent and process monitors) is kept, to be collected
    when the probe is closed. The Gate's lookahead seals a step's probe when its generator
    returns and closes it later, after the next step's generation has begun.

    Attributes:
        token: the monitor's step index this probe belongs to.
        calls: hook calls while open.
        late_calls: hook calls after it closed or was sealed (ignored).
    """

    def __init__(self, monitor: "InstabilityMonitor", token: int):
        self._monitor = monitor
        self.token = token
        self.calls = 0
        self.late_calls = 0
        self.last_u = float("nan")
        self._reading: Optional[InstabilityReading] = None
        self._measuring = False
        self._open = True
        self._sealed = False
        self._sealed_measuring = False
        self._lock = threading.Lock()

    @property
    def open(self) -> bool:
        return self._open

    @property
    def sealed(self) -> bool:
        """True once :meth:`seal` or :meth:`close` ran: later hook calls are ignored."""
        return self._sealed or not self._open

    def seal(self) -> None:
        """Take no more hook calls (a late one is counted in ``late_calls``); keep the reading."""
        with self._lock:
            if not self._sealed:
                self._sealed = True
                self._sealed_measuring = self._measuring  # a measurement still running now never counts

    def __call__(self, velocity_fn: Callable, z: Any, u: Any, cond: Any = None, v: Any = None) -> None:
        """Measure R at the first call of this step with ``u >= probe_time``; ignore the rest."""
        monitor = self._monitor
        with self._lock:
            if not self._open or self._sealed:
                self.late_calls += 1
                return None
            self.calls += 1
            if self._reading is not None or self._measuring:
                return None
            try:
                uval = _time_of(u)
            except Exception as exc:  # a hook never raises into the generator
                self._reading = monitor._failed(float("nan"), f"unreadable ODE time u: {_short(exc)}", 0.0, self.token)
                return None
            self.last_u = uval
            if uval < monitor.probe_time - 1e-9:
                return None
            self._measuring = True
        reading = monitor._measure(velocity_fn, z, u, uval, cond, v, self.token)
        with self._lock:
            self._measuring = False
            if self._open and not self._sealed:
                self._reading = reading
        return None

    def close(self) -> InstabilityReading:
        """Close the probe and return its reading (a "not probed" one when it has none)."""
        with self._lock:
            self._open = False
            reading, calls, last_u = self._reading, self.calls, self.last_u
            measuring = self._sealed_measuring if self._sealed else self._measuring
        if reading is not None:
            return reading
        monitor = self._monitor
        if measuring:
            why = "not probed: the Stage 2 measurement was still running when the generator returned"
        elif calls == 0:
            why = "not probed: the generator never called the Stage 2 hook"
        else:
            why = (f"not probed: the hook was called {calls} times but u "
                   f"(last {last_u:.3g}) never reached probe_time {monitor.probe_time:.3g}")
        return InstabilityReading(float("nan"), float("nan"), float("nan"), False, False,
                                  False, None, why, 0.0, None, 0, self.token)

    def abandon(self) -> None:
        """Close the probe without its reading (a discarded step): a running measurement is dropped."""
        with self._lock:
            self._open = False
            self._sealed = True
            self._reading = None


class InstabilityMonitor:
    """Streaming Stage 2: measures R once per generation step.

    The Gate calls :meth:`begin_step`, which returns this step's :class:`StepProbe`, hands that
    probe to ``generator.sample(..., probe=...)``, then reads :meth:`end_step`. The generator calls
    the probe at each ODE step; it measures at the first call with ``u >= probe_time`` (so
    ``probe_time=0.0`` with NFE = 1 probes the only step) and ignores the rest. The monitor itself
    is also a :class:`~flowguard.protocols.ProbeHook` (it forwards to the open step's probe), for
    callers that drive it by hand. A call never raises and never touches the generator's autograd
    graph or global random state: failures become a reading with ``R = inf`` and ``error`` set.

    One monitor belongs to one streaming session: :meth:`fresh` makes another with the same
    settings (each ``Gate.wrap()`` takes one), and measurements are serialised by a lock
    because the estimator keeps caches.

    Lookahead (the Gate's ``lookahead``): a step's probe may be sealed (:meth:`seal_step`) when
    its generator returns and ended later; meanwhile the next step's probe is begun. Sealed
    probes are ended in the order they were begun (a probe ended out of order gives a "not
    probed" reading), and a begun step that will never execute is dropped with :meth:`discard`
    (no reading recorded).

    Args:
        velocity_fn: the field for :meth:`measure`; the hook uses the one the generator passes.
        tau_stab: threshold on R (the paper's 5.0, :data:`flowguard.defaults.TAU_STAB`).
        probe_time: ODE time at which to probe, in the generator's convention.
        num_probes, method, seed, delta, dtype: as for :class:`DirectionalSensitivity`.
        history_size: readings kept in ``history`` and ``events`` (bounded, so memory stays flat).

    Attributes:
        history: deque of the latest :class:`InstabilityReading` per generation step.
        events: deque of the triggered readings.
    """

    def __init__(
        self,
        velocity_fn: Optional[Callable] = None,
        tau_stab: float = defaults.TAU_STAB,
        probe_time: float = defaults.PROBE_TIME,
        num_probes: int = defaults.NUM_PROBES,
        method: str = defaults.METHOD,
        seed: Optional[int] = None,
        *,
        delta: Optional[float] = None,
        dtype: Any = None,
        history_size: int = defaults.MONITOR_HISTORY,
    ):
        if isinstance(tau_stab, bool) or not (isinstance(tau_stab, (int, float)) and math.isfinite(tau_stab) and tau_stab >= 0):
            raise ConfigError(f"tau_stab must be a finite float >= 0; got {tau_stab!r}")
        if isinstance(probe_time, bool) or not (isinstance(probe_time, (int, float)) and math.isfinite(probe_time)):
            raise ConfigError(f"probe_time must be a finite float; got {probe_time!r}")
        if isinstance(history_size, bool) or not isinstance(history_size, int) or history_size < 1:
            raise ConfigError(f"history_size must be an int >= 1; got {history_size!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ConfigError(f"seed must be an int >= 0 or None; got {seed!r}")
        self.velocity_fn = velocity_fn
        self.tau_stab = float(tau_stab)
        self.probe_time = float(probe_time)
        self.sensitivity = DirectionalSensitivity(velocity_fn, num_probes, method, delta, dtype, seed)
        self.history: deque = deque(maxlen=history_size)
        self.events: deque = deque(maxlen=history_size)
        self._settings = dict(velocity_fn=velocity_fn, tau_stab=tau_stab, probe_time=probe_time,
                              num_probes=num_probes, method=method, seed=seed, delta=delta, dtype=dtype,
                              history_size=history_size)
        self._measure_lock = threading.Lock()
        self._step = 0
        self._probe: Optional[StepProbe] = None
        self._outstanding: deque = deque()  # sealed probes not yet ended, oldest first
        self.begin_step()

    supports_lookahead = False
    """Whether a dropped step leaves later readings unchanged (the concurrent and process monitors,
    whose probe draws are given back); this serial monitor measures inside the hook and draws
    from the estimator's pool, so the Gate's lookahead is not offered for it."""

    def fresh(self) -> "InstabilityMonitor":
        """A new monitor with the same settings and no state (history, auto choice, probe pool)."""
        return InstabilityMonitor(**self._settings)

    @property
    def num_probes(self) -> int:
        return self.sensitivity.num_probes

    @property
    def method(self) -> str:
        return self.sensitivity.method

    @property
    def step(self) -> int:
        """Index of the open step (the token of its probe)."""
        return self._step

    def begin_step(self) -> StepProbe:
        """Start a generation step: close the previous step's probe (unless sealed) and return a new one."""
        if self._probe is not None and not self._probe.sealed:
            self._probe.close()
        self._probe = self._new_probe(self._step + len(self._outstanding))
        return self._probe

    def _new_probe(self, token: int) -> StepProbe:
        return StepProbe(self, token)

    def seal_step(self, probe: StepProbe) -> None:
        """The step's generator returned: ``probe`` takes no more hook calls; end it later."""
        if probe is self._probe and not probe.sealed:
            self._outstanding.append(probe)
        probe.seal()

    def discard(self, probe: StepProbe) -> None:
        """Drop a begun step that will not execute: no reading, nothing recorded, its work abandoned."""
        if probe in self._outstanding:
            self._outstanding.remove(probe)
        probe.abandon()
        if probe is self._probe:
            self._probe = None
            self.begin_step()

    def __call__(self, velocity_fn: Callable, z: Any, u: Any, cond: Any = None, v: Any = None) -> None:
        """The hook, forwarded to the open step's probe."""
        return self._probe(velocity_fn, z, u, cond, v)

    def end_step(self, probe: Optional[StepProbe] = None) -> InstabilityReading:
        """Close the step and return its reading; records it in ``history`` (and ``events`` when triggered).

        Args:
            probe: the probe :meth:`begin_step` returned; a probe of another step (already
                closed) gives a "not probed" reading, never the open step's.
        """
        current = self._probe
        target = probe if probe is not None else current
        in_order = (target is self._outstanding[0]) if self._outstanding else target is current
        if target in self._outstanding:
            self._outstanding.remove(target)
        reading = target.close()
        if not in_order:
            reading = InstabilityReading(float("nan"), float("nan"), float("nan"), False, False, False, None,
                                         f"not probed: probe of step {target.token} read at step {self._step}",
                                         0.0, None, 0, self._step)
        self.history.append(reading)
        if reading.triggered:
            self.events.append(reading)
        self._step += 1
        if current is None or current is target or not current.open:
            self.begin_step()  # an open probe for hand-driven hook calls; a newer begun step stays
        return reading

    def measure(self, z: Any, u: Any, cond: Any = None, v: Any = None) -> InstabilityReading:
        """One measurement with the monitor's own ``velocity_fn``, recorded like a generation step."""
        if self.velocity_fn is None:
            raise ConfigError("InstabilityMonitor.measure needs the velocity_fn given to the constructor")
        probe = self.begin_step()
        probe(self.velocity_fn, z, u, cond, v)
        return self.end_step(probe)

    def warm_up(self, z: Any, u: Any, cond: Any = None, v: Any = None, velocity_fn: Optional[Callable] = None) -> str:
        """Calibrate ``method="auto"`` before streaming, so no generation step pays for it.

        Returns the method the monitor will use; records nothing. Raises like
        :meth:`DirectionalSensitivity.calibrate` (this is a setup call, not the hook).
        """
        if self.sensitivity.method != "auto":
            return self.sensitivity.method
        with self._measure_lock:
            return self.sensitivity.calibrate(z, u, cond, v, velocity_fn if velocity_fn is not None else self.velocity_fn)

    def reset(self) -> None:
        """Forget the history, the events and the step counter (the auto choice is kept)."""
        for probe in list(self._outstanding):
            probe.abandon()
        self._outstanding.clear()
        self.history.clear()
        self.events.clear()
        self._step = 0
        self.begin_step()

    def _measure(self, fn, z, u, uval, cond, v, token) -> InstabilityReading:
        t0 = time.perf_counter()
        fn = fn if fn is not None else self.velocity_fn
        try:
            if fn is None:
                raise ConfigError("no velocity_fn: the generator passed None and the monitor has none")
            with self._measure_lock:
                res = self.sensitivity._evaluate(fn, z, u, cond, None, v)
        except Exception as exc:  # a hook never raises into the generator
            return self._failed(uval, _short(exc), 1e3 * (time.perf_counter() - t0), token)
        latency = 1e3 * (time.perf_counter() - t0)
        i = int(np.argmax(res.R))
        R = float(res.R[i])
        nonfinite = bool(res.nonfinite.any())
        triggered = nonfinite or not R <= self.tau_stab
        if nonfinite:
            reason = "non-finite latent or velocity: R = inf"
        elif triggered:
            reason = f"R {R:.4g} > tau_stab {self.tau_stab:.4g}"
        else:
            reason = f"R {R:.4g} <= tau_stab {self.tau_stab:.4g}"
        return InstabilityReading(R, float(res.g_mean[i]), uval, True, nonfinite, triggered, None,
                                  reason, latency, res.method, res.num_evals, token)

    def _failed(self, uval, error, latency, token) -> InstabilityReading:
        return InstabilityReading(float("inf"), float("nan"), uval, True, False, True, error,
                                  f"Stage 2 measurement failed: {error}", latency, None, 0, token)


def _time_of(u: Any) -> float:
    """The ODE time of a call: u itself, or the smallest entry of a (B,) u."""
    if _is_torch(u) or isinstance(u, np.ndarray):
        arr = u.detach().cpu().numpy() if _is_torch(u) else u
        value = float(np.min(arr))
    else:
        value = float(u)
    if not math.isfinite(value):
        raise InputValidationError(f"u must be finite; got {value}")
    return value
