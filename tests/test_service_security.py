"""Zenoh's own authentication through the service's config file: strangers are refused."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig
from service.zconf import CONFIG_DIR, client_config, zenoh_config


def _write_config(path: Path, port: int, mode: str, auth: dict | None, listen: bool) -> Path:
    conf: dict = {
        "mode": mode,
        "listen": {"endpoints": [endpoint(port)] if listen else []},
        "connect": {"endpoints": [] if listen else [endpoint(port)]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if auth is not None:
        conf["transport"] = {"auth": {"usrpwd": auth}}
    path.write_text(json.dumps(conf))  # JSON is JSON5
    return path


@pytest.fixture
def secured(tmp_path: Path):
    port = free_port()
    creds = tmp_path / "credentials.txt"
    creds.write_text("robot:s3cret\n")
    cfg_file = _write_config(
        tmp_path / "svc.json5",
        port,
        "peer",
        {"user": "svc", "password": "svcpw", "dictionary_file": str(creds)},
        True,
    )
    cfg = ServiceConfig(state_dir=tmp_path / "state", model="untrained", zenoh_config=cfg_file)
    with Service(cfg, load_backend("untrained")) as svc:
        yield svc, port, tmp_path


def test_authenticated_client_is_served(secured) -> None:
    svc, port, tmp = secured
    f = _write_config(
        tmp / "robot.json5", port, "client", {"user": "robot", "password": "s3cret"}, False
    )
    with BrdpnClient(zenoh_config=str(f), timeout=10) as c:
        assert c.wait_ready(timeout=20).instance_id == svc.instance_id
        sc = wire.Scene(("a",), np.array([0.1]), np.array([[0.0, 0.0]]))
        assert wire.SESSION_ID_RE.match(c.create(sc).session.session_id)


@pytest.mark.parametrize(
    "auth",
    [None, {"user": "robot", "password": "wrong"}, {"user": "mallory", "password": "s3cret"}],
)
def test_unauthenticated_client_is_refused(secured, auth: dict | None) -> None:
    _, port, tmp = secured
    f = _write_config(tmp / "stranger.json5", port, "client", auth, False)
    with pytest.raises(zenoh.ZError):
        BrdpnClient(zenoh_config=str(f), timeout=2)


def test_unauthenticated_peer_reaches_nothing(secured) -> None:
    _, port, _ = secured
    with BrdpnClient(client_config(connect=[endpoint(port)]), timeout=2, retries=1) as c:
        with pytest.raises(ServiceError) as e:
            c.health()
        assert e.value.code == "unavailable"
        assert c.instances(timeout=1.0) == []


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIG_DIR.glob("*.json5")))
def test_shipped_zenoh_configs_parse(name: str) -> None:
    conf = zenoh_config(CONFIG_DIR / name)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError, match="zenoh_config"):
        zenoh_config(CONFIG_DIR / "missing.json5")


def _make_certs(d: Path) -> None:
    """A CA and a service certificate for "localhost" (the commands of docs/SERVICE.md)."""

    def ossl(*a: str) -> None:
        subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True, timeout=60)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    ossl(
        "req",
        "-x509",
        *ec,
        "-days",
        "2",
        "-subj",
        "/CN=brdpn-ca",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
    )
    ossl("req", *ec, "-subj", "/CN=localhost", "-keyout", "service-key.pem", "-out", "service.csr")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost\n")
    ossl(
        "x509",
        "-req",
        "-in",
        "service.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca-key.pem",
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        "san.ext",
        "-out",
        "service.pem",
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_tls_endpoint_serves_verified_clients_only(tmp_path: Path) -> None:
    _make_certs(tmp_path)
    text = (CONFIG_DIR / "tls.json5").read_text().replace("/etc/brdpn/tls", str(tmp_path))
    port = free_port()
    text = text.replace("tls/localhost:7447", f"tls/localhost:{port}")
    (tmp_path / "svc.json5").write_text(text)
    cfg = ServiceConfig(
        state_dir=tmp_path / "state", model="untrained", zenoh_config=tmp_path / "svc.json5"
    )
    with Service(cfg, load_backend("untrained")) as svc:
        client = {
            "mode": "client",
            "connect": {"endpoints": [f"tls/localhost:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}}},
        }
        (tmp_path / "client.json5").write_text(json.dumps(client))
        with BrdpnClient(zenoh_config=str(tmp_path / "client.json5"), timeout=10) as c:
            assert c.wait_ready(timeout=20).instance_id == svc.instance_id
        del client["transport"]  # no CA: the service's certificate cannot be verified
        (tmp_path / "noca.json5").write_text(json.dumps(client))
        with pytest.raises(zenoh.ZError):
            BrdpnClient(zenoh_config=str(tmp_path / "noca.json5"), timeout=2)


def test_access_control_example_limits_what_each_user_may_do(tmp_path: Path) -> None:
    creds = tmp_path / "credentials.txt"
    creds.write_text("viewer:look\nrobot:push\n")
    port = free_port()
    text = (CONFIG_DIR / "access-control.json5").read_text()
    text = text.replace("/etc/brdpn/credentials.txt", str(creds))
    (tmp_path / "svc.json5").write_text(text.replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    cfg = ServiceConfig(
        state_dir=tmp_path / "state", model="untrained", zenoh_config=tmp_path / "svc.json5"
    )
    sc = wire.Scene(("a",), np.array([0.1]), np.array([[0.0, 0.0]]))
    with Service(cfg, load_backend("untrained")):
        for user, pw in (("viewer", "look"), ("robot", "push")):
            f = _write_config(
                tmp_path / f"{user}.json5", port, "client", {"user": user, "password": pw}, False
            )
            with BrdpnClient(zenoh_config=str(f), timeout=5, retries=0) as c:
                assert c.wait_ready(timeout=20).status == "degraded"
                if user == "robot":
                    assert wire.SESSION_ID_RE.match(c.create(sc).session.session_id)
                else:
                    with pytest.raises(ServiceError) as e:
                        c.create(sc)
                    assert e.value.code == "unavailable"  # denied: no queryable reached
