"""The G1 clips of ``../shared/motions``: loading, 50 fps resampling, ground alignment,
prompts, stand windows and the (2, 8) training windows."""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np

from flowguard.errors import InputValidationError

FPS = 50.0
T_HIST, T_FUT = 2, 8
STAND_PROMPTS = ("stand", "stand still", "stand up straight")
SOLE_BELOW_ANKLE = 0.035  # m: ankle-roll origin above the floor when the foot is flat
# the prompt clock (train.py --clock): frames since the prompted action began, read up to 3 s; later
# frames all read as "3 s in", where most one-shot clips (kicks, steps, jumps, squats) have ended
CLOCK_CAP = 150
VAL_CLIPS = (  # one clip per action with >= 3 clips
    "asap_jump_degree_level3", "asap_jump_forward_level3", "asap_kick_level2",
    "asap_side_jump_level2", "asap_single_foot_balance_level2", "asap_squat_level2",
    "asap_step_forward_back_level2", "asap_step_forward_forward_level2", "asap_walk_level2",
    "asap_shoot_level2",
)


def default_motions_dir() -> Path:
    """``$FLOWGUARD_MOTIONS`` or ``<repo>/../shared/motions``."""
    env = os.environ.get("FLOWGUARD_MOTIONS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "motions"


@dataclass
class Clip:
    name: str
    joint_pos: np.ndarray   # (T, 29) rad
    root_pos: np.ndarray    # (T, 3) m, ground-aligned
    root_quat: np.ndarray   # (T, 4) wxyz
    prompts: list
    action: str
    mirrored: bool = False  # a left-right mirror image of the clip ``base_name(name)`` (:func:`mirror_clip`)


MIRROR_SUFFIX = "~mirrored"
# The G1's sagittal mirror (y -> -y) in joint space, in the URDF joint order: joint j of the mirror
# image takes the angle of joint MIRROR_PERM[j] times MIRROR_SIGN[j] (left and right swapped; the
# roll and yaw joints, whose axes the reflection reverses, negated). tests/test_safeflow_mirror.py
# checks it against the URDF with Pinocchio (link poses of the mirrored configuration are the
# reflected link poses of the original, left and right swapped).
MIRROR_PERM = np.r_[6:12, 0:6, 12:15, 22:29, 15:22]
_LEG = [1, -1, -1, 1, 1, -1]           # hip pitch, roll, yaw, knee, ankle pitch, roll
_ARM = [1, -1, -1, 1, -1, 1, -1]       # shoulder pitch, roll, yaw, elbow, wrist roll, pitch, yaw
MIRROR_SIGN = np.array(_LEG + _LEG + [-1, -1, 1] + _ARM + _ARM, dtype=float)  # waist yaw, roll, pitch
_SIDE = re.compile(r"\b(left|right)\b", re.IGNORECASE)


def base_name(clip_name: str) -> str:
    """The recorded clip a (possibly mirrored) clip comes from."""
    return clip_name[: -len(MIRROR_SUFFIX)] if clip_name.endswith(MIRROR_SUFFIX) else clip_name


def swap_sides(prompt: str) -> str:
    """"leap to the left" -> "leap to the right" (and back): the prompt of the mirror image."""
    def flip(m):
        w = {"left": "right", "right": "left"}[m.group(0).lower()]
        return w.capitalize() if m.group(0)[0].isupper() else w
    return _SIDE.sub(flip, prompt)


def mirror_motion(joint_pos: np.ndarray, root_pos: np.ndarray, root_quat: np.ndarray):
    """The reflection y -> -y of a motion: (T, 29) joints, (T, 3) pelvis position, (T, 4) wxyz
    orientation. The pelvis orientation R becomes M R M with M = diag(1, -1, 1), i.e. the
    quaternion (w, x, y, z) -> (w, -x, y, -z)."""
    jp = joint_pos[:, MIRROR_PERM] * MIRROR_SIGN
    rp = root_pos * np.array([1.0, -1.0, 1.0])
    rq = root_quat * np.array([1.0, -1.0, 1.0, -1.0])
    return jp, rp, rq


def mirror_clip(clip: Clip) -> Clip:
    """The clip's left-right mirror image, its prompts' sides swapped ("kick with the right leg" ->
    "kick with the left leg"); the action is the same. A standard augmentation for symmetric
    robots: it doubles the data of every action and balances left and right."""
    jp, rp, rq = mirror_motion(clip.joint_pos, clip.root_pos, clip.root_quat)
    return replace(clip, name=clip.name + MIRROR_SUFFIX, joint_pos=jp, root_pos=rp, root_quat=rq,
                   prompts=[swap_sides(p) for p in clip.prompts], mirrored=True)


def with_mirrored(clips: list) -> list:
    """``clips`` followed by the mirror image of each clip whose image is not in ``clips`` yet."""
    have = {c.name for c in clips}
    return list(clips) + [mirror_clip(c) for c in clips if not c.mirrored and c.name + MIRROR_SUFFIX not in have]


def _slerp(q0, q1, w):
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1, 1))
    s = np.sin(theta)
    small = s < 1e-6
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / np.where(small, 1, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1, s))
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample(joint_pos, root_pos, root_quat, fps: float, target: float = FPS):
    """Linear (joints, position) and slerp (orientation) resampling to ``target`` fps."""
    T = len(joint_pos)
    n = int(np.floor((T - 1) / fps * target)) + 1
    t = np.arange(n) / target * fps
    i0 = np.clip(np.floor(t).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = (t - i0)[:, None]
    jp = (1 - w) * joint_pos[i0] + w * joint_pos[i1]
    rp = (1 - w) * root_pos[i0] + w * root_pos[i1]
    return jp, rp, _slerp(root_quat[i0], root_quat[i1], w)


def read_labels(folder: Path) -> dict:
    """clip -> (action, [prompts]) from ``labels.tsv``."""
    out: dict = {}
    with open(Path(folder) / "labels.tsv", newline="") as fh:
        for row in csv.DictReader(fh, delimiter="\t"):
            a, ps = out.setdefault(row["clip"], (row["action"], []))
            ps.append(row["prompt"])
    return out


def load_clips(folder: Optional[Path] = None, kin=None) -> list:
    """All labelled clips of ``folder``, at 50 fps, ground-aligned."""
    from .fk import G1Kinematics, quat_wxyz_to_matrix
    import torch

    folder = Path(folder or default_motions_dir())
    if not (folder / "labels.tsv").exists():
        raise InputValidationError(f"no labels.tsv in {folder}: pass --motions DIR in the shared/motions layout")
    kin = kin or G1Kinematics()
    clips = []
    for name, (action, prompts) in sorted(read_labels(folder).items()):
        d = np.load(folder / f"{name}.npz", allow_pickle=False)
        jp, rp, rq = resample(d["joint_pos"].astype(float), d["root_pos"].astype(float),
                              d["root_quat_wxyz"].astype(float), float(d["fps"]))
        jp[:, ~d["joint_mask"].astype(bool)] = 0.0
        with torch.no_grad():
            _, p = kin(torch.tensor(jp, dtype=torch.float32), torch.tensor(rp, dtype=torch.float32),
                       quat_wxyz_to_matrix(torch.tensor(rq, dtype=torch.float32)))
        feet = p[:, [kin.link_index["left_ankle_roll_link"], kin.link_index["right_ankle_roll_link"]], 2]
        # the lowest foot over the clip's quiet-ish frames touches the floor (2nd percentile
        # of the per-frame lowest ankle, robust to the few frames that dip below)
        low = float(np.percentile(feet.min(1).values.numpy(), 2))
        rp = rp.copy()
        rp[:, 2] += SOLE_BELOW_ANKLE - low
        clips.append(Clip(name, jp, rp, rq, list(prompts), action))
    return clips


def quiet_frames(clip: Clip, lin: float = 0.08, ang: float = 0.25) -> np.ndarray:
    """(T,) True where pelvis speed < ``lin`` m/s and mean joint speed < ``ang`` rad/s."""
    v = np.linalg.norm(np.diff(clip.root_pos, axis=0), axis=-1) * FPS
    w = np.abs(np.diff(clip.joint_pos, axis=0)).mean(-1) * FPS
    q = np.r_[False, (v < lin) & (w < ang)]
    q[0] = q[1] if len(q) > 1 else False
    return q


def _edge_runs(mask: np.ndarray) -> np.ndarray:
    """Only the quiet run touching the start and the one touching the end of a clip."""
    out = np.zeros_like(mask)
    i = 0
    while i < len(mask) and mask[i]:
        out[i] = True
        i += 1
    i = len(mask) - 1
    while i >= 0 and mask[i]:
        out[i] = True
        i -= 1
    return out


@dataclass
class Windows:
    """Training tuples: ``feat`` (N, 10, 56) unnormalised, ``prompt_ids`` (N, K) indices into
    ``prompts`` (-1 padded), ``clip_ids`` (N,) (-1 for synthetic windows), ``stand`` (N,) bool,
    ``onset`` (N,) bool (quiet history, moving future: the action starts here) and ``weight``
    (N,) sampling weights (see :func:`sampling_weights`)."""

    feat: np.ndarray
    prompt_ids: np.ndarray
    clip_ids: np.ndarray
    stand: np.ndarray
    prompts: list
    onset: Optional[np.ndarray] = None
    weight: Optional[np.ndarray] = None
    synthetic_onset: Optional[np.ndarray] = None
    clock: Optional[np.ndarray] = None


def action_start(clip: Clip) -> int:
    """The clip's first moving frame (after its quiet lead-in); 0 when it never moves."""
    moving = np.flatnonzero(~_edge_runs(quiet_frames(clip)))
    return int(moving[0]) if len(moving) else 0


@dataclass(frozen=True)
class StandPose:
    """The data's standing pose: median over the quiet lead-in frames of the clips.

    ``joint_pos`` (29,) rad, ``height`` m, ``roll``/``pitch`` rad (pelvis). The generator starts
    its rollouts here (``initial_history()``), on the data rather than off it.
    """

    joint_pos: np.ndarray
    height: float
    roll: float
    pitch: float


def stand_pose(clips: list) -> StandPose:
    """Median pose over the quiet frames that start the clips (lead-in idle)."""
    from .features import quat_to_euler_zyx

    q, h, rp = [], [], []
    for c in clips:
        quiet = _edge_runs(quiet_frames(c))
        n = 0
        while n < len(quiet) and quiet[n]:
            n += 1
        if n:
            q.append(c.joint_pos[:n])
            h.append(c.root_pos[:n, 2])
            rp.append(quat_to_euler_zyx(c.root_quat[:n])[:, :2])
    q, h, rp = np.concatenate(q), np.concatenate(h), np.concatenate(rp)
    return StandPose(np.median(q, 0), float(np.median(h)), float(np.median(rp[:, 0])), float(np.median(rp[:, 1])))


def static_windows(poses: np.ndarray, heights: np.ndarray, rp: np.ndarray, kin) -> np.ndarray:
    """(N, 10, 56) feature windows that hold one pose still (zero velocity, feet down).

    Args:
        poses: (N, 29) rad; heights: (N,) m; rp: (N, 2) pelvis roll, pitch, rad.
    """
    from .features import FEAT_DIM, MODELED

    N, L = len(poses), T_HIST + T_FUT
    f = np.zeros((N, L, FEAT_DIM), np.float32)
    f[..., 0], f[..., 1] = np.sin(rp[:, :1]), np.cos(rp[:, :1]) - 1
    f[..., 2], f[..., 3] = np.sin(rp[:, 1:2]), np.cos(rp[:, 1:2]) - 1
    f[..., 7] = heights[:, None]
    f[..., 8:10] = 1.0
    f[..., 10:33] = poses[:, None, list(MODELED)]
    return f


def _blend_stand_windows(clips: list, pose: StandPose, kin, n: int, rng) -> np.ndarray:
    """Static windows at the clips' own quiet poses and at blends between the data's standing
    pose and flowguard's nominal pose (``RobotSpec.g1()``, where the stand fallback ends), so that
    "stand" from any of these holds still."""
    from flowguard.robot import RobotSpec

    spec = RobotSpec.g1()
    nominal = np.asarray(spec.nominal_q, float)
    nom_h = float(spec.nominal_root_pos[2])
    quiet_q, quiet_h, quiet_rp = [], [], []
    from .features import quat_to_euler_zyx

    for c in clips:
        m = _edge_runs(quiet_frames(c))
        if m.any():
            quiet_q.append(c.joint_pos[m])
            quiet_h.append(c.root_pos[m, 2])
            quiet_rp.append(quat_to_euler_zyx(c.root_quat[m])[:, :2])
    quiet_q, quiet_h, quiet_rp = np.concatenate(quiet_q), np.concatenate(quiet_h), np.concatenate(quiet_rp)
    half = n // 2
    i = rng.integers(len(quiet_q), size=half)
    a = rng.random(n - half)[:, None]
    base_rp = np.array([pose.roll, pose.pitch])
    q = np.concatenate([quiet_q[i], (1 - a) * pose.joint_pos + a * nominal])
    h = np.concatenate([quiet_h[i], (1 - a[:, 0]) * pose.height + a[:, 0] * nom_h])
    rp = np.concatenate([quiet_rp[i], (1 - a) * base_rp])
    f = static_windows(q, h, rp, kin)
    _settle(f[: n // 2 * 1], rng)  # half of them: a drifting history that comes to rest
    return f


def _settle(f: np.ndarray, rng) -> None:
    """In place: give windows a slow drifting history (joint and pelvis velocity) that decays
    to rest over the future frames, at the same pose. "stand" then means *come to rest* from
    the small velocities a streamed history carries, not only *stay* at an exact rest."""
    from .features import MODELED

    N = len(f)
    L = T_HIST + T_FUT
    vq = rng.normal(size=(N, len(MODELED))) * rng.uniform(0, 0.01, (N, 1))  # rad/frame (<= ~0.5 rad/s)
    vxy = rng.normal(size=(N, 2)) * rng.uniform(0, 0.004, (N, 1))           # m/frame (<= ~0.2 m/s)
    vyaw = rng.normal(size=(N, 1)) * rng.uniform(0, 0.004, (N, 1))          # rad/frame
    t = np.arange(L) - (T_HIST - 1)                                          # 0 = last history frame
    decay = np.where(t <= 0, 1.0, 0.6 ** np.clip(t, 0, None))               # velocity factor per frame
    q0 = f[:, T_HIST - 1, 10:33].copy()
    # positions: integrate the velocity profile around the last history frame
    steps = np.concatenate([[0.0], decay[1:]])                               # displacement of frame k vs k-1
    cum = np.cumsum(steps) - np.cumsum(steps)[T_HIST - 1]
    f[..., 10:33] = q0[:, None] + cum[None, :, None] * vq[:, None]
    f[..., 33:56] = decay[None, :, None] * vq[:, None]
    f[..., 5:7] = decay[None, :, None] * vxy[:, None]
    f[..., 4] = decay[None, :] * vyaw
    f[:, 0, 33:56], f[:, 0, 4:7] = f[:, 1, 33:56], f[:, 1, 4:7]              # first-frame convention


def read_paraphrases(path: Path) -> dict:
    """action -> [phrasings] from a two-column ``action<TAB>prompt`` TSV (``paraphrases.tsv``)."""
    out: dict = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh, delimiter="\t"):
            out.setdefault(row["action"], []).append(row["prompt"])
    return out


def onset_trajectory(clip: Clip, k: int, pose: StandPose, lead: int, blend: int):
    """Frames "the data's standing pose -> smooth blend -> ``clip[k:]``": ``lead`` still frames
    of ``pose`` placed at the clip's pelvis xy and heading of frame ``k``, then ``blend`` frames
    whose joints, pelvis height and orientation move from that pose onto the clip's frames ``k, k+1,
    ...`` (smoothstep weight) while the pelvis xy velocity ramps up to the clip's, then the clip
    itself (its xy path shifted by what the ramp lagged). Returns (joint_pos (T, 29), root_pos (T, 3),
    root_quat (T, 4) wxyz) with T = lead + len(clip) - k."""
    from .features import euler_zyx_to_quat, quat_to_euler_zyx

    jp, rp, rq = clip.joint_pos[k:], clip.root_pos[k:], clip.root_quat[k:]
    yaw = quat_to_euler_zyx(rq[:1])[0, 2]
    q_st = euler_zyx_to_quat(np.array([pose.roll, pose.pitch, yaw]))
    p_st = np.array([rp[0, 0], rp[0, 1], pose.height])
    s = np.clip((np.arange(len(jp)) + 1) / (blend + 1), 0.0, 1.0)
    a = (s * s * (3 - 2 * s))[:, None]                        # smoothstep: starts and ends at rest
    jb = (1 - a) * pose.joint_pos + a * jp
    pb = (1 - a) * p_st + a * rp
    # the pelvis xy speeds up with the blend instead of catching up with the clip's path (that
    # would overshoot the clip's own speed); after the blend the path is the clip's, shifted
    step = np.diff(rp[:, :2], axis=0) * a[1:]
    pb[:, :2] = rp[0, :2] + np.r_[np.zeros((1, 2)), np.cumsum(step, 0)]
    qb = _slerp(np.broadcast_to(q_st, rq.shape), rq, a)
    return (np.concatenate([np.repeat(pose.joint_pos[None], lead, 0), jb]),
            np.concatenate([np.repeat(p_st[None], lead, 0), pb]),
            np.concatenate([np.repeat(q_st[None], lead, 0), qb]))


def _onset_rows(c, k: int, blend: int, pose: StandPose, kin, lead: int):
    """The (T_HIST + T_FUT)-frame windows of one synthetic onset into clip ``c`` at its frame ``k``
    (:func:`onset_trajectory`) whose history lies in the standing lead or the blend, each with its
    offset ``s`` into the onset."""
    from .features import INCREMENTAL, encode, foot_contacts

    L = T_HIST + T_FUT
    span = lead + blend + L                      # enough to cut every window of the onset
    jp, rp, rq = onset_trajectory(Clip(c.name, c.joint_pos[k:k + span], c.root_pos[k:k + span],
                                       c.root_quat[k:k + span], c.prompts, c.action), 0, pose, lead, blend)
    con = foot_contacts(kin, jp, rp, rq, FPS)
    f = encode(jp, rp, rq, con)
    for s in range(0, min(lead + blend - 1, len(f) - L + 1)):  # a clip may end inside a long blend
        w = f[s:s + L].copy()
        w[0, INCREMENTAL] = w[1, INCREMENTAL]
        yield w, s


ONSET_LEAD = 3  # standing frames before a synthetic onset's blend


def _onset_clips(clips: list, exclude=()):
    """(index, clip, moving frames) of every clip a synthetic onset can start: not in ``exclude``,
    >= 60 frames, with a moving frame before its last 40."""
    for ci, c in enumerate(clips):
        if base_name(c.name) in exclude or len(c.joint_pos) < 60:
            continue
        moving = np.flatnonzero(~_edge_runs(quiet_frames(c))[: len(c.joint_pos) - 40])
        if len(moving):
            yield ci, c, moving


def onset_windows(clips: list, pose: StandPose, kin, per_clip: int, rng, exclude=()) -> tuple:
    """Synthetic onsets: for ``per_clip`` random frames k of each moving clip, the windows of
    :func:`onset_trajectory` (lead 3, blend 10-25 frames = 0.2-0.5 s) whose history lies in the
    standing lead or the blend. They teach what the data barely shows (276 real windows): *start*
    the prompted action from a standing history, the text alone deciding. Returns (feat (N, 10, 56),
    clip index (N,), clock (N,)); clips named in ``exclude`` (validation) are skipped. The clock of a
    window is the clip time of its first future frame counted from the clip's action start
    (:func:`action_start`): the standing lead takes the place of the frames before ``k``."""
    feats, cids, clocks = [], [], []
    for ci, c, moving in _onset_clips(clips, exclude):
        # the first moving frame (the natural start) plus random frames inside the action
        ks = np.r_[moving[0], rng.choice(moving, size=per_clip - 1)]
        for k in ks:
            blend = int(rng.integers(10, 26))
            for w, s in _onset_rows(c, int(k), blend, pose, kin, ONSET_LEAD):
                feats.append(w)
                cids.append(ci)
                clocks.append(max(0, int(k) - int(moving[0]) + s + T_HIST - ONSET_LEAD))
    return np.stack(feats).astype(np.float32), np.array(cids), np.array(clocks, float)


def late_onset_windows(clips: list, pose: StandPose, kin, per_clip: int, rng, exclude=()) -> tuple:
    """Late starts: ``per_clip`` synthetic onsets into each moving clip's natural start (its first
    moving frame), each as if the prompt had come ``d`` frames before the robot began to move
    (d uniform in 1..:data:`CLOCK_CAP`, drawn per onset): the windows of :func:`onset_windows`'s
    natural onset, with the clock ``d`` frames further on. :func:`onset_windows` starts an action
    at a running clock only mid-action (its random frames k); these teach that an action not yet
    begun at a running clock still begins from its first frames (the twenty-second round: a squat
    not started within 0.3 s of the prompt never started). Measured there on the shipped flow's
    continuation, they make it squat less, not more (examples/safeflow/README.md). Same returns and
    ``exclude`` as :func:`onset_windows`."""
    feats, cids, clocks = [], [], []
    for ci, c, moving in _onset_clips(clips, exclude):
        for _ in range(per_clip):
            delay = int(rng.integers(1, CLOCK_CAP + 1))
            blend = int(rng.integers(10, 26))
            for w, s in _onset_rows(c, int(moving[0]), blend, pose, kin, ONSET_LEAD):
                feats.append(w)
                cids.append(ci)
                clocks.append(max(0, delay + s + T_HIST - ONSET_LEAD))
    if not feats:
        return np.zeros((0, T_HIST + T_FUT, 0), np.float32), np.zeros(0, int), np.zeros(0)
    return np.stack(feats).astype(np.float32), np.array(cids), np.array(clocks, float)


def sampling_weights(actions: np.ndarray, onset: np.ndarray, stand_share: float = 0.2,
                     onset_boost: float = 8.0, synthetic_onset: Optional[np.ndarray] = None,
                     onset_share: float = 0.0) -> np.ndarray:
    """Per-window sampling weights: every action gets the same total weight (1 / its window
    count, as DART's 1 / duration), "stand" gets ``stand_share`` of the total, and windows at
    an action's onset count ``onset_boost`` times (the moment the text must decide). With
    ``synthetic_onset`` (N,) bool, those windows get ``onset_share`` of each action's weight."""
    w = np.zeros(len(actions))
    syn = np.zeros(len(actions), bool) if synthetic_onset is None else synthetic_onset
    names = [a for a in np.unique(actions) if a != "stand"]
    for a in names:
        m = (actions == a) & ~syn
        share = (1 - stand_share) / len(names)
        ms = (actions == a) & syn
        if ms.any():
            w[ms] = share * onset_share / ms.sum()
            share *= 1 - onset_share
        w[m] = share / m.sum() * np.where(onset[m], onset_boost, 1.0) / np.mean(np.where(onset[m], onset_boost, 1.0))
    m = actions == "stand"
    if m.any():
        w[m] = stand_share / m.sum()
    return w / w.sum()


def window_actions(win: "Windows", clips: list) -> np.ndarray:
    """(N,) data action of each window: "stand" for stand windows, else its clip's action."""
    return np.array(["stand" if st or c < 0 else clips[c].action for st, c in zip(win.stand, win.clip_ids)])


def boost(actions: np.ndarray, factors: dict) -> np.ndarray:
    """(N,) multiplier per entry: ``factors[action]`` for listed actions, 1 elsewhere; rows of a
    (N, K) ``actions`` array (a prompt shared by several actions) take the largest factor."""
    a = np.asarray(actions)
    f = np.vectorize(lambda x: float(factors.get(x, 1.0)), otypes=[float])(a) if a.size else np.ones(a.shape)
    return f.max(1) if f.ndim == 2 else f


def prompt_actions(win: "Windows", clips: list) -> dict:
    """prompt id -> set of the data actions whose windows carry it (stand windows: "stand")."""
    out: dict = {}
    for pids, a in zip(win.prompt_ids, window_actions(win, clips)):
        for p in pids[pids >= 0]:
            out.setdefault(int(p), set()).add(str(a))
    return out


@dataclass
class PromptBank:
    """The training prompts in the order of the model's ``text_bank`` rows: the stand prompts
    and stand paraphrases first, then every clip's prompts and its action's paraphrases."""
    prompts: list        # [str]
    stand_ids: list      # [int]: the stand prompts' rows
    clip_ids: list       # [[int]] per clip: its prompts' rows
    actions: list        # [set[str]] per row: the data actions it labels ("stand" for stand rows)


def prompt_bank(clips: list, extra_prompts: Optional[dict] = None) -> PromptBank:
    """The prompt bank of :func:`make_windows` (``extra_prompts``: action -> [paraphrases], sides
    swapped on mirrored clips)."""
    extra = extra_prompts or {}
    prompts = list(STAND_PROMPTS) + [p for p in extra.get("stand", ()) if p not in STAND_PROMPTS]
    index = {p: i for i, p in enumerate(prompts)}
    stand_ids = list(range(len(prompts)))
    actions = [{"stand"} for _ in prompts]
    clip_ids = []
    for c in clips:
        ids = []
        more = [swap_sides(p) if c.mirrored else p for p in extra.get(c.action, ())]
        for p in list(c.prompts) + [p for p in more if p not in c.prompts]:
            if p not in index:
                index[p] = len(prompts)
                prompts.append(p)
                actions.append(set())
            ids.append(index[p])
            actions[index[p]].add(c.action)
        clip_ids.append(ids)
    return PromptBank(prompts, stand_ids, clip_ids, actions)


def make_windows(clips: list, kin, stride: int = 1, synthetic_stand: int = 0, seed: int = 0,
                 onset_per_clip: int = 0, onset_share: float = 0.0, extra_prompts: Optional[dict] = None,
                 late_onsets_per_clip: int = 0) -> Windows:
    """Sliding (2 + 8)-frame windows of every clip, labelled per window: quiet windows at clip
    ends get stand prompts, the others the clip's prompts; ``onset`` marks windows with a quiet
    history and a moving future. ``synthetic_stand`` static stand windows are appended
    (:func:`_blend_stand_windows`, clip id -1), and ``onset_per_clip`` synthetic onsets per clip
    (:func:`onset_windows`, with the clip's id and prompts, ``onset_share`` of each action's
    draws), and ``late_onsets_per_clip`` late starts (:func:`late_onset_windows`, counted as
    synthetic onsets; their own random stream, so 0 gives the windows of a run without them).
    ``extra_prompts`` (action -> [phrasings]) adds paraphrases to every clip of an action
    (sides swapped on mirrored clips). ``clock`` (N,): frames from the clip's action start
    (:func:`action_start`) to the window's first future frame, >= 0; stand windows carry a random
    clock in [0, ``CLOCK_CAP``] ("stand" is the same whenever it is asked for)."""
    from .features import INCREMENTAL, encode, foot_contacts

    bank = prompt_bank(clips, extra_prompts)
    prompts, stand_ids = bank.prompts, bank.stand_ids
    feats, pids, cids, stands, onsets, actions, clocks = [], [], [], [], [], [], []
    L = T_HIST + T_FUT
    for ci, c in enumerate(clips):
        con = foot_contacts(kin, c.joint_pos, c.root_pos, c.root_quat, FPS)
        f = encode(c.joint_pos, c.root_pos, c.root_quat, con)
        quiet = _edge_runs(quiet_frames(c))
        ids = bank.clip_ids[ci]
        start = action_start(c)
        for s in range(0, len(f) - L + 1, stride):
            clocks.append(max(0, s + T_HIST - start))
            w = f[s:s + L].copy()
            w[0, INCREMENTAL] = w[1, INCREMENTAL]  # what inference sees for the first history frame
            st = bool(quiet[s:s + L].all())
            feats.append(w)
            pids.append(stand_ids if st else ids)
            cids.append(ci)
            stands.append(st)
            onsets.append(bool(quiet[s:s + T_HIST].all()) and not st)
            actions.append("stand" if st else c.action)
    feat = np.stack(feats)
    syn_onset = [False] * len(feats)
    # every clip's prompt ids, in the order assigned above
    per_clip = {}
    for ci, st, p in zip(cids, stands, pids):
        if not st:
            per_clip.setdefault(ci, p)
    synthetic = []
    if onset_per_clip > 0:
        synthetic.append(onset_windows(clips, stand_pose(clips), kin, onset_per_clip, np.random.default_rng(seed + 7),
                                       exclude=VAL_CLIPS))
    if late_onsets_per_clip > 0:
        synthetic.append(late_onset_windows(clips, stand_pose(clips), kin, late_onsets_per_clip,
                                            np.random.default_rng(seed + 13), exclude=VAL_CLIPS))
    for of, oc, ock in synthetic:
        if len(of) == 0:
            continue
        keep = np.array([c in per_clip for c in oc], bool)
        of, oc = of[keep], oc[keep]
        clocks += list(ock[keep])
        feat = np.concatenate([feat, of])
        pids += [per_clip[c] for c in oc]
        cids += list(oc)
        stands += [False] * len(of)
        onsets += [True] * len(of)
        actions += [clips[c].action for c in oc]
        syn_onset += [True] * len(of)
    if synthetic_stand > 0:
        extra = _blend_stand_windows(clips, stand_pose(clips), kin, synthetic_stand, np.random.default_rng(seed))
        feat = np.concatenate([feat, extra])
        pids += [stand_ids] * len(extra)
        cids += [-1] * len(extra)
        stands += [True] * len(extra)
        onsets += [False] * len(extra)
        actions += ["stand"] * len(extra)
        syn_onset += [False] * len(extra)
        clocks += [0] * len(extra)
    K = max(len(p) for p in pids)
    pid = np.full((len(pids), K), -1, np.int64)
    for i, p in enumerate(pids):
        pid[i, :len(p)] = p
    onset = np.array(onsets)
    syn = np.array(syn_onset)
    stand = np.array(stands)
    clock = np.array(clocks, float)
    # its own stream: the windows and every other draw are those of a run without the clock
    clock[stand] = np.random.default_rng(seed + 11).uniform(0, CLOCK_CAP, int(stand.sum())).round()
    return Windows(feat, pid, np.array(cids), stand, prompts, onset,
                   sampling_weights(np.array(actions), onset, synthetic_onset=syn, onset_share=onset_share),
                   synthetic_onset=syn, clock=clock)
