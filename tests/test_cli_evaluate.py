"""`flowguard evaluate` on a generator that is not the reference model (toy flow model, fake tracker)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("pinocchio")

from flowguard.cli import main  # noqa: E402

HERE = str(Path(__file__).resolve().parent)


def _args(tmp_path, *extra):
    (tmp_path / "id.txt").write_text("walk forward\nwave both arms\n")
    (tmp_path / "ood.txt").write_text("double backflip\ncartwheel\n")
    return ["evaluate", "stage2", "--generator", "flowguard.testing:ToyFlowGenerator", "--tracker", "eval_fakes:FallingTracker",
            "--encoder", "eval_fakes:make_encoder", "--app-dir", HERE, "--prompts", str(tmp_path / "id.txt"),
            "--ood", str(tmp_path / "ood.txt"), "--num-prompts", "1", "--seeds", "1", "--out", str(tmp_path / "out"),
            "--no-progress", "--bootstrap", "50", *extra]


def test_stage2_on_the_toy_generator_fills_every_table(tmp_path, capsys):
    rc = main(_args(tmp_path, "--frames", "200", "--tracker-kwargs", '{"fall_at": 120}',
                    "--generator-kwargs", '{"instability": 1.0}'))
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "0 errors" in err
    auc = pd.read_csv(tmp_path / "out" / "stage2_auc.csv")
    window = auc[(auc["unit"] == "window") & (auc["group"] == "all") & (auc["score"] == "R")].iloc[0]
    assert window["n"] == 24 and window["positives"] == 10 and 0.0 <= window["AUC"] <= 1.0
    assert window["AUC 95% CI"].startswith("[")
    tau = pd.read_csv(tmp_path / "out" / "stage2_tau.csv")
    pooled = tau[(tau["unit"] == "window") & (tau["seed"] == "pooled")].iloc[0]
    assert pooled["tau_star"] > 0 and pooled["tau* 95% CI"].startswith("[")
    assert "tau_stab for this model:" in out
    quint = pd.read_csv(tmp_path / "out" / "stage2_quintiles.csv")
    assert quint["count"].sum() == 24 and "mean 95% CI" in quint
    rollouts = pd.read_csv(tmp_path / "out" / "stage2_rollouts.csv")
    assert len(rollouts) == 2 and rollouts["error"].isna().all()  # "" is read back as empty


def test_an_errored_rollout_exits_nonzero_and_shows_the_error(tmp_path, capsys):
    rc = main(_args(tmp_path, "--frames", "16", "--generator-kwargs", '{"variant": "reflow"}'))
    err = capsys.readouterr().err
    assert rc == 1
    assert "2 rollouts errored" in err and "unexpected keyword argument 'variant'" in err


def test_without_a_generator_or_a_plan_the_command_says_what_to_pass(tmp_path, capsys):
    rc = main(["evaluate", "stage2", "--app-dir", str(tmp_path), "--tracker", "eval_fakes:FallingTracker"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--generator" in err


def test_bad_kwargs_json_is_a_one_line_usage_error(tmp_path, capsys):
    rc = main(_args(tmp_path, "--generator-kwargs", "{not json"))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--generator-kwargs must be a JSON object" in err
