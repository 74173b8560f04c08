"""The inference rollout (`brdpn.system.fast_rollout`, chunked) against the reference loop.

`brdpn.system.rollout` takes a folded, precomputing path in inference; these tests hold it
to `brdpn.system.rollout_reference` (the straightforward step-by-step loop through
``PhysicsNet.forward``) for every architecture the project ships or trains, padded
batches, soft relations, scenes without edges, and chunking; and check that gradients and
training-mode dropout still take the reference path.

"Equal to float32 rounding" is checked two ways: a few frames agree to 1e-6 m, and over a
long contact-rich rollout (where a 1e-7 m change of the start grows to millimetres) the
fast path is no further from the same loop run in float64 than float32 rounding takes the
reference: the envelope of the float32 reference itself and of the reference started from
positions moved by at most 1e-7 m (a few float32 ulps).
"""

from __future__ import annotations

import copy
import dataclasses
import threading

import numpy as np
import pytest
import torch

from brdpn import physics
from brdpn.api import BRDPN
from brdpn.configs import release_physics_config, session_physics_config
from brdpn.physics import PhysicsNet
from brdpn.system import auto_workers, fast_rollout, parallel_map, rollout, rollout_reference

pytestmark = pytest.mark.usefixtures("one_torch_thread")


SHORT_ATOL_M = 1e-6  # a few frames: float32 rounding of positions of about 0.3 m


def _scenes(seed: int, B: int, N: int, C: int, T: int = 30) -> dict[str, torch.Tensor]:
    """B clustered scenes pushed through by the hand (many pairs inside the cutoff)."""
    g = torch.Generator().manual_seed(seed)
    pos0 = (torch.rand(B, N, 2, generator=g) - 0.5) * 0.5
    start = pos0[:, :1] - torch.tensor([0.25, 0.0])
    steps = torch.arange(T + 1, dtype=torch.float32)[None, :, None]
    ang = (torch.rand(B, 1, 1, generator=g) - 0.5) * 0.6
    direction = torch.cat([torch.cos(ang), torch.sin(ang)], -1)
    rel = torch.rand(B, N, N, C, generator=g) ** 4  # soft, mostly peaked distributions
    rel = rel + rel.transpose(1, 2)
    return {
        "pos0": pos0,
        "disp0": torch.randn(B, N, 2, generator=g) * 1e-3,
        "hand": start + 0.012 * steps * direction,
        "diameters": 0.08 + 0.08 * torch.rand(B, N, generator=g),
        "hand_diameter": torch.full((B,), 0.1),
        "relations": rel / rel.sum(-1, keepdim=True),
    }


def _nets() -> list[tuple[str, PhysicsNet]]:
    torch.manual_seed(0)
    out = [("default-mixed", BRDPN.load("default-mixed").physics)]
    out.append(("default-fixed", BRDPN.load("default-fixed").physics))
    out.append(("release-mixed", PhysicsNet(release_physics_config("mixed"))))
    plain = dataclasses.replace(
        session_physics_config("mixed"), layernorm=False, edge_extra=False, standardise=False
    )
    out.append(("session-plain", PhysicsNet(plain)))
    one_layer = dataclasses.replace(
        session_physics_config("fixed"), relation_encoder=(32,), relation_propagator=(40,)
    )
    out.append(("one-layer-mlps", PhysicsNet(one_layer)))
    return [(name, net.eval()) for name, net in out]


def _as_float64(net: PhysicsNet, sc: dict[str, torch.Tensor]) -> torch.Tensor:
    """`rollout_reference` of the same net and scenes in float64 ("exact" arithmetic)."""
    net64 = copy.deepcopy(net).double()
    with torch.no_grad():
        return rollout_reference(net64, **{k: v.double() for k, v in sc.items()}).float()


