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

import numpy as np
import pytest
import torch

from brdpn.api import BRDPN
from brdpn.configs import release_physics_config, session_physics_config
from brdpn.physics import PhysicsNet
from brdpn.system import fast_rollout, rollout, rollout_reference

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


def test_api_predict_is_unchanged_by_the_fast_path() -> None:
    """``BRDPN.predict`` through the fast rollout equals it through the reference loop."""
    import brdpn.api as api

    model = BRDPN.load("default-mixed")
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.15, 0.15, (5, 2)) + np.arange(5)[:, None] * [0.12, 0.0]
    state = model.new_belief(np.full(5, 0.1))
    hand = np.stack([np.linspace(-0.4, -0.3, 4), np.zeros(4)], 1)
    state = model.observe(state, np.repeat(pos[None], 4, 0), hand)
    paths = np.stack(
        [np.stack([np.linspace(-0.3, 0.2, 41), np.full(41, y)], 1) for y in (-0.05, 0.0, 0.04)]
    )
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
