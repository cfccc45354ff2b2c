"""`flowguard demo` and `flowguard replay` end to end (toy generator, so no checkpoint is needed)."""

from __future__ import annotations

import json

from flowguard.cli import main


def test_demo_writes_log_and_timeline_and_replays(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--toy", "--seconds", "10.5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    records = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines()]
    assert (out / "timeline.png").stat().st_size > 10_000
    assert len(records) >= 40 and printed.count(" ACCEPT ") >= 20
    by_prompt = {}
    for r in records:
        by_prompt.setdefault(r["prompt"], []).append(r)
    # The demo script's OOD prompts are stopped by Stage 1 and the Gate waits for the next command.
    for prompt in ("double backflip", "crochet a sweater"):
        first, *rest = by_prompt[prompt]
        assert first["stage"] == "semantic" and first["fallback"] and not first["accepted"]
        assert rest and all(r["awaiting"] and r["command"] == "stand" for r in rest)
    assert any(r["accepted"] for r in by_prompt["walk forward"])
    assert main(["replay", str(out / "decisions.jsonl")]) == 0
    assert "rejected by semantic" in capsys.readouterr().out


def test_replay_of_missing_log_is_a_usage_error(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.jsonl")]) == 2
    assert "error" in capsys.readouterr().err
