"""Physics cost C of a decoded segment and the guided velocity of the paper (eq. guided_velocity).

C = lam_lim C_lim + lam_col C_col + lam_sm C_sm + lam_stab C_stab with
ReLU-squared joint-limit and sphere self-collision barriers, joint smoothness
sum ||dq||^2 + beta_q ||d2q||^2 and CoM stability sum ||dc||^2 + beta_c ||d2c||^2.

Adaptation (documented): time derivatives are per-frame finite differences (rad/frame,
m/frame at 50 fps), not per-second ones; per-second units would multiply the acceleration
terms by 2500 relative to the velocity terms and make beta meaningless. The two history
frames are prepended so the differences at the segment start are against executed frames.

Two further adaptations, both measured on the validation prompts (benchmarks/bench_generator.py):
the per-element clamp of alpha(u) grad is 1.0 instead of 0.2 (our latent is normalised to unit
variance per element, and alpha >= 500 makes the clamp bind almost everywhere, so it sets the
step: 0.2 cut joint-limit violations by only ~20 %), and the cost is evaluated at the one-step
endpoint estimate z + (1 - u) v rather than at the noisy z_u (``GuidanceConfig.endpoint``);
``GuidanceConfig(clamp=0.2, endpoint=False)`` is the paper's literal setting.
Third round (README "Third round"): because the clamp makes the step sign-like, the smoothness and
CoM terms (non-zero on every segment) pushed every motion toward holding still; the shipped teacher
uses barriers only (``lam_sm = lam_stab = 0``, ``lim_margin``, ``lam_rate``), stored in the checkpoint.

Self-collision (measured on 610 histories from closed-loop reflow rollouts of the validation
prompts, one guided NFE-10 step each). With the paper's lambda_col = 0.01 the collision
gradient on colliding rows is ~1e-4 against ~8e-2 for the smoothness term (~800x smaller; a
violating pair costs only pen^2 ~ 1e-3 m^2, the smoothness term ~1), and its cosine with the
total gradient is about -0.08: the clamped, sign-like step is set by smoothness/CoM terms that
favour holding the current (crouched, hand-at-pelvis) pose, so guidance slightly pushes *into*
collision and the guided rollouts collide more than Flow. ~90 % of colliding frames continue a
history that already collides; the paper's barrier is zero until the screen flags the pair, so it
acts only once contact exists. Collision-aware teacher (``train.py --lam-col 100 --col-buffer
0.02``; the values are stored in the checkpoint and applied by ``load_pretrained``, the dataclass
defaults stay the paper's): lambda_col = 100 brings the collision gradient to ~10x the
smoothness one where it is active (one-step SC 6.1 % -> 3.4 %) and ``col_buffer`` = 0.02 m of
extra barrier clearance lets it act before contact (collision-free histories then never gave a
colliding segment: 0.28 % -> 0.00 %); its closed-loop SC is 1.5 % (0.37x Flow). The NFE-1
student does not copy the escape itself (from already-colliding histories it still collides on
~93 % of frames vs ~55 % for the teacher); distilling on dataset windows plus the previous
student's rollout histories, with screened pairs (reflow.py, "reflow on screened guided pairs"),
it avoids entering collisions (SC 0.38x Flow) but its JV rose (0.40x vs 0.31x), so the shipped
checkpoint is still the lambda_col = 0.01 one (see the readme note).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from .features import decode, euler_zyx_to_matrix
from .fk import G1Kinematics

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class GuidanceConfig:
    """The paper's weights and schedule (SafeFlow, Implementation Details)."""

    lam_lim: float = 1.0
    # The paper's 0.01 (also the shipped checkpoint's). At 0.01 the collision gradient is ~800x
    # smaller than the smoothness one and loses the clamp; train.py --lam-col 100 (module docstring).
    lam_col: float = 0.01
    lam_sm: float = 0.1
    lam_stab: float = 1.0
    beta_q: float = 50.0
    beta_c: float = 10.0
    alpha_start: float = 500.0
    alpha_end: float = 10000.0
    # Adapted (see module docstring): the paper clamps at 0.2; here the clamp binds on nearly
    # every latent element (alpha >= 500), so it is the step size; 0.2 in our unit-variance latent
    # removed only ~20 % of joint-limit violations, 1.0 removed them on the validation prompts.
    clamp: float = 1.0
    endpoint: bool = True  # evaluate C at the one-step estimate z + (1 - u) v instead of at z_u
    # Extra clearance (m) of the collision barrier on top of the sphere file's margin; 0 is the
    # paper's barrier, which is zero (no gradient) until the screen already flags the pair.
    col_buffer: float = 0.0
    # Not in the paper: a barrier on the joint *speed and acceleration* limits that Stage 3 screens
    # (relu(|dq| fps / v_max - rate_margin)^2 + the same for |d2q| fps^2 / a_max). 0 = the paper's
    # cost. With ``lam_sm = lam_stab = 0`` the cost is barriers only: zero (no push) on a safe
    # segment, so the clamped sign-like step no longer damps every motion toward holding still.
    lam_rate: float = 0.0
    # Not in the paper: the position barrier starts this far (rad) inside each joint's range, so
    # the push acts before the screen's limit is crossed (0 = the paper's barrier at the limit).
    lim_margin: float = 0.0
    rate_margin: float = 0.9
    fps: float = 50.0

    def alpha(self, u: float) -> float:
        return self.alpha_start + (self.alpha_end - self.alpha_start) * float(u)


