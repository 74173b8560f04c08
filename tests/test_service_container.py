"""What can be checked of the container without a Docker engine: its commands and files."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig
from service.zconf import CONFIG_DIR, zenoh_config

ROOT = Path(__file__).resolve().parents[1]


def _dockerfile() -> dict[str, list[str]]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            word, _, rest = line.strip().partition(" ")
            out.setdefault(word, []).append(rest.strip())
    return out


def _env(df: dict[str, list[str]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for line in df["ENV"]:
        for k, v in re.findall(r'(\w+)=("[^"]*"|\S+)', line):
            env[k] = v.strip('"')
    return env


def test_dockerfile_shape() -> None:
    df = _dockerfile()
    assert df["FROM"][0].startswith("python:3.11")
    assert any("torch==2.13.0" in r and "/whl/cpu" in r for r in df["RUN"])
    assert df["USER"] == ["brdpn"] and any("useradd" in r for r in df["RUN"])
    assert json.loads(df["VOLUME"][0]) == [_env(df)["BRDPN_STATE_DIR"]]
    assert json.loads(df["ENTRYPOINT"][0]) == ["brdpn-service"]
    assert "health" in df["HEALTHCHECK"][0].split()
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {"state", "data", "runs", "out", ".git"} <= set(ignored)


def test_the_image_copies_what_pip_install_dot_builds_from() -> None:
    """Every COPY source exists, and the build's readme and license files are copied
    (a license file missing from the image fails its ``pip install .``)."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    sources = {src for line in _dockerfile()["COPY"] for src in line.split()[:-1]}
    assert all((ROOT / src).exists() for src in sources), sources
    needed = {project["readme"], *project.get("license-files", [])}
    assert needed <= sources, needed - sources
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert {p.rstrip("*") for p in packages["packages"]["find"]["include"]} <= sources


def test_entrypoint_command_runs_and_reads_the_baked_config(tmp_path: Path) -> None:
    df = _dockerfile()
    env = _env(df)
    # the image copies service/config/docker.json5 to BRDPN_ZENOH_CONFIG
    assert any("service/config/docker.json5 " + env["BRDPN_ZENOH_CONFIG"] in r for r in df["RUN"])
    run_env = {
        **os.environ,
        **env,
        "BRDPN_ZENOH_CONFIG": str(CONFIG_DIR / "docker.json5"),
        "BRDPN_STATE_DIR": str(tmp_path / "state"),
    }
    entry = json.loads(df["ENTRYPOINT"][0]) + json.loads(df["CMD"][0])
    exe = shutil.which(entry[0])
    cmd = [exe] if exe else [sys.executable, "-m", "service.server"]
    res = subprocess.run(
        [*cmd, *entry[1:], "--check"],
        env=run_env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    eff = json.loads(res.stdout)
    assert eff["model"] == "default-mixed" and eff["allow_untrained_fallback"] is False
    assert eff["zenoh_config"].endswith("docker.json5") and eff["state_dir"] == str(
        tmp_path / "state"
    )
    conf = zenoh_config(CONFIG_DIR / "docker.json5")
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    bad = subprocess.run(
        [*cmd, "--check", "--zenoh-config", str(tmp_path / "nope.json5")],
        env=run_env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2 and "zenoh_config" in bad.stderr


def test_healthcheck_asks_the_containers_own_instance(tmp_path: Path) -> None:
    """The HEALTHCHECK command, run as the image would (its env substituted), is healthy
    only while the instance serving its state directory answers: behind a router another
    instance must not answer for a dead one (both client mode, as in docs/SERVICE.md)."""
    df = _dockerfile()
    hc = df["HEALTHCHECK"][0]
    shell_cmd = hc[hc.index("CMD") + 3 :].strip()  # shell form: Docker runs /bin/sh -c
    rport = free_port()
    env = {**os.environ, **_env(df), "BRDPN_STATE_DIR": str(tmp_path / "a")}
    env["BRDPN_HEALTH_ARGS"] = f"--connect {endpoint(rport)}"  # client mode: the router
    if not shutil.which("brdpn-client"):  # not installed as a script: the module instead
        shim = tmp_path / "bin" / "brdpn-client"
        shim.parent.mkdir()
        shim.write_text(f'#!/bin/sh\nexec {sys.executable} -m clients.cli "$@"\n')
        shim.chmod(0o755)
        env["PATH"] = f"{shim.parent}{os.pathsep}{env.get('PATH', '')}"

    def check() -> subprocess.CompletedProcess:
        return subprocess.run(
            ["/bin/sh", "-c", shell_cmd], capture_output=True, text=True, timeout=60,
            check=False, env=env,
        )  # fmt: skip

    # unhealthy is exit 1 exactly (Docker reserves 2): nothing started there yet
    assert check().returncode == 1
    router = zenoh.open(zenoh_config(None, mode="router", listen=[endpoint(rport)]))
    backend = load_backend("untrained")
    via = (endpoint(rport),)
    try:
        a = Service(ServiceConfig(state_dir=tmp_path / "a", model="untrained", mode="client",
                                  connect=via), backend).start()  # fmt: skip
        b = Service(ServiceConfig(state_dir=tmp_path / "b", model="untrained", mode="client",
                                  connect=via), backend).start()  # fmt: skip
        try:
            up = check()
            assert up.returncode == 0, up.stdout + up.stderr
            assert json.loads(up.stdout)["instance_id"] == a.instance_id
        finally:
            a.close()
        assert check().returncode == 1  # a is gone; b alone must not make it healthy
        b.close()
    finally:
        router.close()


@pytest.mark.parametrize("name", ["peer-loopback.json5", "client-router.json5"])
def test_default_configs_stay_on_loopback(name: str) -> None:
    conf = zenoh_config(CONFIG_DIR / name)
    eps = [json.loads(conf.get_json(k)) for k in ("listen/endpoints", "connect/endpoints")]
    flat = [e for v in eps for e in (v if isinstance(v, list) else [])]  # per-mode defaults: dicts
    assert flat and all("127.0.0.1" in e for e in flat)
