"""The shipped SafeFlow generator: loading, sampling, the probe hook and physics guidance."""

import numpy as np
import pytest
import torch

from examples.safeflow import CHECKPOINT, load_pretrained
from examples.safeflow.guidance import GuidanceConfig, PhysicsCost, guidance_term, segment_cost
from flowguard.errors import InputValidationError
from flowguard.protocols import MotionGenerator, Segment, has_velocity_field

pytestmark = pytest.mark.skipif(not CHECKPOINT.exists(), reason=f"no shipped checkpoint at {CHECKPOINT}")


@pytest.fixture(scope="module")
def gens():
    return {v: load_pretrained(v) for v in ("flow", "guided", "reflow")}


@pytest.fixture(scope="module")
def emb():
    rng = np.random.default_rng(0)
    e = rng.normal(size=384).astype(np.float32)
    return e / np.linalg.norm(e)  # any unit vector works as a MiniLM-like embedding


def test_protocol_attributes(gens):
    g = gens["reflow"]
    assert isinstance(g, MotionGenerator) and has_velocity_field(g)
    assert (g.history_frames, g.future_frames, g.fps, g.embedding_dim) == (2, 8, 50.0, 384)
    assert len(g.joint_names) == 29 and g.joint_names[0] == "left_hip_pitch_joint"
    assert (gens["flow"].nfe, gens["guided"].nfe, g.nfe) == (10, 10, 1)


@pytest.mark.parametrize("variant", ["flow", "guided", "reflow"])
def test_sample_shapes_finite_and_seeded(gens, emb, variant):
    g = gens[variant]
    h = g.initial_history()

    def first(seed):  # the first sample of a stream (a clocked checkpoint reads the prompt's clock, 0 here)
        g.start_stream()
        return g.sample(h, emb, seed=seed)

    a, b, c = first(3), first(3), first(4)
    assert isinstance(a, Segment) and a.joint_pos.shape == (8, 29) and a.root_pos.shape == (8, 3)
    assert a.is_finite()
    np.testing.assert_array_equal(a.joint_pos, b.joint_pos)
    assert not np.allclose(a.joint_pos, c.joint_pos)
    np.testing.assert_allclose(np.linalg.norm(a.root_quat_wxyz, axis=1), 1.0, atol=1e-9)
    # world frame continues the history: the first new frame is near the last executed one
    assert np.linalg.norm(a.root_pos[0] - h.root_pos[-1]) < 0.1


def test_probe_gets_a_velocity_differentiable_in_z(gens, emb):
    """The probe comes before each forward (v=None), at the point the generator then integrates."""
    g = gens["flow"]
    calls = []

    def probe(velocity_fn, z, u, cond, v=None):
        assert v is None  # handed over before the forward, so a concurrent monitor can overlap it
        zz = z.detach().clone().requires_grad_(True)
        out = velocity_fn(zz, u, cond)
        (grad,) = torch.autograd.grad(out.pow(2).sum(), zz)
        calls.append((u, float(grad.abs().sum()), z.detach().clone(), out.detach()))
        # batch-expandable condition: B copies give B identical velocities
        big = {k: t.expand(3, *t.shape[1:]) for k, t in cond.items()}
        vb = velocity_fn(z.detach().expand(3, -1), u, big)
        assert torch.allclose(vb, vb[:1].expand_as(vb), atol=1e-5)

    g.sample(g.initial_history(), emb, probe=probe, seed=0)
    assert [round(c[0], 6) for c in calls] == [round(k / 10, 6) for k in range(10)]
    assert all(c[1] > 0 for c in calls)
    # the field the probe gets is the one the (unguided) flow integrates: z_{k+1} = z_k + v(z_k) / 10
    for (_, _, z, v), (_, _, z_next, _) in zip(calls, calls[1:]):
        torch.testing.assert_close(z_next, z + v / 10, rtol=1e-4, atol=1e-4)


