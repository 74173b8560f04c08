"""``rollout_workers``: a predict's rollouts split over threads, over real Zenoh on loopback.

The setting is validated, reported by ``info``, gives the serial predictions (to float32
rounding), and a parallel predict in flight leaves other sessions' observes and health
answered.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from brdpn.system import auto_workers
from clients.client import BrdpnClient
from service import wire
from service.local import endpoint, free_port
from service.model import Backend, load_backend
from service.resample import straight_path
from service.server import Service, _parser, build_config
from service.settings import ServiceConfig, settings_from_dict

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def backend() -> Backend:
    return load_backend("untrained")


def _scene() -> wire.Scene:
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [0.22, 0.02], [0.05, 0.15], [-0.2, 0.2]])
    return wire.Scene(("a", "b", "c", "d", "e"), np.full(5, 0.1), pos, 0.10)


def _frames(n: int, t0: float = 0.0) -> wire.Frames:
    t = t0 + np.arange(n) * 0.05
    pos = np.repeat(_scene().positions[None], n, 0)
    hand = np.stack([-0.25 + 0.01 * np.arange(n), np.zeros(n)], 1)
    return wire.Frames(t, pos, hand)


CANDIDATES = [
    wire.StraightPush((-0.15, 0.02 * k - 0.04), (0.25, 0.02 * k - 0.04), 0.1) for k in range(5)
]


def test_rollout_workers_setting_is_validated_and_parsed() -> None:
    assert ServiceConfig().rollout_workers == 0  # auto
    assert settings_from_dict({"rollout_workers": 3}).rollout_workers == 3
    for bad in (-1, True, 1.5, "2"):
        with pytest.raises(ValueError, match="rollout_workers"):
            settings_from_dict({"rollout_workers": bad})
    assert build_config(_parser().parse_args(["--rollout-workers", "1"])).rollout_workers == 1
    assert build_config(_parser().parse_args([])).rollout_workers == 0


def test_parallel_predict_over_zenoh_equals_serial_and_is_reported(
    tmp_path: Path, backend: Backend
) -> None:
    port = free_port()
    cfg = ServiceConfig(
        state_dir=tmp_path / "state", model="untrained", listen=(endpoint(port),), workers=3
    )
    with Service(cfg, backend), BrdpnClient(connect=[endpoint(port)], timeout=120) as c:
        c.wait_ready()
        assert c.info().load["rollout_workers"] == backend.rollout_workers == auto_workers()
        sid = c.create(_scene()).session.session_id
        c.observe(sid, _frames(6))
        got = c.predict(sid, CANDIDATES, n_hypotheses=6, seed=3)
        # the same call in this process, serially
        f6 = _frames(6)
        state = backend.observe(backend.new_state(_scene()), f6.positions, f6.pusher)
        paths = np.stack([straight_path(k.start, k.end, k.speed, 0.05) for k in CANDIDATES])
        backend.set_rollout_workers(1)
        try:
            want = backend.predict(state, paths, 6, 3, _scene().positions)
        finally:
            backend.set_rollout_workers(0)
    np.testing.assert_array_equal(got.hypotheses, want.hypotheses)
    for k, cand in enumerate(got.candidates):
        np.testing.assert_allclose(cand.mean, want.mean[k], atol=1e-6, rtol=0)
        np.testing.assert_allclose(cand.most_likely, want.most_likely[k], atol=1e-6, rtol=0)
    assert float(np.abs(want.mean[:, -1] - _scene().positions).max()) > 0.01  # pushed


def test_observe_and_health_answered_while_a_parallel_predict_runs(
    tmp_path: Path, backend: Backend
) -> None:
    port = free_port()
    cfg = ServiceConfig(
        state_dir=tmp_path / "state",
        model="untrained",
        listen=(endpoint(port),),
        workers=3,
        rollout_workers=2,
    )
    big = [wire.StraightPush((-0.15, 0.01 * k), (0.35, 0.0), 0.05) for k in range(8)]  # 8 x 100
    with Service(cfg, backend), BrdpnClient(connect=[endpoint(port)], timeout=120) as c:
        c.wait_ready()
        busy, other = (c.create(_scene()).session.session_id for _ in range(2))
        c.observe(busy, _frames(4))
        done, failed = threading.Event(), []

        def slow() -> None:
            try:
                c.predict(busy, big, n_hypotheses=16)
            except Exception as e:  # surfaced below
                failed.append(e)
            finally:
                done.set()

        th = threading.Thread(target=slow)
        th.start()
        answered_during = 0
        t = 0.0
        while not done.is_set():
            reply = c.observe(other, _frames(1, t))
            t += 0.05
            health = c.health()
            answered_during += int(health.in_flight >= 1 and not done.is_set())
        th.join()
        assert not failed, failed
        assert answered_during >= 1, "no observe/health answered while the predict ran"
        assert reply.n_frames == round(t / 0.05)  # every observe was applied, in order
