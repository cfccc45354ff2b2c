"""Text fidelity of G1 motion: does a rollout show the action its prompt asks for?

Two independent readings of one motion (root path + joint angles at 50 fps, world frame, z up,
ground-aligned so that a flat sole touches z = 0):

* **Physical signatures** (:func:`measure`, :func:`shows_action`): a handful of measurements
  per motion (forward/lateral displacement in the heading frame, pelvis drop, flight, foot height,
  single-foot support, joint activity, root drift) and one rule per action, with thresholds set
  from the real clips of ``../shared/motions`` (each rule holds on its own action's clips).
* **Action classifier** (:class:`ActionClassifier`): scikit-learn on pose/velocity features of
  2 s windows of the real clips (label = the clip's action; quiet lead-in/out windows = "stand");
  for a rollout it averages the window probabilities and gives the rank of the prompt's action
  among all actions (R-precision-style retrieval: top-1 / top-3).

Needs numpy, scikit-learn and Pinocchio (foot heights from the G1 URDF); no torch.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

FPS = 50.0
SOLE_BELOW_ANKLE = 0.035   # m: ankle-roll origin above the floor with the foot flat
FLIGHT_CLEARANCE = 0.07    # m: both soles this high = flight (walks on the real clips stay below)
LIFT_CLEARANCE = 0.08      # m: a sole this high is a lifted foot (balance, kick)
DOWN_CLEARANCE = 0.04      # m: a sole below this is on the floor
HERE = Path(__file__).resolve().parent

# Held-out / dev prompt actions -> the data's actions the classifier may answer for them.
ACCEPTED = {
    "walk": ("walk", "walk_stand"),
    "squat": ("squat",),
    "stand": ("stand",),
    "crawl": ("crawl",),
    "kick": ("kick", "airkick", "kick_walk"),
    "jump_forward": ("jump_forward",),
    "side_jump": ("side_jump",),
    "single_foot_balance": ("single_foot_balance",),
    "step": ("step_forward_forward", "step_forward_back"),
    "dance": ("dance", "apt", "waltz"),
}


def read_prompt_set(path: Path) -> list[tuple[str, str]]:
    """(action, prompt) rows of a ``heldout_prompts.tsv`` / ``dev_prompts.tsv`` file."""
    with open(path, newline="") as fh:
        return [(r["action"], r["prompt"]) for r in csv.DictReader(fh, delimiter="\t")]


# ---- geometry ------------------------------------------------------------------------------
def yaw_of(root_quat_wxyz: np.ndarray) -> np.ndarray:
    """(T, 4) wxyz -> (T,) heading (yaw about z), rad."""
    w, x, y, z = np.moveaxis(np.asarray(root_quat_wxyz, float), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def heading_path(root_pos: np.ndarray, root_quat_wxyz: np.ndarray) -> np.ndarray:
    """(T, 2) pelvis xy relative to frame 0, in frame 0's heading frame (x forward, y left), m."""
    yaw0 = yaw_of(root_quat_wxyz[:1])[0]
    d = np.asarray(root_pos, float)[:, :2] - np.asarray(root_pos, float)[0, :2]
    c, s = np.cos(yaw0), np.sin(yaw0)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def local_velocity(root_pos: np.ndarray, root_quat_wxyz: np.ndarray, fps: float = FPS) -> np.ndarray:
    """(T-1, 2) pelvis velocity in the running heading frame of the earlier frame, m/s."""
    yaw = yaw_of(root_quat_wxyz)[:-1]
    d = np.diff(np.asarray(root_pos, float)[:, :2], axis=0) * fps
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


class FootKinematics:
    """Sole heights of the G1 (Pinocchio on the URDF; joint order of the clips)."""

    def __init__(self, urdf: Optional[Path] = None):
        import pinocchio as pin

        from flowguard.robot import RobotSpec, default_g1_urdf

        self.pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf or default_g1_urdf()), pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        names = list(RobotSpec.g1().joint_names)
        # configuration index of each clip joint (free flyer takes q[0:7])
        self.q_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in names])
        self.feet = [self.model.getFrameId(f) for f in ("left_ankle_roll_link", "right_ankle_roll_link")]

    def sole_positions(self, joint_pos, root_pos, root_quat_wxyz) -> np.ndarray:
        """(T, 2, 3) left/right sole point, m: the ankle-roll origin, ``SOLE_BELOW_ANKLE`` lower."""
        pin = self.pin
        out = np.empty((len(joint_pos), 2, 3))
        q = np.zeros(self.model.nq)
        for t in range(len(joint_pos)):
            w, x, y, z = root_quat_wxyz[t]
            q[:3], q[3:7] = root_pos[t], (x, y, z, w)
            q[self.q_index] = joint_pos[t]
            pin.framesForwardKinematics(self.model, self.data, q)
            out[t] = [self.data.oMf[f].translation for f in self.feet]
        out[..., 2] -= SOLE_BELOW_ANKLE
        return out

    def sole_heights(self, joint_pos, root_pos, root_quat_wxyz) -> np.ndarray:
        """(T, 2) left/right sole height above the floor, m (ankle-roll origin minus the sole offset)."""
        return self.sole_positions(joint_pos, root_pos, root_quat_wxyz)[..., 2]


