"""flowguard.eval.analysis: windows, fall AUC / F1 tau*, the tables and their intervals."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from flowguard.eval import analysis as an


# --- windowing ---------------------------------------------------------------------------------------
def test_window_R_is_max_of_overlapping_steps_and_mpjpe_the_window_mean():
    step_R = np.array([0.5, 2.0, 0.1, 7.0, 0.2])  # steps cover frames [0,8), [8,16), [16,24), [24,32), [32,40)
    err = np.arange(40.0)  # frame t has error t mm
    w = an.window_table(step_R, err, None, step_g=-np.arange(5.0), step_frames=8)
    # windows [0,10) -> steps 0,1; [10,20) -> 1,2; [20,30) -> 2,3; [30,40) -> 3,4
    assert list(w["R"]) == [2.0, 2.0, 7.0, 7.0]
    assert list(w["g_mean"]) == [0.0, -1.0, -2.0, -3.0]
    assert np.allclose(w["mpjpe_mm"], [4.5, 14.5, 24.5, 34.5])
    assert not w["fall_soon"].any()


def test_windows_stop_before_the_fall_and_label_the_horizon():
    w = an.window_table(np.ones(20), np.zeros(57), 57, step_frames=8, horizon=20)  # fell at frame 57
    assert list(w["start"]) == [0, 10, 20, 30, 40]  # the window [50, 60) holds the fall: dropped
    # the fall is < 20 frames after the window's end (ends 10..50 -> 47, 37, 27, 17, 7 frames before)
    assert list(w["fall_soon"]) == [False, False, False, True, True]


def test_windows_need_the_steps_that_made_them():
    assert list(an.window_table(np.ones(2), np.zeros(40), None, step_frames=8)["start"]) == [0]


def test_windows_with_uneven_steps():
    # a gated rollout: 8-frame steps, a 25-frame fallback, 8-frame steps
    w = an.window_table([1.0, 9.0, 2.0, 3.0], np.zeros(49), None, step_frames=[8, 25, 8, 8])
    assert list(w["R"]) == [9.0, 9.0, 9.0, 9.0]  # [30,40) still overlaps step1 [8,33)
    w = an.window_table([1.0, 9.0, 2.0, 3.0, 4.0], np.zeros(60), None, step_frames=[8, 25, 8, 8, 8])
    assert list(w["R"]) == [9.0, 9.0, 9.0, 9.0, 4.0]  # [40,50) overlaps steps 2-4


def test_steps_before_the_fall_follow_the_recorded_step_lengths():
    assert an.steps_before([8] * 5, -1) == 5
    assert an.steps_before([8] * 5, 35) == 5 and an.steps_before([8] * 5, 32) == 4 and an.steps_before([8] * 5, 0) == 1
    assert an.steps_before([8, 25, 8], 34) == 3 and an.steps_before([8, 25, 8], 33) == 2


# --- AUC and F1 --------------------------------------------------------------------------------------
def test_fall_auc_and_f1_on_a_synthetic_case():
    rng = np.random.default_rng(0)
    safe, risky = rng.uniform(0.0, 4.0, 200), rng.uniform(6.0, 10.0, 50)
    s, y = np.r_[safe, risky], np.r_[np.zeros(200, bool), np.ones(50, bool)]
    assert an.fall_auc(s, y) == pytest.approx(1.0)
    assert an.fall_auc(-s, y) == pytest.approx(0.0)  # a flipped sign shows, not a coin flip
    tau, f1 = an.f1_tau(s, y)
    assert f1 == pytest.approx(1.0) and tau == pytest.approx(risky.min())
    assert np.isnan(an.fall_auc(s, np.zeros_like(y)))  # one class only
    assert an.fall_auc([0.1, 0.2, np.inf], [False, False, True]) == pytest.approx(1.0)  # inf is the riskiest
    # the Mann-Whitney form equals sklearn's ROC AUC, ties included
    from flowguard.metrics import auroc

    t = np.round(s, 0)
    assert an.fall_auc(t, y) == pytest.approx(auroc(t[~y], t[y]), abs=1e-12)


def _rows(seeds=2, ood_R=8.0):
    rows = []
    for seed in range(seeds):
        for group, r, fall in (("ID", 0.5, -1), ("OOD", ood_R, 35)):
            n = 40 if fall < 0 else fall
            rows.append({"task_id": f"{group}{seed}", "arm": "x", "group": group, "seed": seed, "error": "",
                         "fall_frame": fall, "fell": fall >= 0, "step_R": [r] * 5, "step_g_mean": [r / 2] * 5,
                         "step_frames": [8] * 5, "frame_mpjpe_mm": [10.0 * r] * n})
    return pd.DataFrame(rows)


def test_stage2_analysis_on_hand_built_rollouts():
    res = an.stage2_analysis(_rows(), horizon=50, n_resamples=50)
    q = res["quintiles"]
    assert set(q["group"]) == {"ID", "OOD"} and q["count"].sum() == len(res["windows"]) == 2 * (4 + 3)
    auc = res["auc"].set_index(["unit", "score", "group"])
    assert auc.loc[("rollout", "max_R", "all"), "AUC"] == pytest.approx(1.0)
    # perfectly separated in every resample that keeps both classes
    assert auc.loc[("rollout", "max_R", "all"), "AUC 95% CI"] == "[1, 1]"
    tau = res["tau"][res["tau"]["unit"] == "window"].set_index("seed")
    assert tau.loc["0", "tau_star"] == tau.loc["1", "tau_star"] == tau.loc["pooled", "tau_star"] == pytest.approx(8.0)
    assert tau.loc["pooled", "tau* 95% CI"] == "[8, 8]"
    assert tau.loc["spread (std over seeds)", "tau_star"] == pytest.approx(0.0)
    assert (q["mean 95% CI"] != "").all()


def test_tau_interval_widens_when_the_fallers_disagree():
    df = _rows(seeds=6)
    df.loc[df["group"] == "OOD", "step_R"] = pd.Series([[r] * 5 for r in (2.0, 3.0, 5.0, 8.0, 13.0, 21.0)],
                                                       index=df.index[df["group"] == "OOD"])
    tau = an.stage2_analysis(df, n_resamples=60)["tau"]
    row = tau[(tau["unit"] == "rollout") & (tau["seed"] == "pooled")].iloc[0]
    lo, hi = (float(x) for x in row["tau* 95% CI"].strip("[]").split(","))
    assert lo <= row["tau_star"] <= hi and hi > lo


def test_summarize_arms_has_wilson_intervals_on_success_and_falls():
    df = pd.DataFrame({"arm": ["a"] * 4, "error": [""] * 4, "success": [True, True, True, False],
                       "fell": [False, False, False, True], "e_mpjpe_mm": 1.0, "e_dof_deg": 1.0, "jv": 0.0, "sc": 0.0,
                       "torque_sat": 0.0, "fallback_episodes": 0, "n_steps": 3,
                       **{f"rej_{s}": 0 for s in ("semantic", "generator", "instability", "kinematic")}})
    t = an.summarize_arms(df).iloc[0]
    assert t["Succ %"] == 75.0 and t["falls"] == 1
    assert t["Succ 95% CI"] == "[30.1, 95.4]"  # Wilson 3/4 (e.g. Brown, Cai & DasGupta 2001): 0.301-0.954
    assert t["Fall 95% CI (%)"] == "[4.56, 69.9]"
    assert an.summarize_arms(df.iloc[:0]).empty
