"""flowguard.eval.store: atomic one-file-per-rollout store, bound to one system's fingerprint."""

from __future__ import annotations

import pytest

pytest.importorskip("pyarrow")

from flowguard.errors import ConfigError  # noqa: E402
from flowguard.eval.store import RolloutStore  # noqa: E402


def test_rows_round_trip_and_failed_rows_are_not_done(tmp_path):
    store = RolloutStore(tmp_path)
    store.write({"task_id": "a", "error": "", "value": 1.0, "steps": [1.0, 2.0]})
    store.write({"task_id": "b", "error": "RuntimeError: boom", "value": 2.0, "steps": []})
    assert store.done_ids() == {"a"}
    df = store.read(["b", "a", "missing"])
    assert list(df["task_id"]) == ["b", "a"] and list(df.loc[1, "steps"]) == [1.0, 2.0]
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "c.parquet").write_bytes(b"not parquet")  # an unreadable file is redone, not trusted
    assert store.done_ids() == {"a"}


def test_bind_refuses_another_system_once_rollouts_exist(tmp_path):
    store = RolloutStore(tmp_path)
    store.bind({"settings": "1"})
    store.bind({"settings": "2"})  # empty: takes the new one
    store.write({"task_id": "a", "error": ""})
    store.bind({"settings": "2"})
    with pytest.raises(ConfigError, match="different settings"):
        store.bind({"settings": "3"})
    (tmp_path / "context.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        store.bind({"settings": "2"})
