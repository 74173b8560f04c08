"""Recovery of damaged, unreadable and idle session logs, and closes that fail (real
service, real Zenoh on loopback, real files)."""

from __future__ import annotations

import os
import shutil
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port
from service.model import Backend, load_backend
from service.server import Service, main
from service.settings import ServiceConfig
from service.store import Store, _frame


@pytest.fixture(scope="module")
def backend() -> Backend:
    return load_backend("untrained")


def _scene() -> wire.Scene:
    return wire.Scene(("a", "b"), np.array([0.1, 0.1]), np.array([[0.0, 0.0], [0.12, 0.0]]))


def _frames(t0: float) -> wire.Frames:
    t = t0 + np.arange(8) * 0.05
    pos = np.stack(
        [np.stack([0.002 * np.arange(8), np.zeros(8)], 1), np.tile([0.12, 0.0], (8, 1))], 1
    )
    return wire.Frames(t, pos, np.stack([-0.06 + 0.002 * np.arange(8), np.zeros(8)], 1))


@contextmanager
def _running(state: Path, backend: Backend, **kw: object) -> Iterator[tuple[Service, BrdpnClient]]:
    port = free_port()
    cfg = ServiceConfig(state_dir=state, model="untrained", listen=(endpoint(port),), **kw)
    with Service(cfg, backend) as svc, BrdpnClient(connect=[endpoint(port)], timeout=20) as c:
        yield svc, c


def _two_sessions(state: Path, backend: Backend) -> tuple[str, str, wire.BeliefReply]:
    with _running(state, backend) as (_, c):
        a, b = (c.create(_scene()).session.session_id for _ in range(2))
        for sid in (a, b):
            for k in range(3):
                c.observe(sid, _frames(float(k)))
        return a, b, c.belief(a)


def test_an_unreadable_session_does_not_stop_the_service(tmp_path: Path, backend: Backend) -> None:
    """A log that cannot be read (here: a directory in its place) is left where it is and
    counted; the other sessions are served. A session set aside twice gets a new name."""
    good, bad, before = _two_sessions(tmp_path, backend)
    log = tmp_path / "sessions" / bad / "log.bin"
    log.unlink()
    log.mkdir()
    with _running(tmp_path, backend) as (_, c):
        assert [s.session_id for s in c.list_sessions()] == [good]
        np.testing.assert_array_equal(c.belief(good).probabilities, before.probabilities)
        assert c.info().load["unrecovered_sessions"] == 1
        with pytest.raises(ServiceError, match="damaged or unreadable") as e:
            c.belief(bad)
        assert e.value.code == "not_found"
    assert log.is_dir()  # left in place
    # an operator copies a moved-aside session back to retry: a second set-aside is named anew
    shutil.rmtree(tmp_path / "sessions" / bad)
    root = tmp_path / "sessions"
    (root / f".corrupt-{good}").mkdir()
    (root / f".corrupt-{good}" / "log.bin").write_bytes(b"old")
    data = bytearray((root / good / "log.bin").read_bytes())
    data[8 + int.from_bytes(data[:4], "little") + 8 + 5] ^= 0xFF  # damage before the end
    (root / good / "log.bin").write_bytes(bytes(data))
    with _running(tmp_path, backend) as (_, c):
        assert c.list_sessions() == [] and c.info().load["unrecovered_sessions"] == 1
    assert (root / f".corrupt-{good}-1" / "log.bin").read_bytes() == bytes(data)


