"""The methods that compute g = eps^T J eps: finite differences (forward, central) and autodiff (jvp, vjp).

:class:`_Methods` is a mixin of :class:`~flowguard.instability.DirectionalSensitivity`; it
holds the arithmetic of each method, the estimator holds the probes, the preparation of z and v,
and the ``"auto"`` choice.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import ConfigError, FlowguardError, StageError

from .backends import _is_torch, _machine_eps, _no_grad, _torch
from .pytree import _detach, _tile
from .results import SensitivityResult

_STAGE = "instability"


class UnsafeStepWarning(UserWarning):
    """A finite-difference step is so small that rounding dominates g for the dtype."""


class ForwardADFallbackWarning(UserWarning):
    """Forward-mode AD failed on the field (e.g. a fused SDPA kernel); another route was used."""


class _Methods:
    """g by each method on the stacked (M * B) batch; see the module docstring."""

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

