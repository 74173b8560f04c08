"""Graph building, features, shapes and permutation equivariance of both nets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from brdpn.api import BRDPN
from brdpn.belief_net import BeliefNet
from brdpn.configs import session_belief_config, session_physics_config
from brdpn.features import EDGE_EXTRA_FIELDS, EDGE_FIELDS, Scaler, edge_features, object_features
from brdpn.graph import active_pairs, build_scene_graph, pair_relations, reverse_pairs
from brdpn.physics import PhysicsNet
from brdpn.system import belief_logits, physics_step, prepare_nodes, rollout
from brdpn.toy import toy_push


def test_scene_graph_enumerates_ordered_pairs_per_scene() -> None:
    g = build_scene_graph(torch.tensor([2, 1]))  # scene 0: hand + 2 objects, scene 1: hand + 1
    assert g.n_nodes == 5
    assert g.offsets.tolist() == [0, 3]
    assert g.node_object.tolist() == [-1, 0, 1, -1, 0]
    pairs = sorted(zip(g.senders.tolist(), g.receivers.tolist(), strict=True))
    assert pairs == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (3, 4), (4, 3)]
    rev = reverse_pairs(g)
    assert torch.equal(g.senders[rev], g.receivers) and torch.equal(g.receivers[rev], g.senders)
    with pytest.raises(ValueError, match="counts"):
        build_scene_graph(torch.tensor([0]))


def test_gating_and_relations_of_a_literal_two_object_scene() -> None:
    # hand at (0, 0); object A (d 0.10) at (0.10, 0) touching it; B (d 0.12) far at (0.6, 0)
    g = build_scene_graph(torch.tensor([2]))
    pos = torch.tensor([[0.0, 0.0], [0.10, 0.0], [0.6, 0.0]])
    act = active_pairs(pos, g.senders, g.receivers, 0.35)
    on = {
        (s, r) for s, r, a in zip(g.senders.tolist(), g.receivers.tolist(), act, strict=True) if a
    }
    assert on == {(0, 1), (1, 0)}
    rel = torch.zeros(1, 2, 2, 4)
    rel[0, 0, 1, 1] = rel[0, 1, 0, 1] = 1.0  # A-B fixed
    pr = pair_relations(g, rel)
    for k, (s, r) in enumerate(zip(g.senders.tolist(), g.receivers.tolist(), strict=True)):
        expect = 1 if {s, r} == {1, 2} else 0
        assert int(pr[k].argmax()) == expect and float(pr[k].sum()) == 1.0


def test_hand_checked_edge_and_object_features() -> None:
    scaler = Scaler(diameter=6.0, position=2.0, velocity=100.0)
    diameter = torch.tensor([0.10, 0.10])
    is_hand = torch.tensor([1.0, 0.0])
    pos = torch.tensor([[0.0, 0.0], [0.10, 0.0]])
    disp = torch.tensor([[0.01, 0.0], [0.0, 0.0]])
    s, r = torch.tensor([0]), torch.tensor([1])  # hand -> A
    rel = torch.tensor([[1.0, 0.0]])
    e = edge_features(diameter, is_hand, pos, disp, s, r, scaler, rel, extra=True)
    names = ["none", "fixed", *EDGE_FIELDS, *EDGE_EXTRA_FIELDS]
    got = dict(zip(names, e[0].tolist(), strict=True))
    expect = {
        "none": 1.0, "fixed": 0.0, "dx": 0.2, "dy": 0.0, "dvx": -1.0, "dvy": 0.0,
        "r_diameter": 0.6, "r_is_hand": 0.0, "s_diameter": 0.6, "s_is_hand": 1.0,
        "distance": 0.2, "gap": 0.0,
    }  # fmt: skip
    for k, v in expect.items():
        assert got[k] == pytest.approx(v, abs=1e-6), k
    o = object_features(diameter, is_hand, disp, scaler)
    torch.testing.assert_close(o, torch.tensor([[1.0, 0.0, 0.6, 1.0], [0.0, 0.0, 0.6, 0.0]]))


def _random_scene(seed: int, N: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "pos0": torch.rand(1, N, 2, generator=g) * 0.5,
        "disp0": torch.randn(1, N, 2, generator=g) * 0.005,
        "hand": torch.cumsum(torch.full((1, 4, 2), 0.01), 1) - 0.05,
        "diameters": 0.08 + torch.rand(1, N, generator=g) * 0.08,
        "hand_diameter": torch.tensor([0.10]),
        "relations": torch.eye(4)[torch.randint(0, 4, (1, N, N), generator=g)],
    }


def _symmetric(rel: torch.Tensor) -> torch.Tensor:
    upper = torch.triu(torch.ones(rel.shape[1], rel.shape[1]), 1).bool()
    cls = rel.argmax(-1)[0]
    cls = torch.where(upper, cls, cls.T)
    cls.fill_diagonal_(0)
    return torch.eye(rel.shape[-1])[cls][None]


def test_physics_net_is_permutation_equivariant() -> None:
    torch.manual_seed(0)
    net = PhysicsNet(session_physics_config("mixed")).eval()
    sc = _random_scene(1)
    sc["relations"] = _symmetric(sc["relations"])
    perm = torch.tensor([3, 0, 4, 1, 2])
    with torch.no_grad():
        a = rollout(net, **sc)
        p = dict(sc)
        for k in ("pos0", "disp0", "diameters"):
            p[k] = sc[k][:, perm]
        p["relations"] = sc["relations"][:, perm][:, :, perm]
        b = rollout(net, **p)
    assert a.shape == (1, 3, 5, 2)
    torch.testing.assert_close(a[:, :, perm], b, atol=1e-5, rtol=1e-5)


def test_physics_step_batches_scenes_of_different_sizes_independently() -> None:
    torch.manual_seed(0)
    net = PhysicsNet(session_physics_config("fixed")).eval()
    s1, s2 = _random_scene(2, N=3), _random_scene(3, N=5)
    for s in (s1, s2):
        s["relations"] = s["relations"][..., :2] / s["relations"][..., :2].sum(
            -1, keepdim=True
        ).clamp(min=1)
        s["relations"][..., 0] = 1 - s["relations"][..., 1]
    with torch.no_grad():
        one = [rollout(net, **s) for s in (s1, s2)]
        pad = {k: torch.zeros_like(s2[k]) for k in s2}
        for k in s2:
            pad[k] = torch.cat([torch.nn.functional.pad(s1[k], _pad(s1[k], s2[k])), s2[k]])
        both = rollout(net, **pad, counts=torch.tensor([3, 5]))
    torch.testing.assert_close(both[0, :, :3], one[0][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(both[1], one[1][0], atol=1e-5, rtol=1e-5)
    assert torch.all(both[0, :, 3:] == 0)


def _pad(a: torch.Tensor, b: torch.Tensor) -> tuple[int, ...]:
    """F.pad widths that grow ``a``'s object dims to ``b``'s (dims 1 and, for N x N, 2)."""
    widths: list[int] = []
    for dim in reversed(range(1, a.dim())):
        widths += [0, b.shape[dim] - a.shape[dim]]
    return tuple(widths)


def test_physics_step_sees_only_gated_edges() -> None:
    # Moving a far object further away (still out of range) must not change the others.
    torch.manual_seed(0)
    net = PhysicsNet(session_physics_config("mixed")).eval()
    sc = _random_scene(4, N=3)
    sc["pos0"] = torch.tensor([[[0.1, 0.0], [0.2, 0.0], [2.0, 2.0]]])
    sc["relations"] = torch.zeros(1, 3, 3, 4)
    sc["relations"][..., 0] = 1
    with torch.no_grad():
        g, nodes = prepare_nodes(**sc, counts=None)
        a = physics_step(
            net, g, nodes["diameter"], nodes["is_hand"], nodes["pos"], nodes["disp"], nodes["rel"]
        )
        moved = nodes["pos"].clone()
        moved[3] = torch.tensor([5.0, -3.0])
        b = physics_step(
            net, g, nodes["diameter"], nodes["is_hand"], moved, nodes["disp"], nodes["rel"]
        )
    torch.testing.assert_close(a[:3], b[:3])


def test_belief_net_is_permutation_equivariant_and_symmetric() -> None:
    torch.manual_seed(0)
    net = BeliefNet(session_belief_config("mixed")).eval()
    rec = toy_push(T=20, jointed=True)
    pos = torch.tensor(rec.pos[None], dtype=torch.float32)
    hand = torch.tensor(rec.hand[None], dtype=torch.float32)
    d = torch.tensor(rec.diameters[None], dtype=torch.float32)
    hd = torch.tensor([0.10])
    perm = torch.tensor([2, 0, 1])
    from brdpn.system import pair_matrix

    with torch.no_grad():
        la, _, ga = belief_logits(net, pos, hand, d, hd)
        lb, _, gb = belief_logits(net, pos[:, :, perm], hand, d[:, perm], hd)
        ma = pair_matrix(ga, la[:, -1], 3)[0]
        mb = pair_matrix(gb, lb[:, -1], 3)[0]
    assert la.shape == (12, 19, 4)  # (hand + 3)^2 - 4 ordered pairs, 19 steps
    torch.testing.assert_close(ma[perm][:, perm], mb, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ma, ma.transpose(0, 1))  # symmetric logits


def test_untrained_models_build_for_both_joint_variants() -> None:
    for joints, c in (("fixed", 2), ("mixed", 4)):
        m = BRDPN.untrained(joints=joints, seed=1)
        assert m.model_classes == c and m.n_classes == 4
        assert m.supported_classes == ("none", "fixed", "prismatic", "revolute")[:c]
    a = BRDPN.untrained("mixed", seed=1)
    b = BRDPN.untrained("mixed", seed=1)
    for pa, pb in zip(a.physics.parameters(), b.physics.parameters(), strict=True):
        assert torch.equal(pa, pb)
    with pytest.raises(ValueError, match="joints"):
        BRDPN.untrained("springs")
    assert np.isfinite(a.class_prior).all()