def joint_limits(kin: G1Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) rad, from the shipped G1 data (flowguard/robots/g1) when present, else the URDF."""
    try:
        from flowguard.robot import RobotSpec

        spec = RobotSpec.g1()
        names = list(spec.joint_names)
        idx = [names.index(n) for n in kin.joint_names]
        return np.asarray(spec.q_min, float)[idx], np.asarray(spec.q_max, float)[idx]
    except Exception:  # the helper module may not exist yet; the URDF holds the same limits
        return kin.tree.lower.copy(), kin.tree.upper.copy()


def rate_limits(kin: G1Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """(v_max rad/s, a_max rad/s^2) per joint of ``kin``, the limits flowguard's Stage 3 screens."""
    from flowguard.robot import RobotSpec

    spec = RobotSpec.g1()
    names = list(spec.joint_names)
    idx = [names.index(n) for n in kin.joint_names]
    return np.asarray(spec.v_max, float)[idx], np.asarray(spec.a_max, float)[idx]


def load_spheres(kin: G1Kinematics, path: Optional[Path] = None):
    """Sphere model: (link_idx (K,), offset (K, 3), radius (K,), pairs (P, 2), margin)."""
    path = Path(path or REPO / "flowguard" / "robots" / "g1" / "collision_spheres.toml")
    with open(path, "rb") as fh:
        cfg = tomllib.load(fh)
    names = [s["name"] for s in cfg["sphere"]]
    link = np.array([kin.link_index[s["link"]] for s in cfg["sphere"]])
    off = np.array([s["offset"] for s in cfg["sphere"]], float)
    rad = np.array([s["radius"] for s in cfg["sphere"]], float)
    pairs = np.array([[names.index(p["a"]), names.index(p["b"])] for p in cfg["pair"]])
    return link, off, rad, pairs, float(cfg.get("margin", 0.03))


