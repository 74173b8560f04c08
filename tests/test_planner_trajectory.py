"""Candidate push -> UR10 IK -> chained Ruckig segments: limits, continuity, rejection."""

from __future__ import annotations

import numpy as np
import pytest

from planner import candidates as cand
from planner.config import PushSpace
from planner.timing import JointTrajectory
from planner.trajectory import UnreachableError, build_trajectory, concat_at_rest
from planner.ur10 import (
    LIMITS,
    LINK_CLEARANCE_M,
    REST_Q,
    TOOL_DOWN_COS,
    fk,
    ik_path,
    pose_margins,
)

DT = 0.008
SPACE = PushSpace()


def _path(U: list[float]) -> np.ndarray:
    return cand.contact_paths(np.asarray([U]), SPACE)[0][0]


def _check_limits_and_continuity(traj: JointTrajectory) -> None:
    tol = 1e-6
    assert np.allclose(np.diff(traj.t), DT)  # one fixed step, across every join
    assert (np.abs(traj.qd) <= LIMITS.qd_max + tol).all()
    assert (np.abs(traj.qdd) <= LIMITS.qdd_max + tol).all()
    assert (traj.q >= LIMITS.q_min).all() and (traj.q <= LIMITS.q_max).all()
    # continuity: no sample-to-sample jump beyond what the velocity limit allows
    assert (np.abs(np.diff(traj.q, axis=0)) <= LIMITS.qd_max * DT + 1e-6).all()
    assert (np.abs(np.diff(traj.qd, axis=0)) <= LIMITS.qdd_max * DT + 1e-6).all()
    jerk = np.abs(np.diff(traj.qdd, axis=0)) / DT
    assert (jerk <= LIMITS.qddd_max * 1.01 + 1e-6).all()
    assert np.abs(traj.qd[[0, -1]]).max() < 1e-9  # starts and ends at rest


@pytest.mark.parametrize(
    "params",
    [
        [0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0],  # straight, away from the base
        [0.2, 0.1, np.pi, 0.25, 0.05, -0.05],  # zig-zag, across the table
    ],
)
def test_push_trajectory_starts_at_q_start_within_limits_and_follows_the_path(
    params: list[float],
) -> None:
    path = _path(params)
    q_start = REST_Q + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2])
    plan = build_trajectory(path, q_start, 0.2, SPACE, DT)
    traj = plan.trajectory
    np.testing.assert_array_equal(traj.q[0], q_start)
    _check_limits_and_continuity(traj)
    names = [p.name for p in plan.phases]
    assert names == ["approach", "contact", "retreat"]
    assert plan.phases[0].i0 == 0 and plan.phases[-1].i1 == len(traj.t)
    for a, b in zip(plan.phases[:-1], plan.phases[1:], strict=True):
        assert a.i1 == b.i0 and a.t1 == b.t0
    c = plan.phases[1]
    xyz = plan.pusher_xyz[c.i0 : c.i1 + 1]
    np.testing.assert_allclose(xyz[:, 2], SPACE.push_z, atol=1e-3)
    np.testing.assert_allclose(xyz[0, :2], path[0], atol=1e-3)
    np.testing.assert_allclose(xyz[-1, :2], path[-1], atol=1e-3)
    assert plan.path_error_m < 4e-3
    np.testing.assert_allclose(plan.pusher_xyz, fk(traj.q)[:, :3, 3])
    # before contact the pusher comes down from above; after it, it lifts
    assert plan.pusher_xyz[c.i0 - 1, 2] > SPACE.push_z - 1e-4
    assert plan.pusher_xyz[-1, 2] == pytest.approx(SPACE.push_z + SPACE.approach_height, abs=1e-3)
    # the contact phase lasts as long as the Cartesian profile of the path
    assert c.t1 - c.t0 >= np.linalg.norm(np.diff(path, axis=0), axis=1).sum() / 0.2


