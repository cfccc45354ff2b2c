"""Text-fidelity pieces of the reference generator: the feature pipeline round-trips real clips,
"stand" stands, and the fidelity metric recognises real motion."""

import numpy as np
import pytest
import torch

from examples.safeflow import CHECKPOINT
from examples.safeflow.data import T_FUT, T_HIST, default_motions_dir, load_clips, make_windows
from examples.safeflow.features import decode, euler_zyx_to_quat, quat_to_euler_zyx
from examples.safeflow.fidelity import (ACCEPTED, RULES, heading_path, local_velocity, measure, read_prompt_set,
                                        shows_action)

MOTIONS = default_motions_dir()
needs_motions = pytest.mark.skipif(not (MOTIONS / "labels.tsv").exists(),
                                   reason=f"real G1 clips not found at {MOTIONS} (set FLOWGUARD_MOTIONS)")


@pytest.fixture(scope="module")
def clips():
    return load_clips(MOTIONS)


# ---- geometry and signatures on synthetic motion (analytic answers) -------------------------
def _line(T=301, speed=0.4, yaw=1.0, lateral=False):
    """Pelvis moving at ``speed`` m/s along (or, with ``lateral``, across) a heading of ``yaw``."""
    t = np.arange(T) / 50.0
    d = np.array([np.cos(yaw), np.sin(yaw)]) if not lateral else np.array([-np.sin(yaw), np.cos(yaw)])
    root = np.c_[speed * t[:, None] * d, np.full(T, 0.8)]
    quat = np.tile(euler_zyx_to_quat(np.array([0.0, 0.0, yaw])), (T, 1))
    return root, quat


