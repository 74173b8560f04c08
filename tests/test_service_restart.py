"""Durability: a service process killed with SIGKILL comes back with every session's belief
(``new_push`` calls included: the flag is in the log and replayed)."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port, kill9, spawn_service, stop, wait_health
from service.model import load_backend
from service.resample import GridState, resample_frames


def _scene() -> wire.Scene:
    return wire.Scene(
        ("a", "b", "c", "d"),
        np.array([0.1, 0.1, 0.12, 0.08]),
        np.array([[0.0, 0.0], [0.1, 0.0], [0.3, 0.2], [-0.3, 0.3]]),
        0.1,
        (wire.Prior("c", "d", known="none"),),
    )


def _frames(t: np.ndarray) -> wire.Frames:
    sc = _scene()
    x = np.maximum(0.0, t - 0.3) * 0.1
    pos = np.repeat(sc.positions[None], len(t), 0).copy()
    pos[:, :2, 0] += x[:, None]
    hand = np.stack([-0.1 + x, np.zeros(len(t))], 1)
    return wire.Frames(t, pos, hand)


def _later(f: wire.Frames, dt: float) -> wire.Frames:
    """The same frames ``dt`` seconds later (after an unfilmed gap)."""
    return wire.Frames(f.t + dt, f.positions, f.pusher)


def _local(calls: list[wire.Frames], new_push: tuple[int, ...] = ()) -> np.ndarray:
    """The belief computed here; calls whose index is in ``new_push`` begin a new push."""
    be = load_backend("untrained")  # the same seeded weights as the service process
    state, grid = be.new_state(_scene()), GridState()
    for k, f in enumerate(calls):
        flag = k in new_push
        grid, gt, gp, gh = resample_frames(
            grid, f.t, f.positions, f.pusher, be.frame_dt, restart=flag
        )
        if len(gt):
            state = be.observe(state, gp, gh, new_push=flag)
    return be.belief(state)


def _observe_in_thread(
    c: BrdpnClient, sid: str, frames: wire.Frames
) -> tuple[threading.Thread, list[object]]:
    """Start ``c.observe(sid, frames)`` on a thread; its reply or `ServiceError` lands in
    the returned list."""
    outcome: list[object] = []

    def run() -> None:
        try:
            outcome.append(c.observe(sid, frames))
        except ServiceError as e:
            outcome.append(e)

    th = threading.Thread(target=run)
    th.start()
    return th, outcome


def test_kill9_and_restart_give_the_same_belief(tmp_path: Path) -> None:
    state, port = tmp_path / "state", free_port()
    proc = spawn_service(state, port, log_path=tmp_path / "svc1.log")
    try:
        wait_health(port, proc=proc)
        t = np.arange(0, 2.0, 1 / 30)
        calls = [_frames(t[i : i + 10]) for i in range(0, 40, 10)]
        calls[2:] = [_later(f, 1.0) for f in calls[2:]]  # call 2 begins a second push
        inflight = _later(_frames(t[40:]), 1.0)
        events: list[tuple[str, bool]] = []
        with BrdpnClient(connect=[endpoint(port)], timeout=20) as c:
            iid = c.health().instance_id
            sub = c.watch_instances(lambda i, alive: events.append((i, alive)))
            sid = c.create(_scene()).session.session_id
            other = c.create(_scene()).session.session_id  # a second, untouched session
            for k, f in enumerate(calls):
                c.observe(sid, f, new_push=k == 2)
            before = c.belief(sid)
            th, outcome = _observe_in_thread(c, sid, inflight)
            time.sleep(0.02)
            kill9(proc)  # in the middle of (or just after) that observe
            th.join(timeout=60)
            deadline = time.monotonic() + 30
            while (iid, False) not in events:  # liveliness: the death is noticed
                assert time.monotonic() < deadline, events
                time.sleep(0.05)
            sub.undeclare()
        acked = isinstance(outcome[0], wire.BeliefReply)

        port2 = free_port()
        proc = spawn_service(state, port2, log_path=tmp_path / "svc2.log")
        wait_health(port2, proc=proc)
        with BrdpnClient(connect=[endpoint(port2)], timeout=20) as c:
            assert {s.session_id for s in c.list_sessions()} == {sid, other}
            after = c.belief(sid)
            if acked or after.n_frames != before.n_frames:  # the in-flight call was made durable
                applied = [*calls, inflight]
                assert after.frames_received == len(t)
            else:  # it was lost whole, and its caller saw it fail
                applied = calls
                assert (after.n_frames, after.frames_received) == (
                    before.n_frames,
                    before.frames_received,
                )
                np.testing.assert_array_equal(after.probabilities, before.probabilities)
            np.testing.assert_allclose(after.probabilities, _local(applied, (2,)), atol=1e-9)
            # the replayed log kept the flag: without it the belief would be another one
            assert not np.allclose(after.probabilities, _local(applied), atol=1e-6)
            assert c.belief(other).n_frames == 0
            # the recovered session keeps working
            more = c.observe(sid, _frames(np.array([5.0, 5.05])))
            assert more.n_frames > after.n_frames
    finally:
        stop(proc)


def test_a_log_damaged_before_its_end_is_set_aside_and_counted(tmp_path: Path) -> None:
    """Two sessions; one log gets a flipped byte in its first observe record (damage with
    good records after it). On restart the other session comes back, the damaged one is
    moved aside whole, not cut, and `info` counts it."""
    from service.server import Service
    from service.settings import ServiceConfig

    backend = load_backend("untrained")

    def start() -> tuple[Service, int]:
        port = free_port()
        cfg = ServiceConfig(state_dir=tmp_path, model="untrained", listen=(endpoint(port),))
        return Service(cfg, backend).start(), port

    svc, port = start()
    try:
        with BrdpnClient(connect=[endpoint(port)], timeout=20) as c:
            good, bad = (c.create(_scene()).session.session_id for _ in range(2))
            for sid in (good, bad):
                for k in range(3):
                    c.observe(sid, _frames(np.arange(10) * 0.05 + k))
            before = c.belief(good)
    finally:
        svc.close()
    path = tmp_path / "sessions" / bad / "log.bin"
    data = bytearray(path.read_bytes())
    first = int.from_bytes(data[:4], "little")
    data[8 + first + 8 + 5] ^= 0xFF
    path.write_bytes(bytes(data))
    svc, port = start()
    try:
        with BrdpnClient(connect=[endpoint(port)], timeout=20) as c:
            assert [s.session_id for s in c.list_sessions()] == [good]
            np.testing.assert_array_equal(c.belief(good).probabilities, before.probabilities)
            load = c.info().load
            assert load["unrecovered_sessions"] == 1 and load["recovered_other_model"] == 0
        kept = tmp_path / "sessions" / f".corrupt-{bad}" / "log.bin"
        assert kept.read_bytes() == bytes(data)
    finally:
        svc.close()


def _grid_scene(n: int = 24) -> wire.Scene:
    xy = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 6), np.linspace(-0.3, 0.3, 4)), -1)
    return wire.Scene(tuple(f"o{i}" for i in range(n)), np.full(n, 0.08), xy.reshape(-1, 2), 0.1)


def _sweep(t: np.ndarray) -> wire.Frames:
    """The pusher sweeps along y = -0.45 past the grid's 24 objects (at rest)."""
    pos = np.repeat(_grid_scene().positions[None], len(t), 0)
    hand = np.stack([-0.5 + 0.01 * t, np.full(len(t), -0.45)], 1)
    return wire.Frames(t, pos, hand)


