"""The docs/PROTOCOL.md example: a third-party Zenoh tool (zenoh-cli) talks to the service."""

from __future__ import annotations

import base64
import shutil
import subprocess
from pathlib import Path

import msgpack
import pytest

from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig

pytestmark = pytest.mark.skipif(shutil.which("zenoh") is None, reason="zenoh-cli not installed")


def _get(port: int, key: str, body: dict | None) -> subprocess.CompletedProcess:
    cmd = [
        "zenoh",
        "--mode",
        "client",
        "--connect",
        endpoint(port),
        "--cfg",
        "scouting/multicast/enabled:false",
        "get",
        "-s",
        key,
        "--decoder",
        "base64",
    ]
    if body is not None:
        cmd += ["--encoder", "base64", "-v", base64.b64encode(msgpack.packb(body)).decode()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)


def _decode(res: subprocess.CompletedProcess) -> dict:
    line = next(ln for ln in res.stdout.split() if ln.strip())
    return msgpack.unpackb(base64.b64decode(line))


def test_zenoh_cli_creates_observes_and_reads_a_belief(tmp_path: Path) -> None:
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp_path, model="untrained", listen=(endpoint(port),))
    with Service(cfg, load_backend("untrained")):
        assert _decode(_get(port, "brdpn/v1/health", None))["status"] == "degraded"
        scene = {"object_ids": ["a", "b"], "diameters": [0.1, 0.1], "positions": [[0, 0], [0.1, 0]]}
        created = _decode(
            _get(port, "brdpn/v1/sessions/create", {"schema_version": 1, "scene": scene})
        )
        keys = created["session"]["session_id"], created["keys"]
        frames = {
            "t": [0.0, 0.05, 0.1],
            "positions": [[[0, 0], [0.1, 0]]] * 3,
            "pusher": [[-0.2, 0], [-0.19, 0], [-0.18, 0]],
        }
        belief = _decode(_get(port, keys[1]["observe"], {"schema_version": 1, "frames": frames}))
        assert belief["session_id"] == keys[0] and belief["n_frames"] == 3
        assert len(belief["pairs"]) == 1 and set(belief["pairs"][0]) >= {
            "probabilities",
            "most_likely",
        }
        # an error reply: zenoh-cli exits 0 and logs it; the structured body is in the log line
        bad = _get(port, keys[1]["observe"], {"schema_version": 1})
        assert "invalid_field" in bad.stderr and not bad.stdout.strip()
