"""plan / explore on the real BRDPN (untrained nets: the wiring, not the model's skill)."""

from __future__ import annotations

import numpy as np
import pytest

from brdpn.api import BRDPN
from planner.api import (
    Goal,
    ObjectTarget,
    PlanMode,
    PlanRequest,
    PlanRequestError,
    PlanStatus,
    explore,
    plan,
)
from planner.hypotheses import one_hot
from planner.shell import PushPlanner
from planner.ur10 import REST_Q

POS = np.array([[0.0, 0.0], [0.13, 0.02], [-0.15, 0.12], [0.1, 0.2]])
D = np.array([0.1, 0.12, 0.09, 0.1])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model() -> BRDPN:
    return BRDPN.untrained("mixed", seed=0)


def _observed(model: BRDPN, allowed: np.ndarray | None = None):  # -> BeliefState
    state = model.new_belief(D, 0.1, allowed)
    return model.observe(state, np.repeat(POS[None], 3, 0), np.tile([[0.0, -0.3]], (3, 1)))


def _req(**kw: object) -> PlanRequest:
    base = {
        "q_start": tuple(REST_Q),
        "goal": Goal(targets=(ObjectTarget(0, (0.0, 0.1), 0.03),)),
        "mode": PlanMode.TASK,
        "time_budget_s": None,
        "sample_budget": 24,
        "n_hypotheses": 4,
        "seed": 3,
    }
    base.update(kw)
    return PlanRequest(**base)


def test_plan_on_brdpn_returns_a_full_seeded_result(model: BRDPN) -> None:
    state = _observed(model)
    res = plan(model, state, _req())
    assert res.status is PlanStatus.SUCCESS, res.message
    assert res.model_version == model.version and res.seed == 3
    np.testing.assert_array_equal(res.trajectory.q[0], REST_Q)
    H = len(res.hypothesis_weights)
    assert 1 < H <= 4 and res.hypotheses.shape == (H, 4, 4)
    assert res.hypothesis_weights.sum() == pytest.approx(1.0)
    T1 = len(res.pred_t)
    assert res.pred_mean.shape == res.pred_std.shape == (T1, 4, 2)
    np.testing.assert_allclose(res.pred_mean[0], POS)  # frame 0 is the observed state
    assert np.isfinite(res.expected_cost) and res.info_gain >= 0.0
    again = plan(model, state, _req())
    assert again.push.params == res.push.params
    np.testing.assert_array_equal(again.pred_mean, res.pred_mean)
    np.testing.assert_array_equal(again.trajectory.q, res.trajectory.q)


def test_certain_belief_prediction_is_the_models_own_rollout(model: BRDPN) -> None:
    allowed = np.zeros((4, 4, 4), dtype=bool)
    allowed[..., 0] = True  # only "none": the belief is certain
    state = _observed(model, allowed)
    res = plan(model, state, _req())
    assert res.ok and len(res.hypothesis_weights) == 1 and res.info_gain == 0.0
    assert res.pred_std.max() == 0.0
    rel = one_hot(np.zeros((1, 4, 4), dtype=int), model.n_classes)
    direct = model.rollout(POS, np.zeros((4, 2)), res.pred_hand[None], D, rel, 0.1)[0]
    np.testing.assert_allclose(res.pred_mean[1:], direct, atol=1e-6)  # float32 batches


def test_explore_and_auto_on_brdpn(model: BRDPN) -> None:
    state = _observed(model)
    ex = explore(model, state, _req(goal=None))
    assert ex.ok and ex.mode is PlanMode.EXPLORE and ex.info_gain > 0.0
    auto = plan(model, state, _req(mode=PlanMode.AUTO))
    assert auto.ok and auto.mode in (PlanMode.EXPLORE, PlanMode.TASK)
    assert auto.mode_reason.startswith("auto: " + auto.mode.value)
    again = plan(model, state, _req(mode=PlanMode.AUTO))
    assert again.push.params == auto.push.params and again.mode_reason == auto.mode_reason
    task = plan(model, state, _req())
    if auto.mode is PlanMode.TASK:  # the task search of auto is task mode's, sample for sample
        assert auto.push.params == task.push.params
    last = plan(model, state, _req(mode=PlanMode.AUTO, pushes_left=1))
    assert last.mode is PlanMode.TASK and "1 push(es) left" in last.mode_reason
    assert last.push.params == task.push.params


def test_auto_on_a_certain_brdpn_belief_is_task_mode(model: BRDPN) -> None:
    allowed = np.zeros((4, 4, 4), dtype=bool)
    allowed[..., 0] = True  # only "none": the belief is certain
    state = _observed(model, allowed)
    auto = plan(model, state, _req(mode=PlanMode.AUTO))
    task = plan(model, state, _req())
    assert auto.mode is PlanMode.TASK and "certain belief" in auto.mode_reason
    assert auto.push.params == task.push.params


def test_fixed_joint_model_plans_with_two_classes() -> None:
    fixed = BRDPN.untrained("fixed", seed=1)
    state = _observed(fixed)
    res = plan(fixed, state, _req())
    assert res.ok
    assert set(np.unique(res.hypotheses)) <= {0, 1}


def test_unobserved_state_and_bad_goal_are_refused(model: BRDPN) -> None:
    with pytest.raises(PlanRequestError) as info:
        plan(model, model.new_belief(D, 0.1), _req())
    assert info.value.field == "state"
    with pytest.raises(ValueError, match=r"^goal\.targets\[0\]\.index"):
        plan(model, _observed(model), _req(goal=Goal(targets=(ObjectTarget(4, (0, 0)),))))


def test_push_planner_warm_starts_from_the_rest_of_its_sequence(model: BRDPN) -> None:
    planner = PushPlanner(model)
    state = _observed(model)
    first = planner.plan(state, _req(n_pushes=2, sample_budget=16))
    assert first.ok and len(first.sequence) == 2
    assert planner.warm_start == (first.sequence[1].params,)
    second = planner.plan(state, _req(n_pushes=1, sample_budget=8))
    assert second.ok and planner.warm_start == ()
