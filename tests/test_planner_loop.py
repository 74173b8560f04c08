"""Closed loop on the real simulator: plan on BRDPN, push with the simulated UR10, observe."""

from __future__ import annotations

import numpy as np
import pytest

from brdpn.api import BRDPN
from brdpn.joints import JointType
from planner.api import Goal, ObjectTarget, PlanMode, PlanRequest
from planner.loop import closed_loop, observe_at_rest
from planner.ur10 import REST_Q
from sim.scenes import JointSpec, Scene
from sim.world import World, WorldConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_world_runs_a_plans_joint_trajectory_and_records_its_contact() -> None:
    """What a controller does with a plan: the arm follows the returned trajectory (the
    pusher within a few mm of the planned one at every recorded frame) and the recording
    covers the contact phase frame for frame, so it lines up with the prediction."""
    from planner.candidates import contact_paths
    from planner.config import PushSpace
    from planner.trajectory import build_trajectory

    space = PushSpace()
    path = contact_paths(np.asarray([[0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0]]), space)[0][0]
    plan = build_trajectory(path, REST_Q, 0.2, space, 0.008)
    c = plan.phases[1]
    scene = Scene(diameters=np.array([0.1]), positions=np.array([[0.0, 0.0]]), joints=())
    with World(WorldConfig(arm=True)) as world:
        world.reset(scene)
        world.arm.reset(REST_Q)
        tr = plan.trajectory
        rec = world.execute_trajectory(tr.t, tr.q, tr.qd, (c.t0, c.t1))
        end_q = world.arm.joint_positions()
        world.arm.reset(REST_Q)
        longer = world.execute_trajectory(tr.t, tr.q, tr.qd, (c.t0, c.t1), frames=200)
        with pytest.raises(ValueError, match="starts"):  # the arm is no longer at q[0]
            world.execute_trajectory(tr.t, tr.q, tr.qd, (c.t0, c.t1))
    T = int(np.floor((c.t1 - c.t0) / 0.05 + 1e-9)) + 1
    assert rec.pos.shape == (T, 1, 2) and len(rec.hand) == T
    want = np.array([np.interp(c.t0 + 0.05 * np.arange(T), tr.t, plan.pusher_xyz[:, i])
                     for i in range(2)]).T  # fmt: skip
    assert np.abs(rec.hand - want).max() < 0.005  # the arm tracks the plan
    assert np.linalg.norm(rec.pos[-1, 0] - rec.pos[0, 0]) > 0.05  # and pushed the object
    np.testing.assert_allclose(end_q, tr.q[-1], atol=0.02)  # it ran the retreat too
    assert rec.arm_t[0] == pytest.approx(tr.t[0] - c.t0)  # arm_t on the frames' clock
    # frames past the trajectory's end: the arm holds its last pose while they are taken
    assert len(longer.t) == 200 and longer.t[-1] > tr.t[-1] - c.t0
    np.testing.assert_allclose(longer.hand[-1], plan.pusher_xyz[-1, :2], atol=0.005)


@pytest.mark.parametrize("execute", ["trajectory", "path"])
def test_two_rounds_with_the_simulated_arm(execute: str) -> None:
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [-0.2, 0.12]])
    d = np.array([0.1, 0.1, 0.1])
    joint = JointSpec(0, 1, JointType.FIXED, pivot=pos[:2].mean(0), axis=np.zeros(2))
    scene = Scene(diameters=d, positions=pos, joints=(joint,))
    model = BRDPN.untrained("mixed", seed=0)
    state = observe_at_rest(model, model.new_belief(d, 0.1), pos)
    req = PlanRequest(
        q_start=tuple(REST_Q),
        goal=Goal(targets=(ObjectTarget(2, (-0.2, 0.25), 0.03),)),
        mode=PlanMode.TASK,
        time_budget_s=None,
        sample_budget=12,
        n_hypotheses=3,
        seed=5,
    )
    with World(WorldConfig(arm=True)) as world:
        world.reset(scene)
        steps, final = closed_loop(model, world, state, req, max_pushes=2, execute=execute)
        q_after = world.arm.joint_positions()
    assert 1 <= len(steps) <= 2
    for k, s in enumerate(steps):
        assert s.result.ok, s.result.message
        assert s.result.seed == 5 + k
        assert s.pos.shape[1:] == (3, 2) and len(s.pos) == len(s.hand) >= 2
        np.testing.assert_allclose(s.hand[0], s.result.push.path_xy[0], atol=0.01)
        assert np.isfinite(s.prediction_error_m)
        assert s.belief.shape == (3, 3, 4)
    if len(steps) == 2:  # the second plan started where the arm was after the first push
        np.testing.assert_allclose(steps[1].result.q_start, steps[1].result.trajectory.q[0])
        assert not np.allclose(steps[1].result.q_start, REST_Q)
    assert final.n_frames == state.n_frames + sum(len(s.pos) for s in steps)
    assert q_after.shape == (6,)


def test_the_loop_stops_with_the_failed_plan_when_nothing_is_reachable() -> None:
    pos = np.array([[0.0, 0.6], [0.15, 0.6]])  # beyond the pusher's workspace
    d = np.array([0.1, 0.1])
    model = BRDPN.untrained("mixed", seed=0)
    state = observe_at_rest(model, model.new_belief(d, 0.1), pos)
    req = PlanRequest(
        q_start=tuple(REST_Q),
        goal=Goal(targets=(ObjectTarget(0, (0.0, 0.65), 0.03),)),
        mode=PlanMode.TASK,
        time_budget_s=None,
        sample_budget=12,
        n_hypotheses=2,
    )
    with World(WorldConfig(arm=False)) as world:
        world.reset(Scene(diameters=d, positions=pos))
        steps, final = closed_loop(model, world, state, req, max_pushes=3)
    assert len(steps) == 1 and not steps[0].result.ok
    assert steps[0].result.status.value == "no_reachable_candidate"
    assert steps[0].pos.shape == (0, 2, 2) and final.n_frames == state.n_frames


def test_only_the_first_round_plans_from_the_callers_moving_start() -> None:
    """A request's qd_start is the arm's state now: after a push the arm is at rest, so the
    later rounds plan from rest (they kept the first round's velocities before)."""
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [-0.2, 0.12]])
    d = np.array([0.1, 0.1, 0.1])
    model = BRDPN.untrained("mixed", seed=0)
    state = observe_at_rest(model, model.new_belief(d, 0.1), pos)
    qd = (0.2, -0.1, 0.1, 0.0, 0.0, 0.3)
    req = PlanRequest(
        q_start=tuple(REST_Q),
        goal=Goal(targets=(ObjectTarget(2, (0.12, 0.12), 0.01),)),  # 32 cm: two pushes
        mode=PlanMode.TASK,
        time_budget_s=None,
        sample_budget=12,
        n_hypotheses=2,
        seed=5,
        qd_start=qd,
    )
    with World(WorldConfig(arm=False)) as world:
        world.reset(Scene(diameters=d, positions=pos))
        steps, _ = closed_loop(model, world, state, req, max_pushes=2, execute="path")
    assert len(steps) == 2 and all(s.result.ok for s in steps), steps[-1].result.message
    np.testing.assert_allclose(steps[0].result.trajectory.qd[0], qd, atol=1e-9)
    assert np.abs(steps[1].result.trajectory.qd[0]).max() == 0.0
