"""The atomic, content-addressed rollout store: one Parquet file per finished rollout."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Mapping, Optional

from ..errors import ConfigError


class RolloutStore:
    """A Parquet dataset directory with one file per finished rollout (``<task_id>.parquet``).

    A file is written to a temporary name and renamed, so an interrupted run leaves
    only whole rollouts behind; rows with an ``error`` are kept but redone on resume.
    """

    def __init__(self, root):
        from ..errors import require

        self.pa = require("pyarrow", "cluster")
        import pyarrow.parquet as pq

        self.pq = pq
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def bind(self, fingerprint: Mapping[str, str]) -> None:
        """Tie the dataset to a :meth:`~flowguard.eval.context.RunContext.fingerprint`, or refuse a different one.

        A dataset that already holds rollouts made under another generator, tracker,
        Gate or settings raises :class:`~flowguard.errors.ConfigError` naming what
        changed (resuming it would mix two systems in one table); an empty one, or
        one without a record (written before records existed), takes the new one.
        """

        path = self.root / "context.json"
        fingerprint = dict(fingerprint)
        if path.is_file() and self.done_ids():
            try:
                old = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{path} is not valid JSON ({exc}); delete it or choose another --data directory") from exc
            changed = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
            if changed:
                raise ConfigError(f"{self.root} holds rollouts made with a different {', '.join(changed)} "
                                  f"(files or settings changed since); choose another --data directory or delete it")
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(fingerprint, indent=1, sort_keys=True))
        os.replace(tmp, path)

    def done_ids(self) -> set:
        """Task ids already finished without error."""
        done = set()
        for f in self.root.glob("*.parquet"):
            try:
                err = self.pq.read_table(f, columns=["error"]).column("error").to_pylist()
            except Exception:  # an unreadable file is redone, not trusted
                continue
            if err and not err[0]:
                done.add(f.stem)
        return done

    def write(self, row: Mapping) -> Path:
        path = self.root / f"{row['task_id']}.parquet"
        tmp = path.with_suffix(".parquet.tmp")
        self.pq.write_table(self.pa.Table.from_pylist([dict(row)]), tmp)
        os.replace(tmp, path)
        return path

    def read(self, task_ids: Optional[Iterable[str]] = None):
        """The rows as a pandas DataFrame (all, or those of ``task_ids``, in that order)."""
        import pandas as pd

        ids = list(task_ids) if task_ids is not None else sorted(f.stem for f in self.root.glob("*.parquet"))
        rows = [self.pq.read_table(self.root / f"{i}.parquet").to_pylist()[0]
                for i in ids if (self.root / f"{i}.parquet").exists()]
        return pd.DataFrame(rows)