def _rounding_envelope(
    net: PhysicsNet, sc: dict[str, torch.Tensor], exact: torch.Tensor, n: int = 4, **kw
) -> float:
    """Largest distance from ``exact`` of float32 reference rollouts whose start positions
    differ by at most 1e-7 m (and of the unperturbed one): what rounding alone can do.

    Shapes: exact (B, T, N, 2) -> float (m)
    """
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        env = float((rollout_reference(net, **sc, **kw) - exact).abs().max())
        for _ in range(n):
            jitter = (torch.rand(sc["pos0"].shape, generator=g) - 0.5) * 2e-7
            moved = rollout_reference(net, **{**sc, "pos0": sc["pos0"] + jitter}, **kw)
            env = max(env, float((moved - exact).abs().max()))
    return env


@pytest.mark.parametrize(("name", "net"), _nets(), ids=[n for n, _ in _nets()])
def test_inference_rollout_equals_the_reference_loop(name: str, net: PhysicsNet) -> None:
    sc = _scenes(1, B=6, N=7, C=net.config.n_classes)
    with torch.no_grad():
        ref = rollout_reference(net, **sc)
        fast = rollout(net, **sc)
        exact = _as_float64(net, sc)
    assert fast.shape == ref.shape == (6, 30, 7, 2)
    moved = (ref[:, -1] - sc["pos0"]).norm(dim=-1)
    assert float(moved.max()) > 0.005, "the pushes must move objects for this test to bite"
    torch.testing.assert_close(fast[:, :3], ref[:, :3], atol=SHORT_ATOL_M, rtol=0)
    err_fast = float((fast - exact).abs().max())
    envelope = _rounding_envelope(net, sc, exact)
    assert err_fast <= 2 * envelope + SHORT_ATOL_M, (err_fast, envelope)


