"""Wire schema, numpy codec, resampling and the session store (no network)."""

from __future__ import annotations

import pickle
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service import wire
from service.lanes import Lane, Pool
from service.resample import (
    GridState,
    grid_frames_completed,
    resample_frames,
    straight_path,
    timed_path,
)
from service.store import Store, _frame

L = wire.Limits()


def test_array_codec_round_trips_numeric_and_refuses_objects() -> None:
    for a in (
        np.arange(6, dtype=np.float32).reshape(2, 3),
        np.array([1, -2], dtype=np.int64),
        np.zeros((0, 2)),
        np.array([True, False]),
    ):
        b = wire.decode_array(wire.unpackb(wire.packb(a)))
        assert b.dtype == a.dtype.newbyteorder("<") and np.array_equal(a, b)
    with pytest.raises(ValueError, match="dtype object"):
        wire.encode_array(np.array([{"x": 1}], dtype=object))
    bad = {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8}
    with pytest.raises(wire.WireError) as e:
        wire.decode_array(bad, "f")
    assert e.value.code is wire.ErrorCode.INVALID_FIELD and e.value.field == "f"
    big_endian = np.arange(3, dtype=">f8")
    assert np.array_equal(wire.decode_array(wire.encode_array(big_endian)), big_endian)


def test_unpackb_never_unpickles_and_refuses_extensions() -> None:
    for data in (pickle.dumps({"schema_version": 1}), b"\xd4\x05\x00", b"\xc1"):
        with pytest.raises(wire.WireError) as e:
            wire.unpackb(data)
        assert e.value.code is wire.ErrorCode.BAD_REQUEST
    with pytest.raises(wire.WireError) as e:
        wire.unpackb(b"\x90" * 11, max_bytes=10)
    assert e.value.code is wire.ErrorCode.TOO_LARGE


def _scene() -> wire.Scene:
    return wire.Scene(
        ("a", "b", "c"),
        np.array([0.1, 0.12, 0.08]),
        np.array([[0.0, 0.0], [0.1, 0.0], [0.3, 0.2]]),
        0.1,
        (wire.Prior("a", "b", known="revolute"), wire.Prior("b", "c", forbidden=("fixed",))),
    )


def _rt(msg: object) -> dict:
    return wire.unpackb(wire.packb(msg.to_wire()))


def test_every_request_round_trips() -> None:
    s = _scene()
    got = wire.CreateRequest.from_wire(_rt(wire.CreateRequest(s)), L, wire.JOINT_NAMES).scene
    assert got.object_ids == s.object_ids and got.priors == s.priors
    np.testing.assert_array_equal(got.positions, s.positions)
    fr = wire.Frames(np.array([0.0, 0.04]), np.zeros((2, 3, 2)), np.ones((2, 2)))
    back = wire.ObserveRequest.from_wire(_rt(wire.ObserveRequest(fr)), 3, L).frames
    np.testing.assert_array_equal(back.pusher, fr.pusher)
    for flag in (False, True):
        obs = wire.ObserveRequest.from_wire(_rt(wire.ObserveRequest(fr, flag)), 3, L)
        assert obs.new_push is flag
        np.testing.assert_array_equal(obs.frames.t, fr.t)
    cands = (
        wire.StraightPush((0.0, 0.0), (0.3, 0.1), 0.2),
        wire.TimedPath(np.array([0.0, 1.0]), np.array([[0.0, 0.0], [0.1, 0.0]])),
    )
    p = wire.PredictRequest.from_wire(_rt(wire.PredictRequest(cands, 5, 7)), L)
    assert p.n_hypotheses == 5 and p.seed == 7 and p.candidates[0] == cands[0]
    np.testing.assert_array_equal(p.candidates[1].xy, cands[1].xy)
    assert wire.EmptyRequest.from_wire(_rt(wire.EmptyRequest())) == wire.EmptyRequest()


