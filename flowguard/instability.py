"""Stage 2: the directional sensitivity discrepancy R of a velocity field (SafeFlow III-D).

For a velocity field ``v(z, u, cond)`` and M random unit probes ``eps_m``,
``g_m = eps_m^T J eps_m`` with ``J = dv/dz`` at ``(z, u)``, and
``R = sqrt(mean_m (g_m - mean(g))^2)`` (the population standard deviation).
A high R means the field is strongly anisotropic at ``z``: the paper rejects the
generation when ``R > tau_stab`` (5.0).

:class:`DirectionalSensitivity` computes R for any torch or numpy velocity field;
:class:`InstabilityMonitor` is the streaming :class:`~flowguard.protocols.ProbeHook`
the Gate hands to a generator.

The velocity field must treat batch rows independently (no train-mode BatchNorm):
all M probes of all B rows run as one stacked batch of ``K * B`` rows.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from .errors import ConfigError, FlowguardError, InputValidationError, StageError

METHODS = ("jvp", "vjp", "forward-diff", "central-diff")
"""The methods that compute g; ``"auto"`` picks one of them per field."""

AUTO_TOLERANCE = 1e-3
"""Largest :func:`relative_error` (a bound on the relative error of R) that ``"auto"`` accepts."""

COST_ORDER = ("forward-diff", "central-diff", "vjp", "jvp")
"""Cheapest first: ``"auto"`` takes the first method of this order that is accurate on the field."""

PAPER_DELTA = 1e-6
"""The paper's forward-difference step; unsafe in float32 (see the README)."""

_STAGE = "instability"


class UnsafeStepWarning(UserWarning):
    """A finite-difference step is so small that rounding dominates g for the dtype."""


class ForwardADFallbackWarning(UserWarning):
    """Forward-mode AD failed on the field (e.g. a fused SDPA kernel); another route was used."""


@dataclass(frozen=True)
class SensitivityResult:
    """Directional sensitivities of one call.

    Attributes:
        R: (B,) float64 instability score per batch row; ``inf`` where ``nonfinite``.
        g: (B, M) float64 directional sensitivities ``eps_m^T J eps_m``.
        g_mean: (B,) float64 mean of ``g`` over the probes.
        method: the method that produced ``g`` (never ``"auto"``).
        num_evals: velocity evaluations per batch row (a jvp or a vjp counts as one).
        nonfinite: (B,) bool, True where z, the given v or any evaluation held NaN/inf.
        delta: (B,) float64 step of a difference method, None for jvp/vjp.
    """

    R: np.ndarray
    g: np.ndarray
    g_mean: np.ndarray
    method: str
    num_evals: int
    nonfinite: np.ndarray
    delta: Optional[np.ndarray] = None


@dataclass(frozen=True)
class AutoCalibration:
    """What ``method="auto"`` measured on its first call for one field signature.

    Attributes:
        method: the chosen method, the first of :data:`COST_ORDER` with
            ``errors[m] <= tolerance``.
        errors: :func:`relative_error` of each method tried, against the jvp reference
            (vjp where forward mode failed; central-diff for numpy fields).
        times_ms: wall time of each calibration run, ms; informative only (first runs include
            warm-up, and the choice does not depend on timing).
        tolerance: the accepted error.
    """

    method: str
    errors: dict
    times_ms: dict
    tolerance: float


# ----------------------------------------------------------------------------- backends


def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _torch():
    global _TORCH
    if _TORCH is None:
        from .errors import require

        torch = require("torch", "torch")
        global _NUMPY_FLOATS
        _NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)
        _TORCH = torch
    return _TORCH


_TORCH = None
_NUMPY_FLOATS: tuple = ()  # the torch dtypes numpy shares memory with, filled when torch is loaded


def _machine_eps(dtype: Any) -> float:
    eps = _EPS.get(dtype)
    if eps is None:
        eps = _EPS[dtype] = float(_torch().finfo(dtype).eps if _is_torch_dtype(dtype) else np.finfo(dtype).eps)
    return eps


_EPS: dict = {}


