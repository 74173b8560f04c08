"""Session keys nobody owns are answered with a structured ``not_found`` (real Zenoh, loopback).

Every instance declares an incomplete queryable on ``P/session/*/*``; a session's owner
declares a complete one on ``P/session/<sid>/*``. These tests check, with raw Zenoh gets
(not only through the client), that unknown and closed ids get ``not_found`` with the
field ``session``, and that real sessions still get exactly one reply, from their owner,
on one instance and on two.
"""

from __future__ import annotations

import secrets
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port
from service.model import Backend, load_backend
from service.server import Service
from service.settings import ServiceConfig
from service.zconf import client_config


@pytest.fixture(scope="module")
def backend() -> Backend:
    return load_backend("untrained")


def _start(tmp: Path, backend: Backend, **kw: object) -> tuple[Service, int]:
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp, model="untrained", listen=(endpoint(port),), **kw)
    return Service(cfg, backend).start(), port


def _scene() -> wire.Scene:
    return wire.Scene(("a", "b"), np.array([0.1, 0.1]), np.array([[0.0, 0.0], [0.3, 0.0]]))


def _get(z: zenoh.Session, key: str, target: zenoh.QueryTarget | None = None) -> list:
    """All replies of one raw query (no consolidation), as ('ok', body) / ('err', body)."""
    kw: dict = {"consolidation": zenoh.ConsolidationMode.NONE, "timeout": 20.0}
    if target is not None:
        kw["target"] = target
    body = wire.packb({"schema_version": wire.SCHEMA_VERSION})
    out = []
    for r in z.get(key, payload=body, encoding=zenoh.Encoding(wire.ENCODING), **kw):
        if r.ok is not None:
            out.append(("ok", wire.unpackb(r.ok.payload.to_bytes())))
        else:
            assert str(r.err.encoding) == wire.ERROR_ENCODING
            out.append(("err", wire.unpackb(r.err.payload.to_bytes())))
    return out


def _assert_not_found(replies: list, n: int) -> None:
    assert len(replies) == n, replies
    for kind, body in replies:
        assert kind == "err"
        assert body["code"] == "not_found" and body["field"] == "session"


def test_unknown_and_closed_sessions_get_not_found(tmp_path: Path, backend: Backend) -> None:
    svc, port = _start(tmp_path / "s", backend)
    keys = wire.Keys()
    try:
        conf = client_config(mode="client", connect=[endpoint(port)])
        with zenoh.open(conf) as z, BrdpnClient(connect=[endpoint(port)], timeout=20) as c:
            c.wait_ready()
            unknown = secrets.token_hex(16)
            for op in ("observe", "belief", "predict", "plan", "close", "nonsense"):
                _assert_not_found(_get(z, keys.session(unknown, op)), 1)
            _assert_not_found(_get(z, keys.session("not-even-hex", "belief")), 1)
            with pytest.raises(ServiceError) as e:
                c.belief(unknown)
            assert e.value.code == "not_found" and unknown in e.value.message
            sid = c.create(_scene()).session.session_id
            stored = svc.sessions[sid].snapshot.n_frames
            # the owner answers, once, also when every queryable is asked
            for target in (None, zenoh.QueryTarget.ALL):
                replies = _get(z, keys.session(sid, "belief"), target)
                assert [k for k, _ in replies] == ["ok"], replies
                assert replies[0][1]["session_id"] == sid
            assert svc.sessions[sid].snapshot.n_frames == stored
            c.close_session(sid)
            deadline = time.monotonic() + 10
            while True:  # the closed session's keys are undeclared in the background
                replies = _get(z, keys.session(sid, "belief"))
                # a query that races the undeclaring may get no reply at all, which
                # PROTOCOL.md defines as not_found too (the client maps it so); never two
                _assert_not_found(replies, len(replies))
                assert len(replies) <= 1, replies
                done = bool(replies) and "never created" in replies[0][1]["message"]
                if done or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            assert done, "fallback never took over"
            for _ in range(5):  # once retired: exactly one not_found, every time
                _assert_not_found(_get(z, keys.session(sid, "belief")), 1)
    finally:
        svc.close()


def test_two_instances_real_sessions_answered_only_by_their_owner(
    tmp_path: Path, backend: Backend
) -> None:
    a, port_a = _start(tmp_path / "a", backend)
    b, port_b = _start(tmp_path / "b", backend, connect=(endpoint(port_a),))
    keys = wire.Keys()
    try:
        both = [endpoint(port_a), endpoint(port_b)]
        with zenoh.open(client_config(connect=both)) as z, BrdpnClient(connect=both) as c:
            deadline = time.monotonic() + 20
            while len(c.instances()) < 2:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            sid_b = c.create(_scene(), instance=b.instance_id).session.session_id
            deadline = time.monotonic() + 10
            while [k for k, _ in _get(z, keys.session(sid_b, "belief"))] != ["ok"]:
                assert time.monotonic() < deadline, "b's session never became reachable"
                time.sleep(0.05)
            for _ in range(5):
                replies = _get(z, keys.session(sid_b, "belief"))
                assert [k for k, _ in replies] == ["ok"], replies
                assert replies[0][1]["session_id"] == sid_b
            assert c.belief(sid_b).session_id == sid_b
            # nobody owns it: each instance says so
            _assert_not_found(_get(z, keys.session(secrets.token_hex(16), "belief")), 2)
            # target ALL reaches the other instance's fallback too: owner ok, other not_found
            replies = _get(z, keys.session(sid_b, "belief"), zenoh.QueryTarget.ALL)
            assert sorted(k for k, _ in replies) == ["err", "ok"], replies
    finally:
        b.close()
        a.close()