@pytest.mark.parametrize(("name", "net"), _nets(), ids=[n for n, _ in _nets()])
def test_torchscript_frames_equal_the_eager_functions(
    name: str, net: PhysicsNet, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`FastPhysics` runs TorchScript here, with the eager functions' numbers (one frame of
    the net on a hand-made graph, and whole rollouts)."""
    assert isinstance(physics._compiled()[1], torch.jit.ScriptFunction)
    c = net.config
    sc = _scenes(6, B=5, N=6, C=c.n_classes, T=25)
    g = torch.Generator().manual_seed(0)
    frame_in = (
        torch.rand(7, c.n_classes + 8 + int(c.edge_extra), generator=g) * 0.2,  # edge_x
        torch.rand(4, c.object_encoder[0], generator=g),  # obj_pre
        torch.rand(4, 2, generator=g) * 0.01,  # disp
        torch.tensor([0, 1, 2, 3, 3, 1, 0]),  # senders
        torch.tensor([1, 0, 3, 2, 1, 2, 2]),  # receivers
    )
    results = []
    for scripted in (True, False):
        monkeypatch.setattr(physics, "SCRIPTED", scripted)
        with torch.no_grad():
            results.append((rollout(net, **sc), net.fast()(*frame_in)))
    assert physics._compiled()[1] is physics._frames  # the eager run was eager
    (roll_s, frame_s), (roll_e, frame_e) = results
    assert float((roll_s[:, -1] - sc["pos0"]).norm(dim=-1).max()) > 0.005
    torch.testing.assert_close(roll_s, roll_e, atol=1e-7, rtol=0)
    assert frame_s.shape == (4, 2) and float(frame_s.abs().max()) > 0
    torch.testing.assert_close(frame_s, frame_e, atol=1e-7, rtol=0)


def test_padded_batches_and_scenes_without_edges_match_the_reference() -> None:
    net = BRDPN.load("default-mixed").physics
    sc = _scenes(2, B=4, N=6, C=4)
    sc["pos0"][3] = torch.arange(6, dtype=torch.float32)[:, None] * torch.tensor([0.5, 0.0])
    sc["hand"][3] = torch.tensor([-5.0, -5.0])  # far from everything: no active pair at all
    counts = torch.tensor([6, 3, 1, 6])
    for b, n in enumerate(counts.tolist()):
        for k in ("pos0", "disp0", "diameters"):
            sc[k][b, n:] = 0.0
    with torch.no_grad():
        ref = rollout_reference(net, **sc, counts=counts)
        fast = rollout(net, **sc, counts=counts)
    torch.testing.assert_close(fast[:, :3], ref[:, :3], atol=SHORT_ATOL_M, rtol=0)
    exact = _as_float64(net, {**sc, "counts": counts})
    err_fast = float((fast - exact).abs().max())
    envelope = _rounding_envelope(net, sc, exact, counts=counts)
    assert err_fast <= 2 * envelope + SHORT_ATOL_M, (err_fast, envelope)
    torch.testing.assert_close(fast[3], ref[3], atol=SHORT_ATOL_M, rtol=0)
    assert torch.all(fast[1, :, 3:] == 0) and torch.all(fast[2, :, 1:] == 0)


def test_chunked_rollout_equals_one_batch() -> None:
    net = BRDPN.load("default-mixed").physics
    sc = _scenes(3, B=11, N=5, C=4, T=20)
    with torch.no_grad():
        whole = rollout(net, **sc, chunk=64)
        chunked = rollout(net, **sc, chunk=4)
        direct = fast_rollout(net.fast(), **sc)
    torch.testing.assert_close(chunked, whole, atol=1e-6, rtol=0)
    torch.testing.assert_close(direct, whole, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="chunk"):
        rollout(net, **sc, chunk=0)


def test_gradients_and_training_mode_take_the_reference_path() -> None:
    torch.manual_seed(0)
    net = PhysicsNet(session_physics_config("mixed"))
    sc = _scenes(4, B=2, N=4, C=4, T=5)
    net.train()
    torch.manual_seed(1)
    a = rollout(net, **sc)
    torch.manual_seed(1)
    b = rollout_reference(net, **sc)
    torch.testing.assert_close(a, b)  # same dropout draws: the same code ran
    assert a.requires_grad
    net.eval()
    pos0 = sc["pos0"].clone().requires_grad_(True)
    out = rollout(net, **{**sc, "pos0": pos0})
    out.sum().backward()
    assert pos0.grad is not None and float(pos0.grad.abs().sum()) > 0


def _observed(
    model: BRDPN, seed: int, N: int, spacing: float, end_x: float, T: int, ys: tuple
) -> tuple[np.ndarray, object, np.ndarray]:
    """A row of N objects observed for 4 frames, and straight pushes along it at ``ys``.

    Shapes: -> pos (N, 2), belief state, paths (len(ys), T + 1, 2)
    """
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.15, 0.15, (N, 2)) * (spacing / 0.12)  # jitter scales with spacing
    pos += np.arange(N)[:, None] * [spacing, 0.0]
    state = model.new_belief(np.full(N, 0.1))
    hand = np.stack([np.linspace(-0.4, -0.3, 4), np.zeros(4)], 1)
    state = model.observe(state, np.repeat(pos[None], 4, 0), hand)
    paths = np.stack(
        [np.stack([np.linspace(-0.3, end_x, T + 1), np.full(T + 1, y)], 1) for y in ys]
    )
    return pos, state, paths


def test_api_predict_is_unchanged_by_the_fast_path() -> None:
    """``BRDPN.predict`` through the fast rollout equals it through the reference loop."""
    import brdpn.api as api

    model = BRDPN.load("default-mixed")
    pos, state, paths = _observed(model, 0, 5, 0.12, 0.2, 40, (-0.05, 0.0, 0.04))
    fast = model.predict(state, paths, 6, np.random.default_rng(1))
    original = api.rollout
    api.rollout = lambda net, *a, **k: rollout_reference(net, *a)
    try:
        ref = model.predict(state, paths, 6, np.random.default_rng(1))
    finally:
        api.rollout = original
    np.testing.assert_array_equal(fast.hypotheses, ref.hypotheses)
    short = (slice(None), slice(None), slice(0, 3))
    np.testing.assert_allclose(fast.samples[short], ref.samples[short], atol=SHORT_ATOL_M, rtol=0)
    np.testing.assert_allclose(fast.samples, ref.samples, atol=2e-5, rtol=0)  # measured 4e-6
    np.testing.assert_allclose(fast.most_likely, ref.most_likely, atol=2e-5, rtol=0)
    assert float(np.abs(ref.most_likely[:, -1] - pos).max()) > 0.05


# ---------------------------------------------------------------------- parallel rollout


@pytest.mark.parametrize(
    ("B", "chunk", "workers"),
    [(2, 64, 2), (5, 64, 2), (11, 64, 3), (11, 3, 2), (23, 4, 3)],
    ids=["B2-w2", "B5-w2", "B11-w3", "B11-chunk3-w2", "B23-chunk4-w3"],
)
def test_parallel_rollout_equals_serial(B: int, chunk: int, workers: int) -> None:
    """Rows split over threads give the serial result to float32 rounding (padded scenes,
    soft relations): the first frames to 1e-6 m, the whole rollout within the envelope."""
    net = BRDPN.load("default-mixed").physics
    sc = _scenes(5 + B, B=B, N=6, C=4, T=20)
    counts = torch.tensor([6 - (b % 4) for b in range(B)])
    padded = {k: v.clone() for k, v in sc.items()}
    for b, n in enumerate(counts.tolist()):
        for k in ("pos0", "disp0", "diameters"):
            padded[k][b, n:] = 0.0
    kw = {"chunk": chunk, "workers": workers, "min_parallel_rows": 2}
    for scenes, cnt in ((padded, counts), (sc, None)):
        with torch.no_grad():
            serial = rollout(net, **scenes, counts=cnt, chunk=chunk)
            par = rollout(net, **scenes, counts=cnt, **kw)
        assert float((serial[:, -1] - scenes["pos0"]).norm(dim=-1).max()) > 0.005
        torch.testing.assert_close(par[:, :3], serial[:, :3], atol=SHORT_ATOL_M, rtol=0)
        exact = _as_float64(net, scenes if cnt is None else {**scenes, "counts": cnt})
        envelope = _rounding_envelope(net, scenes, exact, counts=cnt)
        err = float((par - exact).abs().max())
        assert err <= 2 * envelope + SHORT_ATOL_M, (err, envelope)
    for b, n in enumerate(counts.tolist()):
        assert torch.all(rollout(net, **padded, counts=counts, **kw)[b, :, n:] == 0)


def test_parallel_rollout_under_inference_mode_and_argument_checks() -> None:
    net = BRDPN.load("default-mixed").physics
    sc = _scenes(9, B=8, N=5, C=4, T=10)
    with torch.inference_mode():
        serial = rollout(net, **sc)
        par = rollout(net, **sc, workers=2, min_parallel_rows=2)
    assert par.is_inference()
    torch.testing.assert_close(par, serial, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="workers"):
        rollout(net, **sc, workers=0)


def test_parallel_map_runs_concurrently_in_order_and_reraises() -> None:
    barrier = threading.Barrier(2)

    def meet(i: int) -> int:
        barrier.wait(timeout=30)  # raises unless a second thread runs the other one
        return i

    assert parallel_map([lambda: meet(0), lambda: meet(1)], 2) == [0, 1]
    assert parallel_map([lambda i=i: i * i for i in range(7)], 3) == [0, 1, 4, 9, 16, 25, 36]

    def boom() -> int:
        raise ValueError("part failed")

    with pytest.raises(ValueError, match="part failed"):
        parallel_map([lambda: 1, boom, lambda: 3], 2)
    assert parallel_map([lambda: 5, lambda: 6], 2) == [5, 6]  # still usable


def test_parallel_map_does_not_wait_for_busy_helpers() -> None:
    """With every helper blocked by another call, a call runs all its parts itself."""
    from brdpn.system import _HELPERS

    release = threading.Event()
    helpers = max(1, _HELPERS.size)
    started = threading.Semaphore(0)

    def hold() -> None:
        started.release()
        assert release.wait(timeout=60)

    other = threading.Thread(target=parallel_map, args=([hold] * (helpers + 1), helpers + 1))
    other.start()
    try:
        for _ in range(helpers + 1):  # every helper and the other caller are now blocked
            assert started.acquire(timeout=30)
        done = parallel_map([lambda i=i: (i, threading.get_ident()) for i in range(4)], 2)
        assert [i for i, _ in done] == [0, 1, 2, 3]
        assert {t for _, t in done} == {threading.get_ident()}
        assert not release.is_set()
    finally:
        release.set()
        other.join(timeout=60)
    assert not other.is_alive()


def test_concurrent_rollouts_split_only_over_free_threads() -> None:
    """A rollout that starts while another runs counts that one's thread as busy (2 workers:
    no split), and the concurrent results equal the serial ones."""
    import brdpn.system as system

    net = BRDPN.load("default-mixed").physics
    sc = _scenes(12, B=8, N=5, C=4, T=15)
    parts: list[int] = []
    original = system.parallel_map

    def counting(fns: list, workers: int) -> list:
        parts.append(len(fns))
        return original(fns, workers)

    with torch.no_grad():
        serial = rollout(net, **sc)
        system.parallel_map = counting
        try:
            alone = rollout(net, **sc, workers=2)
            with system._ACTIVE:  # as if another query's rollout were running
                beside = rollout(net, **sc, workers=2)
                three = rollout(net, **sc, workers=3)
        finally:
            system.parallel_map = original
    assert parts == [2, 2]  # alone: 2 parts; beside another with 2 workers: serial; 3 -> 2
    for out in (alone, beside, three):
        torch.testing.assert_close(out, serial, atol=1e-6, rtol=0)


def _child_rollout(queue: object) -> None:
    barrier = threading.Barrier(2)
    try:  # needs a live helper thread in this child, not the parent's (gone) one
        met = parallel_map([lambda: barrier.wait(timeout=20) >= 0] * 2, 2) == [True, True]
    except threading.BrokenBarrierError:
        met = False
    net = BRDPN.load("default-mixed").physics
    with torch.no_grad():
        out = rollout(net, **_scenes(13, B=6, N=4, C=4, T=8), workers=2)
    queue.put((met, out.numpy()))


def test_parallel_rollout_in_a_forked_child() -> None:
    """A child forked after the helpers started gets its own (the parent's threads are gone)."""
    import multiprocessing

    net = BRDPN.load("default-mixed").physics
    sc = _scenes(13, B=6, N=4, C=4, T=8)
    with torch.no_grad():
        parent = rollout(net, **sc, workers=2)  # helpers running in this process
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child_rollout, args=(queue,))
    child.start()
    met, got = queue.get(timeout=120)
    child.join(timeout=60)
    assert child.exitcode == 0
    assert met, "no helper thread ran in the forked child"
    np.testing.assert_allclose(got, parent.numpy(), atol=1e-6, rtol=0)


def test_api_predict_parallel_equals_serial() -> None:
    model = BRDPN.load("default-mixed")
    _, state, paths = _observed(model, 3, 6, 0.1, 0.3, 30, (-0.04, 0.0, 0.03))
    assert model.rollout_workers == 1
    serial = model.predict(state, paths, 6, np.random.default_rng(2))
    model.rollout_workers = 2
    par = model.predict(state, paths, 6, np.random.default_rng(2))
    np.testing.assert_array_equal(par.hypotheses, serial.hypotheses)
    np.testing.assert_allclose(par.samples, serial.samples, atol=1e-6, rtol=0)
    np.testing.assert_allclose(par.most_likely, serial.most_likely, atol=1e-6, rtol=0)
    model.rollout_workers = 0
    assert model.rollout_workers == auto_workers() >= 1
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="rollout_workers"):
            model.rollout_workers = bad