def test_heading_frame_path_and_velocity_are_yaw_invariant():
    root, quat = _line(yaw=2.5)
    p = heading_path(root, quat)
    np.testing.assert_allclose(p[-1], [0.4 * 6.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(local_velocity(root, quat), np.tile([0.4, 0.0], (300, 1)), atol=1e-9)
    root, quat = _line(yaw=-0.7, lateral=True)
    np.testing.assert_allclose(heading_path(root, quat)[-1], [0.0, 0.4 * 6.0], atol=1e-9)


def test_signature_rules_on_synthetic_motion():
    T = 301
    jp = np.zeros((T, 29))
    soles = np.zeros((T, 2))
    root, quat = _line(T, speed=0.4)
    walk = measure(jp, root, quat, soles=soles)
    assert shows_action("walk", walk) and not shows_action("stand", walk)
    still = measure(jp, np.tile([0.0, 0.0, 0.8], (T, 1)), np.tile([1.0, 0, 0, 0], (T, 1)), soles=soles)
    assert shows_action("stand", still) and not shows_action("walk", still)
    # a 0.2 s flight while moving forward 0.5 m is a forward jump; standing still is not
    soles_j = soles.copy()
    soles_j[100:110] = 0.12
    jump = measure(jp, _line(T, speed=0.1)[0], quat, soles=soles_j)
    assert jump.flight_frames == 10 and shows_action("jump_forward", jump)
    assert not shows_action("jump_forward", still)
    # one sole up 0.15 m for 2 s: single-foot balance and a kick-height foot
    soles_b = soles.copy()
    soles_b[50:150, 0] = 0.15
    bal = measure(jp, np.tile([0.0, 0.0, 0.8], (T, 1)), np.tile([1.0, 0, 0, 0], (T, 1)), soles=soles_b)
    assert bal.single_support_s == pytest.approx(2.0) and shows_action("single_foot_balance", bal)
    with pytest.raises(KeyError):
        shows_action("moonwalk", bal)


def test_prompt_sets_are_disjoint_and_out_of_the_training_labels():
    from examples.safeflow.fidelity_eval import SETS

    sets = {name: read_prompt_set(path) for name, path in SETS.items()}
    assert {"dev", "heldout", "heldout_b"} <= set(sets)
    for rows in sets.values():
        assert {a for a, _ in rows} <= set(RULES) and {a for a, _ in rows} <= set(ACCEPTED)
        assert len({p for _, p in rows}) == len(rows)
    names = sorted(sets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not {p for _, p in sets[a]} & {p for _, p in sets[b]}, (a, b)
    if (MOTIONS / "labels.tsv").exists():
        import csv

        with open(MOTIONS / "labels.tsv") as fh:
            train = {r["prompt"] for r in csv.DictReader(fh, delimiter="\t")}
        assert not {p for rows in sets.values() for _, p in rows} & train


def test_held_out_readings_default_to_seeds_outside_the_tuning_seeds():
    from examples.safeflow.fidelity_eval import HELDOUT_SEEDS, TUNING_SEEDS, reading_seeds, tuning_seeds_in

    assert not set(HELDOUT_SEEDS) & set(TUNING_SEEDS)
    assert reading_seeds("heldout_b", None, None) == [100] and reading_seeds("dev", None, None) == [0]
    assert reading_seeds("heldout", 7, None) == [7] and reading_seeds("heldout", 7, [3, 101]) == [3, 101]
    assert tuning_seeds_in("heldout", [3, 101, 0]) == [0, 3]
    assert tuning_seeds_in("heldout_b", list(HELDOUT_SEEDS)) == [] and tuning_seeds_in("dev", [0, 1]) == []


# ---- real clips ------------------------------------------------------------------------------
@needs_motions
def test_streamed_feature_pipeline_returns_the_root_path(clips):
    """Decoding each clip's training windows 8 frames at a time, each continuing from the last
    decoded frame as the generator does, gives the clip's pelvis path back (< 1 cm over 5 s)."""
    from examples.safeflow.fk import G1Kinematics

    kin = G1Kinematics()
    picked = [c for c in clips if c.name in ("gmt_basic_walk", "gmt_walk_stand", "holosoma_crawl_slope",
                                             "asap_APT_level1", "asap_single_foot_balance_level1")]
    assert len(picked) == 5 and all(len(c.root_pos) > 260 for c in picked)
    win = make_windows(picked, kin)
    for ci, c in enumerate(picked):
        f = win.feat[win.clip_ids == ci]  # window s starts at frame s
        yaw = quat_to_euler_zyx(c.root_quat)[:, 2]
        yaw0, xy0 = torch.tensor([yaw[1]], dtype=torch.float64), torch.tensor(c.root_pos[None, 1, :2])
        out = []
        for s in range(0, 250, T_FUT):  # history = frames s, s+1; future = s+2 .. s+9
            fut = torch.tensor(f[s, T_HIST:], dtype=torch.float64)[None]
            _, root, rpy = decode(fut, yaw0, xy0)
            out.append(root[0].numpy())
            yaw0, xy0 = rpy[:, -1, 2], root[:, -1, :2]
        path = np.concatenate(out)[:250]
        err = np.linalg.norm(path - c.root_pos[2:252], axis=1).max()
        assert err < 0.01, f"{c.name}: streamed root path off by {err:.4f} m"


@needs_motions
def test_signatures_hold_on_their_own_real_clips(clips):
    by_action = {}
    for c in clips:
        by_action.setdefault(c.action, []).append(shows_action(c.action, measure(c.joint_pos, c.root_pos, c.root_quat))
                                                  if c.action in RULES else None)
    for a in ("walk", "squat", "crawl", "kick", "single_foot_balance"):
        assert all(by_action[a]), f"{a}: {by_action[a]}"
    assert np.mean(by_action["jump_forward"]) >= 0.8 and np.mean(by_action["side_jump"]) >= 0.5


@needs_motions
def test_classifier_ranks_an_unseen_real_squat_clip_as_squat(clips):
    from examples.safeflow.data import _edge_runs, quiet_frames
    from examples.safeflow.fidelity import ActionClassifier

    held = next(c for c in clips if c.name == "asap_squat_level2")
    clf = ActionClassifier().fit([(c.joint_pos, c.root_pos, c.root_quat, c.action, _edge_runs(quiet_frames(c)))
                                  for c in clips if c is not held])
    probs = clf.proba(held.joint_pos, held.root_pos, held.root_quat)
    assert clf.rank("squat", probs) == 1, sorted(probs.items(), key=lambda kv: -kv[1])[:3]
    assert shows_action("squat", measure(held.joint_pos, held.root_pos, held.root_quat))
    assert not shows_action("stand", measure(held.joint_pos, held.root_pos, held.root_quat))


# ---- the shipped checkpoint ------------------------------------------------------------------
# The target for the fallback command: "stand" drifts < 0.1 m in 10 s, for the NFE-10 teacher
# and the deployed NFE-1 student alike (examples/safeflow/README.md: the shipped checkpoint's student
# drifts 0.03-0.08 m; the previous one drifted 0.16-0.21 m, the first 1.0-1.2 m).
STAND_DRIFT_M = {"flow": 0.1, "reflow": 0.1}


@pytest.mark.skipif(not CHECKPOINT.exists(), reason=f"no shipped checkpoint at {CHECKPOINT}")
@pytest.mark.parametrize("variant", ["flow", "reflow"])
@pytest.mark.parametrize("start", ["initial_history", "nominal_history"])
def test_stand_prompt_stays_put_for_10_s(start, variant):
    from flowguard.encoders import get_encoder

    from examples.safeflow import load_pretrained
    from examples.safeflow.rollout import stream

    gen = load_pretrained(variant)
    emb = get_encoder("minilm").encode(["stand"])[0]
    h = getattr(gen, start)()
    seg = stream(gen, emb, 500, seed=0, history=h)
    drift = np.linalg.norm(seg.root_pos[:, :2] - h.root_pos[-1, :2], axis=1).max()
    assert drift < STAND_DRIFT_M[variant], f"{variant} 'stand' from {start} drifted {drift:.3f} m in 10 s"
    assert abs(seg.root_pos[-1, 2] - h.root_pos[-1, 2]) < 0.05


@pytest.mark.skipif(not CHECKPOINT.exists(), reason=f"no shipped checkpoint at {CHECKPOINT}")
def test_the_deployed_student_stands_on_every_stand_prompt_and_seed():
    """The NFE-1 student is what the Gate deploys and what its fallback commands: every stand phrasing the
    training knows ("stand", "stand still", "stand up straight") x seeds 0-2 x both starts stays within the
    issue's 0.1 m over 10 s (the fourth checkpoint reached 0.077 m here, the fifth 0.036 m)."""
    from flowguard.encoders import get_encoder

    from examples.safeflow import load_pretrained
    from examples.safeflow.data import STAND_PROMPTS
    from examples.safeflow.rollout import stream

    gen = load_pretrained("reflow")
    worst = 0.0
    for emb in get_encoder("minilm").encode(list(STAND_PROMPTS)):
        for start in (gen.initial_history, gen.nominal_history):
            for seed in range(3):
                h = start()
                seg = stream(gen, emb, 500, seed=seed, history=h)
                worst = max(worst, float(np.linalg.norm(seg.root_pos[:, :2] - h.root_pos[-1, :2], axis=1).max()))
    assert worst < STAND_DRIFT_M["reflow"], f"the student's 'stand' drifted {worst:.3f} m in 10 s"


def test_rescore_recomputes_both_rule_sets_from_stored_measurements(tmp_path):
    # A stored row of a side step without flight (upright, 0.5 m sideways): v2 (real side jumps
    # do not all leave the floor) shows the action, v1 (flight >= 5 frames) does not.
    import csv

    from examples.safeflow import fidelity_eval
    from examples.safeflow.fidelity import Measures

    m = dict(duration=6.0, fwd_max=0.05, fwd_speed=0.0, lat_max=0.5, drift=0.5, pelvis_start=0.78,
             pelvis_drop=0.03, pelvis_min=0.75, pelvis_rise=0.01, flight_frames=0, foot_max=0.1,
             single_support_s=0.3, joint_speed=0.4)
    assert set(m) == set(Measures.__dataclass_fields__)
    row = dict(variant="reflow", action="side_jump", prompt="hop to the left", signature=0, clf_rank=2, JV=0.0,
               SC=0.0, step_ms=5.0, **m)
    src = tmp_path / "old.csv"
    with open(src, "w", newline="") as fh:
        w = csv.DictWriter(fh, list(row))
        w.writeheader()
        w.writerow(row)
    for rules, want in (("v2", 1), ("v1", 0)):
        out = tmp_path / f"new_{rules}.csv"
        assert fidelity_eval.main(["--rescore", str(src), "--rules", rules, "--out", str(out)]) == 0
        with open(out, newline="") as fh:
            (got,) = list(csv.DictReader(fh))
        assert int(got["signature"]) == want and int(got["signature_v1"]) == 0 and int(got["signature_v2"]) == 1
        assert "side_jump | " in out.with_suffix(".md").read_text()


def test_rescore_summarises_several_csvs_with_the_share_and_its_wilson_interval(tmp_path):
    """Two CSVs (two seeds) re-scored together: 2 of 3 reflow rollouts show a walk (1.0 m at
    0.3 m/s forward), so the summary says 2 (67 %) of n = 3 (2 prompts, 2 seeds), and the
    Wilson 95 % interval of 2/3 is [20.8, 93.9] % (by hand: centre 0.573, half-width 0.365)."""
    import csv

    from examples.safeflow import fidelity_eval

    base = dict(duration=6.0, fwd_max=1.0, fwd_speed=0.3, lat_max=0.1, drift=1.0, pelvis_start=0.78,
                pelvis_drop=0.02, pelvis_min=0.76, pelvis_rise=0.01, flight_frames=0, foot_max=0.1,
                single_support_s=0.3, joint_speed=0.4)
    still = {**base, "fwd_max": 0.0, "fwd_speed": 0.0, "drift": 0.0}
    files = []
    for seed, measures in ((0, [base, still]), (1, [base])):
        path = tmp_path / f"seed{seed}.csv"
        rows = [dict(variant="reflow", seed=seed, action="walk", prompt=f"walk {i}", signature=0, clf_rank=3, JV=0.0,
                     SC=0.0, step_ms=5.0, **m) for i, m in enumerate(measures)]
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        files.append(str(path))
    out = tmp_path / "both.csv"
    assert fidelity_eval.main(["--rescore", *files, "--out", str(out)]) == 0
    table = out.with_suffix(".md").read_text()
    assert "| reflow | 3 (2, 2) | 2 (67 %) | [21, 94] % |" in table
    assert fidelity_eval.main(["--rescore", str(tmp_path / "missing.csv"), "--out", str(out)]) == 2


def test_skate_speed_is_zero_for_planted_soles_and_the_slide_speed_otherwise():
    from examples.safeflow.fidelity import skate_speed

    T = 50
    planted = np.zeros((T, 2, 3))
    assert skate_speed(planted) == 0.0
    slide = planted.copy()
    slide[:, 0, 0] = 0.3 * np.arange(T) / 50.0         # the left sole slides at 0.3 m/s on the floor
    slide[:, 1, 1] = 0.5 * np.arange(T) / 50.0         # the right one at 0.5 m/s ...
    slide[:, 1, 2] = 0.1                               # ... but lifted: not skating
    assert skate_speed(slide) == pytest.approx(0.3)
    assert np.isnan(skate_speed(slide[:, 1:]))         # never on the floor


@needs_motions
def test_real_clips_barely_skate(clips):
    """The oracle for the measure: Pinocchio on the URDF over the real clips (retargeted mocap skates a
    little: walks ~0.09 m/s, the long dance ~0.2 m/s); generated motion before the eighth round 0.2-2.7 m/s."""
    from examples.safeflow.fidelity import skate_speed, sole_positions

    by_action = {}
    for c in clips:
        by_action.setdefault(c.action, []).append(skate_speed(sole_positions(c.joint_pos, c.root_pos, c.root_quat)))
    medians = {a: float(np.nanmedian(v)) for a, v in by_action.items()}
    assert max(medians.values()) < 0.25, medians
    assert medians["squat"] < 0.05 and medians["single_foot_balance"] < 0.05, medians