def test_unreachable_push_is_rejected_with_a_reason() -> None:
    far = _path([0.0, 0.6, 0.0, 0.2, 0.0, 0.0])  # 1.35 m from the base: beyond the reach
    with pytest.raises(UnreachableError, match="unreachable"):
        build_trajectory(far, REST_Q, 0.2, SPACE, DT)
    near = _path([0.0, -0.7, 0.0, 0.1, 0.0, 0.0])  # over the base itself
    with pytest.raises(UnreachableError):
        build_trajectory(near, REST_Q, 0.2, SPACE, DT)


@pytest.mark.parametrize(
    "q_start",
    [
        np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0]),  # UR's upright home pose
        REST_Q + np.array([0.0, 0.0, 0.0, 0.0, np.pi, 0.0]),  # wrist 2 half a turn off
    ],
)
def test_a_start_off_the_branch_pushes_tool_down_with_the_arm_above_the_table(
    q_start: np.ndarray,
) -> None:
    """Seeded from these starts, IK used to land on a tool-up branch with joints under the
    table; the approach now falls back to the rest pose's branch."""
    plan = build_trajectory(_path([0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0]), q_start, 0.2, SPACE, DT)
    np.testing.assert_array_equal(plan.trajectory.q[0], q_start)
    _, down, lowest = pose_margins(plan.trajectory.q)
    assert lowest.min() >= LINK_CLEARANCE_M - 1e-6
    low = plan.pusher_xyz[:, 2] < SPACE.push_z + 0.5 * SPACE.approach_height
    assert low.any() and down[low].min() >= TOOL_DOWN_COS


def test_a_start_with_a_low_tilted_tool_is_refused_with_a_reason() -> None:
    """q = 0 holds the tool horizontal 1 cm above the table: no tool-down lift exists."""
    with pytest.raises(UnreachableError, match="straight down"):
        build_trajectory(_path([0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0]), np.zeros(6), 0.2, SPACE, DT)


def test_concat_at_rest_holds_off_grid_ends_to_the_next_step() -> None:
    q = np.zeros((3, 6))
    a = JointTrajectory(np.array([0.0, 0.1, 0.15]), q, q * 0, q * 0, 0.1)
    b = JointTrajectory(np.array([0.0, 0.1, 0.2]), q + 1, q * 0, q * 0, 0.1)
    traj, starts = concat_at_rest([a, b], 0.1)
    np.testing.assert_allclose(traj.t, [0.0, 0.1, 0.2, 0.3, 0.4])
    assert starts == [0, 2]
    assert len(traj.q) == 5


def test_a_low_start_lifts_straight_up_before_moving_over() -> None:
    low = ik_path(np.array([[0.2, 0.2]]), SPACE.push_z, REST_Q).q[0]  # after some push
    plan = build_trajectory(_path([-0.2, 0.0, 0.0, 0.15, 0.0, 0.0]), low, 0.2, SPACE, DT)
    _check_limits_and_continuity(plan.trajectory)
    np.testing.assert_array_equal(plan.trajectory.q[0], low)
    xyz = plan.pusher_xyz[: plan.phases[1].i0]
    low_z = SPACE.push_z + 0.5 * SPACE.approach_height
    low = xyz[:, 2] < low_z
    away = np.linalg.norm(xyz[:, :2] - [0.2, 0.2], axis=-1) > 0.01
    near_push = np.linalg.norm(xyz[:, :2] - [-0.2, 0.0], axis=-1) < 0.01
    assert not (low & away & ~near_push).any()  # low only above the old or the new point
    first_high = np.flatnonzero(~low)[0]
    assert not away[:first_high].any()  # it rose straight up from where it was


