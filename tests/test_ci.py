"""The README's test command and .ci/run stay the same command."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _readme_test_command() -> str:
    blocks = re.findall(r"```bash\n(.*?)\n```", (REPO / "README.md").read_text(), flags=re.S)
    (cmd,) = [b.strip() for b in blocks if "pytest" in b and b.strip().startswith("python3 -m venv")]
    return cmd


def test_ci_runs_every_step_of_the_readme_test_command():
    cmd = _readme_test_command()
    ci = (REPO / ".ci" / "run").read_text()
    assert f"#   {cmd}" in ci  # documented verbatim
    body = [line.split("#")[0].strip() for line in ci.splitlines() if not line.lstrip().startswith("#")]
    for step in (s.strip() for s in cmd.split("&&")):
        assert any(line.replace("--quiet ", "") == step for line in body), f"{step!r} is not a step of .ci/run"
