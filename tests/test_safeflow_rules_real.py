"""The v2 signature rules against the real clips' 6 s windows only (examples/safeflow/rule_calibration.py):
the stored thresholds are what the written principle derives, each rule holds on its own action's
real windows and rarely on the other actions' ones."""

import numpy as np
import pytest

from examples.safeflow import rule_calibration as rc
from examples.safeflow.data import default_motions_dir, load_clips
from examples.safeflow.fidelity import (PELVIS_FLOOR, REDERIVED_V2, RULE_SETS, RULES_V1, THRESHOLDS_V1, Measures,
                                        rule_from_thresholds, shows_action)

MOTIONS = default_motions_dir()
needs_motions = pytest.mark.skipif(not (MOTIONS / "labels.tsv").exists(),
                                   reason=f"real G1 clips not found at {MOTIONS} (set FLOWGUARD_MOTIONS)")

# Actions whose rule the principle cannot bring to 80 % on the real windows with the v1 measurements,
# and why (rules_real_windows.md): the floor each must still keep.
LIMITED = {
    "walk": 0.75,    # one of seven walk clips crouch-walks backwards; loosening further passes half the steps
    "crawl": 0.35,   # the only crawl clip climbs a slope: its pelvis rises with the terrain
    "dance": 0.45,   # slow waltzes and far-travelling dances: joint speed / drift overlap every other action
    "stand": 0.70,   # the specification (< 0.1 m, no lift), not calibrated; quiet runs are not all still
}


@pytest.fixture(scope="module")
def windows():
    return rc.real_windows(load_clips(MOTIONS))


def _m(**kw) -> Measures:
    base = dict(duration=6.0, fwd_max=0.0, fwd_speed=0.0, lat_max=0.0, drift=0.0, pelvis_start=0.8, pelvis_drop=0.0,
                pelvis_min=0.8, pelvis_rise=0.0, flight_frames=0, foot_max=0.0, single_support_s=0.0, joint_speed=0.0)
    return Measures(**{**base, **kw})


def test_weighted_quantile_and_threshold_rules_on_analytic_cases():
    assert rc.weighted_quantile([3.0, 1.0, 2.0], [1, 1, 1], 0.0) == 1.0
    assert rc.weighted_quantile([3.0, 1.0, 2.0], [1, 1, 1], 0.5) == 2.0
    # a heavy value decides: 1.0 carries 90 % of the weight
    assert rc.weighted_quantile([1.0, 5.0], [9, 1], 0.85) == 1.0 and rc.weighted_quantile([1.0, 5.0], [9, 1], 0.95) == 5.0
    rule = rule_from_thresholds("side_jump", {"flight_frames": 0, "lat_max": 0.3, "lat_over_fwd": 2.0, "pelvis_min": 0.6})
    assert rule(_m(lat_max=0.5, fwd_max=0.1, drift=0.5))
    assert not rule(_m(lat_max=0.5, fwd_max=0.3, drift=0.6))       # more forward than half the lateral
    assert not rule(_m(lat_max=0.5, fwd_max=0.1, pelvis_min=0.5))   # crouched: not upright
    # a None threshold drops its condition (the v1 side jump has no pelvis condition)
    assert rule_from_thresholds("side_jump", THRESHOLDS_V1["side_jump"])(_m(lat_max=0.5, flight_frames=6, pelvis_min=0.2))


def test_v1_rules_are_kept_for_earlier_results():
    side_step = _m(lat_max=0.6, fwd_max=0.05, drift=0.6)
    assert not shows_action("side_jump", side_step, rules="v1") and shows_action("side_jump", side_step, rules="v2")
    assert RULE_SETS["v1"] is RULES_V1 and set(RULE_SETS["v2"]) == set(RULES_V1)
    with pytest.raises(KeyError):
        shows_action("walk", side_step, rules="v0")


@needs_motions
def test_stored_v2_thresholds_are_the_principles_output(windows):
    thresholds, _ = rc.derive_thresholds(windows)
    derived = {a: t for a, t in thresholds.items() if t != THRESHOLDS_V1[a]}
    assert derived == REDERIVED_V2


@needs_motions
def test_v2_rules_hold_on_their_own_real_windows_and_rarely_on_others(windows):
    v1 = rc.confusion(RULE_SETS["v1"], windows)
    v2 = rc.confusion(RULE_SETS["v2"], windows)
    for a in rc.ACTIONS:
        assert v2[a][a] >= min(rc.MIN_SENSITIVITY, LIMITED.get(a, 1.0)), f"{a}: {v2[a][a]:.2f} of its own windows"
        assert v2[a][a] >= v1[a][a] - 1e-9, f"{a}: v2 holds on fewer own windows than v1"
    for a in REDERIVED_V2:  # a re-derived rule stays specific: no other action above max(cap, its v1 rate)
        for b, r in v2[a].items():
            if b not in (a, "other"):
                assert r <= max(rc.OTHER_ACTION_CAP, v1[a][b]) + 1e-9, f"rule {a} passes {r:.2f} of {b} windows"
    off = [v2[a][b] for a in rc.ACTIONS for b in v2[a] if b not in (a, "other")]
    assert np.mean(off) < 0.15, f"mean off-diagonal pass rate {np.mean(off):.2f}"
    assert v2["side_jump"]["side_jump"] >= 0.8 and v1["side_jump"]["side_jump"] <= 0.5  # what v2 was for


def test_v3_is_v2_with_the_pelvis_above_the_floor():
    # the tenth round's ensemble teacher "crawled" with the pelvis 0.4 m under the floor: v2 counted it
    dive = _m(pelvis_min=-0.4, drift=1.9, flight_frames=30)
    assert shows_action("crawl", dive, rules="v2") and not shows_action("crawl", dive, rules="v3")
    crawl = _m(pelvis_min=0.35, drift=0.8)
    assert shows_action("crawl", crawl, rules="v3")
    assert not shows_action("crawl", _m(pelvis_min=PELVIS_FLOOR - 1e-3), rules="v3")
    assert set(RULE_SETS["v3"]) == set(RULES_V1)


@needs_motions
def test_v3_agrees_with_v2_on_every_real_window(windows):
    # no real clip puts the pelvis near the floor (lowest 0.24 m), so the guard removes no real window
    assert rc.confusion(RULE_SETS["v3"], windows) == rc.confusion(RULE_SETS["v2"], windows)
    assert min(w.measures.pelvis_min for w in windows) > 2 * PELVIS_FLOOR