def test_guided_cost_decreases_along_negative_gradient(gens, emb):
    g = gens["guided"]
    m = g.model
    cond = g.make_cond(g.initial_history(), emb)
    z = torch.randn(4, m.config["latent_dim"], generator=torch.Generator().manual_seed(0)) * 2
    cond = {k: t.expand(4, *t.shape[1:]) for k, t in cond.items()}
    from examples.safeflow.generator import _LatentDecoder

    dec = _LatentDecoder(m)
    # the paper's cost (smoothness and CoM terms are positive on every segment); the checkpoint's
    # teacher may use barriers only, which are zero on a safe segment (next test)
    cost = PhysicsCost(g.kin, GuidanceConfig())
    zz = z.clone().requires_grad_(True)
    c0 = segment_cost(cost, dec, zz, cond, m.feat_mean, m.feat_std)
    (grad,) = torch.autograd.grad(c0.sum(), zz)
    with torch.no_grad():
        c1 = segment_cost(cost, dec, z - 1e-3 * grad / grad.norm(dim=1, keepdim=True), cond, m.feat_mean, m.feat_std)
    assert (c1 < c0.detach()).all()
    term = guidance_term(cost, dec, z, 0.5, cond, m.feat_mean, m.feat_std, GuidanceConfig())
    assert term.abs().max() <= GuidanceConfig().clamp + 1e-7


def test_barrier_only_cost_is_zero_on_a_safe_segment_and_grows_past_each_limit(gens):
    """lam_sm = lam_stab = 0: no push on a segment inside every limit (the sign-like clamped step
    would otherwise damp every motion), a positive cost past the position margin and past the
    speed and acceleration limits of flowguard's G1 (independent of the URDF parse in fk)."""
    from flowguard.robot import RobotSpec

    kin = gens["guided"].kin
    cfg = GuidanceConfig(lam_sm=0.0, lam_stab=0.0, lam_rate=1.0, lam_lim=10.0, lim_margin=0.05, lam_col=0.0)
    cost = PhysicsCost(kin, cfg)
    spec = RobotSpec.g1()
    j = list(kin.joint_names).index("left_knee_joint")
    sj = list(spec.joint_names).index("left_knee_joint")
    hi, vmax = float(spec.q_max[sj]), float(spec.v_max[sj])
    T = 10
    q = torch.zeros(1, T, 29)
    q[..., j] = 0.5
    root = torch.tensor([0.0, 0.0, 0.8]).expand(1, T, 3)
    rpy = torch.zeros(1, T, 3)
    assert float(cost(q, root, rpy)) == 0.0
    inside = q.clone()
    inside[..., j] = hi - 0.06                       # within the limit and outside the margin
    assert float(cost(inside, root, rpy)) == 0.0
    past = q.clone()
    past[:, 2:, j] = hi - 0.01                       # inside the limit, inside the 0.05 rad margin
    assert float(cost.terms(past, root, rpy)["lim"]) > 0
    fast = q.clone()
    fast[:, :, j] = 0.5 + torch.arange(T) * (0.95 * vmax / 50.0)  # 95 % of the speed limit
    assert float(cost.terms(fast, root, rpy)["rate"]) > 0
    slow = q.clone()
    slow[:, :, j] = 0.5 + torch.arange(T) * (0.5 * vmax / 50.0)
    assert float(cost.terms(slow, root, rpy)["rate"]) == 0.0


def test_joint_limit_cost_is_zero_inside_and_quadratic_outside(gens):
    cost = PhysicsCost(gens["guided"].kin, GuidanceConfig())  # the paper's barrier, at the limit
    q = torch.zeros(1, 10, 29)
    root = torch.zeros(1, 10, 3)
    root[..., 2] = 0.75
    rpy = torch.zeros(1, 10, 3)
    assert float(cost.terms(q, root, rpy)["lim"]) == 0.0
    q[0, 5, 3] = float(cost.q_max[3]) + 0.1  # left knee over its upper limit in one future frame
    assert float(cost.terms(q, root, rpy)["lim"]) == pytest.approx(0.01, rel=1e-4)
    inset = PhysicsCost(gens["guided"].kin, GuidanceConfig(lim_margin=0.05))  # starts 0.05 rad inside
    assert float(inset.terms(q, root, rpy)["lim"]) == pytest.approx(0.15 ** 2, rel=1e-4)


def test_bad_inputs_raise(gens, emb):
    g = gens["reflow"]
    h = g.initial_history()
    with pytest.raises(InputValidationError):
        g.sample(h, emb[:100])
    with pytest.raises(InputValidationError):
        g.sample(h, np.full(384, np.nan, np.float32))
    with pytest.raises(InputValidationError):
        g.sample(Segment(np.zeros((2, 23)), np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), 50.0), emb)
    bad = Segment(np.full((2, 29), np.nan), h.root_pos, h.root_quat_wxyz, 50.0)
    with pytest.raises(InputValidationError):
        g.sample(bad, emb)
    with pytest.raises(InputValidationError):
        load_pretrained("diffusion")
