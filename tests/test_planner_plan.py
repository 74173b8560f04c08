"""Whole plans on the toy quasi-static dynamics: task, exploration, auto, errors, sequences.

The dynamics are injected (planner.shell.plan_scene); IK, Ruckig and the scoring are real.
Plans run on sample budgets, so every result is reproducible.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from planner.api import (
    Goal,
    GroupTarget,
    ObjectTarget,
    PlanMode,
    PlanRequest,
    PlanRequestError,
    PlanStatus,
    Region,
    validate_request,
)
from planner.candidates import path_box_distance
from planner.config import OptimiserConfig
from planner.hypotheses import relevant_entropy
from planner.shell import DEFAULT_CONFIG, Scene, plan_scene
from planner.toy import toy_dynamics
from planner.ur10 import JOINT_NAMES, LIMITS, REST_Q

POS = np.array([[0.0, 0.0], [0.2, 0.05], [-0.2, 0.1]])
D = np.full(3, 0.1)
DYN = toy_dynamics(D, 0.1)


def _scene(p01: list[float] | None = None, pos: np.ndarray = POS) -> Scene:
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    if p01 is not None:
        b[0, 1] = b[1, 0] = p01
    return Scene(pos, np.zeros((3, 2)), D, 0.1, b)


def _req(**kw: object) -> PlanRequest:
    base = {
        "q_start": tuple(REST_Q),
        "goal": Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),)),
        "mode": PlanMode.TASK,
        "time_budget_s": None,
        "sample_budget": 120,
        "seed": 1,
    }
    base.update(kw)
    return PlanRequest(**base)


def test_task_plan_reaches_the_target_and_carries_what_a_controller_needs() -> None:
    res = plan_scene(DYN, _scene(), _req())
    assert res.status is PlanStatus.SUCCESS and res.ok, res.message
    assert res.mode is PlanMode.TASK
    assert res.joint_names == JOINT_NAMES
    np.testing.assert_array_equal(res.trajectory.q[0], REST_Q)
    np.testing.assert_array_equal(res.q_start, REST_Q)
    assert [p.name for p in res.phases] == ["approach", "contact", "retreat"]
    S = len(res.trajectory.t)
    assert res.pusher_xyz.shape == (S, 3) and res.frame == "table"
    # the predicted frames start where the contact phase starts, at the pusher
    c = res.phases[1]
    assert res.pred_t[0] == pytest.approx(c.t0)
    np.testing.assert_allclose(res.pusher_xyz[c.i0, :2], res.pred_hand[0], atol=2e-3)
    np.testing.assert_allclose(res.push.path_xy[0], res.pred_hand[0], atol=1e-9)
    T1 = len(res.pred_t)
    assert res.pred_mean.shape == (T1, 3, 2) == res.pred_std.shape
    # object 0 is predicted to end within tolerance of its target; the others stay
    assert np.linalg.norm(res.pred_mean[-1, 0] - [0.0, 0.15]) <= 0.02 + 1e-9
    np.testing.assert_allclose(res.pred_mean[-1, 1:], POS[1:], atol=1e-9)
    assert res.goal_probability == 1.0
    assert res.expected_cost < 0.01  # effort only
    assert 0 < res.n_scored <= 120 and res.planning_time_s > 0  # within the sample budget
    assert set(res.timings) == {"sample", "model", "score", "ik", "ruckig", "other"}
    assert res.limits.qd_max.shape == (6,) and res.limits.push_speed == 0.2
    # the realised contact speed/acceleration are reported, measured on the trajectory
    c = res.phases[1]
    v = np.diff(res.pusher_xyz[c.i0 : c.i1 + 1], axis=0) / res.trajectory.dt
    assert res.limits.contact_speed_max == pytest.approx(np.linalg.norm(v, axis=1).max())
    assert 0.9 * 0.2 < res.limits.contact_speed_max < 1.1 * 0.2
    assert res.limits.contact_accel_max > 0
    assert 1 <= len(res.alternatives) <= 4
    assert res.alternatives[0].push.params == res.push.params
    scores = [a.score for a in res.alternatives]
    assert scores == sorted(scores) and all(a.reachable for a in res.alternatives)
    assert res.seed == 1


def test_alternatives_say_how_many_hypotheses_their_numbers_are_over() -> None:
    """Beyond the few candidates re-scored under every hypothesis, alternatives carry the
    search's numbers over its first hypotheses only: they rank after the re-scored ones,
    each group best first, and say so (``n_hypotheses``)."""
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    for i, j in ((0, 1), (0, 2), (1, 2)):
        b[i, j] = b[j, i] = [0.4, 0.3, 0.3, 0.0]
    scene = Scene(POS, np.zeros((3, 2)), D, 0.1, b)
    res = plan_scene(DYN, scene, _req(n_hypotheses=8, n_alternatives=8, sample_budget=200))
    H, n_search = len(res.hypothesis_weights), DEFAULT_CONFIG.opt.search_hypotheses
    alts = res.alternatives
    assert res.ok and n_search < H and len(alts) == 9
    assert alts[0].push.params == res.push.params and alts[0].n_hypotheses == H
    assert alts[0].expected_cost == res.expected_cost and alts[0].info_gain == res.info_gain
    n = [a.n_hypotheses for a in alts[1:]]
    assert n == sorted(n, reverse=True) and set(n) == {H, n_search}
    for group in (H, n_search):
        scores = [a.score for a in alts[1:] if a.n_hypotheses == group]
        assert scores == sorted(scores)


def test_same_seed_same_plan_and_another_seed_searches_differently() -> None:
    a = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(n_hypotheses=4))
    b = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(n_hypotheses=4))
    assert a.push.params == b.push.params
    np.testing.assert_array_equal(a.trajectory.q, b.trajectory.q)
    np.testing.assert_array_equal(a.pred_mean, b.pred_mean)
    np.testing.assert_array_equal(a.hypotheses, b.hypotheses)
    c = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(n_hypotheses=4, seed=2))
    assert c.push.params != a.push.params


def test_task_is_risk_aware_under_an_uncertain_joint() -> None:
    """Object 0 may be fixed to object 1 (50/50), and object 1 must stay still. Pushing 0
    to its target would drag 1 along in one hypothesis out of two (expected still-penalty
    0.75, spread 0.75); the risk-aware planner declines, while with the joint known to be
    absent it pushes 0 to the target."""
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), still=(1,))
    res = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(goal=goal, risk_aversion=1.0))
    assert res.ok and len(res.hypothesis_weights) == 2
    assert res.expected_cost < 0.3 and res.cost_std < 0.05
    assert res.pred_std[-1, 1].max() < 1e-9  # object 1 stays put under both hypotheses
    np.testing.assert_allclose(res.pred_mean[-1, 1], POS[1], atol=1e-9)
    for a in res.alternatives:
        assert a.score == pytest.approx(a.expected_cost + 1.0 * a.cost_std)
    known = plan_scene(DYN, _scene(), _req(goal=goal, risk_aversion=1.0))
    assert known.goal_probability == 1.0
    assert np.linalg.norm(known.pred_mean[-1, 0] - [0.0, 0.15]) <= 0.02 + 1e-9


def test_explore_picks_the_push_that_separates_the_hypotheses() -> None:
    res = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(mode=PlanMode.EXPLORE, goal=None))
    assert res.ok and res.mode is PlanMode.EXPLORE
    assert res.info_gain == pytest.approx(np.log(2), rel=0.02)
    assert np.isnan(res.goal_probability)  # no goal: nothing to meet
    # the push moves object 0 or 1: whether the other follows tells the joint
    moved = np.linalg.norm(res.pred_mean[-1] - POS, axis=-1)
    assert moved[:2].max() > 0.01 and moved[2] < 1e-9


def test_certain_belief_gives_zero_information() -> None:
    res = plan_scene(DYN, _scene(), _req(mode=PlanMode.EXPLORE, goal=None))
    assert res.ok and res.info_gain == 0.0
    assert len(res.hypothesis_weights) == 1


def _keep_out_goal(lo: float = 0.06) -> Goal:
    """Object 0 up to (0, 0.15); no object centre above y = ``lo`` in a box around object 1
    (at y = 0.05). With the joint 0-1 a coin toss, pushing 0 up drags 1 into the box in one
    hypothesis of two: with ``lo`` 0.06 any push up is at risk (the risk-aware task push
    does not move 0 at all), with 0.07 a 2 cm push up is safe and tells the joint."""
    return Goal(
        targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), keep_out=(Region((0.12, lo), (0.28, 0.3)),)
    )


def test_auto_is_exactly_the_task_plan_when_the_belief_is_certain() -> None:
    auto = plan_scene(DYN, _scene(), _req(mode=PlanMode.AUTO))
    task = plan_scene(DYN, _scene(), _req(mode=PlanMode.TASK))
    assert auto.ok and auto.mode is PlanMode.TASK
    assert auto.mode_reason == "auto: task, certain belief (1 hypothesis)"
    assert auto.push.params == task.push.params and auto.n_scored == task.n_scored
    np.testing.assert_array_equal(auto.trajectory.q, task.trajectory.q)


def test_auto_does_not_explore_when_the_uncertain_pair_does_not_change_the_goal() -> None:
    """The joint 0-1 is a coin toss. (a) The goal is object 2's: no hypothesis differs on a
    pair touching it. (b) The goal is object 0's, and whether 1 is dragged along changes
    nothing the goal asks for (the toy's objects do not push each other): the entropy
    rule explored here (pair entropy log 2 > 0.4 nats); the task push meets the goal under
    every hypothesis, so auto plans exactly the task."""
    unsure = _scene([0.5, 0.5, 0, 0])
    goal2 = Goal(targets=(ObjectTarget(2, (-0.2, 0.25), 0.02),))
    far = plan_scene(DYN, unsure, _req(mode=PlanMode.AUTO, goal=goal2))
    assert far.ok and far.mode is PlanMode.TASK
    assert "agree on every pair touching the goal's objects" in far.mode_reason
    assert relevant_entropy(unsure.belief, (0,)) == pytest.approx(np.log(2))
    auto = plan_scene(DYN, unsure, _req(mode=PlanMode.AUTO))
    task = plan_scene(DYN, unsure, _req(mode=PlanMode.TASK))
    assert auto.ok and auto.mode is PlanMode.TASK
    assert "does not change the task" in auto.mode_reason
    assert "under 100% of the belief" in auto.mode_reason
    assert auto.push.params == task.push.params and auto.goal_probability == 1.0
    assert auto.info_gain > 0.5  # the task push is informative itself (1 follows 0 or not)
    # under a time budget the time kept for exploring goes to the task search instead
    timed = plan_scene(DYN, unsure, _req(mode=PlanMode.AUTO, time_budget_s=0.5, sample_budget=None))
    assert timed.ok and timed.mode is PlanMode.TASK and timed.goal_probability == 1.0
    assert timed.mode_reason.endswith("task search continued for the rest of the time budget")


def test_auto_explores_when_the_hypotheses_predict_different_goal_outcomes() -> None:
    """The task push under the belief cannot move 0 safely (it barely moves it: no goal
    under any hypothesis, little learnt), while the best push under "none" reaches the
    target: the regret is large. A push of 0 sideways tells the joint (1 follows or not) and keeps 1
    out of the box under both hypotheses: auto explores."""
    goal = _keep_out_goal(0.06)
    res = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(mode=PlanMode.AUTO, goal=goal))
    assert res.ok and res.mode is PlanMode.EXPLORE
    assert res.mode_reason.startswith("auto: explore, at stake")
    assert "regret" in res.mode_reason and "nats needed" in res.mode_reason
    assert res.info_gain == pytest.approx(np.log(2), rel=0.02)
    assert res.pred_std[-1, 1].max() > 0.01  # 1 follows 0 in one hypothesis only
    # 1 stays below the box under both hypotheses (two of weight 1/2: mean +- std)
    assert (res.pred_mean[:, 1, 1] + res.pred_std[:, 1, 1]).max() < 0.06
    task = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(mode=PlanMode.TASK, goal=goal))
    assert task.ok and task.info_gain < 0.3 * res.info_gain and task.goal_probability == 0.0
    # under a time budget the task search and the exploring search share it
    timed = plan_scene(
        DYN, _scene([0.5, 0.5, 0, 0]),
        _req(mode=PlanMode.AUTO, goal=goal, time_budget_s=1.0, sample_budget=None),
    )  # fmt: skip
    assert timed.ok and timed.mode is PlanMode.EXPLORE


def test_auto_does_not_explore_when_the_task_push_tells_the_joint_itself() -> None:
    """With room for a safe 2 cm push up, the task push moves 0 and tells whether 1 follows
    (most of the 0.69 nats): an exploring push could tell no more, so auto plans the task."""
    goal = _keep_out_goal(0.07)
    auto = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(mode=PlanMode.AUTO, goal=goal))
    task = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(mode=PlanMode.TASK, goal=goal))
    assert auto.ok and auto.mode is PlanMode.TASK
    assert "at stake" in auto.mode_reason and "exploring does not pay" in auto.mode_reason
    assert auto.push.params == task.push.params and auto.info_gain > 0.5


@pytest.mark.parametrize(("left", "explores"), [(1, False), (2, False), (3, True), (None, True)])
def test_auto_never_explores_on_the_last_pushes(left: int | None, explores: bool) -> None:
    req = _req(mode=PlanMode.AUTO, goal=_keep_out_goal(), pushes_left=left)
    res = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), req)
    assert res.ok and (res.mode is PlanMode.EXPLORE) is explores
    if not explores:
        assert res.mode_reason == (
            f"auto: task, {left} push(es) left < 3: no exploring on the last pushes"
        )
        task = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), replace(req, mode=PlanMode.TASK))
        assert res.push.params == task.push.params


def test_auto_is_seeded() -> None:
    req = _req(mode=PlanMode.AUTO, goal=_keep_out_goal(), n_hypotheses=4)
    a = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), req)
    b = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), req)
    assert a.mode is b.mode is PlanMode.EXPLORE and a.mode_reason == b.mode_reason
    assert a.push.params == b.push.params and a.n_scored == b.n_scored
    np.testing.assert_array_equal(a.trajectory.q, b.trajectory.q)
    np.testing.assert_array_equal(a.pred_mean, b.pred_mean)
    c = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), replace(req, seed=2))
    assert c.push.params != a.push.params


def test_group_region_goal() -> None:
    goal = Goal(groups=(GroupTarget((0, 1), Region((-0.05, 0.1), (0.3, 0.3))),))
    res = plan_scene(DYN, _scene([0.0, 1.0, 0, 0]), _req(goal=goal, sample_budget=240))
    assert res.ok
    final = res.pred_mean[-1]
    inside = (final[:2] >= [-0.05, 0.1]).all(-1) & (final[:2] <= [0.3, 0.3]).all(-1)
    assert inside.all(), final
    assert res.goal_probability == 1.0


def test_goal_already_met_plans_nothing() -> None:
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.01), 0.02),))
    res = plan_scene(DYN, _scene(), _req(goal=goal))
    assert res.status is PlanStatus.GOAL_ALREADY_MET and res.trajectory is None
    assert res.goal_probability == 1.0
    auto = plan_scene(DYN, _scene([0.5, 0.5, 0, 0]), _req(goal=goal, mode=PlanMode.AUTO))
    assert auto.status is PlanStatus.GOAL_ALREADY_MET and auto.mode is PlanMode.TASK
    assert auto.mode_reason == "auto: task, the goal is already met"


def test_objects_out_of_reach_give_no_reachable_candidate() -> None:
    far = np.array([[0.0, 0.6], [0.3, 0.6], [-0.3, 0.6]])  # beyond the workspace
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.62), 0.02),))
    res = plan_scene(DYN, _scene(pos=far), _req(goal=goal, sample_budget=60))
    assert res.status is PlanStatus.NO_REACHABLE_CANDIDATE and res.trajectory is None
    assert "feasible" in res.message


def test_targets_where_objects_already_are_are_never_out_of_reach() -> None:
    """An object beyond the pusher's workspace whose target is where it stands: the goal
    is met, not refused; a target just beyond it is still refused."""
    far = np.array([[0.0, 0.9], [0.3, 0.0], [-0.3, 0.0]])
    here = Goal(targets=(ObjectTarget(0, (0.0, 0.9), 0.02),))
    assert plan_scene(DYN, _scene(pos=far), _req(goal=here)).status is PlanStatus.GOAL_ALREADY_MET
    region = Goal(groups=(GroupTarget((0,), Region((-0.05, 0.85), (0.05, 0.95))),))
    res = plan_scene(DYN, _scene(pos=far), _req(goal=region))
    assert res.status is PlanStatus.GOAL_ALREADY_MET
    with pytest.raises(PlanRequestError, match="no push reaches it"):
        plan_scene(DYN, _scene(pos=far), _req(goal=Goal(targets=(ObjectTarget(0, (0.0, 1.5)),))))


def test_two_push_sequence_starts_the_second_from_the_first_outcome() -> None:
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.38), 0.02),))  # more than one push away
    res = plan_scene(DYN, _scene(), _req(goal=goal, n_pushes=2, sample_budget=240))
    assert res.ok and len(res.sequence) == 2
    assert res.sequence[0].params == res.push.params
    first_end = res.pred_mean[-1, 0]
    second = res.sequence[1].path_xy
    assert np.linalg.norm(second[0] - first_end) < 0.2  # it pushes object 0 again


def test_a_sequence_ends_when_its_time_budget_is_spent() -> None:
    """Past the deadline no later push of a sequence is searched (each would still score
    a whole population): the plan returns the pushes it had time for and says so, and
    auto mode does not search on after the task plan."""
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.38), 0.02),))
    for mode in (PlanMode.TASK, PlanMode.AUTO):
        req = _req(goal=goal, mode=mode, n_pushes=8, time_budget_s=1e-3, sample_budget=None)
        res = plan_scene(DYN, _scene([0.5, 0.5, 0.0, 0.0]), req)
        assert res.ok, res.message
        assert len(res.sequence) == 1 and "1 of the 8 pushes asked planned" in res.message
        assert "search continued" not in res.mode_reason


def test_a_goal_met_by_a_sliding_object_is_not_already_met() -> None:
    """goal_already_met needs the goal met where the objects come to rest: an object
    sliding through its target (dynamics that keep it going) gets a plan instead."""

    def sliding(pos0: np.ndarray, vel0: np.ndarray, hand: np.ndarray, hyps: np.ndarray):
        steps = np.arange(hand.shape[1])[:, None, None] * 0.05  # (T+1, 1, 1) s
        traj = pos0[:, None, None] + vel0[:, None, None] * steps  # (H, 1, T+1, N, 2)
        return np.broadcast_to(traj, (len(pos0), hand.shape[0], *traj.shape[2:])).copy()

    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.0), 0.03),))
    at_rest = _scene()
    assert plan_scene(sliding, at_rest, _req(goal=goal)).status is PlanStatus.GOAL_ALREADY_MET
    moving = replace(at_rest, vel=np.array([[0.6, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    res = plan_scene(sliding, moving, _req(goal=goal, sample_budget=8))
    assert res.status is not PlanStatus.GOAL_ALREADY_MET, res.message
    # slow enough to stop inside the tolerance: already met
    creeping = replace(at_rest, vel=np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    assert plan_scene(sliding, creeping, _req(goal=goal)).status is PlanStatus.GOAL_ALREADY_MET


def test_warm_start_seeds_the_search() -> None:
    first = plan_scene(DYN, _scene(), _req())
    again = plan_scene(DYN, _scene(), _req(sample_budget=8, warm_start=(first.push.params,)))
    assert again.alternatives[0].score <= first.alternatives[0].score + 1e-12


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"goal": Goal(targets=(ObjectTarget(7, (0.0, 0.0)),))}, "goal.targets[0].index"),
        ({"goal": Goal(targets=(ObjectTarget(0, (0.0, np.nan)),))}, "goal.targets[0].position"),
        ({"goal": Goal(targets=(ObjectTarget(0, (0.0, 0.1), -1.0),))}, "goal.targets[0].tolerance"),
        ({"goal": Goal(keep_out=(Region((0.1, 0.1), (0.0, 0.2)),))}, "goal.keep_out[0]"),
        (
            {"goal": Goal(groups=(GroupTarget((), Region((0, 0), (1, 1))),))},
            "goal.groups[0].indices",
        ),
        (
            {"goal": Goal(targets=(ObjectTarget(0, (0.0, 0.1)),), still=(0,))},
            "goal.still[0]",
        ),
        ({"goal": Goal(still=(1,))}, "goal.targets"),  # a task needs a target
        # beyond what any push reaches (the pusher stays within 0.45 m of the centre)
        ({"goal": Goal(targets=(ObjectTarget(0, (3.0, 0.5)),))}, "goal.targets[0].position"),
        (
            {"goal": Goal(groups=(GroupTarget((0,), Region((0.8, 0.8), (1.0, 1.0))),))},
            "goal.groups[0].region",
        ),
        ({"goal": None}, "goal"),
        ({"q_start": (0.0,) * 5}, "q_start"),
        ({"q_start": (0.0, -1.57, 3.5, -1.57, 0.0, 0.0)}, "q_start[2]"),  # elbow past pi
        ({"q_start": (0.0, 0.8, 0.0, 0.0, 0.0, 0.0)}, "q_start"),  # upper arm into the table
        ({"warm_start": ((0.0,) * 6, (0.0,) * 5)}, "warm_start[1]"),
        ({"warm_start": (0.0,) * 6}, "warm_start[0]"),  # a flat row, not a list of rows
        ({"time_budget_s": None, "sample_budget": None}, "time_budget_s"),
        ({"time_budget_s": -1.0}, "time_budget_s"),
        ({"n_hypotheses": 0}, "n_hypotheses"),
        ({"mode": "dance"}, "mode"),
        ({"speed": 3.0}, "speed"),
        ({"pushes_left": 0}, "pushes_left"),
        ({"qd_start": (0.0,) * 5}, "qd_start"),
        ({"qd_start": (0.0, 0.0, float("nan"), 0.0, 0.0, 0.0)}, "qd_start"),
        ({"qd_start": (0.0, 0.0, 0.0, 4.0, 0.0, 0.0)}, "qd_start[3]"),  # above pi rad/s
        ({"qdd_start": (0.0, -50.0, 0.0, 0.0, 0.0, 0.0)}, "qdd_start[1]"),
        # at its velocity limit and still accelerating: the jerk limit cannot level it off
        ({"qd_start": (0, 0, 0, np.pi, 0, 0), "qdd_start": (0, 0, 0, 5.0, 0, 0)}, "qdd_start[3]"),
    ],
)
def test_bad_requests_raise_naming_the_field(change: dict, field: str) -> None:
    req = _req(**change)
    with pytest.raises(PlanRequestError) as info:
        plan_scene(DYN, _scene(), req)
    assert info.value.field == field
    assert str(info.value).startswith(field + ":")
    assert info.value.status is (
        PlanStatus.INVALID_GOAL if field.startswith("goal") else PlanStatus.INVALID_REQUEST
    )
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("tip_z", [-0.03, -0.004])
def test_a_start_with_the_pusher_tip_under_the_table_is_refused(tip_z: float) -> None:
    """Every joint above the table, the tip under it: refused beyond 5 mm (the tolerance
    for a real arm's reading at the end of a push), accepted within."""
    from planner.ur10 import pose_margins, solve_point

    q, err = solve_point(np.array([0.0, -0.2, tip_z]), REST_Q)
    tool, _, lowest = pose_margins(q[None])
    assert err < 1e-6 and lowest[0] > 0.05 and abs(tool[0, 2] - tip_z) < 1e-6
    req = _req(q_start=tuple(q))
    if tip_z < -0.005:
        with pytest.raises(PlanRequestError, match=r"pusher's tip 0\.030 m below") as info:
            plan_scene(DYN, _scene(), req)
        assert info.value.field == "q_start"
    else:
        np.testing.assert_array_equal(plan_scene(DYN, _scene(), req).q_start, q)


def test_a_moving_start_brakes_into_the_plan_within_the_limits() -> None:
    """A controller re-planning while the arm still moves gets a trajectory whose first
    sample is that state, which stays within the limits and joins the same approach."""
    qd = np.array([0.4, -0.3, 0.2, 0.0, 0.1, -0.5])
    qdd = np.array([0.5, 0.0, -0.5, 0.2, 0.0, 0.3])
    rest = plan_scene(DYN, _scene(), _req())
    res = plan_scene(DYN, _scene(), _req(qd_start=tuple(qd), qdd_start=tuple(qdd)))
    assert res.status is PlanStatus.SUCCESS
    traj = res.trajectory
    np.testing.assert_array_equal(traj.q[0], REST_Q)
    np.testing.assert_allclose(traj.qd[0], qd, atol=1e-9)
    np.testing.assert_allclose(traj.qdd[0], qdd, atol=1e-9)
    assert not np.allclose(traj.q[:50], rest.trajectory.q[:50])  # it does not start at rest
    assert (np.abs(traj.qd) <= LIMITS.qd_max + 1e-6).all()
    assert (np.abs(traj.qdd) <= LIMITS.qdd_max + 1e-6).all()
    assert (np.abs(np.diff(traj.qd, axis=0)) <= LIMITS.qdd_max * traj.dt + 1e-6).all()
    # the same push, reached from the moving start
    assert res.push.params == rest.push.params
    c = res.phases[1]
    np.testing.assert_allclose(res.pusher_xyz[c.i0, :2], res.push.path_xy[0], atol=1e-3)
    assert np.abs(traj.qd[-1]).max() < 1e-9


def test_a_start_moving_into_a_joint_limit_gives_no_plan_and_says_why() -> None:
    """Braking from 2 rad/s, 0.02 rad short of a joint's limit, overshoots it."""
    q = np.array(REST_Q, dtype=float)
    q[0] = LIMITS.q_max[0] - 0.02
    qd = np.zeros(6)
    qd[0] = 2.0
    res = plan_scene(DYN, _scene(), _req(q_start=tuple(q), qd_start=tuple(qd)))
    assert res.status is PlanStatus.NO_REACHABLE_CANDIDATE
    assert res.trajectory is None
    # one reason, counted, not the same line three times
    assert "candidates failed IK/timing (24 x timing: " in res.message, res.message
    assert res.message.count("timing:") == 1


def test_validate_request_accepts_the_defaults() -> None:
    validate_request(_req(), 3)
    validate_request(replace(_req(), mode=PlanMode.EXPLORE, goal=None), 3)


def test_rescored_prediction_is_the_rollout_of_the_chosen_push_alone() -> None:
    """More hypotheses than the search uses: the best few are re-scored under all of them,
    and the reported prediction (cut from a batch) equals a rollout of that push alone."""
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    for i, j, p in ((0, 1, 0.5), (0, 2, 0.4), (1, 2, 0.3)):
        b[i, j] = b[j, i] = [1 - p, p, 0, 0]
    scene = Scene(POS, np.zeros((3, 2)), D, 0.1, b)
    res = plan_scene(DYN, scene, _req(n_hypotheses=8, sample_budget=60))
    assert res.ok and len(res.hypothesis_weights) > 2
    H = len(res.hypothesis_weights)
    alone = DYN(
        np.repeat(POS[None], H, 0), np.zeros((H, 3, 2)), res.pred_hand[None], res.hypotheses
    )
    w = res.hypothesis_weights[:, None, None, None]
    np.testing.assert_allclose(res.pred_mean, (w * alone[:, 0]).sum(0), atol=1e-12)


def test_mode_may_be_given_as_its_wire_string() -> None:
    res = plan_scene(DYN, _scene(), _req(mode="task", sample_budget=24))
    assert res.ok and res.mode is PlanMode.TASK


def test_non_finite_predictions_fail_the_plan_with_a_clear_status() -> None:
    def broken(pos0: np.ndarray, vel0: np.ndarray, hand: np.ndarray, hyps: np.ndarray):
        out = DYN(pos0, vel0, hand, hyps)
        out[:, :, 1:] = np.nan
        return out

    res = plan_scene(broken, _scene(), _req(sample_budget=24))
    assert res.status is PlanStatus.PLANNING_FAILED and res.trajectory is None
    assert "not finite" in res.message


@pytest.mark.parametrize("top", [-0.18, -0.06])
def test_plans_keep_objects_and_the_pusher_out_of_keep_out_regions(top: float) -> None:
    """A box below object 0. The straight push up starts with the pusher's centre 11 cm
    below the object's: with the box's top at -0.18 its disc (5 cm) still clears the box
    by more than the 1 cm margin; at -0.06 every push from below would enter the box."""
    box = Region((-0.08, -0.3), (0.08, top))
    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), keep_out=(box,))
    res = plan_scene(DYN, _scene(), _req(goal=goal, sample_budget=240))
    assert res.ok
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    for pts in (res.pred_hand, res.pred_mean.reshape(-1, 2), res.push.path_xy):
        assert not ((pts > lo) & (pts < hi)).all(-1).any()
    # the arm's pusher, wherever it is low (descent, contact, lift), keeps its whole disc
    # out of the box: a hard limit, not a cost
    space = DEFAULT_CONFIG.push
    low = res.pusher_xyz[:, 2] < space.push_z + 0.5 * space.approach_height
    gap = np.maximum(np.maximum(lo - res.pusher_xyz[low, :2], res.pusher_xyz[low, :2] - hi), 0)
    assert np.sqrt((gap**2).sum(-1)).min() >= 0.05
    for alt in res.alternatives:
        assert path_box_distance(alt.push.path_xy[None], lo[None], hi[None]).min() >= 0.06
    assert res.expected_cost <= 0.15  # never worse than leaving object 0 where it is
    if top < -0.1:
        assert np.linalg.norm(res.pred_mean[-1, 0] - [0.0, 0.15]) <= 0.02 + 1e-9