class PhysicsCost(nn.Module):
    """C(x_ref) of the paper on decoded frames; returns per-sample costs (B,)."""

    def __init__(self, kin: G1Kinematics, config: GuidanceConfig = GuidanceConfig()):
        super().__init__()
        self.kin, self.cfg = kin, config
        lo, hi = joint_limits(kin)
        self.register_buffer("q_min", torch.tensor(lo, dtype=torch.float32))
        self.register_buffer("q_max", torch.tensor(hi, dtype=torch.float32))
        link, off, rad, pairs, margin = load_spheres(kin)
        self.register_buffer("s_link", torch.tensor(link))
        self.register_buffer("s_off", torch.tensor(off, dtype=torch.float32))
        self.register_buffer("s_rad", torch.tensor(rad, dtype=torch.float32))
        self.register_buffer("pairs", torch.tensor(pairs))
        self.margin = margin
        vmax, amax = rate_limits(kin)
        self.register_buffer("v_max", torch.tensor(vmax, dtype=torch.float32))
        self.register_buffer("a_max", torch.tensor(amax, dtype=torch.float32))

    def terms(self, q: torch.Tensor, root: torch.Tensor, rpy: torch.Tensor, n_hist: int = 2) -> dict:
        """The costs (B,) each (``lim``, ``col``, ``sm``, ``stab`` of the paper, ``rate`` of the speed
        and acceleration barrier) on frames (B, T, 29), (B, T, 3), (B, T, 3); the first ``n_hist``
        frames enter only the finite differences."""
        qf = q[:, n_hist:]
        mg = self.cfg.lim_margin
        lim = (torch.relu(qf - (self.q_max - mg)) ** 2 + torch.relu((self.q_min + mg) - qf) ** 2).sum((1, 2))
        R, p = self.kin(q, root, euler_zyx_to_matrix(rpy))
        c = self.kin.com(R, p)  # (B, T, 3)
        centres = self.kin.points(R[:, n_hist:], p[:, n_hist:], self.s_link, self.s_off)
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        d = (centres[..., a, :] - centres[..., b, :]).norm(dim=-1)
        col = (torch.relu(self.s_rad[a] + self.s_rad[b] + self.margin + self.cfg.col_buffer - d) ** 2).sum((1, 2))
        dq, d2q = q.diff(dim=1)[:, n_hist - 1:], q.diff(n=2, dim=1)[:, n_hist - 2:]
        sm = (dq ** 2).sum((1, 2)) + self.cfg.beta_q * (d2q ** 2).sum((1, 2))
        dc, d2c = c.diff(dim=1)[:, n_hist - 1:], c.diff(n=2, dim=1)[:, n_hist - 2:]
        stab = (dc ** 2).sum((1, 2)) + self.cfg.beta_c * (d2c ** 2).sum((1, 2))
        fps, m = self.cfg.fps, self.cfg.rate_margin
        rate = ((torch.relu(dq.abs() * fps / self.v_max - m) ** 2).sum((1, 2))
                + (torch.relu(d2q.abs() * fps ** 2 / self.a_max - m) ** 2).sum((1, 2)))
        return {"lim": lim, "col": col, "sm": sm, "stab": stab, "rate": rate}

    def forward(self, q, root, rpy, n_hist: int = 2) -> torch.Tensor:
        t = self.terms(q, root, rpy, n_hist)
        c = self.cfg
        total = c.lam_lim * t["lim"] + c.lam_col * t["col"] + c.lam_sm * t["sm"] + c.lam_stab * t["stab"]
        return total + c.lam_rate * t["rate"] if c.lam_rate else total