_FEET: Optional[FootKinematics] = None


def sole_positions(joint_pos, root_pos, root_quat_wxyz) -> np.ndarray:
    """(T, 2, 3) sole points with a shared :class:`FootKinematics`."""
    global _FEET
    if _FEET is None:
        _FEET = FootKinematics()
    return _FEET.sole_positions(np.asarray(joint_pos, float), np.asarray(root_pos, float),
                                np.asarray(root_quat_wxyz, float))


def sole_heights(joint_pos, root_pos, root_quat_wxyz) -> np.ndarray:
    """(T, 2) sole heights with a shared :class:`FootKinematics`."""
    return sole_positions(joint_pos, root_pos, root_quat_wxyz)[..., 2]


SKATE_HEIGHT = 0.02  # m: a sole this low is on the floor for the skate measure


def skate_speed(soles: np.ndarray, fps: float = FPS, height: float = SKATE_HEIGHT) -> float:
    """Foot skating of a motion: the median horizontal speed (m/s) of the soles over the frame
    steps where a sole stays below ``height`` (both frames), NaN when no sole touches the floor.
    ``soles`` (T, 2, 3) from :func:`sole_positions`. A planted foot does not slide; the real (retargeted)
    clips' medians are 0.02-0.21 m/s per action (squat 0.03, walk 0.09, dance 0.21; the test bounds them)."""
    soles = np.asarray(soles, float)
    v = np.linalg.norm(np.diff(soles[..., :2], axis=0), axis=-1) * fps
    low = (soles[1:, :, 2] < height) & (soles[:-1, :, 2] < height)
    return float(np.median(v[low])) if low.any() else float("nan")


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


def _longest_landed_flight(up: np.ndarray, max_frames: int = 75) -> int:
    """Longest run of ``up`` (both soles off the floor) that takes off from and lands on the
    floor within the motion and lasts at most ``max_frames``: a motion that floats away (root
    rising with the feet) never lands and is no jump."""
    best, start = 0, None
    for t, u in enumerate(up):
        if u and start is None:
            start = t
        elif not u and start is not None:
            if start > 0 and t - start <= max_frames:
                best = max(best, t - start)
            start = None
    return best


# ---- signatures ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Measures:
    """Physical measurements of one motion (units in the names' docs)."""

    duration: float          # s
    fwd_max: float           # m, largest forward displacement from the start (start heading frame)
    fwd_speed: float         # m/s, mean velocity along the running heading
    lat_max: float           # m, largest |lateral| displacement from the start
    drift: float             # m, largest horizontal distance from the start
    pelvis_start: float      # m
    pelvis_drop: float       # m, start height - lowest height
    pelvis_min: float        # m
    pelvis_rise: float       # m, highest - start height
    flight_frames: int       # longest landed run with both soles >= FLIGHT_CLEARANCE (<= 1.5 s)
    foot_max: float          # m, highest sole
    single_support_s: float  # s, longest run with one sole >= LIFT_CLEARANCE and the other down
    joint_speed: float       # rad/s, mean |dq| over joints and frames

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def measure(joint_pos, root_pos, root_quat_wxyz, fps: float = FPS, soles=None) -> Measures:
    """The :class:`Measures` of a motion: (T, 29) rad, (T, 3) m, (T, 4) wxyz; ``soles`` (T, 2) m
    (computed with Pinocchio when omitted)."""
    joint_pos, root_pos = np.asarray(joint_pos, float), np.asarray(root_pos, float)
    if len(joint_pos) < 3:
        raise ValueError(f"need at least 3 frames; got {len(joint_pos)}")
    soles = sole_heights(joint_pos, root_pos, root_quat_wxyz) if soles is None else np.asarray(soles, float)
    path = heading_path(root_pos, root_quat_wxyz)
    v = local_velocity(root_pos, root_quat_wxyz, fps)
    z = root_pos[:, 2]
    up = soles >= FLIGHT_CLEARANCE
    lifted = soles >= LIFT_CLEARANCE
    down = soles < DOWN_CLEARANCE
    single = (lifted[:, 0] & down[:, 1]) | (lifted[:, 1] & down[:, 0])
    return Measures(
        duration=(len(z) - 1) / fps,
        fwd_max=float(path[:, 0].max()),
        fwd_speed=float(v[:, 0].mean()),
        lat_max=float(np.abs(path[:, 1]).max()),
        drift=float(np.linalg.norm(path, axis=1).max()),
        pelvis_start=float(z[0]),
        pelvis_drop=float(z[0] - z.min()),
        pelvis_min=float(z.min()),
        pelvis_rise=float(z.max() - z[0]),
        flight_frames=_longest_landed_flight(up.all(1)),
        foot_max=float(soles.max()),
        single_support_s=_longest_run(single) / fps,
        joint_speed=float(np.abs(np.diff(joint_pos, axis=0)).mean() * fps),
    )