def test_a_keep_out_box_over_every_push_leaves_no_candidate() -> None:
    """A keep-out box over the whole table: every push is rejected before the model, and
    the status says so with the reason (nothing is rolled out)."""
    calls: list[int] = []

    def counting(*args: np.ndarray) -> np.ndarray:
        calls.append(1)
        return DYN(*args)

    goal = Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), keep_out=(Region((-2, -2), (2, 2)),))
    res = plan_scene(counting, _scene(), _req(goal=goal))
    assert not res.ok and res.status is PlanStatus.NO_REACHABLE_CANDIDATE
    assert "pusher_in_keep_out" in res.message
    assert not calls


def test_explore_searches_under_every_hypothesis_and_task_under_the_first_few() -> None:
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    for i, j in ((0, 1), (0, 2), (1, 2)):  # three coin tosses: 8 hypotheses, enumerated
        b[i, j] = b[j, i] = [0.5, 0.5, 0.0, 0.0]
    scene = Scene(POS, np.zeros((3, 2)), D, 0.1, b)
    seen: list[int] = []

    def recording(pos0: np.ndarray, *rest: np.ndarray) -> np.ndarray:
        seen.append(pos0.shape[0])  # hypotheses rolled out in this call
        return DYN(pos0, *rest)

    res = plan_scene(recording, scene, _req(mode=PlanMode.EXPLORE, goal=None, n_hypotheses=8))
    assert res.ok and len(res.hypothesis_weights) == 8
    assert seen and set(seen) == {8}  # DEFAULT_CONFIG.opt.explore_search_hypotheses
    seen.clear()
    res = plan_scene(recording, scene, _req(n_hypotheses=8))
    assert res.ok and seen[0] == 2  # DEFAULT_CONFIG.opt.search_hypotheses, then a rescore
    with pytest.raises(ValueError, match="explore_search_hypotheses"):
        OptimiserConfig(explore_search_hypotheses=0)