def test_observe_new_push_is_optional_and_must_be_a_bool() -> None:
    fr = wire.Frames(np.array([0.0]), np.zeros((1, 3, 2)), np.ones((1, 2)))
    body = _rt(wire.ObserveRequest(fr))
    assert "new_push" not in body  # absent unless set: old readers see the same request
    assert wire.ObserveRequest.from_wire({**body, "new_push": None}, 3, L).new_push is False
    for bad in ("yes", 1, 0.0, [True]):
        with pytest.raises(wire.WireError) as e:
            wire.ObserveRequest.from_wire({**body, "new_push": bad}, 3, L)
        assert e.value.code is wire.ErrorCode.INVALID_FIELD and e.value.field == "new_push"


def test_every_reply_round_trips() -> None:
    p = np.full((3, 3, 4), 0.25)
    b = wire.BeliefReply.from_probabilities(
        "s" * 32, wire.JOINT_NAMES, ("a", "b", "c"), p, 5, 7, 1.5
    )
    b2 = wire.BeliefReply.from_wire(_rt(b))
    assert b2.pairs == b.pairs and b2.pair("c", "a").entropy_bits == pytest.approx(2.0)
    np.testing.assert_array_equal(b2.probabilities, p)
    info = wire.SessionInfo("s" * 32, "i", ("a",), 1, 2, None, 3.0, 0.5)
    assert wire.SessionInfo.from_wire(_rt(info)) == info
    assert wire.ListReply.from_wire(_rt(wire.ListReply("i", (info,)))).sessions == (info,)
    assert wire.CreateReply.from_wire(_rt(wire.CreateReply(info, {"observe": "k"}))).session == info
    assert wire.CloseReply.from_wire(_rt(wire.CloseReply("x", True))).closed
    h = wire.HealthReply("ok", "i", 1.0, 2, 0, 0)
    assert wire.HealthReply.from_wire(_rt(h)) == h
    m = wire.ModelInfo("m", "v", wire.JOINT_NAMES, 0.05, True)
    inf = wire.InfoReply("0.1", wire.PROTOCOL, "i", (m,), L.to_wire(), {"sessions": 0}, ("info",))
    assert wire.InfoReply.from_wire(_rt(inf)) == inf
    c = wire.CandidatePrediction(
        np.zeros((3, 2)), np.ones((2, 4, 2)), np.zeros((2, 4, 2)), np.ones((2, 4, 2))
    )
    pr = wire.PredictReply(
        "s",
        0.05,
        None,
        ("a",),
        wire.JOINT_NAMES,
        (c,),
        np.zeros((2, 4, 4), int),
        np.array([0.5, 0.5]),
        3,
    )
    pr2 = wire.PredictReply.from_wire(_rt(pr))
    np.testing.assert_array_equal(pr2.candidates[0].mean, c.mean)
    assert pr2.hypotheses.dtype.kind == "i" and pr2.seed == 3
    e = wire.ErrorReply("out_of_range", "too far", "frames.t[3]")
    assert wire.ErrorReply.from_wire(_rt(e)) == e


def test_priors_become_a_symmetric_allowed_mask() -> None:
    m = _scene().allowed()
    assert m.shape == (3, 3, 4) and np.array_equal(m, m.transpose(1, 0, 2))
    assert m[0, 1].tolist() == [False, False, False, True]
    assert m[2, 1].tolist() == [True, False, True, True]
    assert m[0, 2].all() and m[1, 1].tolist() == [True, False, False, False]


def test_resampling_is_independent_of_how_frames_are_split() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.01, 0.07, 60)) + 100.0
    pos = rng.normal(size=(60, 2, 2))
    hand = rng.normal(size=(60, 2))
    _, gt, gp, gh = resample_frames(GridState(), t, pos, hand, 0.05)
    assert gt[0] == t[0] and np.allclose(np.diff(gt), 0.05)
    np.testing.assert_allclose(gp[0], pos[0])
    parts, g = [], GridState()
    for idx in np.array_split(np.arange(60), 9):
        g, a, b, c = resample_frames(g, t[idx], pos[idx], hand[idx], 0.05)
        parts.append((a, b, c))
    np.testing.assert_allclose(np.concatenate([p[0] for p in parts]), gt)
    np.testing.assert_allclose(np.concatenate([p[1] for p in parts]), gp)
    np.testing.assert_allclose(np.concatenate([p[2] for p in parts]), gh)
    # a grid point halfway between two received frames is their mean
    _, _gt2, gp2, _ = resample_frames(
        GridState(),
        np.array([0.0, 0.1]),
        np.array([[[0.0, 0.0]], [[1.0, 2.0]]]),
        np.zeros((2, 2)),
        0.05,
    )
    np.testing.assert_allclose(gp2[1, 0], [0.5, 1.0])
    with pytest.raises(ValueError, match="not after"):
        resample_frames(g, t[:1], pos[:1], hand[:1], 0.05)