def test_a_bad_last_record_is_set_aside_but_torn_and_zero_tails_are_cut(
    tmp_path: Path, backend: Backend
) -> None:
    """A complete last record that fails its CRC may be an acknowledged observe: the
    session is set aside, not served one call short. A torn record (the file ends inside
    it) and a zero-filled tail are what a crash leaves: cut off and counted."""
    a, b, before = _two_sessions(tmp_path, backend)
    root = tmp_path / "sessions"
    last = bytearray((root / b / "log.bin").read_bytes())
    last[-3] ^= 0x01
    (root / b / "log.bin").write_bytes(bytes(last))
    clean = (root / a / "log.bin").read_bytes()
    (root / a / "log.bin").write_bytes(clean + bytes(4096))  # zeros after the last record
    with _running(tmp_path, backend) as (_, c):
        assert [s.session_id for s in c.list_sessions()] == [a]
        np.testing.assert_array_equal(c.belief(a).probabilities, before.probabilities)
        load = c.info().load
        assert load["unrecovered_sessions"] == 1 and load["torn_tails_cut"] == 1
    assert (root / a / "log.bin").read_bytes() == clean
    assert (root / f".corrupt-{b}" / "log.bin").read_bytes() == bytes(last)
    torn = Store(tmp_path)
    record = _frame({"op": "observe", "frames": {"t": list(range(50))}})
    (root / a / "log.bin").write_bytes(clean + record[: len(record) // 2])  # cut short
    (got,) = torn.recover()
    assert torn.cut_tails == 1 and (root / a / "log.bin").read_bytes() == clean
    assert len(got.records) == 4


def test_a_close_whose_delete_fails_leaves_the_session_whole(
    tmp_path: Path, backend: Backend
) -> None:
    """The durable delete fails (a leftover directory blocks its rename): the close
    answers an error and the session stays served, then and after a restart."""
    with _running(tmp_path, backend) as (_, c):
        sid = c.create(_scene()).session.session_id
        c.observe(sid, _frames(0.0))
        blocker = tmp_path / "sessions" / f".gone-{sid}"
        blocker.mkdir()
        (blocker / "x").write_bytes(b"x")
        with pytest.raises(ServiceError) as e:
            c.close_session(sid)
        assert e.value.code == "internal"
        assert c.belief(sid).n_frames == 8  # still whole
        c.observe(sid, _frames(1.0))  # and still taking frames
    with _running(tmp_path, backend) as (_, c):  # the restart deletes the stale .gone-*
        assert c.belief(sid).frames_received == 16
        assert c.close_session(sid).closed
        with pytest.raises(ServiceError, match="closed, expired or never created"):
            c.belief(sid)


def test_an_unusable_state_directory_is_a_one_line_error(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / "file").write_text("not a directory")
    args = ["--model", "untrained", "--listen", endpoint(free_port())]
    assert main([*args, "--state-dir", str(tmp_path / "file")]) == 2
    assert "unusable" in caplog.text or "not a directory" in caplog.text.lower()


def test_health_says_recovering_while_stored_sessions_replay(
    tmp_path: Path, backend: Backend
) -> None:
    """info and health answer from the start; health is "recovering" until every stored
    session is replayed (create and list are declared after it)."""
    import threading

    from service.store import _frame

    with _running(tmp_path, backend) as (_, c):
        sid = c.create(_scene()).session.session_id
    f = _frames(0.0)
    with open(tmp_path / "sessions" / sid / "log.bin", "ab") as log:  # a long-streamed session
        for k in range(1500):
            one = wire.Frames(f.t[:1] + 0.05 * k, f.positions[:1], f.pusher[:1])
            log.write(_frame({"op": "observe", "frames": one.to_wire()}))
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp_path, model="untrained", listen=(endpoint(port),))
    svc = Service(cfg, backend)
    starter = threading.Thread(target=svc.start)
    starter.start()
    try:
        while svc.zsession is None and starter.is_alive():
            time.sleep(0.005)
        seen = []
        with BrdpnClient(connect=[endpoint(port)], timeout=5, retries=0) as c:
            while not seen or seen[-1] == "recovering":
                try:
                    seen.append(c.health().status)
                except ServiceError:
                    seen.append("no answer")
            assert c.wait_ready().status == "degraded"
            assert [s.session_id for s in c.list_sessions()] == [sid]
        assert "recovering" in seen and seen[-1] == "degraded", seen
    finally:
        starter.join()
        svc.close()


def test_a_restart_replays_only_the_records_after_the_checkpoint(
    tmp_path: Path, backend: Backend
) -> None:
    """Checkpoints every 4 records: a restart after 13 replays 1, and the session's
    belief, then and after more frames, is bitwise the one a whole replay gives."""
    with _running(tmp_path / "a", backend, checkpoint_every=4) as (_, c):
        sid = c.create(_scene()).session.session_id
        for k in range(12):  # contiguous 8-frame calls, a new push every fifth
            c.observe(sid, _frames(0.4 * k), new_push=k % 5 == 0)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    (tmp_path / "b" / "sessions" / sid / "checkpoint.bin").unlink()  # b: the whole log
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    ck = tmp_path / "c" / "sessions" / sid / "checkpoint.bin"
    ck.write_bytes(ck.read_bytes()[:-1] + b"\x00")  # c: a damaged checkpoint, not used
    got = {}
    for d in ("a", "b", "c"):
        with _running(tmp_path / d, backend, checkpoint_every=0) as (_, c):
            at_start = c.belief(sid)
            got[d] = (c.info().load["records_replayed"], at_start, c.observe(sid, _frames(4.8)))
    (r1, b1, a1), (r2, b2, a2) = got["a"], got["b"]
    assert (r1, r2, got["c"][0]) == (1, 12, 12)
    np.testing.assert_array_equal(got["c"][1].probabilities, b2.probabilities)
    np.testing.assert_array_equal(b1.probabilities, b2.probabilities)
    np.testing.assert_array_equal(a1.probabilities, a2.probabilities)
    assert (b1.n_frames, b1.frames_received, b1.last_t) == (
        b2.n_frames,
        b2.frames_received,
        b2.last_t,
    )


def _record_ends(data: bytes) -> list[int]:
    ends, off = [], 0
    while off < len(data):
        off += 8 + int.from_bytes(data[off : off + 4], "little")
        ends.append(off)
    return ends


def test_a_refused_checkpoint_is_dropped_and_a_regrown_log_is_replayed(
    tmp_path: Path, backend: Backend
) -> None:
    """A log cut back below its checkpoint (a restored backup, say): the checkpoint is
    refused and removed, so when the log grows back to the same length with other frames
    the next restart replays it instead of taking a state that is not its own."""
    with _running(tmp_path, backend, checkpoint_every=4) as (_, c):
        sid = c.create(_scene()).session.session_id
        for k in range(12):
            c.observe(sid, _frames(0.4 * k))
    log_path = tmp_path / "sessions" / sid / "log.bin"
    ck = tmp_path / "sessions" / sid / "checkpoint.bin"
    assert ck.exists()
    saved = ck.read_bytes()
    data = log_path.read_bytes()
    log_path.write_bytes(data[: _record_ends(data)[8]])  # 9 of the 13 records
    with _running(tmp_path, backend, checkpoint_every=0) as (_, c):
        assert c.info().load["records_replayed"] == 8 and not ck.exists()
        for k in range(8, 11):  # grow back to 12 records, other frames
            c.observe(sid, _frames(0.4 * k + 0.01))
        live = c.belief(sid)
    assert log_path.stat().st_size == len(data) - (_record_ends(data)[12] - _record_ends(data)[11])
    ck.write_bytes(saved)  # had it stayed: the same count and length, another last record
    with _running(tmp_path, backend, checkpoint_every=0) as (_, c):
        assert c.info().load["records_replayed"] == 11  # refused by its last record's CRC
        np.testing.assert_array_equal(c.belief(sid).probabilities, live.probabilities)


def _log_path(state: Path, sid: str) -> Path:
    return state / "sessions" / sid / "log.bin"


def _set_mtime(path: Path, t: float) -> None:
    os.utime(path, (t, t))


def test_idle_time_carries_over_a_restart_without_the_downtime(
    tmp_path: Path, backend: Backend
) -> None:
    """A restart starts each session's idle clock where the last service left it: from
    the log's last use to that service's last heartbeat (the LOCK file's mtime); the days
    with no service running do not count, and the next restart counts on from there."""
    state = tmp_path / "st"
    with _running(state, backend) as (_, c):
        old, recent = (c.create(_scene()).session.session_id for _ in range(2))
        c.observe(old, _frames(0.0))
    # as if the service last beat 3 days ago, `old` then idle 3000 s and `recent` 10 s
    alive = time.time() - 3 * 86400
    _set_mtime(state / "LOCK", alive)
    _set_mtime(_log_path(state, old), alive - 3000)
    _set_mtime(_log_path(state, recent), alive - 10)
    with _running(state, backend) as (_, c):
        idle = {s.session_id: s.idle_s for s in c.list_sessions()}
    assert 3000 <= idle[old] < 3000 + 60 and 10 <= idle[recent] < 10 + 60, idle
    # the next start counts on from the re-anchored use, not from the 3 days ago
    with _running(state, backend, idle_timeout_s=1000.0) as (svc, c):
        deadline = time.monotonic() + 30
        while old in svc.sessions:
            assert time.monotonic() < deadline, "the session idle 3000 s never expired"
            time.sleep(0.1)
        assert [s.session_id for s in c.list_sessions()] == [recent]
        assert not (state / "sessions" / old).exists()


def test_a_read_marks_the_log_used(tmp_path: Path, backend: Backend) -> None:
    """belief and predict write nothing, but set the log's mtime (at most every
    idle_timeout_s / 20), which is what a restart reads as the last use."""
    state = tmp_path / "st"
    with _running(state, backend, idle_timeout_s=20.0) as (_, c):
        sid = c.create(_scene()).session.session_id
        log_path = _log_path(state, sid)
        then = time.time() - 5000
        _set_mtime(log_path, then)
        time.sleep(1.1)  # past the marking interval (1 s here)
        c.belief(sid)
        assert log_path.stat().st_mtime > then + 4000
    with _running(state, backend, idle_timeout_s=20.0) as (_, c):
        (info,) = c.list_sessions()
    assert info.idle_s < 20  # not the 5000 s the old mtime would give


def test_a_failed_start_and_an_old_lock_do_not_count_as_time_served(
    tmp_path: Path, backend: Backend
) -> None:
    """Locking keeps the heartbeat: a start that fails (its listen port taken) before it
    serves leaves the last live holder's, so the next start still carries 10 s of idle
    time, not the 3 days since. A LOCK of a version without heartbeats (the pid alone) is
    no heartbeat: idle time starts at 0 rather than from that version's start."""
    state = tmp_path / "st"
    with _running(state, backend) as (_, c):
        sid = c.create(_scene()).session.session_id
    alive = time.time() - 3 * 86400
    _set_mtime(state / "LOCK", alive)
    _set_mtime(_log_path(state, sid), alive - 10)
    port = free_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        cfg = ServiceConfig(state_dir=state, model="untrained", listen=(endpoint(port),))
        with pytest.raises(Exception):  # noqa: B017 - zenoh's error type
            Service(cfg, backend).start()
    assert abs((state / "LOCK").stat().st_mtime - alive) < 1e-3
    with _running(state, backend) as (_, c):
        (info,) = c.list_sessions()
    assert 10 <= info.idle_s < 10 + 60
    (state / "LOCK").write_text("12345\n")  # as the version before heartbeats left it
    _set_mtime(state / "LOCK", alive)
    _set_mtime(_log_path(state, sid), alive - 5000)
    with _running(state, backend) as (_, c):
        (info,) = c.list_sessions()
    assert info.idle_s < 60


def test_concurrent_first_puts_through_a_router_all_go_out(
    tmp_path: Path, backend: Backend
) -> None:
    """In client mode a new publisher takes a moment to see the service's subscriber:
    every put in that moment waits for it (not only the first thread's), so two threads'
    first puts to a new session are both sent."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from service.zconf import client_config

    with _running(tmp_path / "st", backend, mode="router") as (svc, c0):
        routed = client_config(connect=list(svc.config.listen), mode="client")
        with BrdpnClient(routed, timeout=20) as c, ThreadPoolExecutor(2) as pool:
            for _ in range(5):
                sid = c0.create(_scene()).session.session_id
                start = threading.Barrier(2)

                def put(k: int, sid: str = sid, start: threading.Barrier = start) -> None:
                    start.wait()
                    c.put_frames(sid, _frames(10.0 * k))

                list(pool.map(put, range(2)))  # re-raises a refused put