# One rule per action. v1: thresholds set by hand from the real clips (each rule holds on its own
# action's whole clips); kept as it was so that earlier results stay reproducible.
RULES_V1 = {
    "walk": lambda m: m.fwd_speed >= 0.15 and m.fwd_max >= 0.5 and m.lat_max < m.fwd_max,
    "step": lambda m: m.fwd_max >= 0.15 and m.lat_max < m.fwd_max and m.flight_frames < 5 and m.drift < 1.5,
    "squat": lambda m: m.pelvis_drop >= 0.12 and m.drift < 0.5,
    "crawl": lambda m: m.pelvis_min <= 0.45,
    "kick": lambda m: m.foot_max >= 0.15 and m.drift < 1.0,
    "jump_forward": lambda m: m.flight_frames >= 5 and m.fwd_max >= 0.2,
    # a jump leaves the ground; sideways displacement dominates forward
    "side_jump": lambda m: m.flight_frames >= 5 and m.lat_max >= 0.3 and m.lat_max >= 2 * m.fwd_max,
    "single_foot_balance": lambda m: m.single_support_s >= 1.0 and m.drift < 0.5,
    "stand": lambda m: m.drift < 0.1 and m.pelvis_drop < 0.05 and m.pelvis_rise < 0.05 and m.foot_max < 0.05,
    "dance": lambda m: m.joint_speed >= 0.35 and m.pelvis_min > 0.5 and m.drift < 1.5,
}

# The measurements each rule reads and their direction (the structure of the v1 rules), for the
# re-derivation on real windows (rule_calibration.py). Ratios: see feature_value.
RULE_CONDITIONS = {
    "walk": (("fwd_speed", ">="), ("fwd_max", ">="), ("fwd_over_lat", ">=")),
    "step": (("fwd_max", ">="), ("fwd_over_lat", ">="), ("flight_frames", "<="), ("drift", "<=")),
    "squat": (("pelvis_drop", ">="), ("drift", "<=")),
    "crawl": (("pelvis_min", "<="),),
    "kick": (("foot_max", ">="), ("drift", "<=")),
    "jump_forward": (("flight_frames", ">="), ("fwd_max", ">=")),
    "side_jump": (("flight_frames", ">="), ("lat_max", ">="), ("lat_over_fwd", ">="), ("pelvis_min", ">=")),
    "single_foot_balance": (("single_support_s", ">="), ("drift", "<=")),
    "stand": (("drift", "<="), ("pelvis_drop", "<="), ("pelvis_rise", "<="), ("foot_max", "<=")),
    "dance": (("joint_speed", ">="), ("pelvis_min", ">="), ("drift", "<=")),
}
# v1's thresholds in that form (for the rules v2 keeps; the v1 rules themselves are RULES_V1);
# None = a condition v1 does not have (side jump: upright, the pelvis not lower than a standing one's)
THRESHOLDS_V1 = {
    "walk": {"fwd_speed": 0.15, "fwd_max": 0.5, "fwd_over_lat": 1.0},
    "step": {"fwd_max": 0.15, "fwd_over_lat": 1.0, "flight_frames": 4, "drift": 1.5},
    "squat": {"pelvis_drop": 0.12, "drift": 0.5},
    "crawl": {"pelvis_min": 0.45},
    "kick": {"foot_max": 0.15, "drift": 1.0},
    "jump_forward": {"flight_frames": 5, "fwd_max": 0.2},
    "side_jump": {"flight_frames": 5, "lat_max": 0.3, "lat_over_fwd": 2.0, "pelvis_min": None},
    "single_foot_balance": {"single_support_s": 1.0, "drift": 0.5},
    "stand": {"drift": 0.1, "pelvis_drop": 0.05, "pelvis_rise": 0.05, "foot_max": 0.05},
    "dance": {"joint_speed": 0.35, "pelvis_min": 0.5, "drift": 1.5},
}
# v2: the output of rule_calibration.derive_thresholds on ../shared/motions (real 6 s windows only;
# the principle is written there; tests/test_safeflow_rules_real.py re-derives and compares).
# Rules whose v1 form holds on >= 80 % of their own action's real windows are v1 unchanged.
REDERIVED_V2 = {
    # curving real walks (gmt_basic_walk) end more sideways than forward in the start heading frame
    "walk": {"fwd_speed": 0.15, "fwd_max": 0.5, "fwd_over_lat": 0.556},
    # two of the four real side jumps never lift both soles 7 cm: a lateral shift of an upright body
    "side_jump": {"flight_frames": 0.0, "lat_max": 0.3, "lat_over_fwd": 2.0, "pelvis_min": 0.615},
}