def test_explore_keeps_a_goals_still_object_still_under_every_hypothesis() -> None:
    """Pushing object 0 or 1 tells the coin-toss joint 0-1, but object 1 must stay: the
    explorer may move it only up to its tolerance, under either hypothesis."""
    scene = _scene([0.5, 0.5, 0, 0])

    def worst_motion(res: object, i: int) -> float:
        H = len(res.hypothesis_weights)
        traj = DYN(np.repeat(POS[None], H, 0), np.zeros((H, 3, 2)), res.pred_hand[None],
                   res.hypotheses)  # fmt: skip
        return float(np.linalg.norm(traj[:, 0, :, i] - POS[i], axis=-1).max())

    free = plan_scene(DYN, scene, _req(mode=PlanMode.EXPLORE, goal=None))
    assert free.ok and worst_motion(free, 1) > 0.02  # unconstrained, it moves object 1
    goal = Goal(still=(1,))
    res = plan_scene(DYN, scene, _req(mode=PlanMode.EXPLORE, goal=goal))
    assert res.ok and worst_motion(res, 1) <= goal.still_tolerance + 0.005


def test_no_pusher_path_touches_a_still_object() -> None:
    """A goal's "still" objects are a hard limit for the pusher itself: in every mode,
    the plan and its alternatives keep the pusher's disc off the still object's disc
    (beyond the 1 cm margin), though pushing it would be cheaper (here: unconstrained
    explore pushes it)."""
    scene = _scene([0.5, 0.5, 0, 0])
    free = plan_scene(DYN, scene, _req(mode=PlanMode.EXPLORE, goal=None, n_alternatives=5))

    def clearance(res: object, i: int) -> float:
        paths = [a.push.path_xy for a in res.alternatives]
        return (
            min(float(np.linalg.norm(np.asarray(p) - POS[i], axis=-1).min()) for p in paths)
            - D[i] / 2
            - 0.05
        )

    assert free.ok and clearance(free, 1) < 0.01  # the explorer's pushes touch object 1
    for mode, goal in (
        (PlanMode.EXPLORE, Goal(still=(1,))),
        (PlanMode.TASK, Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), still=(1,))),
        (PlanMode.AUTO, Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), still=(1, 2))),
    ):
        res = plan_scene(DYN, scene, _req(mode=mode, goal=goal, n_alternatives=5))
        assert res.ok, res.message
        for i in goal.still:
            assert clearance(res, i) >= 0.01 - 1e-9, (mode, i)
    boxed = Goal(targets=(ObjectTarget(0, (0.0, 0.15), 0.02),), still=(0,))
    with pytest.raises(PlanRequestError):  # a target that must also stay still
        plan_scene(DYN, scene, _req(goal=boxed))