def _is_torch_dtype(dtype: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(dtype, torch.dtype)


def _resolve_dtype(dtype: Any) -> Any:
    """A torch or numpy floating dtype from ``dtype`` (a dtype or its name)."""
    if dtype is None or _is_torch_dtype(dtype):
        if dtype is not None and not dtype.is_floating_point:
            raise ConfigError(f"dtype must be a floating dtype; got {dtype}")
        return dtype
    if isinstance(dtype, str) and "torch" in sys.modules:
        t = getattr(_torch(), dtype.replace("torch.", ""), None)
        if _is_torch_dtype(t):
            return _resolve_dtype(t)
    try:
        np_dtype = np.dtype(dtype)
    except TypeError as exc:
        raise ConfigError(f"dtype must be a floating dtype such as 'float32'; got {dtype!r}") from exc
    if not np.issubdtype(np_dtype, np.floating):
        raise ConfigError(f"dtype must be a floating dtype; got {dtype!r}")
    return np_dtype


def _tile(x: Any, k: int, batch: int) -> Any:
    """Repeat every array leaf of ``x`` whose leading dim is ``batch`` k times: (B, ...) -> (k*B, ...).

    Row ``j*B + b`` of the result is row ``b`` of ``x``, matching the (k, B) probe layout.
    """
    if k == 1 or x is None:
        return x
    if _is_torch(x) or isinstance(x, np.ndarray):
        if x.ndim == 0 or x.shape[0] != batch:
            return x
        reps = (k,) + (1,) * (x.ndim - 1)  # one copy, already in the (k, B) row order
        return x.repeat(*reps) if _is_torch(x) else np.tile(x, reps)
    if isinstance(x, dict):
        return type(x)((key, _tile(val, k, batch)) for key, val in x.items())
    if isinstance(x, tuple) and hasattr(x, "_fields"):  # namedtuple
        return type(x)(*(_tile(val, k, batch) for val in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_tile(val, k, batch) for val in x)
    return x


def _leaves(x: Any, out: list) -> list:
    """The torch/numpy leaves of ``x`` in :func:`_tile`'s traversal order, appended to ``out``."""
    if _is_torch(x) or isinstance(x, np.ndarray):
        out.append(x)
    elif isinstance(x, dict):
        for val in x.values():
            _leaves(val, out)
    elif isinstance(x, (list, tuple)):
        for val in x:
            _leaves(val, out)
    return out


class _TiledCond:
    """The last tiled condition, reused while the caller passes the same, unchanged leaves.

    A generator hands the same condition to every solver step, and repeating it costs more
    than the rest of Stage 2's bookkeeping next to a small field. The copy is reused only if
    every leaf is the same object with the same data pointer and version counter, its contents
    (on the CPU, where writes through a numpy view bypass the counter) equal the ones tiled, and
    the tiled copy itself is unmodified, so a reused copy always equals a fresh one. Only torch
    leaves that track versions are cached (not numpy arrays, not inference tensors).
    """

    __slots__ = ("key", "marks", "tiled", "tiled_marks", "views")

    def __init__(self):
        self.key = None

    def get(self, cond: Any, k: int, batch: int) -> Any:
        if k == 1 or cond is None or isinstance(cond, (int, float, str)):
            return cond
        leaves = _leaves(cond, [])
        if self.key == (k, batch, len(leaves)) and self._valid(leaves):
            return self.tiled
        self.key = None
        tiled = _tile(cond, k, batch)
        if not leaves or not all(_is_torch(x) and not x.is_inference() and not x.requires_grad for x in leaves):
            return tiled
        out = _leaves(tiled, [])
        if any(x.is_inference() for x in out):  # tiled under inference_mode
            return tiled
        self.marks = [(x, x.data_ptr(), x._version) for x in leaves]
        self.tiled_marks = [(y, y._version) for x, y in zip(leaves, out) if y is not x]
        # (live numpy view of a CPU leaf, copy of what was tiled) for the content check
        self.views = [(x.numpy(), x.numpy().copy()) for x, y in zip(leaves, out) if y is not x and x.device.type == "cpu"]
        self.key, self.tiled = (k, batch, len(leaves)), tiled
        return tiled

    def _valid(self, leaves) -> bool:
        for new, (old, ptr, version) in zip(leaves, self.marks):
            if new is not old or new._version != version or new.data_ptr() != ptr:
                return False
        for y, version in self.tiled_marks:
            if y._version != version:
                return False
        for view, saved in self.views:
            if not (view == saved).all():
                return False
        return True


def _detach(x: Any) -> Any:
    """Detached views of the torch leaves of ``x``, so Stage 2 never joins the caller's graph."""
    if _is_torch(x):
        return x.detach()
    if isinstance(x, dict):
        return type(x)((key, _detach(val)) for key, val in x.items())
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_detach(val) for val in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_detach(val) for val in x)
    return x


def _check_u(u: Any, batch: int) -> None:
    if _is_torch(u) or isinstance(u, np.ndarray):
        if u.ndim == 0 or (u.ndim == 1 and u.shape[0] == batch):
            return
        raise InputValidationError(f"u must be a float or have shape ({batch},); got shape {tuple(u.shape)}")
    if not isinstance(u, (int, float, np.floating, np.integer)):
        raise InputValidationError(f"u must be a float or a ({batch},) array; got {type(u).__name__}")


# ----------------------------------------------------------------------------- estimator


class DirectionalSensitivity:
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
        num_probes: int = 16,
        method: str = "auto",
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
        res = self._calibrate(fn, z, u, cond, self._probes(z, None), v, backend)
        if res.nonfinite.any():
            raise InputValidationError("calibration needs a finite z and velocity; got NaN/inf")
        return self.calibration_.method

    # -- core ------------------------------------------------------------------------------

    def _evaluate(self, fn, z, u, cond, probes, v) -> SensitivityResult:
        z, v, backend = self._prepare(z, v)
        _check_u(u, z.shape[0])
        eps = self._probes(z, probes)
        method = self.method
        if method == "auto":
            method = self._auto_choice.get(self._signature(z, v, backend))
            if method is None:
                return self._calibrate(fn, z, u, cond, eps, v, backend)
        return self._run(method, fn, z, u, cond, eps, v, backend)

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
            if z.device.type == "cpu" and z.dtype in _NUMPY_FLOATS:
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

    def _run(self, method, fn, z, u, cond, eps, v, backend) -> SensitivityResult:
        if backend == "numpy" and method in ("jvp", "vjp"):
            raise ConfigError(f"method {method!r} needs a torch velocity_fn; use a difference method for numpy fields")
        if method in ("forward-diff", "central-diff"):
            return self._difference(method, fn, z, u, cond, eps, v, backend)
        if method == "jvp":
            return self._jvp(fn, z, u, cond, eps)
        return self._autodiff("vjp", fn, z, u, cond, eps)

    def _call(self, fn, zz, u, cond, k, batch, backend, detach=True):
        """One batched velocity call on k*B rows (zz in z's array type), errors wrapped for the Gate."""
        uu, cc = _tile(u, k, batch), self._cond_cache.get(cond, k, batch)
        on_np = isinstance(zz, np.ndarray)
        arg = _torch().from_numpy(zz) if backend == "torch" and on_np else zz
        try:
            out = fn(arg, uu, cc)
        except FlowguardError:
            raise
        except Exception as exc:
            raise StageError(_STAGE, f"velocity_fn raised {type(exc).__name__}: {exc}") from exc
        if backend == "torch":
            if not _is_torch(out):
                raise StageError(_STAGE, f"velocity_fn returned {type(out).__name__}; expected a torch tensor like z")
            if on_np:
                try:  # a CPU tensor without grad: a view, no calls
                    out = out.numpy()
                except (RuntimeError, TypeError):
                    out = out.detach().cpu().numpy()
            elif detach:
                out = out.detach()
        else:
            out = np.asarray(out)
        if tuple(out.shape) != tuple(zz.shape):
            raise StageError(_STAGE, f"velocity_fn returned shape {tuple(out.shape)} for input {tuple(zz.shape)}")
        return out

    def _steps(self, method, z):
        """(B,) float64 steps ``eps**p * max(||z_b||, 1)`` and (B,) bool non-finite rows of z."""
        dt = self.dtype if self.dtype is not None else z.dtype
        macheps = _machine_eps(dt)
        power = 0.5 if method == "forward-diff" else 1.0 / 3.0
        flat = z.reshape(z.shape[0], -1)
        if isinstance(z, np.ndarray):
            zn = np.sqrt(np.einsum("ij,ij->i", flat, flat, dtype=np.float64))
        else:
            torch = _torch()
            zn = torch.linalg.vector_norm(flat, dim=1, dtype=torch.float64).cpu().numpy()
        bad_z = ~np.isfinite(zn)  # float64 norm: NaN/inf in z, never an overflow of a real latent
        default = macheps**power * np.maximum(np.where(bad_z, 1.0, zn), 1.0)
        if self.delta is None:
            return default, bad_z
        bound = 0.1 * default
        if np.any(self.delta < bound):
            warnings.warn(
                f"{method} step delta={self.delta:g} is below the safe bound {bound.min():.2g} "
                f"for {dt} (rounding then dominates g); leave delta=None for the default "
                f"{default.min():.2g}",
                UnsafeStepWarning,
                stacklevel=6,
            )
        return np.full(z.shape[0], self.delta), bad_z

    def _difference(self, method, fn, z, u, cond, eps, v, backend) -> SensitivityResult:
        M, B = eps.shape[0], z.shape[0]
        bshape = (1, B) + (1,) * (z.ndim - 1)
        delta, bad_z = self._steps(method, z)
        central = method == "central-diff"
        k = 2 * M if central else (M if v is not None else M + 1)
        if isinstance(z, np.ndarray):
            # Next to a small field every array op counts: write the stacked batch in place
            # (the same floats as z + eps*d and z - eps*d) and reduce in one float64 einsum.
            d = delta.astype(z.dtype).reshape(bshape)
            zz = np.empty((k, B) + tuple(z.shape[1:]), dtype=z.dtype)
            step = zz[:M] if v is not None or central else zz[1:]
            np.multiply(eps, d, out=step)
            if central:
                np.subtract(z, step, out=zz[M:])
            elif v is None:
                zz[0] = z
            np.add(z, step, out=step)
            with np.errstate(all="ignore"), _no_grad(backend):
                out = self._call(fn, zz.reshape((k * B,) + tuple(z.shape[1:])), u, cond, k, B, backend)
                out = out.reshape(k, B, -1)
                # never in place: out may be memory the field still owns
                if central:
                    diff = out[:M] - out[M:]
                elif v is None:
                    diff = out[1:] - out[:1]
                else:
                    diff = out - v.reshape(1, B, -1)
                # The difference of two nearby floats is exact (Sterbenz), so only the dot product
                # needs float64. A NaN/inf anywhere in an output makes its g NaN/inf (inf * 0 is NaN).
                g = np.einsum("mbd,mbd->bm", diff, eps.reshape(M, B, -1), dtype=np.float64)
                g /= (2.0 * delta if central else delta)[:, None]
            return _result(g, bad_z, method, k, delta)
        torch = _torch()
        d64 = torch.from_numpy(delta).to(z.device)
        d, scale = d64.to(z.dtype).reshape(bshape), d64[:, None]
        step = eps * d
        if central:
            zz = torch.cat([z + step, z - step])
        elif v is None:
            zz = torch.cat([z[None], z + step])
        else:
            zz = z + step
        with _no_grad(backend):
            out = self._call(fn, zz.reshape((k * B,) + tuple(z.shape[1:])), u, cond, k, B, backend)
            out = out.reshape(k, B, -1)
            if central:
                diff, denom = out[:M] - out[M:], 2.0
            elif v is None:
                diff, denom = out[1:] - out[:1], 1.0
            else:
                diff, denom = out - v.reshape(1, B, -1), 1.0
            g = torch.einsum("mbd,mbd->bm", diff.double(), eps.reshape(M, B, -1).double()) / (denom * scale)
        return _result(g.cpu().numpy(), bad_z, method, k, delta)

    def _jvp(self, fn, z, u, cond, eps) -> SensitivityResult:
        if self._jvp_route == "vjp":
            return self._autodiff("vjp", fn, z, u, cond, eps)
        route = self._jvp_route
        try:
            return self._autodiff(route, fn, z, u, cond, eps)
        except StageError as exc:
            cause = exc.__cause__
            if cause is None or route != "jvp":
                raise
            first = cause
        # Forward mode is not implemented for fused attention kernels (flash / memory-efficient
        # SDPA, the nn.Transformer fast path): retry with the math SDPA backend, then reverse mode.
        if _mentions_forward_ad(first):
            try:
                res = self._autodiff("jvp-math", fn, z, u, cond, eps)
            except StageError:
                pass
            else:
                self._jvp_route = "jvp-math"
                warnings.warn(
                    f"forward-mode AD failed on this field ({_short(first)}); "
                    "jvp now runs with the math SDPA backend",
                    ForwardADFallbackWarning,
                    stacklevel=5,
                )
                return res
        try:
            res = self._autodiff("vjp", fn, z, u, cond, eps)
        except StageError as exc:
            raise StageError(_STAGE, f"velocity_fn raised under jvp ({_short(first)}) and vjp ({exc})") from first
        self._jvp_route = "vjp"
        warnings.warn(
            f"forward-mode AD failed on this field ({_short(first)}); using vjp (reverse mode) instead",
            ForwardADFallbackWarning,
            stacklevel=5,
        )
        return res

    def _autodiff(self, route, fn, z, u, cond, eps) -> SensitivityResult:
        """g by forward ("jvp", "jvp-math") or reverse ("vjp") mode on the stacked (M*B) batch."""
        import contextlib

        torch = _torch()
        M, B = eps.shape[0], z.shape[0]
        shape = (M * B,) + tuple(z.shape[1:])
        cond = _detach(cond)
        if isinstance(z, np.ndarray):
            z, eps = torch.from_numpy(z), torch.from_numpy(np.ascontiguousarray(eps))
        # Clones leave inference mode (a generator may run under torch.inference_mode).
        with torch.inference_mode(False):
            zz = z.unsqueeze(0).expand(M, *z.shape).reshape(shape).clone()
            ee = eps.reshape(shape).clone()
            uu, cc = _tile(u, M, B), _tile(cond, M, B)
            if route == "vjp":
                with torch.enable_grad():
                    x = zz.requires_grad_(True)
                    out = self._call(fn, x, uu, cc, 1, M * B, "torch", detach=False)
                    if out.requires_grad:
                        (tangent,) = torch.autograd.grad(out, x, grad_outputs=ee, allow_unused=True)
                    else:
                        tangent = None
                    if tangent is None:  # v does not depend on z: J = 0
                        tangent = torch.zeros_like(x)
                    out, tangent = out.detach(), tangent.detach()
            else:
                ctx = contextlib.nullcontext()
                if route == "jvp-math":
                    from torch.nn.attention import SDPBackend, sdpa_kernel

                    ctx = sdpa_kernel([SDPBackend.MATH])
                with torch.no_grad(), ctx:
                    try:
                        out, tangent = torch.func.jvp(lambda x: fn(x, uu, cc), (zz,), (ee,))
                    except FlowguardError:
                        raise
                    except Exception as exc:
                        raise StageError(_STAGE, f"velocity_fn raised {type(exc).__name__}: {exc}") from exc
                if not _is_torch(out) or tuple(out.shape) != shape:
                    got = tuple(out.shape) if _is_torch(out) else type(out).__name__
                    raise StageError(_STAGE, f"velocity_fn returned shape {got} for input {shape}")
            with torch.no_grad():
                g = (tangent.reshape(M, B, -1).double() * ee.reshape(M, B, -1).double()).sum(-1).T
                bad = ~torch.isfinite(out.reshape(M, B, -1)).all(dim=2).all(dim=0)
                bad |= ~torch.isfinite(z.reshape(B, -1)).all(dim=1)
                g, bad = g.cpu().numpy(), bad.cpu().numpy()
        return _result(g, bad, "vjp" if route == "vjp" else "jvp", M, None)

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


def _no_grad(backend: str):
    """torch.no_grad() for a torch field (difference methods need no graph), else a no-op."""
    if backend == "torch":
        return _TORCH.no_grad() if _TORCH is not None else _torch().no_grad()
    return _NULL_CTX


_NULL_CTX = __import__("contextlib").nullcontext()  # reusable: it holds no state


def _result(g: np.ndarray, bad: np.ndarray, method: str, num_evals: int, delta) -> SensitivityResult:
    g = np.asarray(g, dtype=np.float64)
    M = g.shape[1]
    with np.errstate(invalid="ignore", over="ignore"):
        g_mean = g.sum(axis=1) / M
        dev = g - g_mean[:, None]
        R = np.sqrt(np.einsum("bm,bm->b", dev, dev) / M)  # NaN when g holds NaN/inf
    bad = bad | (R != R) | (R == np.inf)
    if bad.any():
        R[bad] = np.inf
    for arr in (g, g_mean, R, bad) if delta is None else (g, g_mean, R, bad, delta):
        arr.setflags(write=False)
    return SensitivityResult(R, g, g_mean, method, int(num_evals), bad, delta)


def relative_error(res: SensitivityResult, ref: SensitivityResult) -> float:
    """Error of ``res`` against ``ref`` (same probes): max over rows of std_m(g - g_ref) / R_ref.

    It bounds the relative error of R (``|std(a) - std(b)| <= std(a - b)``) and, unlike
    ``|R - R_ref| / R_ref``, does not depend on the lucky sign of the errors of one probe
    draw, so one calibration call estimates it reliably. A floor keeps an isotropic field
    (R_ref ~ 0) from dividing by zero.
    """
    dg = res.g - ref.g
    spread = np.sqrt(np.mean((dg - dg.mean(axis=1, keepdims=True)) ** 2, axis=1))
    floor = 1e-6 * np.abs(ref.g).max(axis=1) + 1e-300
    return float(np.max(spread / np.maximum(ref.R, floor)))


def _mentions_forward_ad(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "forward ad" in text or "forward-mode" in text or "forward mode" in text or "jvp" in text


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:200]


# ----------------------------------------------------------------------------- streaming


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


class InstabilityMonitor:
    """Streaming Stage 2: a :class:`~flowguard.protocols.ProbeHook` that measures R once per step.

    The Gate calls :meth:`begin_step`, hands the monitor to ``generator.sample(..., probe=monitor)``,
    then reads :meth:`end_step`. The generator calls the monitor at each ODE step; it measures at
    the first call with ``u >= probe_time`` (so ``probe_time=0.0`` with NFE = 1 probes the only
    step) and ignores the rest. A call never raises and never touches the generator's autograd
    graph or global random state: failures become a reading with ``R = inf`` and ``error`` set.

    Args:
        velocity_fn: the field for :meth:`measure`; the hook uses the one the generator passes.
        tau_stab: threshold on R (the paper's 5.0).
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
        tau_stab: float = 5.0,
        probe_time: float = 0.0,
        num_probes: int = 16,
        method: str = "auto",
        seed: Optional[int] = None,
        *,
        delta: Optional[float] = None,
        dtype: Any = None,
        history_size: int = 10000,
    ):
        if not (isinstance(tau_stab, (int, float)) and math.isfinite(tau_stab) and tau_stab >= 0):
            raise ConfigError(f"tau_stab must be a finite float >= 0; got {tau_stab!r}")
        if not (isinstance(probe_time, (int, float)) and math.isfinite(probe_time)):
            raise ConfigError(f"probe_time must be a finite float; got {probe_time!r}")
        if isinstance(history_size, bool) or not isinstance(history_size, int) or history_size < 1:
            raise ConfigError(f"history_size must be an int >= 1; got {history_size!r}")
        self.velocity_fn = velocity_fn
        self.tau_stab = float(tau_stab)
        self.probe_time = float(probe_time)
        self.sensitivity = DirectionalSensitivity(velocity_fn, num_probes, method, delta, dtype, seed)
        self.history: deque = deque(maxlen=history_size)
        self.events: deque = deque(maxlen=history_size)
        self._step = 0
        self.begin_step()

    @property
    def num_probes(self) -> int:
        return self.sensitivity.num_probes

    @property
    def method(self) -> str:
        return self.sensitivity.method

    def begin_step(self) -> None:
        """Start a generation step: forget any measurement of the previous one."""
        self._reading: Optional[InstabilityReading] = None
        self._calls = 0
        self._last_u = float("nan")

    def __call__(self, velocity_fn: Callable, z: Any, u: Any, cond: Any = None, v: Any = None) -> None:
        """The hook: measure R at the first call of this step with ``u >= probe_time``."""
        self._calls += 1
        if self._reading is not None:
            return None
        try:
            uval = _time_of(u)
        except Exception as exc:  # a hook never raises into the generator
            self._reading = self._failed(float("nan"), f"unreadable ODE time u: {_short(exc)}", 0.0)
            return None
        self._last_u = uval
        if uval < self.probe_time - 1e-9:
            return None
        self._reading = self._measure(velocity_fn, z, u, uval, cond, v)
        return None

    def end_step(self) -> InstabilityReading:
        """The step's reading; records it in ``history`` (and ``events`` when triggered)."""
        reading = self._reading
        if reading is None:
            if self._calls == 0:
                why = "not probed: the generator never called the Stage 2 hook"
            else:
                why = (f"not probed: the hook was called {self._calls} times but u "
                       f"(last {self._last_u:.3g}) never reached probe_time {self.probe_time:.3g}")
            reading = InstabilityReading(float("nan"), float("nan"), float("nan"), False, False,
                                         False, None, why, 0.0, None, 0, self._step)
        self.history.append(reading)
        if reading.triggered:
            self.events.append(reading)
        self._step += 1
        self.begin_step()
        return reading

    def measure(self, z: Any, u: Any, cond: Any = None, v: Any = None) -> InstabilityReading:
        """One measurement with the monitor's own ``velocity_fn``, recorded like a generation step."""
        if self.velocity_fn is None:
            raise ConfigError("InstabilityMonitor.measure needs the velocity_fn given to the constructor")
        self.begin_step()
        try:
            uval = _time_of(u)
        except Exception as exc:
            self._reading = self._failed(float("nan"), f"unreadable ODE time u: {_short(exc)}", 0.0)
        else:
            self._reading = self._measure(self.velocity_fn, z, u, uval, cond, v)
        return self.end_step()

    def warm_up(self, z: Any, u: Any, cond: Any = None, v: Any = None, velocity_fn: Optional[Callable] = None) -> str:
        """Calibrate ``method="auto"`` before streaming, so no generation step pays for it.

        Returns the method the monitor will use; records nothing. Raises like
        :meth:`DirectionalSensitivity.calibrate` (this is a setup call, not the hook).
        """
        if self.sensitivity.method != "auto":
            return self.sensitivity.method
        return self.sensitivity.calibrate(z, u, cond, v, velocity_fn if velocity_fn is not None else self.velocity_fn)

    def reset(self) -> None:
        """Forget the history, the events and the step counter (the auto choice is kept)."""
        self.history.clear()
        self.events.clear()
        self._step = 0
        self.begin_step()

    def _measure(self, fn, z, u, uval, cond, v) -> InstabilityReading:
        t0 = time.perf_counter()
        fn = fn if fn is not None else self.velocity_fn
        try:
            if fn is None:
                raise ConfigError("no velocity_fn: the generator passed None and the monitor has none")
            res = self.sensitivity._evaluate(fn, z, u, cond, None, v)
        except Exception as exc:  # a hook never raises into the generator
            return self._failed(uval, _short(exc), 1e3 * (time.perf_counter() - t0))
        latency = 1e3 * (time.perf_counter() - t0)
        i = int(np.argmax(res.R))
        R = float(res.R[i])
        nonfinite = bool(res.nonfinite.any())
        triggered = nonfinite or R > self.tau_stab
        if nonfinite:
            reason = "non-finite latent or velocity: R = inf"
        elif triggered:
            reason = f"R {R:.4g} > tau_stab {self.tau_stab:.4g}"
        else:
            reason = f"R {R:.4g} <= tau_stab {self.tau_stab:.4g}"
        return InstabilityReading(R, float(res.g_mean[i]), uval, True, nonfinite, triggered, None,
                                  reason, latency, res.method, res.num_evals, self._step)

    def _failed(self, uval, error, latency) -> InstabilityReading:
        return InstabilityReading(float("inf"), float("nan"), uval, True, False, True, error,
                                  f"Stage 2 measurement failed: {error}", latency, None, 0, self._step)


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