def test_a_moving_start_is_the_first_sample_and_brakes_within_the_limits() -> None:
    path = _path([0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0])
    qd0 = np.array([0.5, -0.4, 0.3, 0.2, -0.2, 0.6])
    qdd0 = np.array([-0.5, 0.3, 0.0, 0.0, 0.4, -0.3])
    plan = build_trajectory(path, REST_Q, 0.2, SPACE, DT, qd_start=qd0, qdd_start=qdd0)
    traj = plan.trajectory
    np.testing.assert_array_equal(traj.q[0], REST_Q)
    np.testing.assert_allclose(traj.qd[0], qd0, atol=1e-9)
    np.testing.assert_allclose(traj.qdd[0], qdd0, atol=1e-9)
    rest = build_trajectory(path, REST_Q, 0.2, SPACE, DT).trajectory
    assert not np.allclose(traj.q[1], rest.q[1])
    tol = 1e-6  # _check_limits_and_continuity but for the start at rest
    assert np.allclose(np.diff(traj.t), DT)
    assert (np.abs(traj.qd) <= LIMITS.qd_max + tol).all()
    assert (np.abs(traj.qdd) <= LIMITS.qdd_max + tol).all()
    assert (np.abs(np.diff(traj.q, axis=0)) <= LIMITS.qd_max * DT + tol).all()
    assert (np.abs(np.diff(traj.qd, axis=0)) <= LIMITS.qdd_max * DT + tol).all()
    assert (np.abs(np.diff(traj.qdd, axis=0)) / DT <= LIMITS.qddd_max * 1.01 + tol).all()
    assert np.abs(traj.qd[-1]).max() < 1e-9
    c = plan.phases[1]
    np.testing.assert_allclose(plan.pusher_xyz[c.i0, :2], path[0], atol=1e-3)


def test_a_low_start_moving_sideways_lifts_in_place_or_is_refused() -> None:
    """After a push the pusher is low; a slow base rotation brakes within 1 cm of where it
    was, a fast one (0.5 rad/s, about 0.4 m/s at the pusher) would sweep the table."""
    low = ik_path(np.array([[0.2, 0.2]]), SPACE.push_z, REST_Q).q[0]
    path = _path([-0.2, 0.0, 0.0, 0.15, 0.0, 0.0])

    def low_drift(plan: object) -> float:  # farthest the low lift gets from where it was
        xyz = plan.pusher_xyz[: plan.phases[1].i0]
        low_part = xyz[:, 2] < SPACE.push_z + 0.5 * SPACE.approach_height
        near_push = np.linalg.norm(xyz[:, :2] - [-0.2, 0.0], axis=-1) < 0.01
        return float(np.linalg.norm(xyz[low_part & ~near_push, :2] - [0.2, 0.2], axis=-1).max())

    slow = build_trajectory(path, low, 0.2, SPACE, DT, qd_start=np.array([0.1, 0, 0, 0, 0, 0]))
    rest = build_trajectory(path, low, 0.2, SPACE, DT)
    assert slow.trajectory.qd[0, 0] == pytest.approx(0.1)
    assert low_drift(rest) + 0.002 < low_drift(slow) <= 0.01
    with pytest.raises(UnreachableError, match=r"dips low away .* slow it, or lift the pusher"):
        build_trajectory(path, low, 0.2, SPACE, DT, qd_start=np.array([0.5, 0, 0, 0, 0, 0]))


def test_a_start_whose_velocity_overshoots_its_limit_is_refused() -> None:
    """At the velocity limit and accelerating, the jerk limit lets the velocity climb
    8 % over it before the acceleration is back to 0 (the request check refuses this
    start first; the trajectory is checked too)."""
    qd, qdd = np.zeros(6), np.zeros(6)
    qd[3], qdd[3] = LIMITS.qd_max[3], LIMITS.qdd_max[3]
    path = _path([0.0, -0.15, np.pi / 2, 0.2, 0.0, 0.0])
    with pytest.raises(UnreachableError, match=r"over_limits: joint 3's velocity 3\.39"):
        build_trajectory(path, REST_Q, 0.2, SPACE, DT, qd_start=qd, qdd_start=qdd)


