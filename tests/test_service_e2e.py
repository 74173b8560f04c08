"""The service end to end: real Zenoh sessions on loopback, the real (untrained) BRDPN."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port
from service.model import Backend, load_backend
from service.resample import GridState, resample_frames, straight_path, timed_path
from service.server import Service
from service.settings import ServiceConfig
from service.store import StateDirInUseError

LIMITS = wire.Limits(
    max_frames_per_call=50,
    max_candidates=8,
    max_predict_frames=120,
    max_payload_bytes=200_000,
    max_objects=6,
    max_sessions=4,
    max_predict_work=20_000,
)


@pytest.fixture(scope="module")
def backend() -> Backend:
    return load_backend("untrained")


def start(
    tmp: Path, backend: Backend, port: int | None = None, **kw: object
) -> tuple[Service, int]:
    port = port or free_port()
    cfg = ServiceConfig(
        state_dir=tmp,
        model="untrained",
        listen=kw.pop("listen", (endpoint(port),)),
        limits=kw.pop("limits", LIMITS),
        workers=3,
        **kw,
    )
    return Service(cfg, backend).start(), port


@pytest.fixture
def svc(tmp_path: Path, backend: Backend):
    s, port = start(tmp_path / "state", backend)
    yield s, port
    s.close()


@pytest.fixture
def client(svc):
    with BrdpnClient(connect=[endpoint(svc[1])], timeout=30) as c:
        c.wait_ready()
        yield c


def scene() -> wire.Scene:
    return wire.Scene(
        ("a", "b", "c"),
        np.array([0.10, 0.10, 0.12]),
        np.array([[0.0, 0.0], [0.10, 0.0], [0.30, 0.25]]),
        0.10,
        (wire.Prior("b", "c", forbidden=("prismatic", "revolute")),),
    )


def push_frames(t: np.ndarray, speed: float = 0.1, y: float = 0.0) -> wire.Frames:
    """The pusher pushes a and b (touching) along +x from t=0.5 s; c stays put."""
    s0 = scene()
    x = np.maximum(0.0, (t - 0.5) * speed)
    pos = np.repeat(s0.positions[None], len(t), 0).copy()
    pos[:, 0, 0] += x
    pos[:, 1, 0] += x
    pos[:, :2, 1] += y
    hand = np.stack([-0.10 + np.minimum(t, 0.5) * 0.0 + x, np.full(len(t), y)], 1)
    return wire.Frames(t, pos, hand)


def local_belief(
    backend: Backend,
    calls: list[wire.Frames],
    new_push: tuple[bool, ...] = (),
    model_flag: bool = True,
) -> tuple[np.ndarray, object]:
    """The belief computed here with the same model and the documented resampling.

    ``new_push[k]``: call k begins a new push (grid restart; the model gets the flag too
    unless ``model_flag`` is False).
    """
    sc = scene()
    state, grid = backend.new_state(sc), GridState()
    for k, f in enumerate(calls):
        flag = k < len(new_push) and new_push[k]
        grid, gt, gp, gh = resample_frames(
            grid, f.t, f.positions, f.pusher, backend.frame_dt, restart=flag
        )
        if len(gt):
            state = backend.observe(state, gp, gh, new_push=flag and model_flag)
    return backend.belief(state), state


def second_push(t: np.ndarray, start: np.ndarray) -> wire.Frames:
    """A new push from below: the pusher starts under a (from ``start``, (N, 2)) and
    pushes a and b along +y from 0.3 s after ``t[0]``; c stays put."""
    y = np.maximum(0.0, t - t[0] - 0.3) * 0.1
    pos = np.repeat(start[None], len(t), 0).copy()
    pos[:, :2, 1] += y[:, None]
    hand = np.stack([np.full(len(t), start[0, 0]), start[0, 1] - 0.10 + y], 1)
    return wire.Frames(t, pos, hand)


def test_info_and_health(client: BrdpnClient, svc) -> None:
    info = client.info()
    assert info.protocol == wire.PROTOCOL and info.instance_id == svc[0].instance_id
    assert info.limits["max_frames_per_call"] == 50 and info.limits["max_sessions"] == 4
    assert info.models[0].trained is False and info.models[0].frame_dt == pytest.approx(0.05)
    assert set(info.operations) >= {"create", "observe", "belief", "predict", "close", "list"}
    h = client.health()
    assert h.status == "degraded" and h.instance_id == svc[0].instance_id and h.sessions == 0
    assert client.health(instance=svc[0].instance_id).instance_id == svc[0].instance_id


def test_every_operation_end_to_end(client: BrdpnClient, backend: Backend) -> None:
    created = client.create(scene())
    sid = created.session.session_id
    assert wire.SESSION_ID_RE.match(sid) and created.keys["observe"].endswith(f"{sid}/observe")
    b0 = client.belief(sid)
    assert b0.n_frames == 0 and b0.last_t is None
    # the prior: b-c can only be none or fixed
    assert b0.pair("b", "c").probabilities[2:] == (0.0, 0.0)

    t = np.arange(0, 1.5, 1 / 30)  # 30 Hz camera, 45 frames
    calls = [push_frames(t[:20]), push_frames(t[20:])]
    for f in calls:
        b = client.observe(sid, f)
    assert b.n_frames == int(np.floor(t[-1] / 0.05 + 1e-9)) + 1
    assert b.frames_received == len(t) and b.last_t == pytest.approx(t[-1])
    p = b.probabilities
    assert (
        p.shape == (3, 3, 4) and np.allclose(p.sum(-1), 1) and np.allclose(p, p.transpose(1, 0, 2))
    )
    assert np.all(b.entropy_bits >= 0) and np.all(b.entropy_bits <= 2 + 1e-9)
    assert b.pair("a", "b").most_likely == b.joint_classes[int(b.most_likely[0, 1])]
    want, state = local_belief(backend, calls)
    np.testing.assert_allclose(b.probabilities, want, atol=1e-9)
    assert np.array_equal(client.belief(sid).probabilities, b.probabilities)

    cands = [
        wire.StraightPush((0.0, 0.0), (0.2, 0.0), 0.1),
        wire.TimedPath(np.array([0.0, 0.5, 1.0]), np.array([[0.0, 0.1], [0.05, 0.1], [0.05, 0.2]])),
    ]
    pred = client.predict(sid, cands, n_hypotheses=4, seed=3)
    assert [c.mean.shape for c in pred.candidates] == [(40, 3, 2), (20, 3, 2)]
    assert pred.candidates[0].pusher.shape == (41, 2) and pred.hypotheses.shape == (4, 3, 3)
    assert np.all(pred.candidates[0].std >= 0) and pred.weights.sum() == pytest.approx(1)
    assert pred.t0 == pytest.approx(0.05 * (b.n_frames - 1))
    # the same numbers as the model called directly on the same belief
    direct = backend.predict(
        state, straight_path((0.0, 0.0), (0.2, 0.0), 0.1, 0.05)[None], 4, 3, scene().positions
    )
    np.testing.assert_allclose(pred.candidates[0].mean, direct.mean[0], atol=1e-6)
    tp = timed_path(cands[1].t, cands[1].xy, 0.05)
    np.testing.assert_allclose(pred.candidates[1].pusher, tp)
    again = client.predict(sid, cands, n_hypotheses=4, seed=3)
    assert np.array_equal(again.candidates[1].mean, pred.candidates[1].mean)

    listed = {s.session_id: s for s in client.list_sessions()}
    assert listed[sid].n_frames == b.n_frames and listed[sid].object_ids == ("a", "b", "c")
    assert client.close_session(sid).closed
    with pytest.raises(ServiceError) as e:
        client.belief(sid)
    assert e.value.code == "not_found"
    assert sid not in {s.session_id for s in client.list_sessions()}


def test_new_push_restarts_the_grid_and_keeps_the_evidence(
    client: BrdpnClient, backend: Backend
) -> None:
    first = push_frames(np.arange(0, 1.5, 1 / 30))  # 45 frames at 30 Hz, t 0 .. 1.467
    second = second_push(3.0 + np.arange(30) / 30, first.positions[-1])  # after an unfilmed gap
    calls = [first, second]
    flagged = client.create(scene()).session.session_id
    plain = client.create(scene()).session.session_id
    streamed = client.create(scene()).session.session_id
    client.observe(flagged, first)
    b = client.observe(flagged, second, new_push=True)
    for f in calls:
        bp = client.observe(plain, f)
    for f, flag in zip(calls, (False, True), strict=True):
        client.put_frames(streamed, f, new_push=flag)
    # 30 grid frames of the first push, then the grid restarts at t = 3.0: 20 more
    assert (b.n_frames, bp.n_frames) == (30 + 20, 80)
    assert b.frames_received == 75 and b.last_t == pytest.approx(second.t[-1])
    want, _ = local_belief(backend, calls, new_push=(False, True))
    np.testing.assert_allclose(b.probabilities, want, atol=1e-9)
    # the flag reaches the model: the same restarted grid without it gives another belief
    same_grid, _ = local_belief(backend, calls, new_push=(False, True), model_flag=False)
    assert not np.allclose(b.probabilities, same_grid, atol=1e-6)
    assert not np.allclose(b.probabilities, bp.probabilities, atol=1e-6)
    # frame 0 of a prediction is the last grid frame of the restarted grid
    pred = client.predict(flagged, [wire.StraightPush((0.0, -0.2), (0.0, -0.15), 0.1)], 1)
    assert pred.t0 == pytest.approx(3.0 + 19 * 0.05)
    # frames put on the frames key carry the flag the same way
    deadline = time.monotonic() + 30
    while client.belief(streamed).frames_received < 75:
        assert time.monotonic() < deadline, "streamed frames never all arrived"
        time.sleep(0.05)
    np.testing.assert_allclose(client.belief(streamed).probabilities, want, atol=1e-9)


def test_a_long_gap_needs_new_push(client: BrdpnClient) -> None:
    """Frames 500 s after the last ones would complete 10,000 grid frames: refused (too
    large) and nothing changes; the same frames starting a new push are accepted."""
    sid = client.create(scene()).session.session_id
    client.observe(sid, push_frames(np.arange(20) * 0.05))
    f = push_frames(np.arange(10) * 0.05 + 1.0)
    late = wire.Frames(f.t + 499.0, f.positions, f.pusher)  # the same frames, 499 s later
    with pytest.raises(ServiceError) as e:
        client.observe(sid, late)
    assert e.value.code == "too_large" and e.value.field == "frames.t"
    assert "new_push" in e.value.message
    assert client.belief(sid).n_frames == 20
    b = client.observe(sid, late, new_push=True)
    assert b.n_frames == 30 and b.last_t == pytest.approx(500.45)


def test_predict_before_any_frame_starts_from_the_scene(client: BrdpnClient) -> None:
    sid = client.create(scene()).session.session_id
    pred = client.predict(sid, [wire.StraightPush((-0.2, 0.0), (-0.15, 0.0), 0.1)])
    assert pred.t0 is None
    # pusher far away: nothing moves in 10 frames
    np.testing.assert_allclose(pred.candidates[0].mean[0], scene().positions, atol=0.02)


def test_frames_put_stream_equals_observe(client: BrdpnClient, backend: Backend) -> None:
    t = np.arange(0, 1.2, 1 / 25)
    streamed = client.create(scene()).session.session_id
    chunks = np.array_split(np.arange(len(t)), 6)
    for idx in chunks:
        client.put_frames(streamed, push_frames(t[idx]))
    deadline = time.monotonic() + 30
    while client.belief(streamed).frames_received < len(t):
        assert time.monotonic() < deadline, "streamed frames never all arrived"
        time.sleep(0.05)
    got = client.belief(streamed)
    want, _ = local_belief(backend, [push_frames(t[idx]) for idx in chunks])
    np.testing.assert_allclose(got.probabilities, want, atol=1e-9)
    # a bad put is counted, not silently dropped, and changes nothing
    client.put_frames(streamed, push_frames(t[:3]))  # stale timestamps
    while not next(s for s in client.list_sessions() if s.session_id == streamed).put_errors:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    info = next(s for s in client.list_sessions() if s.session_id == streamed)
    assert "stale_frames" in info.last_put_error and info.frames_received == len(t)


def test_a_put_no_service_takes_is_refused_not_lost(client: BrdpnClient, tmp_path: Path) -> None:
    """Frames put to a session nobody serves (never created, closed) raise not_found in
    the client instead of vanishing; with no service running at all, unavailable."""
    t = np.arange(0, 0.2, 1 / 25)
    with pytest.raises(ServiceError) as e:
        client.put_frames("0" * 32, push_frames(t))
    assert (e.value.code, e.value.field) == ("not_found", "session")
    sid = client.create(scene()).session.session_id
    client.put_frames(sid, push_frames(t))  # served: sent
    client.close_session(sid)
    assert sid not in client._publishers  # the close took its publisher along
    # the closed session's subscriber goes just after the close's reply
    deadline = time.monotonic() + 20
    while True:
        try:
            client.put_frames(sid, push_frames(t + 1.0))
        except ServiceError as err:
            assert err.code == "not_found"
            break
        assert time.monotonic() < deadline, "puts to a closed session are still sent"
        time.sleep(0.05)
    with BrdpnClient(connect=[endpoint(free_port())], timeout=2) as alone:
        with pytest.raises(ServiceError) as e:
            alone.put_frames(sid, push_frames(t))
        assert e.value.code == "unavailable"
    with pytest.raises(RuntimeError, match="closed"):  # a put after close, not a ZError
        alone.put_frames(sid, push_frames(t))


def test_puts_from_threads_over_more_sessions_than_cached_publishers(
    client: BrdpnClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """4 threads stream to 4 sessions through a cache of 2 publishers: an evicted
    publisher is undeclared only after its last put, so every frame arrives."""
    import threading

    import clients.client as client_mod

    monkeypatch.setattr(client_mod, "MAX_PUBLISHERS", 2)
    sids = [client.create(scene()).session.session_id for _ in range(4)]
    t = np.arange(0, 1.2, 1 / 25)
    chunks = np.array_split(np.arange(len(t)), 10)
    errors: list[BaseException] = []

    def stream(sid: str) -> None:
        try:
            for idx in chunks:
                client.put_frames(sid, push_frames(t[idx]))
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=stream, args=(sid,)) for sid in sids]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    deadline = time.monotonic() + 30
    for sid in sids:
        while client.belief(sid).frames_received < len(t):
            assert time.monotonic() < deadline, "streamed frames never all arrived"
            time.sleep(0.05)
    assert len(client._publishers) <= 2


def _raw(client: BrdpnClient, key: str, payload: bytes) -> tuple[str, str]:
    replies = list(client.z.get(key, payload=payload, timeout=30))
    assert len(replies) == 1, f"expected exactly one reply on {key}, got {len(replies)}"
    r = replies[0]
    assert r.err is not None, "expected an error reply"
    assert str(r.err.encoding) == wire.ERROR_ENCODING
    body = wire.unpackb(r.err.payload.to_bytes())
    assert body["schema_version"] == wire.SCHEMA_VERSION and body["message"]
    return body["code"], body["field"]


def _obs(**over: object) -> dict:
    t = np.arange(10) * 0.05 + 5.0
    f = push_frames(t).to_wire()
    f = {k: np.asarray(v).tolist() for k, v in f.items()}
    f.update(over)
    return {"schema_version": 1, "frames": f}


def _nan_pos() -> dict:
    b = _obs()
    b["frames"]["positions"][0][1][0] = float("nan")
    return b


def _str_pusher() -> dict:
    b = _obs()
    b["frames"]["pusher"][0][0] = "left"
    return b


def _pred(c: object, **kw: object) -> dict:
    return {"schema_version": 1, "candidates": c, **kw}


S = {"kind": "straight", "start": [0, 0], "end": [0.1, 0], "speed": 0.1}
SCENE = {
    k: (np.asarray(v).tolist() if k in ("diameters", "positions") else v)
    for k, v in scene().to_wire().items()
}


def _create(**over: object) -> dict:
    return {"schema_version": 1, "scene": {**SCENE, **over}}


BAD = [
    # (operation, body bytes, expected code, expected field)
    ("observe", b"\xc1\x00garbage", "bad_request", ""),
    ("observe", wire.packb([1, 2, 3]), "bad_request", ""),
    ("observe", b"\x80\x04\x95pickle", "bad_request", ""),  # a pickle is never unpickled
    ("observe", b"\xd4\x05\x00", "bad_request", ""),  # msgpack extension type
    ("observe", wire.packb({"frames": {}}), "unsupported_schema", "schema_version"),
    ("observe", wire.packb({"schema_version": 2}), "unsupported_schema", "schema_version"),
    ("observe", wire.packb({**_obs(), "bogus": 1}), "invalid_field", "bogus"),
    ("observe", wire.packb({"schema_version": 1}), "invalid_field", "frames"),
    (
        "observe",
        wire.packb(_obs(positions=[[[0, 0]] * 4] * 10)),
        "invalid_field",
        "frames.positions",
    ),
    ("observe", wire.packb(_nan_pos()), "non_finite", "frames.positions[0][1][0]"),
    # 500 s after the last frame without new_push: 10,000 grid frames to interpolate
    ("observe", wire.packb(_obs(t=(np.arange(10) * 0.05 + 500).tolist())), "too_large", "frames.t"),
    ("observe", wire.packb({**_obs(), b"x": 1, "y": 2}), "invalid_field", "y"),  # mixed key types
    ("observe", wire.packb(_obs(t=[5.0, float("inf")] + [6.0] * 8)), "non_finite", "frames.t[1]"),
    (
        "observe",
        wire.packb(_obs(t=[5.0, 5.1, 5.1] + [6.0 + i for i in range(7)])),
        "invalid_field",
        "frames.t[2]",
    ),
    ("observe", wire.packb(_obs(t=[0.1 * i for i in range(10)])), "stale_frames", "frames.t[0]"),
    ("observe", wire.packb(_obs(pusher=[[1e4, 0]] * 10)), "out_of_range", "frames.pusher[0][0]"),
    ("observe", wire.packb(_str_pusher()), "invalid_field", "frames.pusher[0][0]"),
    ("observe", wire.packb(_obs(t=True)), "invalid_field", "frames.t"),
    ("observe", wire.packb({**_obs(), "new_push": "yes"}), "invalid_field", "new_push"),
    ("observe", wire.packb({**_obs(), "new_push": 1}), "invalid_field", "new_push"),
    (
        "observe",
        wire.packb(_obs(t={"__ndarray__": True, "dtype": "|O", "shape": [10], "data": b"x" * 80})),
        "invalid_field",
        "frames.t",
    ),
    (
        "observe",
        wire.packb(_obs(t={"__ndarray__": True, "dtype": "<f8", "shape": [10], "data": b"x" * 7})),
        "invalid_field",
        "frames.t",
    ),
    ("observe", wire.packb(_obs(t=list(range(100, 151)))), "too_large", "frames.t"),
    (
        "observe",
        wire.packb({"schema_version": 1, "frames": {"t": b"x" * 300_000}}),
        "too_large",
        "payload",
    ),
    ("predict", wire.packb(_pred([])), "invalid_field", "candidates"),
    (
        "predict",
        wire.packb(_pred([{**S, "kind": "spiral"}])),
        "invalid_field",
        "candidates[0].kind",
    ),
    ("predict", wire.packb(_pred([S, {**S, "speed": 0}])), "out_of_range", "candidates[1].speed"),
    ("predict", wire.packb(_pred([S, {**S, "end": [0, 0]}])), "invalid_field", "candidates[1].end"),
    ("predict", wire.packb(_pred([S] * 9)), "too_large", "candidates"),
    ("predict", wire.packb(_pred([S], n_hypotheses=0)), "out_of_range", "n_hypotheses"),
    ("predict", wire.packb(_pred([{**S, "end": [5, 0]}])), "too_large", "candidates[0]"),
    (
        "predict",
        wire.packb(_pred([{"kind": "timed", "t": [0, 1], "xy": [[0, 0]]}])),
        "invalid_field",
        "candidates[0].xy",
    ),
    (
        "predict",
        wire.packb(_pred([{**S, "end": [1.0, 0], "speed": 0.2}] * 8, n_hypotheses=64)),
        "too_large",
        "candidates",
    ),
    ("belief", wire.packb({"schema_version": 1, "x": 1}), "invalid_field", "x"),
    ("frames", wire.packb(_obs()), "unknown_operation", "key"),
    ("explode", b"", "unknown_operation", "key"),
    (
        "create",
        wire.packb(_create(object_ids=["a", "a", "c"])),
        "invalid_field",
        "scene.object_ids[1]",
    ),
    (
        "create",
        wire.packb(_create(diameters=[-0.1, 0.1, 0.1])),
        "out_of_range",
        "scene.diameters[0]",
    ),
    ("create", wire.packb(_create(object_ids=list("abcdefg"))), "too_large", "scene.object_ids"),
    (
        "create",
        wire.packb(_create(priors=[{"a": "a", "b": "z", "known": "fixed"}])),
        "invalid_field",
        "scene.priors[0].b",
    ),
    (
        "create",
        wire.packb(_create(priors=[{"a": "a", "b": "b", "known": "glued"}])),
        "invalid_field",
        "scene.priors[0].known",
    ),
    (
        "create",
        wire.packb(_create(priors=[{"a": "a", "b": "b", "forbidden": list(wire.JOINT_NAMES)}])),
        "invalid_field",
        "scene.priors[0].forbidden",
    ),
    (
        "create",
        wire.packb(_create(pusher_diameter=float("nan"))),
        "non_finite",
        "scene.pusher_diameter",
    ),
]


def test_bad_requests_get_structured_errors_and_change_nothing(client: BrdpnClient, svc) -> None:
    sid = client.create(scene()).session.session_id
    client.observe(sid, push_frames(np.arange(20) * 0.05))
    before = client.belief(sid)
    log_file = svc[0].store.root / sid / "log.bin"
    log_size = log_file.stat().st_size
    for op, body, code, field in BAD:
        key = client.keys.create() if op == "create" else client.keys.session(sid, op)
        got = _raw(client, key, body)
        assert got == (code, field), f"{op} {body[:40]!r}: got {got}, want {(code, field)}"
    after = client.belief(sid)
    assert np.array_equal(after.probabilities, before.probabilities)
    assert (after.n_frames, after.frames_received, after.last_t) == (
        before.n_frames,
        before.frames_received,
        before.last_t,
    )
    assert log_file.stat().st_size == log_size
    assert [s.session_id for s in client.list_sessions()] == [sid]
    # the service kept serving throughout
    assert client.health().status == "degraded"


def test_wildcard_keys_change_no_session(client: BrdpnClient) -> None:
    """One get on P/session/*/close reaches every session's queryable: each refuses it
    (invalid_field on "key"), and a put on P/session/*/frames appends nothing."""
    sids = [client.create(scene()).session.session_id for _ in range(2)]
    for sid in sids:
        client.observe(sid, push_frames(np.arange(5) * 0.05))
    before = {s.session_id: s.frames_received for s in client.list_sessions()}
    k = client.keys
    body = wire.packb(_obs())
    for key, payload in (
        (k.session("*", "close"), b""),
        (k.session("*", "observe"), body),
        (k.session("*", "predict"), wire.packb(_pred([S]))),
        (f"{k.prefix}/session/**", b""),
        (f"{k.prefix}/instance/*/create", wire.packb(_create())),
        (f"{k.prefix}/instance/*/*", wire.packb(_create())),
    ):
        replies = list(client.z.get(key, payload=payload, timeout=30))
        assert replies, f"no reply on {key}"
        for r in replies:
            assert r.err is not None, f"{key} was served"
            err = wire.unpackb(r.err.payload.to_bytes())
            assert (err["code"], err["field"]) == ("invalid_field", "key"), (key, err)
    client.z.put(k.session("*", "frames"), body)
    deadline = time.monotonic() + 10
    while not all(s.put_errors for s in client.list_sessions()):
        assert time.monotonic() < deadline, "the wildcard put was not counted"
        time.sleep(0.05)
    after = {s.session_id: s.frames_received for s in client.list_sessions()}
    assert after == before  # nothing closed, nothing observed, nothing created


def test_wildcard_discovery_replies_name_their_key(client: BrdpnClient, svc) -> None:
    """info, health and list answer a wildcard query, each reply on its own concrete key
    (so a client can tell them and their instances apart); the instance keys' operation
    chunk must be named."""
    iid, k = svc[0].instance_id, client.keys
    got = {}
    for r in client.z.get(f"{k.prefix}/**", timeout=30):
        if r.ok is not None:
            got[str(r.ok.key_expr)] = wire.unpackb(r.ok.payload.to_bytes())
    assert set(got) == {k.info(), k.health(), k.list()}
    assert got[k.info()]["instance_id"] == iid and "limits" in got[k.info()]
    assert got[k.health()]["status"] == "degraded"
    assert got[k.list()]["sessions"] == []
    replies = list(client.z.get(f"{k.prefix}/instance/*/info", timeout=30))
    assert [str(r.ok.key_expr) for r in replies] == [f"{k.prefix}/instance/{iid}/info"]


def test_a_second_service_on_the_same_state_directory_is_refused(
    tmp_path: Path, svc, backend: Backend
) -> None:
    """Two instances on one directory would load and append to the same logs."""
    first, _ = svc
    with pytest.raises(StateDirInUseError, match="in use by another service"):
        start(first.config.state_dir, backend)
    assert first.sessions is not None and first.zsession is not None  # the first serves on
    other, _ = start(tmp_path / "other", backend)  # its own directory is fine
    other.close()
    first.close()  # closing releases the lock: a restart on the directory works
    again, _ = start(first.config.state_dir, backend)
    again.close()


def test_unknown_session_and_session_limit(client: BrdpnClient) -> None:
    with pytest.raises(ServiceError) as e:
        client.belief("0" * 32)
    assert e.value.code == "not_found"
    for _ in range(LIMITS.max_sessions):
        client.create(scene())
    with pytest.raises(ServiceError) as e:
        client.create(scene())
    assert e.value.code == "limit_reached"
    assert len(client.list_sessions()) == LIMITS.max_sessions


def test_parallel_clients_on_several_sessions(svc, backend: Backend) -> None:
    port, results, errors = svc[1], {}, []

    def work(k: int) -> None:
        try:
            with BrdpnClient(connect=[endpoint(port)], timeout=60) as c:
                sid = c.create(scene()).session.session_id
                calls = [
                    push_frames(
                        np.arange(i * 6, i * 6 + 6) * 0.05, speed=0.05 + 0.03 * k, y=0.01 * k
                    )
                    for i in range(6)
                ]
                for f in calls:
                    c.observe(sid, f)
                    c.predict(sid, [wire.StraightPush((0.0, 0.0), (0.1, 0.0), 0.1)])
                results[k] = (c.belief(sid).probabilities, calls)
        except Exception as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=240)
    assert not errors, errors
    assert len(results) == 4
    for probs, calls in results.values():  # each session saw its own frames, in order
        want, _ = local_belief(backend, calls)
        np.testing.assert_allclose(probs, want, atol=1e-9)


def test_health_is_answered_while_a_slow_predict_runs(client: BrdpnClient) -> None:
    sid = client.create(scene()).session.session_id
    client.observe(sid, push_frames(np.arange(10) * 0.05))
    big = [wire.StraightPush((0.0, 0.01 * k), (0.25, 0.0), 0.05) for k in range(8)]  # 8 x ~100
    done, failed = threading.Event(), []

    def slow() -> None:
        try:
            client.predict(sid, big, n_hypotheses=16)
        except Exception as e:
            failed.append(e)
        finally:
            done.set()

    th = threading.Thread(target=slow)
    th.start()
    seen_busy = False
    while not done.is_set():
        h = client.health()
        seen_busy |= h.in_flight >= 1 and not done.is_set()
    th.join()
    assert not failed, failed
    assert seen_busy, "health never answered while the predict was running"


def test_liveliness_appear_disappear(tmp_path: Path, svc, backend: Backend) -> None:
    events: list[tuple[str, bool]] = []
    port2 = free_port()  # peers do not relay for each other: the client connects to both
    with BrdpnClient(connect=[endpoint(svc[1]), endpoint(port2)]) as c:
        c.wait_ready()
        sub = c.watch_instances(lambda iid, alive: events.append((iid, alive)))
        other, _ = start(tmp_path / "other", backend, port2)
        deadline = time.monotonic() + 20
        while (other.instance_id, True) not in events:
            assert time.monotonic() < deadline, events
            time.sleep(0.05)
        assert set(c.instances()) >= {svc[0].instance_id, other.instance_id}
        other.close()
        while (other.instance_id, False) not in events:
            assert time.monotonic() < deadline, events
            time.sleep(0.05)
        assert (svc[0].instance_id, True) in events and (svc[0].instance_id, False) not in events
        sub.undeclare()


def test_sessions_expire_after_idle_time(tmp_path: Path, backend: Backend) -> None:
    s, port = start(tmp_path / "st", backend, idle_timeout_s=1.0)
    try:
        with BrdpnClient(connect=[endpoint(port)]) as c:
            c.wait_ready()
            sid = c.create(scene()).session.session_id
            assert (s.store.root / sid).exists()
            deadline = time.monotonic() + 20
            while c.list_sessions():
                assert time.monotonic() < deadline, "session never expired"
                time.sleep(0.2)
            with pytest.raises(ServiceError) as e:
                c.belief(sid)
            assert e.value.code == "not_found"
            assert not (s.store.root / sid).exists()
    finally:
        s.close()


def test_two_instances_each_own_their_sessions(tmp_path: Path, svc, backend: Backend) -> None:
    b, port_b = start(tmp_path / "b", backend, connect=(endpoint(svc[1]),))
    try:
        a = svc[0]
        with BrdpnClient(connect=[endpoint(svc[1]), endpoint(port_b)], timeout=30) as c:
            deadline = time.monotonic() + 20
            while len(c.instances()) < 2:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            sa = c.create(scene(), instance=a.instance_id).session
            sb = c.create(scene(), instance=b.instance_id).session
            assert (sa.instance_id, sb.instance_id) == (a.instance_id, b.instance_id)
            c.observe(sb.session_id, push_frames(np.arange(12) * 0.05))  # routed to b
            assert set(b.sessions) == {sb.session_id} and set(a.sessions) == {sa.session_id}
            assert b.sessions[sb.session_id].snapshot.n_frames == 12
            assert a.sessions[sa.session_id].snapshot.n_frames == 0
            listed = {s.session_id: s.instance_id for s in c.list_sessions()}
            assert listed == {sa.session_id: a.instance_id, sb.session_id: b.instance_id}
            c.create(scene(), instance=a.instance_id)  # a: 2 sessions, b: 1
            assert c.least_loaded_instance() == b.instance_id
    finally:
        b.close()


def test_instances_behind_a_router(tmp_path: Path, backend: Backend) -> None:
    import zenoh

    from service.zconf import client_config, zenoh_config

    rport = free_port()
    router = zenoh.open(zenoh_config(None, mode="router", listen=[endpoint(rport)], connect=[]))
    # no listen given, as from the command line: a client listens nowhere (before, both
    # took the peer default 127.0.0.1:7447 and the second could not start)
    via = (endpoint(rport),)
    insts = [start(tmp_path / f"i{k}", backend, mode="client", listen=None, connect=via)[0]
             for k in range(2)]  # fmt: skip
    try:
        conf = client_config(mode="client", connect=[endpoint(rport)])
        with BrdpnClient(conf, timeout=30) as c:
            deadline = time.monotonic() + 20
            while len(c.instances()) < 2:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            sids = [c.create(scene(), instance=i.instance_id).session.session_id for i in insts]
            for k, sid in enumerate(sids):
                c.observe(sid, push_frames(np.arange(5 + k) * 0.05))
            assert [i.sessions[s].snapshot.n_frames for i, s in zip(insts, sids, strict=True)] == [
                5,
                6,
            ]
            assert len(c.list_sessions()) == 2
    finally:
        for i in insts:
            i.close()
        router.close()


def test_a_timed_out_predict_is_not_run_again(tmp_path: Path, backend: Backend) -> None:
    """A predict the client gave up on still runs on the service; a retry would only run
    it a second and third time beside it, so the client raises timeout at once."""
    svc, port = start(tmp_path / "state", backend, limits=wire.Limits())
    try:
        with BrdpnClient(connect=[endpoint(port)], timeout=30) as c:
            c.wait_ready()
            sid = c.create(scene()).session.session_id
            c.observe(sid, push_frames(np.arange(5) * 0.05))
        deadline = time.monotonic() + 60
        while svc.pool.running or svc.pool.queued:  # a task counts as served after its reply
            assert time.monotonic() < deadline
            time.sleep(0.02)
        served = svc.pool.served
        many = [wire.StraightPush((-0.2, 0.01 * k), (0.3, 0.0), 0.1) for k in range(32)]
        with (
            BrdpnClient(connect=[endpoint(port)], timeout=0.001, retries=2) as quick,
            pytest.raises(ServiceError) as e,
        ):
            quick.predict(sid, many, n_hypotheses=8)
        assert e.value.code == "timeout"
        deadline = time.monotonic() + 60
        while svc.pool.served == served or svc.pool.running or svc.pool.queued:
            assert time.monotonic() < deadline, "the predict never ran"
            time.sleep(0.02)
        time.sleep(0.3)  # every retry was sent before the client raised; let any arrive
        while svc.pool.running or svc.pool.queued:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert svc.pool.served - served == 1  # run once, not three times
    finally:
        svc.close()
