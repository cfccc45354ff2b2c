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


@pytest.fixture(scope="module")
def spec():
    """The shipped G1's RobotSpec (a module may define its own ``spec``)."""
    from flowguard.kinematic import KinematicScreen

    return KinematicScreen.for_g1().spec


@pytest.fixture(scope="module")
def parts():
    """(calibrated scorer, prompt table) of gate_parts.make_parts (a module may define its own)."""
    from gate_parts import make_parts

    return make_parts()


@pytest.fixture(scope="session")
def motions() -> Path:
    path = motions_dir()
    if not (path / "labels.tsv").exists():
        pytest.skip(f"real G1 clips not found at {path} (set FLOWGUARD_MOTIONS to the folder of the npz clips)")
    return path


# The suite once grew ~40 MB/s from a runaway background thread until CI was OOM-killed (exit 137)
# with no name to blame. Past this resident size a module fails here instead, by name.
RSS_LIMIT_MB = float(os.environ.get("FLOWGUARD_TEST_RSS_LIMIT_MB", "8000"))


def _rss_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


@pytest.fixture(scope="module", autouse=True)
def resident_memory_stays_bounded(request):
    yield
    if os.path.exists("/proc/self/statm") and _rss_mb() > RSS_LIMIT_MB:
        pytest.fail(f"{request.module.__name__}: the test process holds {_rss_mb():.0f} MB "
                    f"(> {RSS_LIMIT_MB:.0f} MB): something leaks or runs away", pytrace=False)