class FootSkate(nn.Module):
    """Foot skating of decoded frames (B,): sum over frames and feet of
    w_contact * relu(v_xy - speed_tol)^2, v_xy the horizontal speed (m/s) of the ankle-roll origin
    and w_contact = clamp(1 - h / contact_height, 0, 1) from the higher of the two frames' sole
    heights h (ankle-roll origin minus ``SOLE_BELOW_ANKLE``). A sole on the floor cannot slide on a
    real robot; the real clips' soles on the floor move at a median 0.02-0.21 m/s per action, the
    generated ones at 0.19-2.3 m/s (``fidelity.skate_speed``, eighth round). Zero on a segment whose
    feet stay put or move only while lifted, so like the barriers it does not push a clean motion.
    Not in the paper, and not in the teacher's guidance: a loss on the NFE-1 student's sample
    (``train.py --student-skate``) and a filter of the teacher's pairs (``--skate-filter``). Measured
    (examples/safeflow/README.md, eighth round): it halves the student's skating but the student pays
    less by moving less (shallower squats) or by lifting both soles, so neither is in the recipe."""

    def __init__(self, kin: G1Kinematics, speed_tol: float = 0.1, contact_height: float = 0.05, fps: float = 50.0):
        super().__init__()
        from .data import SOLE_BELOW_ANKLE

        self.kin, self.speed_tol, self.contact_height, self.fps = kin, speed_tol, contact_height, fps
        self.sole_below_ankle = SOLE_BELOW_ANKLE
        self.register_buffer("feet", torch.tensor([kin.link_index["left_ankle_roll_link"],
                                                   kin.link_index["right_ankle_roll_link"]]))

    def forward(self, q: torch.Tensor, root: torch.Tensor, rpy: torch.Tensor, n_hist: int = 2) -> torch.Tensor:
        """Frames (B, T, 29), (B, T, 3), (B, T, 3); the motion from the last history frame on counts."""
        _, p = self.kin(q, root, euler_zyx_to_matrix(rpy))
        f = p[:, n_hist - 1:, self.feet]                                   # (B, 1 + F, 2, 3)
        speed = f[..., :2].diff(dim=1).norm(dim=-1) * self.fps             # (B, F, 2) m/s
        h = f[..., 2] - self.sole_below_ankle
        h = torch.maximum(h[:, 1:], h[:, :-1])
        w = (1 - h / self.contact_height).clamp(0.0, 1.0)
        return (w * torch.relu(speed - self.speed_tol) ** 2).sum((1, 2))


def decoded_frames(fut_n, cond, feat_mean, feat_std) -> tuple:
    """(q, root, rpy) of ``cond``'s executed history frames followed by the decoded normalised future
    features ``fut_n`` (B, 8, 56): (B, 10, 29), (B, 10, 3), (B, 10, 3)."""
    fut = fut_n * feat_std + feat_mean
    q, root, rpy = decode(fut, cond["hist_rpy"][:, -1, 2], cond["hist_root"][:, -1, :2])
    return (torch.cat([cond["hist_q"], q], 1), torch.cat([cond["hist_root"], root], 1),
            torch.cat([cond["hist_rpy"], rpy], 1))


def segment_cost(cost: PhysicsCost, vae, z, cond, feat_mean, feat_std) -> torch.Tensor:
    """C(Dec(history, z)) per sample (B,), differentiable in z.

    ``cond`` carries the normalised history features and the executed history frames
    (``hist_q`` (B, 2, 29), ``hist_root`` (B, 2, 3), ``hist_rpy`` (B, 2, 3)).
    """
    return decoded_cost(cost, vae.decode(cond["hist"], z), cond, feat_mean, feat_std)


def decoded_cost(cost: PhysicsCost, fut_n, cond, feat_mean, feat_std) -> torch.Tensor:
    """C of already decoded normalised future features ``fut_n`` (B, 8, 56) after ``cond``'s history (B,)."""
    return cost(*decoded_frames(fut_n, cond, feat_mean, feat_std))


def guidance_term(cost, vae, z, u, cond, feat_mean, feat_std, config: GuidanceConfig, v=None) -> torch.Tensor:
    """alpha(u) * grad_z C, clamped per element to +-config.clamp (B, D).

    With ``config.endpoint`` and the velocity ``v``, the cost is taken at the straight-line
    estimate of the final latent, z + (1 - u) v (v held constant), so early steps see the
    motion they are heading to rather than a decoded noisy latent.
    """
    with torch.enable_grad():
        base = z + (1.0 - float(u)) * v if (config.endpoint and v is not None) else z
        zz = base.detach().requires_grad_(True)
        c = segment_cost(cost, vae, zz, cond, feat_mean, feat_std).sum()
        (g,) = torch.autograd.grad(c, zz)
    return (config.alpha(u) * g).clamp(-config.clamp, config.clamp)
