"""Shared fixtures: where the real data lives, and skips when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def motions_dir() -> Path:
    """``$FLOWGUARD_MOTIONS`` or ``../shared/motions`` next to the project."""
    env = os.environ.get("FLOWGUARD_MOTIONS")
    return Path(env) if env else PROJECT_ROOT.parent / "shared" / "motions"


@pytest.fixture(scope="session")
def motions() -> Path:
    path = motions_dir()
    if not (path / "labels.tsv").exists():
        pytest.skip(f"real G1 clips not found at {path} (set FLOWGUARD_MOTIONS to the folder of the npz clips)")
    return path