def test_a_low_start_moving_down_is_refused_before_the_tip_goes_through_the_table() -> None:
    """From the low pose after a push, the tip moving down at 0.2 m/s brakes 9 mm under
    the table top (no joint frame check sees the tip); at 0.05 m/s it stops above it."""
    low = ik_path(np.array([[0.2, 0.2]]), SPACE.push_z, REST_Q).q[0]
    path = _path([-0.2, 0.0, 0.0, 0.15, 0.0, 0.0])
    down = np.array([0.0, 0.154, 0.092, 0.0, 0.0, 0.0])  # d(tip z)/dq: 0, -0.96, -0.57
    with pytest.raises(UnreachableError, match=r"pusher_too_low: .* 8\.\d mm under"):
        build_trajectory(path, low, 0.2, SPACE, DT, qd_start=down)
    slow = build_trajectory(path, low, 0.2, SPACE, DT, qd_start=down / 4)
    assert slow.pusher_xyz[:, 2].min() > 0.0


def test_a_moving_low_start_may_not_drift_into_a_box_it_did_not_start_in() -> None:
    """The lift out of a low start is exempt from keep-out for the boxes the pusher's disc
    starts in only: moving, the lift is not straight up."""
    low = ik_path(np.array([[0.2, 0.2]]), SPACE.push_z, REST_Q).q[0]
    path = _path([-0.2, 0.0, 0.0, 0.15, 0.0, 0.0])
    qd = np.array([-0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    free = build_trajectory(path, low, 0.2, SPACE, DT, qd_start=qd)
    xyz = free.pusher_xyz
    up = int(np.flatnonzero(xyz[:, 2] >= SPACE.push_z + SPACE.approach_height - 0.005)[0])
    lift = xyz[:up][xyz[:up, 2] < SPACE.push_z + 0.5 * SPACE.approach_height]
    d = lift[:, :2] - [0.2, 0.2]
    u = d[np.argmax(np.linalg.norm(d, axis=1))]
    assert np.linalg.norm(u) > 0.004  # the moving lift drifts
    centre = np.array([0.2, 0.2]) + u / np.linalg.norm(u) * (0.025 + 0.002 + 0.05)
    box = ((centre - 0.05)[None], (centre + 0.05)[None])  # 2 mm beyond the start's disc
    build_trajectory(path, low, 0.2, SPACE, DT, keep_out=box, pusher_radius=0.025)  # at rest
    with pytest.raises(UnreachableError, match="pusher_in_keep_out"):
        build_trajectory(path, low, 0.2, SPACE, DT, keep_out=box, pusher_radius=0.025,
                         qd_start=qd)  # fmt: skip


def test_the_low_pusher_keeps_its_disc_out_of_keep_out_boxes() -> None:
    """Starting low inside a box, the lift out of it is allowed; every other low sample of
    the executed pusher keeps its 5 cm disc out of the box, or the push is refused."""
    low_start = ik_path(np.array([[0.2, 0.2]]), SPACE.push_z, REST_Q).q[0]
    box = (np.array([[0.15, 0.15]]), np.array([[0.25, 0.25]]))  # around the low start
    path = _path([-0.2, 0.0, 0.0, 0.15, 0.0, 0.0])
    plan = build_trajectory(path, low_start, 0.2, SPACE, DT, keep_out=box, pusher_radius=0.05)
    xyz = plan.pusher_xyz
    low = xyz[:, 2] < SPACE.push_z + 0.5 * SPACE.approach_height
    gap = np.maximum(np.maximum(box[0] - xyz[:, :2], xyz[:, :2] - box[1]), 0.0)
    clear = np.sqrt((gap**2).sum(-1))
    first_high = np.flatnonzero(~low)[0]
    assert clear[:first_high].min() == 0.0  # it starts inside, and lifts out of it
    assert clear[first_high:][low[first_high:]].min() >= 0.05
    # a box 3 cm beside the push's start: the descent's disc overlaps it
    beside = (np.array([[-0.25, 0.03]]), np.array([[-0.15, 0.1]]))
    with pytest.raises(UnreachableError, match="pusher_in_keep_out"):
        build_trajectory(path, REST_Q, 0.2, SPACE, DT, keep_out=beside, pusher_radius=0.05)
    build_trajectory(path, REST_Q, 0.2, SPACE, DT, keep_out=beside, pusher_radius=0.02)
