"""Evaluation metrics on literal arrays with hand-checked answers, and the rollout pooling
checked against the public ``BRDPN.rollout``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from brdpn import eval as ev
from brdpn.api import BRDPN
from brdpn.data import Record, TrajectorySet
from brdpn.joints import JointType


def test_euclidean_mean_and_rmse_on_a_literal_case() -> None:
    true = np.zeros((2, 2, 2))
    pred = np.array([[[3.0, 4.0], [0.0, 0.0]], [[6.0, 8.0], [0.0, 1.0]]])  # errors 5, 0, 10, 1
    err = ev.euclidean_errors(pred, true)
    np.testing.assert_allclose(err, [[5, 0], [10, 1]])
    assert ev.mean_euclidean(err) == pytest.approx(4.0)
    assert ev.rmse(err) == pytest.approx(np.sqrt((25 + 0 + 100 + 1) / 4))
    assert ev.rmse(err) > ev.mean_euclidean(err)  # RMSE >= mean, strictly when errors differ
    mask = np.array([[True, True], [False, False]])
    assert ev.mean_euclidean(err, mask) == pytest.approx(2.5)
    assert ev.rmse(err, mask) == pytest.approx(np.sqrt(12.5))
    assert np.isnan(ev.mean_euclidean(err, np.zeros_like(mask)))
    with pytest.raises(ValueError, match="mask"):
        ev.mean_euclidean(err, mask[0])
    with pytest.raises(ValueError):
        ev.euclidean_errors(pred, true[..., :1])


def test_ece_of_a_perfectly_calibrated_toy_is_zero() -> None:
    # 10 answers at confidence 0.9 of which 9 right, 4 at 0.75 of which 3 right
    conf = np.r_[np.full(10, 0.9), np.full(4, 0.75)]
    correct = np.r_[np.ones(9), 0, np.ones(3), 0].astype(bool)
    r = ev.expected_calibration_error(conf, correct, n_bins=10)
    assert r.ece == pytest.approx(0.0, abs=1e-12)
    assert r.count.sum() == 14 and r.count[8] == 10 and r.count[7] == 4
    np.testing.assert_allclose(r.accuracy[[7, 8]], [0.75, 0.9])
    assert np.isnan(r.accuracy[0])  # empty bin


def test_ece_of_miscalibrated_toys() -> None:
    # always sure, right half the time: ECE = |0.5 - 1|
    r = ev.expected_calibration_error(np.ones(4), np.array([1, 0, 1, 0], bool))
    assert r.ece == pytest.approx(0.5)
    assert r.count[-1] == 4  # confidence 1 falls into the last bin
    # half at 0.9 (calibrated), half at 0.6 but only 30 % right: 0.5 * |0.3 - 0.6|
    conf = np.r_[np.full(10, 0.9), np.full(10, 0.6)]
    correct = np.r_[np.ones(9), 0, np.ones(3), np.zeros(7)].astype(bool)
    assert ev.expected_calibration_error(conf, correct).ece == pytest.approx(0.15)
    with pytest.raises(ValueError, match="confidence"):
        ev.expected_calibration_error(np.array([1.2]), np.array([True]))


def test_pair_accuracy_counts_unordered_pairs() -> None:
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    b[0, 1] = b[1, 0] = [0.2, 0.8, 0, 0]  # fixed: right
    b[1, 2] = b[2, 1] = [0.6, 0.1, 0.3, 0]  # none: wrong (truth prismatic)
    jt = np.zeros((3, 3), int)
    jt[0, 1] = jt[1, 0] = JointType.FIXED
    jt[1, 2] = jt[2, 1] = JointType.PRISMATIC
    assert ev.pair_accuracy(b, jt) == (2, 3)  # (0,1) and (0,2) right, (1,2) wrong


def test_relation_choices() -> None:
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    b[0, 1] = b[1, 0] = [0.29, 0.71, 0, 0]
    b[0, 2] = b[2, 0] = [0.31, 0.69, 0, 0]
    fixed = ev.thresholded_relations(b, 2).argmax(-1)
    assert fixed[0, 1] == JointType.FIXED and fixed[0, 2] == JointType.NONE
    assert np.all(np.diag(fixed) == 0)
    m = np.zeros((3, 3, 4))
    m[..., 0] = 1.0
    m[0, 1] = m[1, 0] = [0.45, 0.1, 0.45, 0.0]  # p(none) < 0.5, prismatic 0.45 >= 0.4
    m[0, 2] = m[2, 0] = [0.5, 0.5, 0.0, 0.0]  # p(none) not < 0.5
    m[1, 2] = m[2, 1] = [0.3, 0.35, 0.0, 0.35]  # no joint class reaches 0.4
    mixed = ev.thresholded_relations(m, 4).argmax(-1)
    assert mixed[0, 1] == JointType.PRISMATIC
    assert mixed[0, 2] == JointType.NONE and mixed[1, 2] == JointType.NONE
    assert ev.most_likely_relations(m).argmax(-1)[1, 2] in (JointType.FIXED, JointType.REVOLUTE)
    # PropNet_f: surfaces 1 cm apart are fixed, 3 cm apart are not
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [0.0, 0.13]])
    d = np.array([0.1, 0.1, 0.1])
    f = ev.contact_fixed_relations(pos, d).argmax(-1)
    assert f[0, 1] == f[1, 0] == JointType.FIXED
    assert f[0, 2] == JointType.NONE and f[0, 0] == JointType.NONE
    assert np.all(ev.no_joint_relations(3).argmax(-1) == 0)


def test_observed_relations_use_the_truth_only_where_an_object_moved() -> None:
    # object 0 slides 2 cm over three frames, object 1 creeps 5 mm, object 2 stays put
    pos = np.zeros((3, 3, 2))
    pos[:, 0, 0] = [0.0, 0.01, 0.02]
    pos[:, 1, 1] = [0.0, 0.002, 0.005]
    pos[:, 2] = [0.3, 0.0]
    truth = np.array([[0, 1, 0], [1, 0, 3], [0, 3, 0]])  # 0-1 fixed, 1-2 revolute
    belief = np.full((3, 3, 4), 0.25)
    r = ev.observed_relations(belief, pos, truth)
    assert r.shape == (3, 3, 4)
    np.testing.assert_array_equal(r[0, 1], np.eye(4)[1])  # seen: object 0 moved
    np.testing.assert_array_equal(r[2, 0], np.eye(4)[0])
    np.testing.assert_array_equal(r[1, 2], belief[1, 2])  # neither moved 1 cm: the belief
    np.testing.assert_array_equal(r[2, 1], belief[2, 1])
    # a looser threshold counts the 5 mm creep, and the revolute joint shows
    loose = ev.observed_relations(belief, pos, truth, 0.004)
    np.testing.assert_array_equal(loose[1, 2], np.eye(4)[3])


def test_first_contact_frame() -> None:
    hand = np.stack([np.linspace(-0.5, 0.0, 11), np.zeros(11)], 1)  # 5 cm per frame
    pos = np.zeros((11, 1, 2))
    # surfaces touch when the centre distance is (0.1 + 0.1) / 2 = 0.1 m: frame 8
    assert ev.first_contact_frame(pos, hand, np.array([0.1]), 0.1, tol=0.0) == 8
    assert ev.first_contact_frame(pos + 5.0, hand, np.array([0.1]), 0.1) == 10  # never: last


def test_belief_metrics_on_literal_beliefs() -> None:
    # one 2-object trajectory of 4 frames, jointed; the belief turns right at frame 2
    rec = Record(np.array([0.1, 0.1]), np.zeros((4, 2, 2)), np.zeros((4, 2)),
                 np.array([[0, 1], [1, 0]]))  # fmt: skip
    data = TrajectorySet.from_trajectories([rec])
    b = np.zeros((4, 2, 2, 4))
    b[..., 0] = 1.0
    b[2:, 0, 1] = b[2:, 1, 0] = [0.1, 0.9, 0, 0]
    r = ev.belief_metrics([b], data, contact=np.array([1]), pre_contact=1)
    np.testing.assert_allclose(r.accuracy_vs_frame, [0, 0, 1, 1])
    assert r.at_contact == 0.0 and r.final == 1.0 and r.pairs == 1
    # paper style: ordered pairs incl. the hand: (0,1), (1,0) + 4 hand pairs counted right
    assert r.paper_style == pytest.approx((4 / 6, 6 / 6))  # wrong at contact (frame 1)
    np.testing.assert_array_equal(r.offsets, np.arange(5) - 1)
    np.testing.assert_allclose(r.accuracy_vs_contact[:4], [0, 0, 1, 1])  # offsets -1..2
    # frames 1..3 from contact: conf 1 wrong, 0.9 right, 0.9 right
    assert r.reliability.ece == pytest.approx((1 / 3) * 1.0 + (2 / 3) * 0.1)


def test_rigid_closure_and_the_rigid_equivalent_accuracy() -> None:
    F, P, R = int(JointType.FIXED), int(JointType.PRISMATIC), int(JointType.REVOLUTE)

    def sym(n: int, pairs: dict[tuple[int, int], int]) -> np.ndarray:
        lab = np.zeros((n, n), dtype=np.int64)
        for (i, j), c in pairs.items():
            lab[i, j] = lab[j, i] = c
        return lab

    # 0-1-2 a fixed chain (0-2 ambiguous), 3-4 revolute, 2-3 prismatic: only fixed links close
    truth = sym(5, {(0, 1): F, (1, 2): F, (3, 4): R, (2, 3): P})
    closed = ev.rigid_closure(truth)
    assert closed[0, 2] == closed[2, 0] == F
    assert closed[2, 3] == P and closed[3, 4] == R and closed[1, 3] == 0 and closed[0, 4] == 0
    np.testing.assert_array_equal(closed, closed.T)
    np.testing.assert_array_equal(ev.rigid_closure(closed), closed)  # idempotent
    np.testing.assert_array_equal(ev.rigid_closure(np.zeros((3, 3), int)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="labels"):
        ev.rigid_closure(np.zeros((2, 3), int))

    # beliefs: the net says 0-2 fixed (ambiguous, right up to rigidity), misses nothing else
    rec = Record(np.full(5, 0.1), np.zeros((3, 5, 2)), np.zeros((3, 2)), truth)
    data = TrajectorySet.from_trajectories([rec])

    def belief(labels: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.eye(4)[labels], (3, 5, 5, 4)).copy()

    said = truth.copy()
    said[0, 2] = said[2, 0] = F
    r = ev.belief_metrics([belief(said)], data, contact=np.array([0]), pre_contact=0)
    assert r.final == pytest.approx(9 / 10) and r.final_rigid == 1.0 and r.rigid_ambiguous == 1
    said[3, 4] = said[4, 3] = F  # revolute in truth: wrong in both; 2-3 keeps clusters apart
    r = ev.belief_metrics([belief(said)], data, contact=np.array([0]), pre_contact=0)
    assert r.final == pytest.approx(8 / 10) and r.final_rigid == pytest.approx(9 / 10)
    said[2, 3] = said[3, 2] = F  # now every object is one predicted rigid cluster
    r = ev.belief_metrics([belief(said)], data, contact=np.array([0]), pre_contact=0)
    # closed prediction: all 10 pairs fixed; closed truth has 3 fixed (0-1, 1-2, 0-2)
    assert r.final_rigid == pytest.approx(3 / 10)


def test_pool_stats_equals_pooled_entries() -> None:
    a = ev.ErrorStats(2.0, 3.0, 10.0, 1, n_entries=4, n_motion=2)
    b = ev.ErrorStats(5.0, 5.0, 20.0, 1, n_entries=1, n_motion=2)
    p = ev.pool_stats([a, b])
    assert p.mean_cm == pytest.approx((2 * 4 + 5) / 5)
    assert p.rmse_cm == pytest.approx(np.sqrt((9 * 4 + 25) / 5))
    assert p.motion_cm == pytest.approx(15.0) and p.n_rows == 2
    assert p.normalised == pytest.approx(p.mean_cm / 15.0)


def _two_scenes() -> TrajectorySet:
    """Two literal pushes with different object counts and lengths (padding exercised)."""
    rng = np.random.default_rng(3)
    recs = []
    for n, T in ((3, 14), (2, 10)):
        t = np.arange(T)[:, None, None]
        start = np.stack([0.12 * np.arange(n), np.zeros(n)], 1)
        pos = start[None] + t * np.array([0.008, 0.0]) * (np.arange(n)[None, :, None] < 2)
        pos = pos + rng.normal(0, 1e-3, pos.shape)
        hand = np.stack([-0.11 + 0.01 * np.arange(T), np.zeros(T)], 1)
        jt = np.zeros((n, n), int)
        jt[0, 1] = jt[1, 0] = JointType.FIXED
        recs.append(Record(np.full(n, 0.1), pos, hand, jt))
    return TrajectorySet.from_trajectories(recs)


def test_batched_rollouts_match_the_public_api() -> None:
    torch.set_num_threads(1)
    model = BRDPN.untrained("mixed", seed=1)
    data = _two_scenes()
    rows = []
    for m in range(2):
        n, L = int(data.counts[m]), int(data.lengths[m])
        gt = ev.true_relations(data.joint_type[m, :n, :n])
        rows.append(ev.RolloutRow(m, 3, L - 4, gt, ("gt", m)))
        rows.append(ev.RolloutRow(m, 3, L - 4, gt, ("twin", m)))  # identical: rolled out once
    stats, kept = ev.run_rollouts(model, data, rows, keep={("gt", 0, 0), ("gt", 1, 1)})
    for m in range(2):
        n, L = int(data.counts[m]), int(data.lengths[m])
        pos = data.pos[m, :L, :n]
        vel0 = (pos[3] - pos[2]) / model.frame_dt
        rel = ev.true_relations(data.joint_type[m, :n, :n])[None]
        ref = model.rollout(pos[3], vel0, data.hand[m, 3:L][None], data.diameters[m, :n], rel)[0]
        np.testing.assert_allclose(kept[("gt", m, m)], ref, atol=1e-5)
        e = ev.euclidean_errors(ref, pos[4:L])
        s = stats[("gt", m)]
        assert s.mean_cm == pytest.approx(100 * e.mean(), rel=1e-4)
        assert s.rmse_cm == pytest.approx(100 * np.sqrt((e**2).mean()), rel=1e-4)
        motion = np.linalg.norm(pos[L - 1] - pos[3], axis=-1).mean()
        assert s.motion_cm == pytest.approx(100 * motion)
        twin = stats[("twin", m)]
        assert (twin.mean_cm, twin.rmse_cm, twin.n_entries) == (s.mean_cm, s.rmse_cm, s.n_entries)
        assert s.per_step_cm.shape == (L - 4,)
    final, _ = ev.run_rollouts(model, data, rows[:1], final_only=True)
    assert final[("gt", 0)].n_entries == int(data.counts[0])  # one frame x n objects


def test_belief_trace_with_a_stride_reads_the_same_beliefs() -> None:
    torch.set_num_threads(1)
    model = BRDPN.untrained("mixed", seed=2)
    data = _two_scenes()
    full = ev.belief_trace(model, data, 0)
    strided = ev.belief_trace(model, data, 0, stride=3, anchor=1, needed=(6,))
    read = np.isfinite(strided[:, 0, 0, 0])
    np.testing.assert_array_equal(np.nonzero(read)[0], [1, 4, 6, 7, 10, 13])
    np.testing.assert_allclose(strided[read], full[read], atol=1e-5)
    assert np.all(np.isfinite(full))
    contact = np.array([1])
    a = ev.belief_metrics([full], data.subset(np.array([0])), contact)
    b = ev.belief_metrics([strided], data.subset(np.array([0])), contact)
    assert a.final == b.final and a.at_contact == b.at_contact
    assert b.reliability.count.sum() == 3 * read[1:].sum()  # 3 pairs x frames read


def test_fixed_model_refuses_mixed_relations_and_data() -> None:
    model = BRDPN.untrained("fixed", seed=0)
    data = _two_scenes()
    bad = ev.true_relations(np.array([[0, 2, 0], [2, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="classes beyond"):
        ev.run_rollouts(model, data, [ev.RolloutRow(0, 1, 3, bad, ("x",))])
    rec = Record(np.full(2, 0.1), np.zeros((5, 2, 2)), np.zeros((5, 2)), np.array([[0, 3], [3, 0]]))
    with pytest.raises(ValueError, match="joint class"):
        ev.evaluate_set(model, TrajectorySet.from_trajectories([rec]), ev.PROTOCOLS["dense"])
    with pytest.raises(ValueError, match="horizon"):
        ev.Protocol("sparse", 0)


def test_baselines_run_by_their_paper_names() -> None:
    """The paper's names (PropNet_gt, PropNet_f, PropNet_n, 1-step BRDPN) select the same
    relations as the ids; an unknown name is refused."""
    model = BRDPN.untrained("fixed", seed=0)
    data = _two_scenes()
    belief = np.full((3, 3, 4), 0.0)
    belief[..., 0] = 1.0
    names = ("PropNet_gt", "propnet-f", "PROPNET N", "1-step BRDPN", "brdpn_1step")
    by_name = ev.variant_relations(model, data, 0, 2, belief, names)
    assert set(by_name) == {"propnet_gt", "propnet_f", "propnet_n", "brdpn_1step"}
    by_id = ev.variant_relations(model, data, 0, 2, belief, tuple(by_name))
    for v in by_id:
        np.testing.assert_array_equal(by_name[v], by_id[v])
    with pytest.raises(ValueError, match="unknown variant"):
        ev.variant_id("PropNet_x")
