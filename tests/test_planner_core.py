"""The planner's pure core: hypotheses, costs, information gain, candidates, the optimiser.

Small literal cases with hand-checked answers; the toy quasi-static push model
(planner.toy) stands in for the physics where the optimiser needs a known answer.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from planner import candidates as cand
from planner.api import Goal, GroupTarget, ObjectTarget, PlanMode, Region
from planner.config import OptimiserConfig, PushSpace, ScoreConfig
from planner.hypotheses import pair_entropy, relevant_classes, relevant_entropy, sample_hypotheses
from planner.optimizer import minimise
from planner.scoring import (
    coverage_gain,
    goal_arrays,
    info_gain,
    pair_info_gain,
    relevant_info_gain,
    risk,
    task_cost,
)
from planner.toy import components, toy_dynamics


def _belief(N: int, uncertain: dict[tuple[int, int], list[float]]) -> np.ndarray:
    b = np.zeros((N, N, 4))
    b[..., 0] = 1.0
    for (i, j), p in uncertain.items():
        b[i, j] = b[j, i] = p
    return b


# --------------------------------------------------------------------------- hypotheses


def test_certain_belief_gives_one_hypothesis_of_weight_one() -> None:
    b = _belief(4, {(0, 1): [0.0, 1.0, 0.0, 0.0]})
    hyps, w = sample_hypotheses(b, 16, np.random.default_rng(0))
    assert hyps.shape == (1, 4, 4) and w.tolist() == [1.0]
    assert hyps[0, 0, 1] == hyps[0, 1, 0] == 1 and hyps[0].sum() == 2


def test_hypotheses_are_seeded_distinct_symmetric_and_most_likely_first() -> None:
    b = _belief(
        4, {(0, 1): [0.6, 0.4, 0, 0], (2, 3): [0.3, 0.0, 0.0, 0.7], (1, 2): [0.5, 0.5, 0, 0]}
    )
    h1, w1 = sample_hypotheses(b, 12, np.random.default_rng(3))
    h2, w2 = sample_hypotheses(b, 12, np.random.default_rng(3))
    np.testing.assert_array_equal(h1, h2)
    np.testing.assert_array_equal(w1, w2)
    assert len(np.unique(h1.reshape(len(h1), -1), axis=0)) == len(h1)
    np.testing.assert_array_equal(h1, h1.transpose(0, 2, 1))
    assert (np.diagonal(h1, axis1=1, axis2=2) == 0).all()
    assert h1[0, 0, 1] == 0 and h1[0, 2, 3] == 3  # argmax per pair (the 0.5/0.5 tie: class 0)
    assert abs(w1.sum() - 1) < 1e-12
    # weight is the product of pair probabilities, normalised: check one ratio by hand
    p = [np.prod([b[i, j, h[i, j]] for i, j in ((0, 1), (2, 3), (1, 2))]) for h in h1]
    np.testing.assert_allclose(w1 / w1[0], np.asarray(p) / p[0])


def test_few_open_pairs_are_enumerated_with_exact_weights() -> None:
    b = _belief(3, {(0, 1): [0.7, 0.3, 0, 0], (1, 2): [0.0, 0.0, 0.2, 0.8]})
    hyps, w = sample_hypotheses(b, 4, np.random.default_rng(0))
    assert len(w) == 4
    np.testing.assert_allclose(w, [0.7 * 0.8, 0.3 * 0.8, 0.7 * 0.2, 0.3 * 0.2])
    assert [(h[0, 1], h[1, 2]) for h in hyps] == [(0, 3), (1, 3), (0, 2), (1, 2)]


def test_a_wide_belief_is_sampled_with_count_weights_not_collapsed_on_its_mode() -> None:
    N = 6
    b = np.broadcast_to(np.array([0.85, 0.05, 0.05, 0.05]), (N, N, 4)).copy()
    b[np.arange(N), np.arange(N)] = [1.0, 0, 0, 0]
    _, w = sample_hypotheses(b, 8, np.random.default_rng(1))
    assert abs(w.sum() - 1) < 1e-12
    np.testing.assert_allclose(w * 8, np.round(w * 8))  # counts out of 8 draws
    assert w.max() < 0.5  # the mode's product probability (0.85^15 = 0.09) does not rule
    assert (np.diff(w) <= 0).all()  # most frequent first


def test_relevant_entropy_only_counts_pairs_touching_goal_objects() -> None:
    b = _belief(4, {(2, 3): [0.5, 0.5, 0, 0]})
    assert relevant_entropy(b, (0,)) == 0.0
    assert relevant_entropy(b, (3,)) == pytest.approx(np.log(2))
    assert pair_entropy(b)[2, 3] == pytest.approx(np.log(2))


# --------------------------------------------------------------------------- costs


def test_task_cost_terms_by_hand() -> None:
    # one hypothesis, one candidate, two frames, three objects
    traj = np.zeros((1, 1, 2, 3, 2))
    traj[0, 0, 0] = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    traj[0, 0, 1] = [[0.1, 0.0], [1.0, 0.5], [2.0, 0.03]]
    hand = np.zeros((1, 2, 2))
    goal = Goal(
        targets=(ObjectTarget(0, (0.3, 0.0), 0.05),),  # 0.2 away, tolerance 0.05 -> 0.15
        groups=(GroupTarget((1,), Region((0.9, -0.1), (1.1, 0.2))),),  # 0.3 above the box
        still=(2,),  # moved 0.03, tolerance 0.01 -> 0.02 * still_weight
        still_tolerance=0.01,
    )
    cfg = ScoreConfig(effort_weight=0.5, still_weight=10.0, centre_weight=0.0)
    cost, met = task_cost(traj, hand, np.array([0.2]), goal_arrays(goal), cfg)
    assert cost.shape == (1, 1)
    assert cost[0, 0] == pytest.approx(0.15 + 0.3 + 10 * 0.02 + 0.5 * 0.2)
    assert not met[0, 0]
    traj[0, 0, 1] = [[0.29, 0.0], [1.0, 0.1], [2.0, 0.005]]
    cost, met = task_cost(traj, hand, np.array([0.0]), goal_arrays(goal), cfg)
    assert cost[0, 0] == pytest.approx(0.0) and met[0, 0]
    # the centre term: 0.01 inside the tolerance costs 0.2 * 0.01; outside, the whole
    # tolerance (0.05) at that rate plus the distance beyond it
    centred = replace(cfg, centre_weight=0.2)
    cost, met = task_cost(traj, hand, np.array([0.0]), goal_arrays(goal), centred)
    assert cost[0, 0] == pytest.approx(0.2 * 0.01) and met[0, 0]
    traj[0, 0, 1, 0] = [0.0, 0.0]  # 0.3 away: 0.25 beyond the tolerance
    cost, met = task_cost(traj, hand, np.array([0.0]), goal_arrays(goal), centred)
    assert cost[0, 0] == pytest.approx(0.25 + 0.2 * 0.05) and not met[0, 0]


def test_keep_out_penalises_objects_and_the_pusher() -> None:
    traj = np.zeros((1, 2, 3, 1, 2))
    traj[0, 1, 1] = [0.5, 0.5]  # candidate 1: the object passes through the box centre
    hand = np.full((2, 3, 2), -1.0)
    hand[0, 2] = [0.45, 0.5]  # candidate 0: the pusher enters the box by 0.05
    goal = goal_arrays(Goal(keep_out=(Region((0.4, 0.4), (0.6, 0.6)),)))
    cost, met = task_cost(traj, hand, np.zeros(2), goal, ScoreConfig(keep_out_weight=1.0))
    np.testing.assert_allclose(cost[0], [0.05, 0.1])
    assert not met.any()


def test_risk_is_weighted_mean_plus_spread() -> None:
    cost = np.array([[1.0, 2.0], [3.0, 2.0]])
    mean, std, score = risk(cost, np.array([0.5, 0.5]), aversion=2.0)
    np.testing.assert_allclose(mean, [2.0, 2.0])
    np.testing.assert_allclose(std, [1.0, 0.0])
    np.testing.assert_allclose(score, [4.0, 2.0])


# --------------------------------------------------------------------------- information gain


def test_info_gain_is_zero_for_one_or_identical_hypotheses() -> None:
    rng = np.random.default_rng(0)
    one = rng.normal(size=(1, 5, 6, 3, 2))
    assert (info_gain(one, np.ones(1), 0.01, 4) == 0).all()
    same = np.repeat(one, 3, axis=0)
    assert np.abs(info_gain(same, np.full(3, 1 / 3), 0.01, 4)).max() < 1e-12


def test_info_gain_reaches_the_hypothesis_entropy_when_outcomes_separate() -> None:
    traj = np.zeros((2, 1, 3, 1, 2))
    traj[1, 0, 1:, 0, 0] = 0.5  # 50 sigma apart
    w = np.array([0.3, 0.7])
    gain = info_gain(traj, w, sigma=0.01, n_frames=2)
    assert gain[0] == pytest.approx(-(w * np.log(w)).sum(), rel=1e-6)


def test_coverage_gain_counts_the_entropy_of_the_pairs_a_push_moves() -> None:
    """Three objects; candidate 0 moves object 0 under both hypotheses and object 1 under
    the first only (weight 0.25); candidate 1 moves nothing within its 2-frame horizon."""
    H01, H02, H12 = 0.5, 0.25, 1.0
    ent = np.array([[0.0, H01, H02], [H01, 0.0, H12], [H02, H12, 0.0]])
    traj = np.zeros((2, 2, 4, 3, 2))
    traj[:, 0, 2:, 0, 0] = 0.05  # object 0 moves 5 cm, both hypotheses
    traj[0, 0, 3:, 1, 1] = 0.02  # object 1 moves 2 cm under hypothesis 0 only
    traj[:, 1, 3:, 2, 0] = 0.05  # candidate 1: object 2 moves, but after its horizon
    w = np.array([0.25, 0.75])
    gain = coverage_gain(traj, w, ent, move=0.01, lengths=np.array([4, 3]))
    assert gain[0] == pytest.approx(H01 + H02 + 0.25 * H12)  # 0-1 and 0-2 seen; 1-2 if h0
    assert gain[1] == 0.0
    assert coverage_gain(traj, w, ent, move=0.01)[1] == pytest.approx(H02 + H12)  # whole T
    assert coverage_gain(traj, w, ent, move=0.06).max() == 0.0  # nothing moved 6 cm
    assert coverage_gain(traj, w, np.zeros((3, 3)), 0.01).max() == 0.0  # a certain belief
    # relative: objects 0 and 1 carried together 5 cm show nothing of their joint
    block = np.zeros((1, 1, 3, 3, 2))
    block[0, 0, 1:, :2, 0] = 0.05
    one = np.ones(1)
    assert coverage_gain(block, one, ent, 0.01)[0] == pytest.approx(H01 + H02 + H12)
    assert coverage_gain(block, one, ent, 0.01, relative=True)[0] == pytest.approx(H02 + H12)


def test_explore_objective_adds_the_weighted_coverage() -> None:
    from planner.shell import DEFAULT_CONFIG, _Objective

    ent = np.full((3, 3), 0.6) - 0.6 * np.eye(3)
    traj = np.zeros((1, 2, 3, 3, 2))
    traj[0, 0, 1:, 0, 0] = 0.05  # only candidate 0 moves anything: one hypothesis, IG 0
    hand = np.zeros((2, 3, 2))
    frames, length, w = np.array([3, 3]), np.array([0.1, 0.1]), np.ones(1)
    cfg = replace(DEFAULT_CONFIG, score=replace(DEFAULT_CONFIG.score, coverage_weight=2.0))
    v = _Objective(PlanMode.EXPLORE, None, cfg, 0.5, None, ent)(traj, hand, length, w, frames)
    np.testing.assert_allclose(v["coverage"], [1.2, 0.0])
    assert v["score"][0] == pytest.approx(v["score"][1] - 2.0 * 1.2)
    none = replace(DEFAULT_CONFIG, score=replace(DEFAULT_CONFIG.score, coverage_weight=0.0))
    off = _Objective(PlanMode.EXPLORE, None, none, 0.5, None, ent)
    assert off(traj, hand, length, w, frames)["score"][0] == pytest.approx(v["score"][1])
    # task and auto scores never see it; a "still" object's pairs do not count
    for mode in (PlanMode.TASK, PlanMode.AUTO):
        with_ent = _Objective(mode, None, cfg, 0.5, None, ent)(traj, hand, length, w, frames)
        plain = _Objective(mode, None, cfg, 0.5)(traj, hand, length, w, frames)
        np.testing.assert_array_equal(with_ent["score"], plain["score"])
    still = _Objective(PlanMode.EXPLORE, Goal(still=(0,)), cfg, 0.5, None, ent)
    assert still(traj, hand, length, w, frames)["coverage"][0] == 0.0


def test_pair_info_gain_counts_each_pair_by_the_motion_of_its_own_objects() -> None:
    """Four objects, two hypotheses that differ in the pairs 0-1 and 2-3. Candidate 0 moves
    object 1 only under hypothesis 1 (so it tells 0-1) and leaves 2 and 3 at rest (so it
    tells nothing about 2-3, although the whole scene's outcome separates the hypotheses);
    candidate 1 moves nothing."""
    hyps = np.zeros((2, 4, 4), dtype=int)
    hyps[1, 0, 1] = hyps[1, 1, 0] = 1
    hyps[1, 2, 3] = hyps[1, 3, 2] = 3
    traj = np.zeros((2, 2, 4, 4, 2))
    traj[1, 0, 1:, 1, 0] = 0.05
    w = np.array([0.5, 0.5])
    gain = pair_info_gain(traj, w, hyps, 0.01, 3)
    assert gain[0] == pytest.approx(np.log(2), rel=1e-3)  # 0-1 told, 2-3 not
    assert gain[1] == 0.0
    assert info_gain(traj, w, 0.01, 3)[0] == pytest.approx(np.log(2), rel=1e-3)
    same = np.zeros_like(hyps)  # the hypotheses agree on every pair: nothing to tell
    assert pair_info_gain(traj, w, same, 0.01, 3).max() == 0.0
    assert pair_info_gain(traj[:1], w[:1] * 2, hyps[:1], 0.01, 3).max() == 0.0
    # any outcomes: the sum over pairs of relevant_info_gain on the pair's own objects
    rng = np.random.default_rng(0)
    traj = rng.normal(size=(5, 3, 6, 4, 2)) * 0.02
    w = rng.dirichlet(np.ones(5))
    hyps = np.triu(rng.integers(0, 4, size=(5, 4, 4)), 1)
    hyps = hyps + hyps.transpose(0, 2, 1)
    frames = np.array([6, 4, 2])
    motion = traj - traj[:, :, :1]  # each hypothesis from its own start (later pushes)
    ref = sum(
        relevant_info_gain(motion[..., [i, j], :], w, hyps[:, i, j], 0.01, 3, frames)
        for i in range(4)
        for j in range(i + 1, 4)
    )
    np.testing.assert_allclose(pair_info_gain(traj, w, hyps, 0.01, 3, frames), ref, rtol=1e-9)
    skip = (1,)  # object 1 "still": its pairs do not count
    ref_skip = sum(
        relevant_info_gain(motion[..., [i, j], :], w, hyps[:, i, j], 0.01, 3, frames)
        for i in range(4)
        for j in range(i + 1, 4)
        if 1 not in (i, j)
    )
    np.testing.assert_allclose(pair_info_gain(traj, w, hyps, 0.01, 3, frames, skip), ref_skip)
    # a later push: the hypotheses start from different predicted places and stay there
    rest = np.zeros((2, 1, 4, 4, 2))
    rest[1, :, :, 0] = 0.05
    two = np.zeros((2, 4, 4), dtype=int)
    two[1, 0, 1] = two[1, 1, 0] = 1
    assert pair_info_gain(rest, np.array([0.5, 0.5]), two, 0.01, 3)[0] == 0.0


def test_explore_objective_adds_the_weighted_pair_information() -> None:
    from planner.shell import DEFAULT_CONFIG, _Objective

    hyps = np.zeros((2, 3, 3), dtype=int)
    hyps[1, 0, 1] = hyps[1, 1, 0] = 1  # the hypotheses differ in the pair 0-1 only
    traj = np.zeros((2, 2, 3, 3, 2))
    traj[1, 0, 1:, 1, 0] = 0.5  # candidate 0 moves object 1 under hypothesis 1 only
    traj[:, 1, 1:, 2, 0] = 0.5  # candidate 1 moves object 2 alike under both
    hand = np.zeros((2, 3, 2))
    frames, length, w = np.array([3, 3]), np.array([0.1, 0.1]), np.array([0.5, 0.5])
    cfg = replace(DEFAULT_CONFIG, score=replace(DEFAULT_CONFIG.score, pair_info_weight=2.0,
                                                coverage_weight=0.0))  # fmt: skip
    v = _Objective(PlanMode.EXPLORE, None, cfg, 0.5, None, None, hyps)(traj, hand, length, w,
                                                                      frames)  # fmt: skip
    np.testing.assert_allclose(v["pair_info"], [np.log(2), 0.0], atol=1e-9)
    assert v["score"][0] == pytest.approx(v["score"][1] - (1.0 + 2.0) * np.log(2))  # + info
    for mode in (PlanMode.TASK, PlanMode.AUTO):  # task and auto scores never see it
        with_h = _Objective(mode, None, cfg, 0.5, None, None, hyps)(traj, hand, length, w,
                                                                    frames)  # fmt: skip
        plain = _Objective(mode, None, cfg, 0.5)(traj, hand, length, w, frames)
        np.testing.assert_array_equal(with_h["score"], plain["score"])
        assert with_h["pair_info"].max() == 0.0
    still = _Objective(PlanMode.EXPLORE, Goal(still=(1,)), cfg, 0.5, None, None, hyps)
    sv = still(traj, hand, length, w, frames)
    assert sv["pair_info"][0] == 0.0  # 0-1 touches 1
    assert sv["info"][0] == 0.0  # only object 1 told the hypotheses apart
    # object 1 moves 0.5 m under hypothesis 1: 0.49 m beyond its tolerance, at 10 per metre
    # in the constraint cost (risk-aware), then explore_constraint_weight (10) x its mean
    excess = 0.5 - Goal().still_tolerance
    c = np.array([0.0, 10.0 * excess]) + DEFAULT_CONFIG.score.effort_weight * 0.1
    risky = (w * c).sum() + 0.5 * np.sqrt((w * (c - (w * c).sum()) ** 2).sum())
    broken = 10.0 * excess * 0.5
    assert sv["score"][0] == pytest.approx(risky + 10.0 * broken)
    # without keep-out or still objects the score has no such term: bit-identical
    plain = _Objective(PlanMode.EXPLORE, None, cfg, 0.5, None, None, hyps)(traj, hand, length,
                                                                          w, frames)  # fmt: skip
    assert plain["score"][1] == -(plain["info"][1] + 2.0 * plain["pair_info"][1]) + (
        DEFAULT_CONFIG.score.effort_weight * 0.1
    )


def test_relevant_classes_group_hypotheses_that_agree_on_the_goals_pairs() -> None:
    hyps = np.zeros((4, 3, 3), dtype=int)
    hyps[1, 1, 2] = hyps[1, 2, 1] = 1  # differs from 0 only on the pair 1-2
    hyps[2, 0, 1] = hyps[2, 1, 0] = 2  # differs on 0-1
    hyps[3] = hyps[2]
    hyps[3, 1, 2] = hyps[3, 2, 1] = 1
    np.testing.assert_array_equal(relevant_classes(hyps, (0,)), [0, 0, 1, 1])
    np.testing.assert_array_equal(relevant_classes(hyps, None), [0, 1, 2, 3])
    np.testing.assert_array_equal(relevant_classes(hyps, (2,)), [0, 1, 0, 1])


def test_relevant_info_gain_counts_only_what_tells_the_classes_apart() -> None:
    """Four hypotheses, every outcome separated: the whole entropy (log 4) about which
    hypothesis holds, but only log 2 about which of two classes; one class: nothing."""
    traj = np.zeros((4, 1, 3, 1, 2))
    traj[:, 0, 1:, 0, 0] = np.array([0.0, 0.5, 1.0, 1.5])[:, None]
    w = np.full(4, 0.25)
    full = info_gain(traj, w, 0.01, 2)
    assert full[0] == pytest.approx(np.log(4), rel=1e-6)
    assert relevant_info_gain(traj, w, np.array([0, 0, 1, 1]), 0.01, 2)[0] == pytest.approx(
        np.log(2), rel=1e-6
    )
    np.testing.assert_allclose(relevant_info_gain(traj, w, np.arange(4), 0.01, 2), full)
    assert relevant_info_gain(traj, w, np.zeros(4, dtype=int), 0.01, 2)[0] == pytest.approx(0.0)
    # a push that separates only the hypotheses inside each class tells nothing relevant
    inside = np.zeros_like(traj)
    inside[[1, 3], 0, 1:, 0, 0] = 0.5
    assert relevant_info_gain(inside, w, np.array([0, 0, 1, 1]), 0.01, 2)[0] < 1e-9
    assert info_gain(inside, w, 0.01, 2)[0] == pytest.approx(np.log(2), rel=1e-6)


def test_two_object_literal_case_separating_push_is_most_informative() -> None:
    """A and B touch; fixed or not, 50/50. Pushing A sideways, away from B's line, tells
    (B follows or stays): the gain is the full log 2. Pushes that touch nothing tell
    nothing, and once the belief is certain no push tells anything."""
    pos = np.array([[0.0, 0.0], [0.1, 0.0]])  # diameters 0.1: touching
    d = np.array([0.1, 0.1])
    belief = _belief(2, {(0, 1): [0.5, 0.5, 0.0, 0.0]})
    hyps, w = sample_hypotheses(belief, 8, np.random.default_rng(0))
    assert len(w) == 2 and w == pytest.approx([0.5, 0.5])
    dyn = toy_dynamics(d, 0.1)
    T = 20
    s = np.linspace(0, 0.15, T + 1)[:, None]
    away = np.array([-0.1, 0.0]) + s * [-1.0, 0.0]  # starts at A's left, moves left: no contact
    separate = np.array([-0.11, 0.0]) + s * [0.0, 0.0]  # does not move
    graze = np.array([-0.3, 0.0]) + s * [1.0, 0.0]  # stops 5 cm short of A
    side = np.array([0.0, -0.11]) + s * [0.0, 1.0]  # pushes A up, away from B's line
    hand = np.stack([away, separate, graze, side])
    traj = dyn(np.repeat(pos[None], len(w), 0), np.zeros((len(w), 2, 2)), hand, hyps)
    gain = info_gain(traj, w, sigma=0.01, n_frames=4)
    np.testing.assert_allclose(gain[:3], 0.0, atol=1e-9)
    assert gain[3] == pytest.approx(np.log(2), rel=1e-3)  # B follows A up, or stays
    assert gain[3] == gain.max()
    certain = sample_hypotheses(_belief(2, {(0, 1): [0, 1, 0, 0]}), 8, np.random.default_rng(0))
    traj_c = dyn(pos[None], np.zeros((1, 2, 2)), hand, certain[0])
    assert (info_gain(traj_c, certain[1], 0.01, 4) == 0).all()


def test_toy_components_are_the_transitive_closure() -> None:
    hyp = np.zeros((1, 4, 4), dtype=int)
    hyp[0, 0, 1] = hyp[0, 1, 0] = 1
    hyp[0, 1, 2] = hyp[0, 2, 1] = 3
    same = components(hyp)[0]
    assert same[0, 2] and same[2, 0] and not same[0, 3] and same[3, 3]


# --------------------------------------------------------------------------- candidates


def _layout() -> cand.Layout:
    return cand.Layout(
        centres=np.array([[0.0, 0.0], [0.3, 0.0]]),
        radii=np.array([0.05, 0.05]),
        hand_radius=0.05,
        focus=np.array([1.0, 0.0]),
        targets=np.array([[0.0, 0.2], [np.nan, np.nan]]),
        base_xy=(0.0, -0.75),
    )


def test_straight_push_path_and_timing_by_hand() -> None:
    space = PushSpace(n_via=2)
    U = np.array([[0.0, -0.11, np.pi / 2, 0.2, 0.0, 0.0]])
    poly = cand.polylines(U)
    np.testing.assert_allclose(poly[0, -1], [0.0, 0.09], atol=1e-12)
    paths, length = cand.contact_paths(U, space)
    assert paths.shape == (1, space.path_points, 2) and length[0] == pytest.approx(0.2)
    hand, frames = cand.hand_frames(paths, length, 0.2, space, 0.05)
    assert frames.tolist() == [hand.shape[1]]
    np.testing.assert_allclose(hand[0, 0], [0.0, -0.11], atol=1e-12)
    np.testing.assert_allclose(hand[0, -1], [0.0, 0.09], atol=1e-9)
    step = np.linalg.norm(np.diff(hand[0], axis=0), axis=-1)
    assert step.max() <= 0.2 * 0.05 + 1e-9  # never faster than the push speed
    assert (step[-space.settle_frames :] == 0).all()  # the pusher rests at the end


def test_bent_push_keeps_its_ends_and_is_longer() -> None:
    space = PushSpace(n_via=2)
    U = np.array([[0.0, 0.0, 0.0, 0.2, 0.04, -0.04]])
    paths, length = cand.contact_paths(U, space)
    np.testing.assert_allclose(paths[0, 0], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(paths[0, -1], [0.2, 0.0], atol=1e-12)
    assert length[0] > 0.2
    assert paths[0, :, 1].max() > 0.01 and paths[0, :, 1].min() < -0.01  # a zig-zag


def test_feasibility_reasons() -> None:
    space = PushSpace()
    lay = _layout()
    U = np.array(
        [
            [0.0, -0.11, np.pi / 2, 0.1, 0, 0],  # fine
            [0.0, 0.0, 0.0, 0.1, 0, 0],  # starts inside object 0
            [0.9, 0.0, 0.0, 0.1, 0, 0],  # off the table
            [0.0, -0.44, 0.0, 0.04, 0, 0],  # too close to the base
        ]
    )
    reason = cand.feasible(cand.contact_paths(U, space)[0], lay, space)
    assert [cand.REASONS[r] for r in reason] == [
        "ok",
        "start_in_object",
        "off_table",
        "out_of_reach",
    ]


def test_a_push_whose_pusher_disc_comes_near_a_keep_out_box_is_infeasible() -> None:
    """The pusher (radius 5 cm) goes up x = 0 from y = -0.11 to -0.01. A box whose nearest
    side is 5.5 cm from the path is within the disc plus the 1 cm margin; at 6.5 cm it is
    not. A box crossed by the path between two samples is caught too."""
    space = PushSpace()
    U = np.array([[0.0, -0.11, np.pi / 2, 0.1, 0, 0]])
    paths = cand.contact_paths(U, space)[0]

    def reason(lo: tuple[float, float], hi: tuple[float, float]) -> str:
        lay = replace(_layout(), keep_lo=np.array([lo]), keep_hi=np.array([hi]))
        return cand.REASONS[cand.feasible(paths, lay, space)[0]]

    assert reason((0.055, -0.2), (0.2, 0.2)) == "pusher_in_keep_out"
    assert reason((0.065, -0.2), (0.2, 0.2)) == "ok"
    assert reason((-0.2, -0.05), (-0.055, -0.04)) == "pusher_in_keep_out"  # beside, left
    assert reason((-0.001, -0.0601), (0.001, -0.0599)) == "pusher_in_keep_out"  # a sliver


def test_a_push_whose_pusher_disc_comes_near_a_still_object_is_infeasible() -> None:
    """The same path; object 1 (radius 5 cm) is still. Its centre 10.5 cm beside the path
    is within both discs plus the 1 cm margin; at 11.5 cm it is not; not still, it is ok."""
    space = PushSpace()
    paths = cand.contact_paths(np.array([[0.0, -0.11, np.pi / 2, 0.1, 0, 0]]), space)[0]

    def reason(centre: tuple[float, float], still: tuple[int, ...] = (1,)) -> str:
        lay = replace(
            _layout(), centres=np.array([[0.0, 0.04], centre]), still=np.array(still, dtype=int)
        )
        return cand.REASONS[cand.feasible(paths, lay, space)[0]]

    assert reason((0.105, -0.05)) == "pusher_touches_still"
    assert reason((0.115, -0.05)) == "ok"
    assert reason((0.105, -0.05), still=()) == "ok"


def test_path_point_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(4)
    for trial in range(20):
        paths = rng.uniform(-1, 1, (3, 1 + trial % 4, 2))
        pts = rng.uniform(-1, 1, (5, 2))
        got = cand.path_point_distance(paths, pts)
        s = np.linspace(0.0, 1.0, 4001)[:, None]
        for k in range(3):
            p = paths[k]
            dense = p if len(p) == 1 else np.concatenate(
                [a + s * (b - a) for a, b in itertools.pairwise(p)]
            )  # fmt: skip
            want = np.linalg.norm(dense[:, None] - pts[None], axis=-1).min(0)
            np.testing.assert_allclose(got[k], want, atol=1e-3)
            assert (got[k] <= want + 1e-12).all()


def test_path_box_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    for trial in range(40):
        paths = rng.uniform(-1, 1, (3, 1 + trial % 4, 2))
        if trial % 3 == 0:
            paths[..., 1] = paths[:, :1, 1]  # horizontal segments
        lo = rng.uniform(-0.5, 0.3, (2, 2))
        hi = lo + rng.uniform(0.01, 0.5, (2, 2))
        got = cand.path_box_distance(paths, lo, hi)
        s = np.linspace(0.0, 1.0, 2001)[:, None]
        for k in range(3):
            p = paths[k]
            segs = [a + s * (b - a) for a, b in itertools.pairwise(p)]
            pts = p if len(p) == 1 else np.concatenate(segs)
            gap = np.maximum(np.maximum(lo[:, None] - pts, pts - hi[:, None]), 0.0)
            want = np.sqrt((gap**2).sum(-1)).min(-1)  # (R,)
            np.testing.assert_allclose(got[k], want, atol=2e-3)
            assert (got[k] <= want + 1e-12).all()  # exact: never above any sampled point's


def test_prior_samples_start_behind_the_focus_object_heading_to_its_target() -> None:
    space = PushSpace()
    U = cand.prior_sample(np.random.default_rng(0), 200, _layout(), space)
    assert U.shape == (200, cand.n_params(space))
    start = U[:, [cand.X0, cand.Y0]]
    gap = np.linalg.norm(start, axis=-1)  # object 0 is the only focus object
    assert (gap >= 0.1).all()
    assert np.median(np.abs(U[:, cand.HEADING] - np.pi / 2)) < 0.4  # towards (0, 0.2)
    assert (U[:, cand.LENGTH] >= space.length_min).all()
    np.testing.assert_array_equal(
        U, cand.prior_sample(np.random.default_rng(0), 200, _layout(), space)
    )


# --------------------------------------------------------------------------- optimiser


def _quadratic(U: np.ndarray) -> dict[str, np.ndarray]:
    target = np.array([0.3, -0.2, 1.0, 0.1, 0.02])
    return {"score": ((U - target) ** 2).sum(-1)}


def _run(seed: int, budget: int = 10_000) -> tuple[float, np.ndarray, np.ndarray]:
    cfg = OptimiserConfig(
        n_candidates=32, n_elites=4, max_iterations=12, patience=4,
        init_std=(0.3,) * 5, min_std=(0.005,) * 5,
    )  # fmt: skip
    used = []

    def allowance(n: int) -> int:
        n = min(n, budget - sum(used))
        used.append(n)
        return n

    s = minimise(
        score=_quadratic,
        prior=lambda g, n: g.uniform(-1, 1, (n, 5)),
        project=lambda U: U,
        n_params=5,
        cfg=cfg,
        rng=np.random.default_rng(seed),
        allowance=allowance,
    )
    return float(s.scores[s.best]), s.params[s.best], s.history


def test_optimiser_lowers_the_cost_on_a_toy_problem() -> None:
    best, _, history = _run(0)
    first = _quadratic(np.random.default_rng(0).uniform(-1, 1, (32, 5)))["score"].min()
    assert best < 0.1 * first
    assert (np.diff(history) <= 1e-12).all()  # elites are kept: the best never gets worse


def test_optimiser_is_seeded_and_respects_the_sample_budget() -> None:
    a, b = _run(7), _run(7)
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    assert _run(8)[0] != a[0]
    cfg = OptimiserConfig(n_candidates=32)
    s = minimise(
        _quadratic, lambda g, n: g.uniform(-1, 1, (n, 5)), lambda U: U, 5, cfg,
        np.random.default_rng(0), allowance=lambda n: min(n, 10),
    )  # fmt: skip
    assert len(s.params) == 10 * s.iterations


def test_optimiser_warm_start_is_scored_first() -> None:
    warm = np.array([[0.3, -0.2, 1.0, 0.1, 0.02]])  # the optimum
    s = minimise(
        _quadratic, lambda g, n: g.uniform(-1, 1, (n, 5)), lambda U: U, 5,
        OptimiserConfig(n_candidates=8, max_iterations=1), np.random.default_rng(0),
        allowance=lambda n: n, warm=warm,
    )  # fmt: skip
    assert s.best == 0 and s.scores[0] == 0.0


def test_configs_refuse_bad_values_naming_the_field() -> None:
    with pytest.raises(ValueError, match=r"^n_candidates"):
        OptimiserConfig(n_candidates=0)
    with pytest.raises(ValueError, match=r"^init_std"):
        OptimiserConfig(init_std=(0.1, 0.1))
    with pytest.raises(ValueError, match=r"^length_min"):
        PushSpace(length_min=0.5)
    with pytest.raises(ValueError, match=r"^explore_goal_p"):
        ScoreConfig(explore_goal_p=0.0)
    with pytest.raises(ValueError, match=r"^explore_min_pushes_left"):
        ScoreConfig(explore_min_pushes_left=0)
    with pytest.raises(ValueError, match=r"^info_sigma"):
        ScoreConfig(info_sigma=0.0)
    with pytest.raises(ValueError, match=r"^explore_spread"):
        ScoreConfig(explore_spread=-1.0)