def test_a_plan_over_its_time_budget_says_so() -> None:
    """The budget is soft at the low end (one population, one verified push): a plan that
    overran it says by how much, and stays a success."""
    res = plan_scene(DYN, _scene(), _req(time_budget_s=1e-3, sample_budget=None))
    assert res.ok, res.message
    assert res.planning_time_s > 1e-3 and "over the 0.001 s time budget" in res.message
    roomy = plan_scene(DYN, _scene(), _req(time_budget_s=30.0, sample_budget=40))
    assert roomy.ok and "over the" not in roomy.message


def test_explore_focus_moves_draw_weight_to_objects_in_uncertain_pairs() -> None:
    from planner.shell import _entropy_focus, _layout

    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    b[0, 1] = b[1, 0] = [0.5, 0.5, 0, 0]  # only the pair (0, 1) is uncertain
    layout = _layout(_scene(), POS, None, PlanMode.EXPLORE)
    focused = _entropy_focus(layout, b, 0.5)
    np.testing.assert_allclose(focused.focus, [0.5 / 3 + 0.25, 0.5 / 3 + 0.25, 0.5 / 3])
    assert _entropy_focus(layout, _certain(), 1.0) is layout  # no entropy: unchanged


def _certain() -> np.ndarray:
    b = np.zeros((3, 3, 4))
    b[..., 0] = 1.0
    return b