def test_resampling_restarts_the_grid_on_a_new_push() -> None:
    pos = np.arange(8, dtype=float).reshape(4, 1, 2)
    hand = np.arange(8, dtype=float).reshape(4, 2)
    g, gt, _, _ = resample_frames(GridState(), np.array([0.0, 0.05, 0.1]), pos[:3], hand[:3], 0.05)
    assert len(gt) == 3 and g.last_grid_time(0.05) == pytest.approx(0.1)
    t1 = np.array([0.37])  # off the old grid: interpolating would emit 0.15 .. 0.35 first
    g2, gt2, gp2, gh2 = resample_frames(g, t1, pos[3:], hand[3:], 0.05, restart=True)
    assert gt2.tolist() == [0.37] and np.array_equal(gp2, pos[3:]) and np.array_equal(gh2, hand[3:])
    assert (g2.t0, g2.next_k, g2.last_grid_time(0.05)) == (0.37, 1, 0.37)
    _, gt3, _, _ = resample_frames(g, t1, pos[3:], hand[3:], 0.05)
    np.testing.assert_allclose(gt3, [0.15, 0.2, 0.25, 0.3, 0.35])  # without it: bridged
    with pytest.raises(ValueError, match="not after"):  # still strictly after the last frame
        resample_frames(g, np.array([0.1]), pos[3:], hand[3:], 0.05, restart=True)
    first, gtf, _, _ = resample_frames(GridState(), t1, pos[3:], hand[3:], 0.05, restart=True)
    assert gtf.tolist() == [0.37] and first.t0 == 0.37  # before any frame: no difference


def test_pusher_paths_on_the_frame_grid() -> None:
    p = straight_path((0.0, 0.0), (0.5, 0.0), 0.2, 0.05)  # 1 cm per frame
    assert p.shape == (51, 2) and np.allclose(np.diff(p[:, 0]), 0.01) and p[-1, 0] == 0.5
    q = straight_path((0.0, 0.0), (0.105, 0.0), 0.2, 0.05)
    assert len(q) == 12 and q[-1, 0] == pytest.approx(0.105)
    tp = timed_path(np.array([2.0, 2.5, 3.0]), np.array([[0, 0], [0.1, 0], [0.1, 0.1]]), 0.05)
    assert tp.shape == (21, 2)
    np.testing.assert_allclose(tp[10], [0.1, 0.0])
    np.testing.assert_allclose(tp[-1], [0.1, 0.1])


def test_store_cuts_a_torn_tail_and_keeps_the_rest(tmp_path: Path) -> None:
    st = Store(tmp_path)
    sid = "ab" * 16
    log = st.create(sid, {"op": "create", "n": 1})
    log.append({"op": "observe", "k": 1})
    log.append({"op": "observe", "k": 2})
    log.close()
    path = tmp_path / "sessions" / sid / "log.bin"
    full = path.read_bytes()
    path.write_bytes(full[:-3])  # a kill -9 in the middle of the last append
    (rec,) = list(Store(tmp_path).recover())
    assert [r.get("k") for r in rec.records] == [None, 1] and rec.truncated_bytes > 0
    assert path.stat().st_size < len(full) - 3  # cut back to the last whole record
    # an interrupted create (tmp dir) is not a session; delete is durable
    (tmp_path / "sessions" / (".tmp-" + "cd" * 16)).mkdir()
    assert [r.session_id for r in Store(tmp_path).recover()] == [sid]
    # a flipped bit in the last, complete record is caught by the CRC; it may have been
    # acknowledged, so the log is set aside whole rather than served one record short
    data = bytearray(path.read_bytes())
    data[-2] ^= 0xFF
    path.write_bytes(bytes(data))
    st2 = Store(tmp_path)
    assert list(st2.recover()) == [] and st2.set_aside == [sid]
    other = "ce" * 16
    Store(tmp_path).create(other, {"op": "create", "n": 2}).close()
    Store(tmp_path).delete(other)
    assert list(Store(tmp_path).recover()) == []