def feature_value(m: Measures, name: str) -> float:
    """A measurement of ``m`` by name; ``fwd_over_lat`` / ``lat_over_fwd`` are the ratios of the
    largest forward and lateral displacements (denominator floored at 1 cm)."""
    if name == "fwd_over_lat":
        return m.fwd_max / max(m.lat_max, 0.01)
    if name == "lat_over_fwd":
        return m.lat_max / max(m.fwd_max, 0.01)
    return float(getattr(m, name))


def rule_from_thresholds(action: str, thresholds: dict):
    """Measures -> bool: every condition of ``RULE_CONDITIONS[action]`` against ``thresholds``
    (a threshold of None drops its condition)."""
    conds = [(f, op, float(thresholds[f])) for f, op in RULE_CONDITIONS[action] if thresholds.get(f) is not None]

    def rule(m: Measures) -> bool:
        return all(feature_value(m, f) >= t if op == ">=" else feature_value(m, f) <= t for f, op, t in conds)
    return rule


def _rules_v2() -> dict:
    return {a: rule_from_thresholds(a, REDERIVED_V2[a]) if a in REDERIVED_V2 else RULES_V1[a] for a in RULES_V1}


RULES_V2 = _rules_v2()

# v3 (tenth round): v2 with a floor guard on every rule. A rollout whose pelvis frame goes below
# 0.1 m has the pelvis in the floor (the URDF puts the pelvis's centre of mass 7.6 cm below its
# frame; the lowest pelvis of any real clip is 0.24 m, a deep squat), which a kinematic rollout can
# do and a robot cannot: such a rollout shows no action. v2's "crawl = pelvis <= 0.45 m" counted
# the floor dives of the tenth round's ensemble teacher (18 of its 25 held-out crawls) as crawls.
# On the real clips v3 and v2 agree window for window (tests/test_safeflow_rules_real.py).
PELVIS_FLOOR = 0.1


def _above_floor(rule):
    return lambda m: m.pelvis_min >= PELVIS_FLOOR and rule(m)


RULES_V3 = {a: _above_floor(r) for a, r in RULES_V2.items()}
RULE_SETS = {"v1": RULES_V1, "v2": RULES_V2, "v3": RULES_V3}
DEFAULT_RULES = "v3"
RULES = RULE_SETS[DEFAULT_RULES]


def shows_action(action: str, m: Measures, rules: str = DEFAULT_RULES) -> bool:
    """True when ``m`` shows the physical signature of ``action`` (a key of :data:`RULES`) under
    the rule set ``rules`` ("v1": hand-set on whole clips; "v2": re-derived on real 6 s windows;
    "v3", the default: v2 and the pelvis above the floor, :data:`PELVIS_FLOOR`)."""
    if rules not in RULE_SETS:
        raise KeyError(f"no rule set {rules!r}; known: {sorted(RULE_SETS)}")
    if action not in RULE_SETS[rules]:
        raise KeyError(f"no signature for action {action!r}; known: {sorted(RULE_SETS[rules])}")
    return bool(RULE_SETS[rules][action](m))


# ---- action classifier ---------------------------------------------------------------------
WINDOW = 100  # frames (2 s at 50 fps)
STRIDE = 25