def test_kill9_in_the_middle_of_a_long_observe_loses_only_that_call(tmp_path: Path) -> None:
    """The kill lands while a long observe (24 objects, 1,500 grid frames: seconds of
    belief updates) is being computed, seen in flight by ``health``: its caller sees it
    fail, and the restarted service has the belief from before it, not a torn one."""
    state, port = tmp_path / "state", free_port()
    proc = spawn_service(state, port, log_path=tmp_path / "svc.log")
    try:
        wait_health(port, proc=proc)
        first, long = _sweep(np.arange(10) / 20), _sweep(np.arange(10, 1510) / 20)
        with BrdpnClient(connect=[endpoint(port)], timeout=60, retries=0) as c:
            sid = c.create(_grid_scene()).session.session_id
            before = c.observe(sid, first)
            th, outcome = _observe_in_thread(c, sid, long)
            deadline = time.monotonic() + 30
            while c.health().in_flight < 1:  # health is answered while the observe runs
                assert time.monotonic() < deadline and th.is_alive(), "never seen in flight"
            time.sleep(0.3)
            kill9(proc)
            th.join(timeout=90)
        assert isinstance(outcome[0], ServiceError), "the observe finished before the kill"
        port2 = free_port()
        proc = spawn_service(state, port2, log_path=tmp_path / "svc2.log")
        wait_health(port2, proc=proc)
        with BrdpnClient(connect=[endpoint(port2)], timeout=20) as c:
            after = c.belief(sid)
            assert (after.n_frames, after.frames_received) == (before.n_frames, len(first.t))
            np.testing.assert_array_equal(after.probabilities, before.probabilities)
            again = c.observe(sid, _sweep(np.arange(10, 20) / 20))  # and it goes on
            assert again.frames_received == 20
    finally:
        stop(proc)


def test_a_spawned_service_ignores_a_same_named_package_in_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``brdpn-demo`` from a folder holding a ``service`` package used to start that one
    (``python -m`` puts the working directory first on ``sys.path``) and fail."""
    (tmp_path / "cwd" / "service").mkdir(parents=True)
    (tmp_path / "cwd" / "service" / "__init__.py").write_text("raise ImportError('not ours')\n")
    monkeypatch.chdir(tmp_path / "cwd")
    port = free_port()
    proc = spawn_service(tmp_path / "state", port, log_path=tmp_path / "svc.log")
    try:
        assert wait_health(port, proc=proc)["status"] in ("ok", "degraded")
        # and it runs this tree's code, whatever is installed (a worktree's tests, say)
        env = Path(f"/proc/{proc.pid}/environ").read_bytes().split(b"\0")
        path = next(e for e in env if e.startswith(b"PYTHONPATH=")).decode()[len("PYTHONPATH=") :]
        assert path.split(os.pathsep)[0] == str(Path(__file__).resolve().parents[1])
    finally:
        stop(proc)