def test_store_moves_a_log_with_a_bad_middle_record_aside_whole(tmp_path: Path) -> None:
    """A bad record followed by good ones is damage, not a torn append: nothing is cut,
    the log is kept whole as .corrupt-<id> and not loaded."""
    st = Store(tmp_path)
    sid = "ef" * 16
    log = st.create(sid, {"op": "create", "n": 1})
    for k in range(5):
        log.append({"op": "observe", "k": k})
    log.close()
    path = tmp_path / "sessions" / sid / "log.bin"
    data = bytearray(path.read_bytes())
    size = len(data)
    first_len = int.from_bytes(data[:4], "little")
    data[8 + first_len + 8 + 2] ^= 0xFF  # inside record 1's body: CRC fails, 4 records follow
    path.write_bytes(bytes(data))
    st2 = Store(tmp_path)
    assert list(st2.recover()) == [] and st2.set_aside == [sid]
    kept = tmp_path / "sessions" / f".corrupt-{sid}" / "log.bin"
    assert kept.read_bytes() == bytes(data) and len(data) == size


def test_store_cuts_zero_filled_tails_and_sets_aside_a_bad_length_in_the_middle(
    tmp_path: Path,
) -> None:
    """After a power loss the unfinished append may read as zeros: a tail, cut. A record
    whose length field points past the end of the file, with good records after it, is
    damage: the log is set aside, not cut back to it."""
    sid = "cd" * 16
    path = tmp_path / "sessions" / sid / "log.bin"
    log = Store(tmp_path).create(sid, {"op": "create"})
    for k in range(3):
        log.append({"op": "observe", "k": k})
    log.close()
    good = path.read_bytes()
    path.write_bytes(good + bytes(512))
    (rec,) = list(Store(tmp_path).recover())
    assert len(rec.records) == 4 and rec.truncated_bytes == 512
    assert path.read_bytes() == good
    data = bytearray(good)
    first = int.from_bytes(data[:4], "little")
    data[8 + first : 8 + first + 4] = (10**6).to_bytes(4, "little")  # record 1's length
    path.write_bytes(bytes(data))
    st = Store(tmp_path)
    assert list(st.recover()) == [] and st.set_aside == [sid]


def test_only_updates_behind_a_running_one_count_as_waiting() -> None:
    """A lane task that finds its lane idle waits in the pool's own queue (counted once,
    in `Pool.queued`), not in `Pool.waiting` too."""
    pool = Pool(1, 3)
    release, started = threading.Event(), threading.Event()

    def block() -> None:
        started.set()
        release.wait(10)

    pool.submit(block)  # the only worker is busy
    assert started.wait(10)
    a, b = Lane(pool), Lane(pool)
    a.submit(lambda: None)
    b.submit(lambda: None)
    assert (pool.queued, pool.waiting) == (2, 0) and not pool.full()
    release.set()
    pool.shutdown()
    with pytest.raises(RuntimeError):  # after shutdown nothing is queued, nothing leaks
        a.submit(lambda: None)
    assert (pool.queued, pool.waiting, a.pending()) == (0, 0, 0)