def window_features(joint_pos, root_pos, root_quat_wxyz, soles, fps: float = FPS) -> np.ndarray:
    """(F,) pose/velocity features of one window (T >= 3 frames): running-heading pelvis velocity,
    yaw rate, pelvis height, sole heights, joint angle statistics and joint speeds."""
    joint_pos = np.asarray(joint_pos, float)
    v = local_velocity(root_pos, root_quat_wxyz, fps)
    yaw = np.unwrap(yaw_of(root_quat_wxyz))
    z = np.asarray(root_pos, float)[:, 2]
    dq = np.abs(np.diff(joint_pos, axis=0)) * fps
    return np.concatenate([
        v.mean(0), v.std(0), [np.abs(np.diff(yaw)).mean() * fps],
        [z.mean(), z.min(), z.max() - z.min()],
        soles.max(0), soles.mean(0), [(soles >= FLIGHT_CLEARANCE).all(1).mean()],
        joint_pos.mean(0), joint_pos.std(0), dq.mean(0),
    ])


def motion_windows(joint_pos, root_pos, root_quat_wxyz, soles=None, fps: float = FPS,
                   window: int = WINDOW, stride: int = STRIDE) -> np.ndarray:
    """(N, F) features of the motion's sliding windows (one window if shorter than ``window``)."""
    joint_pos, root_pos, root_quat_wxyz = (np.asarray(a, float) for a in (joint_pos, root_pos, root_quat_wxyz))
    soles = sole_heights(joint_pos, root_pos, root_quat_wxyz) if soles is None else np.asarray(soles, float)
    starts = range(0, max(len(joint_pos) - window, 0) + 1, stride)
    return np.stack([window_features(joint_pos[s:s + window], root_pos[s:s + window],
                                     root_quat_wxyz[s:s + window], soles[s:s + window], fps) for s in starts])


class ActionClassifier:
    """Random-forest action classifier on 2 s windows of labelled clips.

    ``fit`` takes clips as (joint_pos, root_pos, root_quat_wxyz, action, quiet) tuples, where
    ``quiet`` (T,) marks lead-in/out idle frames whose windows are labelled "stand".
    """

    def __init__(self, seed: int = 0):
        from sklearn.ensemble import RandomForestClassifier

        self.clf = RandomForestClassifier(n_estimators=200, min_samples_leaf=2, class_weight="balanced",
                                          random_state=seed, n_jobs=1)

    def fit(self, clips: Sequence[tuple]) -> "ActionClassifier":
        X, y = [], []
        for jp, rp, rq, action, quiet in clips:
            soles = sole_heights(jp, rp, rq)
            for s in range(0, max(len(jp) - WINDOW, 0) + 1, STRIDE):
                sl = slice(s, s + WINDOW)
                X.append(window_features(jp[sl], rp[sl], rq[sl], soles[sl]))
                y.append("stand" if quiet[sl].all() else action)
        self.clf.fit(np.stack(X), np.array(y))
        self.classes = list(self.clf.classes_)
        return self

    def proba(self, joint_pos, root_pos, root_quat_wxyz, soles=None) -> dict:
        """action -> mean window probability over the motion."""
        p = self.clf.predict_proba(motion_windows(joint_pos, root_pos, root_quat_wxyz, soles)).mean(0)
        return dict(zip(self.classes, p))

    @staticmethod
    def rank(action: str, probs: dict, pool: Sequence[str] = tuple(ACCEPTED)) -> int:
        """1-based rank of a prompt ``action`` among the candidate actions ``pool`` (R-precision
        style; default the ten prompt-set actions, chance top-1 = 10 %), each candidate scored by
        the largest probability among its accepted data classes (:data:`ACCEPTED`)."""
        score = {a: max(probs.get(c, 0.0) for c in ACCEPTED.get(a, (a,))) for a in pool}
        if action not in score:
            raise KeyError(f"action {action!r} not in the candidate pool {list(pool)}")
        return 1 + sum(v > score[action] for v in score.values())


def fit_on_real_clips(folder: Optional[Path] = None) -> ActionClassifier:
    """An :class:`ActionClassifier` trained on every clip of ``folder`` (default ``../shared/motions``)."""
    from .data import _edge_runs, load_clips, quiet_frames

    clips = load_clips(folder)
    return ActionClassifier().fit([(c.joint_pos, c.root_pos, c.root_quat, c.action,
                                    _edge_runs(quiet_frames(c))) for c in clips])
