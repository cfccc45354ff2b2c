"""Stage 2: DirectionalSensitivity and InstabilityMonitor against analytic and float64 references."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from flowguard.errors import ConfigError, InputValidationError, StageError  # noqa: E402
from flowguard.instability import (  # noqa: E402
    COST_ORDER,
    METHODS,
    PAPER_DELTA,
    DirectionalSensitivity,
    ForwardADFallbackWarning,
    InstabilityMonitor,
    InstabilityReading,
    SensitivityResult,
    UnsafeStepWarning,
    relative_error,
)
from flowguard.protocols import ProbeHook  # noqa: E402

torch.set_num_threads(1)


def _unit(e):
    return e / e.norm(dim=-1, keepdim=True)


def _init(model, gain, seed=0):
    """Variance-preserving init: J = dv/dz of order one, like a trained velocity field."""
    gen = torch.Generator().manual_seed(seed)
    for mod in model.modules():
        if isinstance(mod, nn.Linear):
            with torch.no_grad():
                mod.weight.normal_(0.0, gain / math.sqrt(mod.in_features), generator=gen)
                mod.bias.normal_(0.0, 0.1, generator=gen)
    return model.eval()


class MLP(nn.Module):
    def __init__(self, d=32, width=64, cdim=8):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d + cdim + 1, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, d))

    def forward(self, z, u, c):
        t = torch.as_tensor(u, dtype=z.dtype).reshape(-1, 1).expand(z.shape[0], 1)
        return self.net(torch.cat([z, c, t], dim=-1))


class TinyTransformer(nn.Module):
    """z (B, 32) as 4 tokens of 8; attention by plain ops or by F.scaled_dot_product_attention."""

    def __init__(self, width=32, heads=2, sdpa=False):
        super().__init__()
        self.sdpa, self.heads = sdpa, heads
        self.inp, self.qkv, self.o = nn.Linear(8, width), nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.n1, self.n2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))
        self.out = nn.Linear(width, 8)

    def forward(self, z, u, c=None):
        B = z.shape[0]
        x = self.inp(z.reshape(B, 4, 8))
        q, k, v = self.qkv(self.n1(x)).view(B, 4, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        if self.sdpa:
            a = F.scaled_dot_product_attention(q, k, v)
        else:
            a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1) @ v
        x = x + self.o(a.transpose(1, 2).reshape(B, 4, -1))
        x = x + self.ff(self.n2(x))
        return self.out(x).reshape(B, 32)


def _reference_R(model, z, u, cond, probes):
    """R from the full float64 Jacobian, z (1, d), probes (M, d)."""
    m64 = copy.deepcopy(model).double()
    c64 = None if cond is None else cond.double()
    J = torch.autograd.functional.jacobian(lambda x: m64(x[None], u, c64)[0], z[0].double())
    e = _unit(probes.double())
    g = ((e @ J.T) * e).sum(1)
    return g, float(g.std(unbiased=False))


# ----------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_linear_field_matches_quadratic_form(method, dtype):
    gen = torch.Generator().manual_seed(1)
    d, M, B = 12, 8, 3
    A = torch.randn(d, d, generator=gen, dtype=torch.float64)
    field = lambda z, u, c: z @ A.T.to(z.dtype)  # noqa: E731
    z = torch.randn(B, d, generator=gen, dtype=torch.float64)
    probes = torch.randn(M, d, generator=gen, dtype=torch.float64)
    e = _unit(probes)
    g_exact = np.einsum("md,de,me->m", e.numpy(), A.numpy(), e.numpy())
    res = DirectionalSensitivity(field, M, method)(z.to(dtype), 0.5, probes=probes.to(dtype))
    # exact methods to rounding; differences of a linear field have no truncation error
    exact = method in ("jvp", "vjp")
    tol = {torch.float64: 1e-12 if exact else 1e-6, torch.float32: 2e-5 if exact else 5e-3}[dtype]
    assert res.g.shape == (B, M) and res.R.shape == (B,)
    np.testing.assert_allclose(res.g, np.broadcast_to(g_exact, (B, M)), atol=tol * np.abs(A.numpy()).max())
    np.testing.assert_allclose(res.R, np.std(res.g, axis=1), rtol=1e-12)
    np.testing.assert_allclose(res.g_mean, res.g.mean(axis=1), rtol=1e-12)
    assert res.method == method and not res.nonfinite.any()


@pytest.mark.parametrize("method", ["forward-diff", "central-diff"])
def test_numpy_callable_linear_field(method):
    rng = np.random.default_rng(2)
    d, M = 10, 6
    A = rng.standard_normal((d, d))
    z = rng.standard_normal((2, d))
    probes = rng.standard_normal((2, M, d))  # per-row probes, (B, M, d)
    res = DirectionalSensitivity(lambda z, u, c: z @ A.T, M, method)(z, 0.0, probes=probes)
    e = probes / np.linalg.norm(probes, axis=-1, keepdims=True)
    np.testing.assert_allclose(res.g, np.einsum("bmd,de,bme->bm", e, A, e), atol=1e-6)
    assert res.num_evals == (M + 1 if method == "forward-diff" else 2 * M)


def test_numpy_callable_rejects_autodiff_and_auto_picks_a_difference():
    A = np.diag(np.arange(1.0, 6.0))
    field = lambda z, u, c: z @ A  # noqa: E731
    with pytest.raises(ConfigError, match="torch"):
        DirectionalSensitivity(field, 4, "jvp")(np.ones((1, 5)), 0.0)
    ds = DirectionalSensitivity(field, 8, "auto", seed=0)
    res = ds(np.ones((1, 5)), 0.0)
    assert res.method == "forward-diff" == ds.calibration_.method


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 8), st.integers(2, 6), st.integers(0, 10_000))
def test_property_g_is_the_quadratic_form(d, M, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((d, d))
    probes = rng.standard_normal((M, d))
    res = DirectionalSensitivity(lambda z, u, c: z @ A.T, M, "central-diff")(rng.standard_normal((1, d)), 0.3, probes=probes)
    e = probes / np.linalg.norm(probes, axis=1, keepdims=True)
    np.testing.assert_allclose(res.g[0], np.einsum("md,de,me->m", e, A, e), atol=1e-7 * (1 + np.abs(A).max()))


def test_isotropic_field_has_zero_R():
    res = DirectionalSensitivity(lambda z, u, c: -2.0 * z, 16, "jvp", seed=0)(torch.randn(2, 20, dtype=torch.float64), 0.0)
    np.testing.assert_allclose(res.g, -2.0, rtol=1e-12)
    np.testing.assert_allclose(res.R, 0.0, atol=1e-12)


def test_mean_sensitivity_converges_to_trace_over_d():
    d, M = 64, 4000
    a = torch.linspace(-3.0, 5.0, d, dtype=torch.float64)
    ds = DirectionalSensitivity(lambda z, u, c: z * a, M, "jvp", seed=3)
    res = ds(torch.randn(1, d, dtype=torch.float64), 0.0)
    se = res.g.std() / math.sqrt(M)
    assert abs(res.g_mean[0] - float(a.sum()) / d) < 5 * se
    # and the spread matches the analytic std of e^T diag(a) e on the unit sphere
    var = 2.0 / (d + 2) * float(((a - a.mean()) ** 2).mean())
    assert res.R[0] == pytest.approx(math.sqrt(var), rel=0.1)


# ----------------------------------------------------------------------------- float64 references


def _field_and_input(kind):
    gen = torch.Generator().manual_seed(4)
    if kind == "mlp":
        model, cond = _init(MLP(), 1.7), torch.randn(1, 8, generator=gen)
    else:
        model, cond = _init(TinyTransformer(), 1.0), None
    return model, torch.randn(1, 32, generator=gen), cond, torch.randn(16, 32, generator=gen)


@pytest.mark.parametrize("kind", ["mlp", "transformer"])
def test_float32_methods_against_float64_jacobian(kind, record_property):
    model, z, cond, probes = _field_and_input(kind)
    g_ref, R_ref = _reference_R(model, z, 0.4, cond, probes)
    errs = {}
    for method in METHODS:
        res = DirectionalSensitivity(model, 16, method)(z, 0.4, cond, probes=probes)
        errs[method] = abs(res.R[0] - R_ref) / R_ref
    record_property("relative_errors", errs)
    assert errs["jvp"] < 1e-4 and errs["vjp"] < 1e-4
    assert errs["central-diff"] < 1e-3
    assert errs["forward-diff"] < 2e-2  # sound default step: far better than the paper's step


@pytest.mark.parametrize("kind", ["mlp", "transformer"])
def test_paper_step_in_float32_is_off(kind, record_property):
    model, z, cond, probes = _field_and_input(kind)
    _, R_ref = _reference_R(model, z, 0.4, cond, probes)
    with pytest.warns(UnsafeStepWarning, match="below the safe bound"):
        paper = DirectionalSensitivity(model, 16, "forward-diff", delta=PAPER_DELTA)(z, 0.4, cond, probes=probes)
    central = DirectionalSensitivity(model, 16, "central-diff")(z, 0.4, cond, probes=probes)
    err_paper = abs(paper.R[0] - R_ref) / R_ref
    err_central = abs(central.R[0] - R_ref) / R_ref
    print(f"{kind}: paper delta=1e-6 float32 rel. error of R {err_paper:.3g}, central {err_central:.2g}")
    record_property("paper_delta_error", err_paper)
    assert err_paper > 10 * err_central


def test_paper_step_is_fine_in_float64():
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnsafeStepWarning)
        DirectionalSensitivity(lambda z, u, c: z, 4, "forward-diff", delta=PAPER_DELTA)(torch.ones(1, 8, dtype=torch.float64), 0.0)


def test_relative_error_bounds_the_error_of_R():
    model, z, cond, probes = _field_and_input("mlp")
    g_ref, R_ref = _reference_R(model, z, 0.4, cond, probes)
    ref = SensitivityResult(np.array([R_ref]), g_ref.numpy()[None], g_ref.numpy()[None].mean(1), "ref", 0, np.array([False]))
    res = DirectionalSensitivity(model, 16, "forward-diff")(z, 0.4, cond, probes=probes)
    assert abs(res.R[0] - R_ref) / R_ref <= relative_error(res, ref) + 1e-15


def test_given_v_needs_only_the_probe_evaluations():
    model, z, cond, probes = _field_and_input("mlp")
    calls = []
    counted = lambda zz, u, c: calls.append(zz.shape[0]) or model(zz, u, c)  # noqa: E731
    with torch.no_grad():
        v = model(z, 0.4, cond)
    ds = DirectionalSensitivity(counted, 16, "forward-diff")
    with_v = ds(z, 0.4, cond, probes=probes, v=v)
    without = ds(z, 0.4, cond, probes=probes)
    assert calls == [16, 17]  # one batched call each: M rows with v, M + 1 without
    assert with_v.num_evals == 16 and without.num_evals == 17
    np.testing.assert_allclose(with_v.R, without.R, rtol=5e-2)


def test_auto_calibrates_once_and_picks_an_accurate_method():
    model, z, cond, _ = _field_and_input("transformer")
    calls = []
    counted = lambda zz, u, c: calls.append(1) or model(zz, u, c)  # noqa: E731
    ds = DirectionalSensitivity(counted, 16, "auto", seed=0)
    first = ds(z, 0.4, cond)
    n_calib = len(calls)
    second = ds(z, 0.4, cond)
    cal = ds.calibration_
    assert cal.method == first.method == second.method
    assert cal.errors[cal.method] <= cal.tolerance
    # the cheapest accurate method: every cheaper one was tried and found inaccurate
    cheaper = COST_ORDER[: COST_ORDER.index(cal.method)]
    assert all(cal.errors[m] > cal.tolerance for m in cheaper)
    assert len(calls) == n_calib + 1  # the cached choice costs one batched call


def test_auto_takes_forward_diff_where_it_is_accurate():
    ds = DirectionalSensitivity(lambda z, u, c: z * torch.arange(1.0, 9.0, dtype=z.dtype), 8, "auto", seed=0)
    assert ds(torch.randn(1, 8, dtype=torch.float64), 0.0).method == "forward-diff"  # linear: no truncation error


# ----------------------------------------------------------------------------- batching and conditions


def test_batched_rows_equal_row_by_row_with_structured_cond():
    gen = torch.Generator().manual_seed(5)
    B, d, M = 3, 6, 5
    W = torch.randn(d, d, generator=gen, dtype=torch.float64)

    def field(z, u, cond):
        scale, extra = cond["scale"], cond["pair"]
        assert scale.shape == (z.shape[0], 1) and extra[0].shape == (z.shape[0], d) and extra[1].shape == (7,)
        assert torch.is_tensor(u) and u.shape == (z.shape[0],)
        return torch.tanh(z @ W) * scale * (1 + u[:, None]) + extra[0] * z**2 + extra[1].sum()

    z = torch.randn(B, d, generator=gen, dtype=torch.float64)
    cond = {"scale": torch.rand(B, 1, generator=gen, dtype=torch.float64) + 0.5,
            "pair": (torch.randn(B, d, generator=gen, dtype=torch.float64), torch.ones(7, dtype=torch.float64))}
    u = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    probes = torch.randn(B, M, d, generator=gen, dtype=torch.float64)
    for method in METHODS:
        ds = DirectionalSensitivity(field, M, method)
        full = ds(z, u, cond, probes=probes)
        for b in range(B):
            row_cond = {"scale": cond["scale"][b : b + 1], "pair": (cond["pair"][0][b : b + 1], cond["pair"][1])}
            row = ds(z[b : b + 1], u[b : b + 1], row_cond, probes=probes[b : b + 1])
            np.testing.assert_allclose(full.g[b], row.g[0], rtol=1e-6, err_msg=method)


def test_dtype_sets_the_default_step():
    z = torch.randn(1, 16)
    r32 = DirectionalSensitivity(lambda z, u, c: z, 4, "forward-diff")(z, 0.0)
    r16 = DirectionalSensitivity(lambda z, u, c: z, 4, "forward-diff", dtype="float16")(z, 0.0)
    scale = max(float(z.norm()), 1.0)
    assert r32.delta[0] == pytest.approx(math.sqrt(np.finfo(np.float32).eps) * scale)
    assert r16.delta[0] == pytest.approx(math.sqrt(np.finfo(np.float16).eps) * scale)
    rc = DirectionalSensitivity(lambda z, u, c: z, 4, "central-diff")(z, 0.0)
    assert rc.delta[0] == pytest.approx(np.finfo(np.float32).eps ** (1 / 3) * scale)


def test_seed_makes_probes_reproducible_and_leaves_global_rng_alone():
    model, z, cond, _ = _field_and_input("mlp")
    state = torch.get_rng_state()
    a = DirectionalSensitivity(model, 16, "vjp", seed=7)(z, 0.4, cond)
    b = DirectionalSensitivity(model, 16, "vjp", seed=7)(z, 0.4, cond)
    c = DirectionalSensitivity(model, 16, "vjp", seed=8)(z, 0.4, cond)
    assert torch.equal(state, torch.get_rng_state())
    np.testing.assert_array_equal(a.g, b.g)
    assert not np.array_equal(a.g, c.g)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("method", METHODS)
def test_nonfinite_latent_or_velocity_gives_inf(method):
    def field(z, u, c):
        out = z * torch.arange(1.0, z.shape[1] + 1, dtype=z.dtype)
        return torch.where(z[:, :1] > 50, torch.full_like(out, float("nan")), out)

    z = torch.randn(4, 6, dtype=torch.float64)
    z[1, 2] = float("nan")
    z[2, 0] = 100.0  # the field returns NaN for this row
    res = DirectionalSensitivity(field, 8, method, seed=0)(z, 0.0)
    assert res.nonfinite.tolist() == [False, True, True, False]
    assert np.isinf(res.R[1:3]).all() and np.isfinite(res.R[[0, 3]]).all()


def test_nonfinite_given_v_and_inf_latent_flagged():
    ds = DirectionalSensitivity(lambda z, u, c: 0.0 * z, 4, "forward-diff", seed=0)  # ignores z entirely
    z = torch.zeros(2, 5)
    z[0, 0] = float("inf")
    res = ds(z, 0.0)
    assert res.nonfinite.tolist() == [True, False] and np.isinf(res.R[0])
    v = torch.zeros(2, 5)
    v[1, 3] = float("nan")
    assert ds(torch.zeros(2, 5), 0.0, v=v).nonfinite.tolist() == [False, True]


@pytest.mark.parametrize(
    "probes, match",
    [
        (torch.randn(4, 7), "probes must have shape"),
        (torch.randn(3, 4, 6), "probes must have shape"),  # B mismatch
        (torch.randn(1, 6), "at least 2"),
        (torch.zeros(4, 6), "zero vector"),
        (torch.full((4, 6), float("nan")), "NaN"),
    ],
)
def test_bad_probes_raise(probes, match):
    ds = DirectionalSensitivity(lambda z, u, c: z, 4, "jvp")
    with pytest.raises(InputValidationError, match=match):
        ds(torch.randn(2, 6), 0.0, probes=probes)


def test_bad_inputs_raise_typed_errors():
    ds = DirectionalSensitivity(lambda z, u, c: z, 4, "central-diff")
    with pytest.raises(InputValidationError, match="z must have shape"):
        ds(torch.randn(6), 0.0)
    with pytest.raises(InputValidationError, match="floating"):
        ds(torch.ones(2, 3, dtype=torch.int64), 0.0)
    with pytest.raises(InputValidationError, match="u must"):
        ds(torch.randn(2, 3), torch.zeros(5))
    with pytest.raises(InputValidationError, match="v must have"):
        ds(torch.randn(2, 3), 0.0, v=torch.zeros(2, 4))
    for kwargs in ({"num_probes": 1}, {"method": "exact"}, {"delta": -1.0}, {"delta": float("nan")},
                   {"dtype": "int32"}, {"backend": "jax"}, {"seed": 1.5}):
        with pytest.raises(ConfigError):
            DirectionalSensitivity(lambda z, u, c: z, **kwargs)


@pytest.mark.parametrize("method", METHODS)
def test_raising_or_misshapen_field_is_wrapped(method):
    def boom(z, u, c):
        raise KeyError("no such condition")

    with pytest.raises(StageError, match="KeyError") as info:
        DirectionalSensitivity(boom, 4, method)(torch.randn(1, 5), 0.0)
    assert info.value.stage == "instability"
    with pytest.raises(StageError, match="shape") as info:
        DirectionalSensitivity(lambda z, u, c: z[:, :2], 4, method)(torch.randn(1, 5), 0.0)
    assert info.value.stage == "instability"


# ----------------------------------------------------------------------------- forward-mode fallback


class _NoForwardAD(torch.autograd.Function):
    """tanh with a backward but no jvp, standing in for a fused kernel without forward AD."""

    @staticmethod
    def forward(ctx, x):
        y = torch.tanh(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return grad * (1 - y * y)


def test_jvp_falls_back_to_vjp_with_a_warning():
    gen = torch.Generator().manual_seed(6)
    W = torch.randn(8, 8, generator=gen, dtype=torch.float64)
    field = lambda z, u, c: _NoForwardAD.apply(z @ W)  # noqa: E731
    z = torch.randn(1, 8, generator=gen, dtype=torch.float64)
    probes = torch.randn(6, 8, generator=gen, dtype=torch.float64)
    ds = DirectionalSensitivity(field, 6, "jvp")
    with pytest.warns(ForwardADFallbackWarning):
        res = ds(z, 0.0, probes=probes)
    assert res.method == "vjp"
    ref = DirectionalSensitivity(lambda z, u, c: torch.tanh(z @ W), 6, "jvp")(z, 0.0, probes=probes)
    np.testing.assert_allclose(res.g, ref.g, rtol=1e-10)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ForwardADFallbackWarning)
        assert ds(z, 0.0, probes=probes).method == "vjp"  # the route is cached: no second warning


def _sdpa_forward_ad_fails() -> bool:
    q = torch.randn(1, 1, 3, 4)
    try:
        torch.func.jvp(lambda x: F.scaled_dot_product_attention(x, x, x), (q,), (q,))
    except Exception:
        return True
    return False


def test_sdpa_field_jvp_is_correct_and_warns_when_forward_mode_is_missing():
    model = _init(TinyTransformer(sdpa=True), 1.0)
    gen = torch.Generator().manual_seed(7)
    z, probes = torch.randn(1, 32, generator=gen), torch.randn(16, 32, generator=gen)
    _, R_ref = _reference_R(model, z, 0.0, None, probes)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = DirectionalSensitivity(model, 16, "jvp")(z, 0.0, probes=probes)
    fallback = [w for w in caught if issubclass(w.category, ForwardADFallbackWarning)]
    assert bool(fallback) == _sdpa_forward_ad_fails()
    assert res.method in ("jvp", "vjp")  # jvp with the math SDPA backend, or reverse mode
    assert abs(res.R[0] - R_ref) / R_ref < 1e-4


def test_transformer_encoder_layer_fast_path():
    torch.manual_seed(0)
    layer = nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True).eval()
    field = lambda z, u, c: layer(z.reshape(z.shape[0], 4, 16)).reshape(z.shape[0], 64)  # noqa: E731
    z, probes = torch.randn(1, 64), torch.randn(8, 64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ForwardADFallbackWarning)
        fast = DirectionalSensitivity(field, 8, "jvp")(z, 0.0, probes=probes)
    exact = DirectionalSensitivity(field, 8, "vjp")(z, 0.0, probes=probes)
    np.testing.assert_allclose(fast.R, exact.R, rtol=1e-4)


# ----------------------------------------------------------------------------- monitor


class FakeGenerator:
    """Euler sampler that calls the probe hook at every step, like a real generator."""

    def __init__(self, field, nfe):
        self.field, self.nfe = field, nfe
        self.calls = 0

    def velocity(self, z, u, cond):
        self.calls += 1
        return self.field(z, u, cond)

    def sample(self, z, cond=None, probe=None):
        for i in range(self.nfe):
            u = i / self.nfe
            with torch.no_grad():
                v = self.velocity(z, u, cond)
            if probe is not None:
                probe(self.velocity, z, u, cond, v=v)
            z = z + v / self.nfe
        return z


def _aniso(z, u, c):
    return z * torch.linspace(-4.0, 4.0, z.shape[1], dtype=z.dtype)


def test_monitor_is_a_probe_hook_and_probes_at_probe_time():
    mon = InstabilityMonitor(probe_time=0.5, num_probes=8, method="forward-diff", seed=0)
    assert isinstance(mon, ProbeHook)
    gen = FakeGenerator(_aniso, nfe=4)
    mon.begin_step()
    gen.sample(torch.randn(1, 16), probe=mon)
    reading = mon.end_step()
    assert isinstance(reading, InstabilityReading)
    assert reading.probed and reading.u == 0.5 and reading.method == "forward-diff"
    assert gen.calls == 4 + 1  # the 4 ODE steps plus one batched probe call (v was handed in)
    assert reading.num_evals == 8 and reading.latency_ms > 0


def test_monitor_probe_time_zero_with_one_step():
    mon = InstabilityMonitor(num_probes=8, method="jvp", seed=0)
    mon.begin_step()
    FakeGenerator(_aniso, nfe=1).sample(torch.randn(1, 16), probe=mon)
    reading = mon.end_step()
    assert reading.probed and reading.u == 0.0 and np.isfinite(reading.R)


def test_monitor_never_probed():
    mon = InstabilityMonitor(probe_time=0.9)
    mon.begin_step()
    r = mon.end_step()
    assert not r.probed and math.isnan(r.R) and not r.triggered and "never called" in r.reason
    mon.begin_step()
    FakeGenerator(_aniso, nfe=2).sample(torch.randn(1, 8), probe=mon)  # u = 0, 0.5 < 0.9
    r = mon.end_step()
    assert not r.probed and "never reached probe_time" in r.reason
    assert len(mon.history) == 2 and len(mon.events) == 0


def test_monitor_triggers_on_tau():
    z = torch.randn(1, 16, dtype=torch.float64)
    low = InstabilityMonitor(_aniso, tau_stab=0.1, num_probes=16, method="jvp", seed=0).measure(z, 0.0)
    high = InstabilityMonitor(_aniso, tau_stab=1e3, num_probes=16, method="jvp", seed=0).measure(z, 0.0)
    assert low.R == high.R > 0.1
    assert low.triggered and ">" in low.reason and not high.triggered and low.error is None


def test_monitor_never_raises_and_records_failures():
    def boom(z, u, c):
        raise RuntimeError("CUDA out of memory")

    mon = InstabilityMonitor(num_probes=4, method="central-diff")
    mon.begin_step()
    assert mon(boom, torch.randn(1, 4), 0.0) is None
    r = mon.end_step()
    assert r.probed and r.triggered and math.isinf(r.R) and "out of memory" in r.error
    bad = torch.randn(1, 4)
    bad[0, 0] = float("nan")
    r = InstabilityMonitor(_aniso, num_probes=4, method="vjp").measure(bad, 0.0)
    assert r.nonfinite and r.triggered and math.isinf(r.R) and r.error is None
    mon.begin_step()
    mon(_aniso, torch.randn(1, 4), "soon")  # unreadable u
    assert mon.end_step().error is not None
    assert len(mon.events) == 2


def test_monitor_history_is_bounded_and_reset():
    mon = InstabilityMonitor(_aniso, tau_stab=0.0, num_probes=4, method="forward-diff", seed=0, history_size=5)
    z = torch.randn(1, 8)
    for _ in range(40):
        mon.measure(z, 0.0)
    assert len(mon.history) == 5 and len(mon.events) == 5
    assert mon.history[-1].step == 39
    mon.reset()
    assert len(mon.history) == 0 and len(mon.events) == 0
    assert InstabilityMonitor().history.maxlen == 10000


@pytest.mark.parametrize("method", list(METHODS) + ["auto"])
def test_monitor_keeps_generator_autograd_and_rng(method):
    model, z, cond, _ = _field_and_input("mlp")
    mon = InstabilityMonitor(num_probes=8, method=method, seed=0)

    def guided_loss(with_probe):
        zz = z.clone().requires_grad_(True)
        v = model(zz, 0.3, cond)  # the generator's graph, e.g. for guidance
        if with_probe:
            mon.begin_step()
            mon(model, zz * 1.0, 0.3, cond, v=v)
            assert mon.end_step().error is None
        loss = (v**2).sum()
        (grad,) = torch.autograd.grad(loss, zz)
        return grad

    state = torch.get_rng_state()
    plain = guided_loss(False)
    probed = guided_loss(True)
    assert torch.equal(state, torch.get_rng_state())
    torch.testing.assert_close(plain, probed, rtol=0, atol=0)
    assert all(p.grad is None for p in model.parameters())


@pytest.mark.parametrize("method", METHODS)
def test_monitor_under_inference_mode(method):
    model, z, cond, _ = _field_and_input("mlp")
    mon = InstabilityMonitor(num_probes=8, method=method, seed=0)
    with torch.inference_mode():
        mon.begin_step()
        mon(model, z.clone(), 0.3, cond.clone())
        r = mon.end_step()
    assert r.error is None and np.isfinite(r.R)


def test_monitor_warm_up_moves_calibration_out_of_the_step():
    model, z, cond, _ = _field_and_input("mlp")
    mon = InstabilityMonitor(model, num_probes=8, method="auto", seed=0)
    chosen = mon.warm_up(z, 0.3, cond)
    assert chosen in METHODS and len(mon.history) == 0
    assert mon.measure(z, 0.3, cond).method == chosen


@pytest.mark.parametrize("change", ["in_place", "numpy_view", "new_object", "field_writes_cond"])
def test_reused_condition_copy_never_goes_stale(change):
    # The difference methods reuse the tiled condition across calls: every way of changing the
    # condition between calls must give the same g as a fresh estimator (no cache).
    gen = torch.Generator().manual_seed(4)
    W = torch.randn(6, 6, generator=gen) / 3
    seen = []

    def field(z, u, c):
        seen.append(c)
        if change == "field_writes_cond":
            c.mul_(2.0)  # a badly behaved field that writes into its input
        return torch.tanh(z @ W.T) * c[:, :1] + c[:, 1:2]

    z = torch.randn(2, 6, generator=gen)
    cond = torch.randn(2, 2, generator=gen)
    probes = torch.randn(4, 6, generator=gen)
    ds = DirectionalSensitivity(field, 4, "central-diff")
    for _ in range(3):
        got = ds(z, 0.5, cond, probes=probes).g
        want = DirectionalSensitivity(field, 4, "central-diff")(z, 0.5, cond.clone(), probes=probes).g
        np.testing.assert_array_equal(got, want)
        if change == "in_place":
            cond.add_(1.0)
        elif change == "numpy_view":
            cond.numpy()[:] *= 1.5  # bypasses the version counter
        elif change == "new_object":
            cond = cond + 1.0
    unchanged = DirectionalSensitivity(field, 4, "central-diff")
    c0 = torch.randn(2, 2, generator=gen)
    unchanged(z, 0.5, c0, probes=probes)
    unchanged(z, 0.5, c0, probes=probes)
    if change != "field_writes_cond":
        assert seen[-1] is seen[-2]  # the unchanged condition's copy was reused
