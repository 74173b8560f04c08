"""Project-level checks: the README's commands, CI wiring, lint."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from brdpn.joints import JOINT_NAMES, JointType, joint_from_name

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- setup -->\s*```bash\n(.*?)```", text, re.S)
    assert block, "README must keep its set-up commands in a ```bash block after <!-- setup -->"
    return [ln for ln in block.group(1).splitlines() if ln.strip() and not ln.startswith("#")]


def test_readme_has_exactly_two_setup_commands_and_both_pin_torch() -> None:
    cmds = _readme_commands()
    assert len(cmds) == 2
    for c in cmds:
        assert c.startswith("pip install torch==2.13.0 && "), c


def test_ci_runs_the_readme_test_command() -> None:
    test_cmd = _readme_commands()[1]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in ci


def test_joint_names_round_trip() -> None:
    assert JOINT_NAMES == ("none", "fixed", "prismatic", "revolute")
    for j in JointType:
        assert joint_from_name(j.name.lower()) is j
    with pytest.raises(ValueError, match="unknown joint type"):
        joint_from_name("hinge")


@pytest.mark.skipif(shutil.which("ruff") is None, reason="ruff not installed")
def test_ruff_is_clean() -> None:
    res = subprocess.run(
        ["ruff", "check", "--no-cache", str(ROOT)], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stdout + res.stderr