_FAILING_APPEND = """
import os, resource, signal, sys
from pathlib import Path
from service.store import Store, _frame
root = Path(sys.argv[1])
st = Store(root)
log = st.create("ab" * 16, {"op": "create"})
log.append({"op": "observe", "k": 0})
path = root / "sessions" / ("ab" * 16) / "log.bin"
size = path.stat().st_size
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a full disk, as the OS reports it: EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (size + 64, resource.RLIM_INFINITY))
try:
    log.append({"op": "observe", "k": 1, "pad": "x" * 200})
except OSError as e:
    print("refused", e.errno, path.stat().st_size == size)
log.append({"op": "observe", "k": 2})  # a small one still fits
"""


def test_a_failed_append_is_truncated_back_off_the_log(tmp_path: Path) -> None:
    """A real write failure (the file size limit, as a full disk gives) part-way through a
    record: the partial record is cut back off before the error is raised, so the log
    holds exactly the records whose appends succeeded, and later appends go on."""
    res = subprocess.run(
        [sys.executable, "-c", _FAILING_APPEND, str(tmp_path)],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    assert res.stdout.split()[0] == "refused" and res.stdout.split()[-1] == "True", res.stdout
    (rec,) = list(Store(tmp_path).recover())
    assert [r.get("k") for r in rec.records] == [None, 0, 2] and rec.truncated_bytes == 0


def test_lane_backlog_counts_towards_overloaded() -> None:
    """Updates queued behind a session's running one count in `Pool.full`, so a flood of
    one session's frames puts is refused like any other work."""
    pool = Pool(1, 4)
    lane = Lane(pool)
    release = threading.Event()
    started = threading.Event()
    ran: list[int] = []

    def first() -> None:
        started.set()
        release.wait(10)

    lane.submit(first)
    assert started.wait(10)
    for k in range(4):
        assert not pool.full()
        lane.submit(lambda k=k: ran.append(k))
    assert pool.full() and pool.waiting == 4 and lane.pending() == 4
    release.set()
    deadline = time.monotonic() + 10
    while (len(ran) < 4 or pool.waiting) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert ran == [0, 1, 2, 3] and pool.waiting == 0 and not pool.full()
    pool.shutdown()


def test_grid_frames_completed_counts_what_resampling_emits() -> None:
    rng = np.random.default_rng(0)
    st = GridState()
    t = 0.0
    for call in range(30):
        n = int(rng.integers(1, 6))
        ts = t + np.cumsum(rng.uniform(0.001, 0.3 if call % 7 else 4.0, n))
        restart = call % 5 == 3
        want = grid_frames_completed(st, ts, 0.05, restart)
        st, gt, _, _ = resample_frames(st, ts, np.zeros((n, 1, 2)), np.zeros((n, 2)), 0.05, restart)
        assert len(gt) == want
        t = float(ts[-1])


def test_malformed_ndarray_maps_and_keys_are_invalid_field() -> None:
    def arr(shape: list[int], data: bytes = b"") -> dict:
        return {"__ndarray__": True, "dtype": "<f8", "shape": shape, "data": data}

    for bad in (arr([0, 2**63]), arr([0, 2**62, 2**62]), arr([1] * 40, b"\0" * 8)):
        with pytest.raises(wire.WireError) as e:
            wire.decode_array(bad, "frames.t")
        assert e.value.code is wire.ErrorCode.INVALID_FIELD and e.value.field == "frames.t"
    with pytest.raises(wire.WireError) as e:
        wire.ObserveRequest.from_wire({"schema_version": 1, b"x": 1, "y": 2}, 2, wire.Limits())
    assert e.value.code is wire.ErrorCode.INVALID_FIELD and e.value.field in ("x", "y", "b'x'")


def test_field_errors_name_the_field() -> None:
    with pytest.raises(wire.WireError) as e:
        wire.to_array([[0.0, 1.0], [2.0]], "xy", (None, 2))
    assert e.value.code is wire.ErrorCode.INVALID_FIELD and e.value.field.startswith("xy")
    with pytest.raises(wire.WireError) as e:
        wire.to_array([[0.0, 1.0], [2.0, float("nan")]], "xy", (None, 2))
    assert (e.value.code, e.value.field) == (wire.ErrorCode.NON_FINITE, "xy[1][1]")
    with pytest.raises(wire.WireError) as e:
        wire.to_array([[0.0, True]], "xy", (None, 2))
    assert e.value.code is wire.ErrorCode.INVALID_FIELD
    with pytest.raises(wire.WireError) as e:
        wire.check_schema_version({"schema_version": "1"})
    assert e.value.code is wire.ErrorCode.UNSUPPORTED_SCHEMA


def test_plan_query_budgets_default_and_stay_under_the_limits() -> None:
    q0 = [0.0] * 6
    short = wire.Limits(max_plan_time_s=0.5)
    neither = wire.PlanQuery.from_wire({"schema_version": 1, "q_start": q0}, ("a",), short)
    assert neither.time_budget_s == 0.5 and neither.sample_budget is None  # min(2 s, limit)
    samples = {"schema_version": 1, "q_start": q0, "sample_budget": 100}
    only = wire.PlanQuery.from_wire(samples, ("a",), short)
    assert only.sample_budget == 100 and only.time_budget_s is None  # reproducible
    few = wire.Limits(max_plan_samples=50)
    with pytest.raises(wire.WireError) as e:  # bounded by max_plan_samples instead
        wire.PlanQuery.from_wire(samples, ("a",), few)
    assert (e.value.code, e.value.field) == (wire.ErrorCode.OUT_OF_RANGE, "sample_budget")
    full = wire.PlanQuery.from_wire({"schema_version": 1, "q_start": q0}, ("a",), wire.Limits())
    assert full.time_budget_s == 2.0
    with pytest.raises(wire.WireError) as e:
        wire.PlanQuery.from_wire({**samples, "sample_budget": None, "time_budget_s": None},
                                 ("a",), short)  # fmt: skip
    assert e.value.field == "time_budget_s"


def _one_observe_log(tmp_path: Path) -> tuple[str, Path, bytes]:
    """A stored session with a create and one observe record: (id, log path, bytes)."""
    sid = "ab" * 16
    log = Store(tmp_path).create(sid, {"op": "create", "n": 1})
    log.append({"op": "observe", "k": 1})
    log.close()
    path = tmp_path / "sessions" / sid / "log.bin"
    return sid, path, path.read_bytes()


def test_a_record_shaped_run_inside_a_torn_record_is_still_a_torn_tail(tmp_path: Path) -> None:
    """The bytes of a torn append may hold a complete, CRC-valid record (here an empty
    map that ends the file): not a well-formed record (no op), so the tail is cut, not
    taken for damage before acknowledged records."""
    _, path, whole = _one_observe_log(tmp_path)
    torn = _frame({"op": "observe", "k": 2, "pad": b"x" * 64})[:40] + _frame({})
    path.write_bytes(whole + torn)
    again = Store(tmp_path)
    (rec,) = list(again.recover())
    assert [r.get("k") for r in rec.records] == [None, 1] and again.cut_tails == 1
    assert path.read_bytes() == whole


def test_the_tails_a_crash_leaves_are_told_from_damage(tmp_path: Path) -> None:
    """A last record whose unwritten blocks are zeros (a power cut) is cut; one whose
    length field alone is damaged (its bytes are all there and pass the CRC) is damage:
    the log is set aside, not cut one acknowledged record short."""
    sid, path, whole = _one_observe_log(tmp_path)
    big = _frame({"op": "observe", "k": 2, "pad": bytes(range(256)) * 8})
    boundary = -(-(len(whole) + 100) // 512) * 512 - len(whole)  # a block inside it
    path.write_bytes(whole + big[:boundary] + bytes(len(big) - boundary))
    again = Store(tmp_path)
    (rec,) = list(again.recover())
    assert [r.get("k") for r in rec.records] == [None, 1] and again.cut_tails == 1
    assert path.read_bytes() == whole
    bad_len = bytearray(whole + big)
    n = int.from_bytes(bad_len[len(whole) : len(whole) + 4], "little")
    bad_len[len(whole) : len(whole) + 4] = (n + 64).to_bytes(4, "little")  # past the end
    path.write_bytes(bytes(bad_len))
    third = Store(tmp_path)
    assert list(third.recover()) == [] and third.set_aside == [sid]
