"""From a contact path to the UR10 joint trajectory a robot controller runs.

    contact path (M, 2) at table height
      -> UR10 IK above the start point and down a vertical descent (ur10.ik_path)
      -> the push as the simulator times it (timing.time_push's steps): a 1-DoF Ruckig
         profile along the path, IK at its waypoints every WAYPOINT_DT, chained segments
         at the Cartesian durations
      -> IK of a vertical lift at the end
      -> chained Ruckig state-to-state segments under the joint limits (timing.chain_segments):
         approach  q_start (-> straight up if low) -> above the start -> down to it
         contact   the timed push                                        (Cartesian timing)
         retreat   lift straight up                                      (time-optimal)
      -> one JointTrajectory at a fixed step, with phase markers and the pusher's path (FK)

Each part ends at rest, and every part but the approach starts at rest (the approach
starts in the request's state, which may be moving); a part's end state is held to the
next step of the common clock, so the parts join continuously on one fixed-step grid.

Shapes: M path points, S trajectory samples, D arm joints (6).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planner.api import Phase
from planner.candidates import point_box_distance
from planner.config import PushSpace
from planner.timing import WAYPOINT_DT, JointTrajectory, chain_segments, time_cartesian_path
from planner.ur10 import (
    LIMITS,
    LINK_CLEARANCE_M,
    REST_Q,
    TOOL_DOWN_COS,
    ArmLimits,
    fk,
    ik_path,
    pose_margins,
)

__all__ = ["FRAME_DT", "RobotPlan", "UnreachableError", "build_trajectory", "concat_at_rest"]

FRAME_DT: float = 0.05
"""Model frame period (s), `brdpn.api.FRAME_DT`: predicted frames are this far apart."""

TIP_BELOW_TABLE_M: float = 0.001
"""How far under the table top a trajectory may take the pusher's tip (m), unless it
starts lower: the contact phase runs at `PushSpace.push_z` (5 mm above)."""

_DESCENT_STEPS = 3
_MAX_PATH_ERROR_M = 0.006
_NEAR_M = 0.01  # a low pusher must be this close (xy) to the push's start or end, or to
# where it already was (the lift); `candidates.KEEP_OUT_MARGIN_M` is sized from these two


class UnreachableError(ValueError):
    """A push the arm cannot execute (IK, joint limits or timing); the message says why."""


@dataclass(frozen=True, eq=False)
class RobotPlan:
    """A push as the arm executes it.

    Shapes: pusher_xyz (S, 3) tool point along ``trajectory`` (table frame).
    """

    trajectory: JointTrajectory
    phases: tuple[Phase, ...]
    pusher_xyz: np.ndarray
    contact_t0: float  # trajectory time at which the contact phase (and the model) starts
    path_error_m: float  # largest distance of the contact phase's pusher from the path
    timings: dict[str, float]


def concat_at_rest(parts: list[JointTrajectory], dt: float) -> tuple[JointTrajectory, list[int]]:
    """Join trajectories that each end at rest (and, but the first, start at rest) on one
    clock of step ``dt``.

    The end state of each part (at rest) is moved to the next multiple of dt, and the next
    part's first sample (the same state) is dropped.

    Shapes: -> JointTrajectory with q (S, D), and the sample index where each part starts.
    """
    t_all, q_all, qd_all, qdd_all, starts = [], [], [], [], []
    offset, n = 0, 0
    for k, p in enumerate(parts):
        steps = np.round(p.t / dt).astype(int)
        if abs(p.t[-1] - steps[-1] * dt) > 1e-9:  # end off the grid: hold it to the next step
            steps[-1] = int(np.floor(p.t[-1] / dt + 1e-9)) + 1
        first = 0 if k == 0 else 1  # a later part's first sample repeats the previous end
        starts.append(max(n - first, 0))
        t_all.append((offset + steps[first:]) * dt)
        q_all.append(p.q[first:])
        qd_all.append(p.qd[first:])
        qdd_all.append(p.qdd[first:])
        n += len(p.t) - first
        offset += steps[-1]
    traj = JointTrajectory(
        t=np.concatenate(t_all),
        q=np.concatenate(q_all),
        qd=np.concatenate(qd_all),
        qdd=np.concatenate(qdd_all),
        dt=dt,
    )
    return traj, starts


def _lap(timings: dict[str, float], name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] += now - since
    return now


def _ik(xy: np.ndarray, z: float, seed: np.ndarray, what: str, limits: ArmLimits) -> np.ndarray:
    res = ik_path(xy, z, seed, limits=limits)
    if not res.ok:
        raise UnreachableError(f"{what}: {res.reason}")
    return res.q


def _distance_to_path(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of points to a polyline. Shapes: p (S, 2), path (M, 2) -> (S,)."""
    a, b = path[:-1], path[1:]  # (M-1, 2)
    ab = b - a
    u = np.clip(((p[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    closest = a + u[..., None] * ab  # (S, M-1, 2)
    return np.linalg.norm(p[:, None] - closest, axis=-1).min(-1)


def _check_arm(
    t: np.ndarray,
    tip_z: np.ndarray,
    down: np.ndarray,
    lowest: np.ndarray,
    low: np.ndarray,
    lift_end: int,
) -> None:
    """Raise `UnreachableError` where the timed trajectory takes the arm or the pusher too
    low or tilts a low tool.

    Every sample keeps each joint at least `LINK_CLEARANCE_M` above the table, or no lower
    than the start pose already had it (a start below the clearance may only rise), and
    the pusher's tip no more than `TIP_BELOW_TABLE_M` under the table top, or no lower than
    it started ("pusher_too_low": a start moving down brakes through the table). Every
    ``low`` sample (tool point below half the approach height) has the tool pointing down
    (`TOOL_DOWN_COS`), except the lift out of a low start (the samples before ``lift_end``).

    Shapes: t, tip_z, down, lowest, low (S,).
    """
    tip_floor = min(-TIP_BELOW_TABLE_M, float(tip_z[0])) - 1e-6
    under = np.flatnonzero(tip_z < tip_floor)
    if len(under):
        k = int(under[np.argmin(tip_z[under])])
        raise UnreachableError(
            f"pusher_too_low: the pusher's tip comes {-tip_z[k] * 1000:.1f} mm under the"
            f" table top at t = {t[k]:.2f} s"
        )
    floor = min(LINK_CLEARANCE_M, float(lowest[0])) - 1e-6
    below = np.flatnonzero(lowest < floor)
    if len(below):
        k = int(below[0])
        raise UnreachableError(
            f"arm_too_low: an arm joint comes {lowest[k]:.3f} m above the table at t ="
            f" {t[k]:.2f} s (clearance {LINK_CLEARANCE_M:.2f} m)"
        )
    tilted = low & (down < TOOL_DOWN_COS)
    tilted[:lift_end] = False
    if tilted.any():
        k = int(np.flatnonzero(tilted)[0])
        angle = np.rad2deg(np.arccos(np.clip(down[k], -1.0, 1.0)))
        raise UnreachableError(
            f"tool_not_down: the low tool points {angle:.0f} deg away from straight down"
            f" at t = {t[k]:.2f} s"
        )


def _check_limits(traj: JointTrajectory, limits: ArmLimits) -> None:
    """Raise `UnreachableError` where a sample's joint velocity or acceleration is over the
    limits (a moving start the request check let through; Ruckig keeps the rest within)."""
    for name, values, bound in (("velocity", traj.qd, limits.qd_max),
                                ("acceleration", traj.qdd, limits.qdd_max)):  # fmt: skip
        over = np.abs(values) - bound
        if over.max() > 1e-6:
            k, j = np.unravel_index(int(np.argmax(over)), over.shape)
            raise UnreachableError(
                f"over_limits: joint {j}'s {name} {values[k, j]:.3f} is over its limit"
                f" {bound[j]:.3f} at t = {traj.t[k]:.2f} s"
            )


def build_trajectory(
    path_xy: np.ndarray,
    q_start: np.ndarray,
    speed: float,
    space: PushSpace,
    dt: float,
    limits: ArmLimits = LIMITS,
    keep_out: tuple[np.ndarray, np.ndarray] | None = None,
    pusher_radius: float = 0.0,
    qd_start: np.ndarray | None = None,
    qdd_start: np.ndarray | None = None,
) -> RobotPlan:
    """The full joint trajectory of one push, from the start state (``q_start``,
    ``qd_start``, ``qdd_start``; None: at rest) back to rest.

    A moving start brakes into the approach: Ruckig's first segment runs from that state to
    the approach's first waypoint within the limits, and every check below applies to it
    (a low, moving pusher that drifts away from where it was is refused).

    ``keep_out`` (lo, hi), each (R, 2): boxes the pusher's disc (``pusher_radius``) must
    not overlap at any low sample of the trajectory (below half the approach height),
    checked on the forward kinematics of every sample; the lift from where the pusher
    already is, when it starts low, is exempt (it leaves whatever it is in): from rest for
    every box, from a moving start (whose lift drifts) for the boxes it starts in only.

    Raises:
        UnreachableError: an IK point fails (unreachable, joint limits, branch flip), Ruckig
            cannot time a segment (e.g. a start velocity that overshoots a joint limit while
            braking), the contact phase leaves the path by more than 6 mm,
            the approach or retreat dips low away from the push's start or end point, an
            arm joint comes lower than `LINK_CLEARANCE_M` above the table (or lower than
            in ``q_start``; "arm_too_low"), the pusher's tip more than
            `TIP_BELOW_TABLE_M` under it ("pusher_too_low"), a joint's velocity or
            acceleration goes over its limit ("over_limits"), the low tool tilts
            ("tool_not_down"), or the low pusher overlaps a keep-out box (message
            starting "pusher_in_keep_out").

    Shapes: path_xy (M, 2), q_start, qd_start, qdd_start (D,) -> RobotPlan.
    """
    timings = {"ik": 0.0, "ruckig": 0.0}
    moving = any(v is not None and np.any(np.asarray(v) != 0) for v in (qd_start, qdd_start))
    q_start = np.asarray(q_start, dtype=float)
    path_xy = np.asarray(path_xy, dtype=float)
    t0 = time.perf_counter()
    z_top = space.push_z + space.approach_height
    levels = np.linspace(z_top, space.push_z, _DESCENT_STEPS + 1)
    start, end = path_xy[:1], path_xy[-1:]
    here = fk(q_start)[:3, 3]
    lift: list[np.ndarray] = []
    if here[2] < z_top - 0.01:  # the pusher is low (e.g. after a push): straight up first
        seed = q_start
        for z in np.linspace(here[2], z_top, _DESCENT_STEPS + 1)[1:]:
            seed = _ik(here[None, :2], float(z), seed, "lift", limits)[0]
            lift.append(seed)
    via: list[np.ndarray] = []
    try:
        q_top = _ik(start, z_top, lift[-1] if lift else q_start, "approach", limits)
    except UnreachableError:
        # q_start is far from the tool-down branch: go through the rest pose (tool down,
        # high over the table) rather than swing straight across in joint space
        q_top = _ik(start, z_top, REST_Q, "approach", limits)
        if not lift:
            via = [np.asarray(REST_Q, dtype=float)]
    down = [*lift, *via, q_top[0]]
    for z in levels[1:]:
        down.append(_ik(start, float(z), down[-1], "descent", limits)[0])
    timings["ik"] += time.perf_counter() - t0

    # the push as timing.time_push times it (the simulator's way), IK and Ruckig timed apart
    t0 = time.perf_counter()
    t_w, xy_w = time_cartesian_path(path_xy, speed, space.accel, space.jerk, WAYPOINT_DT)
    t0 = _lap(timings, "ruckig", t0)
    q_w = _ik(xy_w, space.push_z, down[-1], "contact", limits)
    t0 = _lap(timings, "ik", t0)
    try:
        contact = chain_segments(q_w, limits, dt, durations=np.diff(t_w))
    except ValueError as err:
        raise UnreachableError(f"contact timing: {err}") from err
    t0 = _lap(timings, "ruckig", t0)
    down[-1] = contact.q[0]
    up = [contact.q[-1]]
    for z in levels[::-1][1:]:
        up.append(_ik(end, float(z), up[-1], "retreat", limits)[0])
    t0 = _lap(timings, "ik", t0)
    try:
        approach = chain_segments(
            np.asarray(down), limits, dt, q0=q_start, qd0=qd_start, qdd0=qdd_start
        )
        retreat = chain_segments(np.asarray(up), limits, dt)
    except ValueError as err:
        raise UnreachableError(f"timing: {err}") from err
    traj, starts = concat_at_rest([approach, contact, retreat], dt)
    timings["ruckig"] += time.perf_counter() - t0
    xy_c = path_xy

    t0 = time.perf_counter()
    xyz, down_cos, lowest = pose_margins(traj.q)
    i_c0, i_c1 = starts[1], starts[2]
    low = xyz[:, 2] < space.push_z + 0.5 * space.approach_height
    lift_end = 0  # the lift out of a low start: the samples before the pusher is up
    if lift:
        up_at = np.flatnonzero(xyz[:i_c0, 2] >= z_top - 0.005)
        lift_end = int(up_at[0]) if len(up_at) else i_c0
    _check_arm(traj.t, xyz[:, 2], down_cos, lowest, low, lift_end)
    _check_limits(traj, limits)
    err = _distance_to_path(xyz[i_c0 : i_c1 + 1, :2], xy_c)
    err = np.maximum(err, np.abs(xyz[i_c0 : i_c1 + 1, 2] - space.push_z))
    path_error = float(err.max())
    if path_error > _MAX_PATH_ERROR_M:
        raise UnreachableError(f"contact: pusher leaves the path by {path_error * 1000:.1f} mm")
    near = np.linalg.norm(xyz[:, None, :2] - np.stack([xy_c[0], xy_c[-1], here[:2]]), axis=-1)
    near = near.min(-1)  # distance to the push's start, its end or where the pusher was
    outside = low & (near > _NEAR_M)
    outside[i_c0 : i_c1 + 1] = False
    if outside.any():
        msg = "approach/retreat: the pusher dips low away from the push"
        if moving and low[0]:
            msg += (" (the arm moves while the pusher is low, and drifts over the table while"
                    " it brakes: slow it, or lift the pusher, before planning)")  # fmt: skip
        raise UnreachableError(msg)
    if keep_out is not None and len(keep_out[0]):
        lo, hi = (np.asarray(b, dtype=float) for b in keep_out)
        clear = point_box_distance(xyz[:, :2], lo, hi)  # (S, R)
        # the lift out of a low start is exempt (it leaves whatever box it is in); a moving
        # start's lift is not straight up, so there only for the boxes it starts in
        exempt = np.zeros_like(clear, dtype=bool)
        exempt[:lift_end] = clear[0] < pusher_radius if moving else True
        clear = np.where(low[:, None] & ~exempt, clear, np.inf)
        if clear.size and not (clear >= pusher_radius).all():
            raise UnreachableError(
                f"pusher_in_keep_out: the pusher's disc comes within {clear.min() * 1000:.1f}"
                f" mm of a keep-out box's edge (radius {pusher_radius * 1000:.0f} mm)"
            )
    timings["ik"] += time.perf_counter() - t0
    t = traj.t
    phases = (
        Phase("approach", 0.0, float(t[i_c0]), 0, i_c0),
        Phase("contact", float(t[i_c0]), float(t[i_c1]), i_c0, i_c1),
        Phase("retreat", float(t[i_c1]), float(t[-1]), i_c1, len(t)),
    )
    return RobotPlan(traj, phases, xyz, float(t[i_c0]), path_error, timings)
