"""Distilling the shipped physics net into a narrower one (brdpn.distill): real nets, CPU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from brdpn import checkpoint
from brdpn.api import BRDPN
from brdpn.distill import StudentShape, _outputs, _Pool, distil, make_student, sample_pushes
from brdpn.system import physics_features, prepare_nodes


def test_sample_pushes_start_behind_an_object_and_carry_one_hot_relations() -> None:
    b = sample_pushes(np.random.default_rng(0), 20, 30)
    n = b["counts"]
    assert b["pos0"].shape == (20, 12, 2) and b["hand"].shape == (20, 31, 2)
    assert ((n >= 3) & (n <= 12)).all()
    r = b["relations"]
    assert torch.equal(r.sum(-1), torch.ones(20, 12, 12))  # one class per pair
    assert torch.equal(r, r.transpose(1, 2))  # symmetric
    step = (b["hand"][:, 1:] - b["hand"][:, :-1]).norm(dim=-1)
    assert step.max() <= 0.01 + 1e-6  # 1 cm per frame at most (0.2 m/s)
    for k in range(20):  # the pusher starts clear of every object
        N = int(n[k])
        gap = (b["pos0"][k, :N] - b["hand"][k, 0]).norm(dim=-1) - 0.5 * b["diameters"][k, :N]
        assert gap.min() > 0.05


def test_the_student_is_narrower_reads_inputs_as_the_teacher_and_learns_it() -> None:
    """The student shares the teacher's standardisation, and a few hundred steps on one
    fixed batch of teacher states drive its distance to the teacher down."""
    teacher = BRDPN.load("default-mixed").physics.eval()
    student = make_student(teacher, StudentShape((32,), (32, 32)), seed=0)
    assert student.config.relation_encoder == (32,)
    assert student.config.scaler == teacher.config.scaler
    assert torch.equal(student.edge_norm.std, teacher.edge_norm.std)
    n_s = sum(p.numel() for p in student.parameters())
    assert n_s < 0.6 * sum(p.numel() for p in teacher.parameters())
    pool = _Pool(teacher, np.random.default_rng(1), size=2, frames=20)
    batch = pool.batch(2, 0.0, 0.0)
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        got, want = _outputs(teacher, student, batch)
        loss = torch.mean((got - want) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]


def test_a_student_with_a_smaller_cutoff_reads_fewer_edges_for_the_same_nodes() -> None:
    teacher = BRDPN.load("default-mixed").physics.eval()
    student = make_student(teacher, StudentShape((32,), (32, 32), cutoff=0.22), seed=0)
    assert student.config.cutoff == 0.22 < teacher.config.cutoff
    b = _Pool(teacher, np.random.default_rng(2), size=1, frames=20).batch(2, 0.0, 0.0)
    got, want = _outputs(teacher, student, b)
    assert got.shape == want.shape and torch.isfinite(got).all()
    n = b["pos"].shape[0]
    graph, nodes = prepare_nodes(
        b["pos"], b["disp"], b["hand"], b["d"], torch.full((n,), 0.1), b["r"], b["c"]
    )
    args = (graph, nodes["diameter"], nodes["is_hand"], nodes["pos"], nodes["disp"], nodes["rel"])
    e_teacher = physics_features(teacher, *args)[2].numel()
    e_student = physics_features(student, *args)[2].numel()
    assert 0 < e_student < e_teacher


def test_distil_checkpoints_resumes_and_packages_a_loadable_model(tmp_path: Path) -> None:
    out = tmp_path / "run"
    shape = StudentShape((32,), (32, 32))
    distil("default-mixed", out, budget_min=5, seed=0, shape=shape, max_steps=4, every=2)
    _, meta = checkpoint.load(out / "last")
    assert meta["step"] == 4
    path = distil("default-mixed", out, budget_min=5, seed=0, shape=shape, resume=True,
                  max_steps=6, every=2)  # fmt: skip
    _, meta = checkpoint.load(out / "last")
    assert meta["step"] == 6  # went on from 4
    with pytest.raises(ValueError, match="seed 0"):  # not another run's checkpoint
        distil("default-mixed", out, budget_min=5, seed=1, shape=shape, resume=True, max_steps=8)
    fast = BRDPN.load(path)
    teacher = BRDPN.load("default-mixed")
    assert fast.version == f"{teacher.version}-fast-e32-p32.32-c0.35"
    assert fast.meta["distilled_from"] == teacher.version
    assert "validation" not in fast.meta and "physics_training" not in fast.meta
    assert fast.meta["teacher_belief_validation"] == teacher.meta["validation"]["belief"]
    assert fast.meta["distill"]["steps_done"] == 6
    assert fast.physics.config.relation_encoder == (32,)
    # the belief net is the teacher's, unchanged
    for (k, a), (_, b) in zip(
        fast.belief_net.state_dict().items(), teacher.belief_net.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    traj = fast.rollout(
        np.array([[0.0, 0.0], [0.2, 0.0]]), np.zeros((2, 2)),
        np.linspace([-0.1, 0.0], [0.1, 0.0], 21)[None], np.array([0.1, 0.1]),
        np.eye(4)[np.zeros((1, 2, 2), dtype=int)],
    )  # fmt: skip
    assert traj.shape == (1, 20, 2, 2) and np.isfinite(traj).all()
