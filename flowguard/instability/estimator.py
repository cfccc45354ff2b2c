"""The estimator of R: :class:`DirectionalSensitivity` (probes, preparation of z and v, ``"auto"``)."""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any, Callable, Optional

import numpy as np

from .. import defaults
from ..errors import ConfigError, InputValidationError
from . import backends
from .backends import _is_torch, _resolve_dtype, _torch
from .methods import _Methods, relative_error
from .pytree import _check_u, _TiledCond
from .results import AutoCalibration, SensitivityResult

METHODS = ("jvp", "vjp", "forward-diff", "central-diff")
"""The methods that compute g; ``"auto"`` picks one of them per field."""

AUTO_TOLERANCE = 1e-3
"""Largest :func:`relative_error` (a bound on the relative error of R) that ``"auto"`` accepts."""

COST_ORDER = ("forward-diff", "central-diff", "vjp", "jvp")
"""Cheapest first: ``"auto"`` takes the first method of this order that is accurate on the field."""

PAPER_DELTA = 1e-6
"""The paper's forward-difference step; unsafe in float32 (see the README)."""


class DirectionalSensitivity(_Methods):
    """Generation-instability score R of a velocity field (SafeFlow Stage 2).

    Args:
        velocity_fn: ``v(z, u, cond)`` with z (B, *latent_shape), u a float or (B,),
            returning (B, *latent_shape). A torch callable supports every method, a
            numpy callable the two difference methods.
        num_probes: M, the number of random unit probes (>= 2).
        method: ``"auto"`` (the cheapest method, in :data:`COST_ORDER`, whose error
            (:func:`relative_error` against jvp) is <= 1e-3 on this field; measured by a short
            calibration on the first call, or at :meth:`calibrate`, and cached per latent
            shape, dtype, device and whether v is handed in; numpy fields compare
            forward-diff with central-diff), ``"jvp"`` (forward mode,
            exact), ``"vjp"`` (reverse mode, exact), ``"forward-diff"`` (the paper's
            formula, M evaluations when v is handed in, else M + 1) or ``"central-diff"``
            (2M evaluations).
        delta: absolute finite-difference step; None picks ``sqrt(eps) * scale`` (forward)
            or ``eps**(1/3) * scale`` (central) with ``scale = max(||z_b||_2, 1)`` per row, so
            each component moves by about sqrt(eps) of its size. A step below a tenth of
            that default raises :class:`UnsafeStepWarning` (the paper's 1e-6 does in float32).
        dtype: precision of the field's arithmetic, for the default step and the warning
            (e.g. ``torch.float16`` under autocast); None uses z's dtype.
        seed: seed of the probes' own random generator (never the global one, so probing
            does not change the generator's samples); None draws fresh entropy.
        backend: ``"auto"`` (numpy for numpy z, torch for torch z), ``"torch"`` or ``"numpy"``;
            z is converted to the backend's array type before calling ``velocity_fn``.

    Attributes:
        calibration_: the :class:`AutoCalibration` of the last ``"auto"`` choice, or None.
    """

    def __init__(
        self,
        velocity_fn: Optional[Callable] = None,
        num_probes: int = defaults.NUM_PROBES,
        method: str = defaults.METHOD,
        delta: Optional[float] = None,
        dtype: Any = None,
        seed: Optional[int] = None,
        backend: str = "auto",
    ):
        if velocity_fn is not None and not callable(velocity_fn):
            raise ConfigError(f"velocity_fn must be callable; got {type(velocity_fn).__name__}")
        if isinstance(num_probes, bool) or not isinstance(num_probes, (int, np.integer)) or num_probes < 2:
            raise ConfigError(f"num_probes must be an int >= 2 (R is a spread over probes); got {num_probes!r}")
        if method != "auto" and method not in METHODS:
            raise ConfigError(f"method must be 'auto' or one of {METHODS}; got {method!r}")
        if delta is not None and not (isinstance(delta, (int, float)) and math.isfinite(delta) and delta > 0):
            raise ConfigError(f"delta must be a positive finite float or None; got {delta!r}")
        if backend not in ("auto", "torch", "numpy"):
            raise ConfigError(f"backend must be 'auto', 'torch' or 'numpy'; got {backend!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ConfigError(f"seed must be an int or None; got {seed!r}")
        self.velocity_fn = velocity_fn
        self.num_probes = int(num_probes)
        self.method = method
        self.delta = None if delta is None else float(delta)
        self.dtype = _resolve_dtype(dtype)
        self.seed = seed
        self.backend = backend
        self.calibration_: Optional[AutoCalibration] = None
        self._auto_choice: dict = {}
        self._torch_gens: dict = {}
        self._np_rng = np.random.default_rng(seed)
        self._pool: dict = {}
        self._cond_cache = _TiledCond()
        self._resolved_backend = backend
        self._jvp_route = "jvp"  # becomes "jvp-math" or "vjp" once forward mode fails on this field

    # -- public ---------------------------------------------------------------------------

    def __call__(self, z: Any, u: Any, cond: Any = None, probes: Any = None, v: Any = None) -> SensitivityResult:
        """R, g and g-bar at ``(z, u)``.

        Args:
            z: (B, *latent_shape) latent, torch tensor or numpy array.
            u: ODE time, a float or (B,).
            cond: the condition ``velocity_fn`` takes: None, an array with leading dim B, or a
                tuple/list/dict of those; leaves with leading dim B are repeated per probe,
                anything else is passed unchanged.
            probes: optional (M, *latent_shape) or (B, M, *latent_shape) probe directions,
                normalised to unit length here; None draws M Gaussian directions.
            v: optional ``velocity_fn(z, u, cond)`` already computed by the caller; the
                forward difference then needs only the M probe evaluations.

        Returns:
            A :class:`SensitivityResult`.

        Raises:
            InputValidationError: bad shapes of z, u, probes or v.
            StageError: ``velocity_fn`` raised or returned the wrong shape (stage "instability").
        """
        if self.velocity_fn is None:
            raise ConfigError("DirectionalSensitivity has no velocity_fn; pass one to the constructor")
        return self._evaluate(self.velocity_fn, z, u, cond, probes, v)

    def calibrate(self, z: Any, u: Any, cond: Any = None, v: Any = None, velocity_fn: Optional[Callable] = None) -> str:
        """Run the ``"auto"`` calibration at ``(z, u)`` now and return the chosen method.

        It otherwise runs inside the first call (a few dozen evaluations), which a latency
        budget may not allow. ``velocity_fn`` defaults to the constructor's.
        """
        fn = velocity_fn if velocity_fn is not None else self.velocity_fn
        if fn is None:
            raise ConfigError("DirectionalSensitivity.calibrate needs a velocity_fn")
        z, v, backend = self._prepare(z, v)
        _check_u(u, z.shape[0])
        if _nonfinite_rows(v) is not None:
            raise InputValidationError("calibration needs a finite z and velocity; got NaN/inf in v")
        res = self._calibrate(fn, z, u, cond, self._probes(z, None), v, backend)
        if res.nonfinite.any():
            raise InputValidationError("calibration needs a finite z and velocity; got NaN/inf")
        return self.calibration_.method

    # -- core ------------------------------------------------------------------------------

    def _evaluate(self, fn, z, u, cond, probes, v) -> SensitivityResult:
        z, v, backend = self._prepare(z, v)
        _check_u(u, z.shape[0])
        eps = self._probes(z, probes)
        bad_v = _nonfinite_rows(v)
        method = self.method
        if method == "auto":
            method = self._auto_choice.get(self._signature(z, v, backend))
            if method is None:
                if bad_v is None:
                    return self._calibrate(fn, z, u, cond, eps, v, backend)
                # Never calibrate on a broken v (it would rule out the methods that read it).
                method = "jvp" if backend == "torch" else "central-diff"
        res = self._run(method, fn, z, u, cond, eps, v, backend)
        return res if bad_v is None else _mark_nonfinite(res, bad_v)

    def _prepare(self, z, v):
        """z and v as the arrays Stage 2 computes with, and the type ``velocity_fn`` takes.

        Arithmetic runs in numpy whenever the data is on the CPU (a numpy op costs a fraction of
        a torch op, which matters next to a small field), on the device otherwise; torch CPU
        tensors cross over without copies.
        """
        backend = self.backend
        if backend == "auto":
            backend = "torch" if _is_torch(z) else "numpy"
        self._resolved_backend = backend
        if backend == "torch":
            torch = _torch()
            if not _is_torch(z):
                z = torch.as_tensor(np.asarray(z))
            if z.requires_grad:
                z = z.detach()
            if v is not None:
                v = (v if _is_torch(v) else torch.as_tensor(np.asarray(v))).detach().to(z.device)
            if z.device.type == "cpu" and z.dtype in backends.NUMPY_FLOATS:
                z = z.numpy()
                v = None if v is None else v.numpy()
        else:
            z = z.detach().cpu().numpy() if _is_torch(z) else np.asarray(z)
            if v is not None:
                v = v.detach().cpu().numpy() if _is_torch(v) else np.asarray(v)
        if z.ndim < 2 or 0 in z.shape:
            raise InputValidationError(f"z must have shape (B, *latent_shape) with B >= 1; got {tuple(z.shape)}")
        floating = z.dtype.kind == "f" if isinstance(z, np.ndarray) else z.dtype.is_floating_point
        if not floating:
            raise InputValidationError(f"z must be a floating array; got dtype {z.dtype}")
        if v is not None and tuple(v.shape) != tuple(z.shape):
            raise InputValidationError(f"v must have z's shape {tuple(z.shape)}; got {tuple(v.shape)}")
        return z, v, backend

    def _signature(self, z, v, backend) -> tuple:
        device = "cpu" if isinstance(z, np.ndarray) else str(z.device)
        return backend, tuple(z.shape[1:]), str(z.dtype), device, v is not None

    def _probes(self, z, probes):
        """(M, B, *latent_shape) unit probes, same array type, dtype and device as z."""
        B, latent = z.shape[0], tuple(z.shape[1:])
        on_np = isinstance(z, np.ndarray)
        if probes is None:
            shape = (self.num_probes, B) + latent
            if on_np:
                return self._pooled_probes(shape, z.dtype, self._resolved_backend == "torch")
            else:
                gen = self._torch_generator(z.device)
                eps = _torch().randn(shape, generator=gen, device=z.device, dtype=z.dtype)
        else:
            if on_np:
                eps = probes.detach().cpu().numpy() if _is_torch(probes) else np.asarray(probes)
                if not np.issubdtype(eps.dtype, np.number):
                    raise InputValidationError(f"probes must be a numeric array; got dtype {eps.dtype}")
                eps = eps.astype(z.dtype, copy=False)
            else:
                torch = _torch()
                eps = probes if _is_torch(probes) else torch.as_tensor(np.asarray(probes))
                eps = eps.detach().to(device=z.device, dtype=z.dtype)
            shape = tuple(eps.shape)
            if len(shape) == len(latent) + 1 and shape[1:] == latent:
                eps = np.broadcast_to(eps[:, None], (shape[0], B) + latent) if on_np else eps.unsqueeze(1).expand(shape[0], B, *latent)
            elif len(shape) == len(latent) + 2 and shape[0] == B and shape[2:] == latent:
                eps = np.swapaxes(eps, 0, 1) if on_np else eps.transpose(0, 1)
            else:
                lat = ", ".join(map(str, latent))
                raise InputValidationError(f"probes must have shape (M, {lat}) or ({B}, M, {lat}); got {shape}")
            if eps.shape[0] < 2:
                raise InputValidationError(f"probes must hold at least 2 directions (R is a spread); got {eps.shape[0]}")
            finite = bool(np.isfinite(eps).all()) if on_np else bool(_torch().isfinite(eps).all())
            if not finite:
                raise InputValidationError("probes hold NaN or inf; pass finite directions")
        M = eps.shape[0]
        flat = eps.reshape(M * B, -1)
        if on_np:
            norms = np.sqrt(np.einsum("ij,ij->i", flat, flat, dtype=np.float64)).astype(z.dtype)
        else:
            norms = _torch().linalg.vector_norm(flat, dim=-1)
        if probes is not None and not bool((norms > 0).all()):
            raise InputValidationError("probes include a zero vector; every probe needs a direction")
        return eps / norms.reshape((M, B) + (1,) * len(latent))

    def _pooled_probes(self, shape, dtype, use_torch):
        """Unit Gaussian probes cut from a pool drawn and normalised in bulk.

        One RNG call and one normalisation serve many calls, which matters next to a small
        field; the sequence is still fixed by ``seed``. torch's generator is used for torch
        fields (a few times faster than numpy's), numpy's otherwise.
        """
        n, d = shape[0] * shape[1], math.prod(shape[2:])
        key = (d, dtype)
        pool, pos = self._pool.get(key, (None, 0))
        if pool is None or pos + n > pool.shape[0]:
            rows = max(n, min(4096, (1 << 20) // d))
            draw = np.float64 if dtype == np.float64 else np.float32
            if use_torch:
                torch = _torch()
                tdt = torch.float64 if draw is np.float64 else torch.float32
                pool = torch.randn((rows, d), generator=self._torch_generator("cpu"), dtype=tdt).numpy()
            else:
                pool = self._np_rng.standard_normal((rows, d), dtype=draw)
            pool /= np.sqrt(np.einsum("ij,ij->i", pool, pool, dtype=np.float64))[:, None].astype(draw)
            pool, pos = pool.astype(dtype, copy=False), 0
        self._pool[key] = (pool, pos + n)
        return pool[pos : pos + n].reshape(shape)

    def _torch_generator(self, device):
        key = str(device)
        gen = self._torch_gens.get(key)
        if gen is None:
            gen = _torch().Generator(device=device)
            if self.seed is None:
                gen.seed()
            else:
                gen.manual_seed(int(self.seed))
            self._torch_gens[key] = gen
        return gen

    # -- auto --------------------------------------------------------------------------------

    def _calibrate(self, fn, z, u, cond, eps, v, backend) -> SensitivityResult:
        """Measure each method's error on this field and cache the cheapest accurate one.

        The cost order COST_ORDER holds wherever a batched call costs about as much as its
        rows (CPU) or less (GPU): M (or M + 1) evaluations < 2M < a forward plus a backward
        of M < eager forward mode. A rule rather than a timing keeps the choice, and so the
        Gate's decisions, independent of how busy the machine was at the first call.
        """
        ref_method = "jvp" if backend == "torch" else "central-diff"
        results, errors, times = {}, {}, {}

        def run(m):
            t0 = time.perf_counter()
            res = self._run(m, fn, z, u, cond, eps, v, backend)
            times[m] = 1e3 * (time.perf_counter() - t0)
            return res

        ref = run(ref_method)  # jvp is exact to rounding (it may fall back to vjp itself)
        if ref.method != ref_method:
            times[ref.method] = times.pop(ref_method)
        if ref.nonfinite.any():
            return ref  # nothing to calibrate on; try again on the next call
        results[ref.method], errors[ref.method] = ref, 0.0
        choice = None
        for m in COST_ORDER:
            if backend == "numpy" and m in ("jvp", "vjp"):
                continue
            if m not in results:
                results[m] = run(m)
                errors[m] = relative_error(results[m], ref)
            if errors[m] <= AUTO_TOLERANCE:
                choice = m
                break
        self.calibration_ = AutoCalibration(choice, errors, times, AUTO_TOLERANCE)
        self._auto_choice[self._signature(z, v, backend)] = choice
        return results[choice]



def _nonfinite_rows(v) -> Optional[np.ndarray]:
    """(B,) bool rows of a handed-in v with NaN/inf, or None when v is None or finite.

    Every method must give R = inf for such a row, also those that never read v
    (central-diff, jvp): a generator whose own velocity is broken is not stable.
    """
    if v is None:
        return None
    if isinstance(v, np.ndarray):
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(v.reshape(v.shape[0], -1)).all(axis=1)
    else:
        bad = (~_torch().isfinite(v.reshape(v.shape[0], -1)).all(dim=1)).cpu().numpy()
    return bad if bad.any() else None


def _mark_nonfinite(res: SensitivityResult, rows: np.ndarray) -> SensitivityResult:
    """``res`` with R = inf and ``nonfinite`` set on ``rows``."""
    R, bad = res.R.copy(), res.nonfinite | rows
    R[bad] = np.inf
    for arr in (R, bad):
        arr.setflags(write=False)
    return replace(res, R=R, nonfinite=bad)
