"""The README's Python example runs against a real service on loopback and says something sane."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from service.local import endpoint, free_port, spawn_service, stop, wait_health

ROOT = Path(__file__).resolve().parents[1]


def _example() -> str:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- example -->\s*```python\n(.*?)```", text, re.S)
    assert block, "README must keep its Python example in a ```python block after <!-- example -->"
    return block.group(1)


def test_readme_example_runs_against_the_default_model(tmp_path: Path) -> None:
    code = _example()
    assert 'ENDPOINT = "tcp/127.0.0.1:7447"' in code
    port = free_port()
    proc = spawn_service(tmp_path / "state", port, model="default-mixed")
    try:
        wait_health(port, timeout=120, proc=proc)
        res = subprocess.run(
            [sys.executable, "-c", code.replace("tcp/127.0.0.1:7447", endpoint(port))],
            capture_output=True, text=True, timeout=180, check=False, cwd=tmp_path,
        )  # fmt: skip
    finally:
        stop(proc)
    assert res.returncode == 0, res.stderr
    pair = re.search(r"^cup box (\w+) \[([^\]]*)\]$", res.stdout, re.M)
    assert pair, res.stdout
    probs = np.array(pair.group(2).split(), dtype=float)
    assert probs.shape == (4,) and abs(probs.sum() - 1.0) < 0.03
    # the two objects moved together: "no joint" must have become unlikely
    assert pair.group(1) != "none" and probs[0] < 0.2, res.stdout
    final = re.search(r"predicted final positions \(m\): (.*)$", res.stdout, re.M | re.S)
    assert final, res.stdout
    xy = np.array(re.findall(r"-?\d+\.\d*", final.group(1)), dtype=float).reshape(2, 2)
    assert np.all(np.isfinite(xy)) and np.all(np.abs(xy) < 1.0)
