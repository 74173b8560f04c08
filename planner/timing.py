"""Jerk-limited timing with Ruckig: Cartesian push profiles and chained joint segments.

Only Ruckig's offline state-to-state planning is used. Intermediate waypoints
(`InputParameter.intermediate_positions`) are a cloud feature in the PyPI build and are
never touched here: multi-waypoint joint paths are chained segments, each starting from
the previous segment's end state, with a via velocity per joint.

A Cartesian push is executed as: `fillet_polyline` (round the corners) ->
`time_cartesian_path` (1-DoF jerk-limited profile along the length, sampled every
`WAYPOINT_DT`) -> IK at the samples (`planner.ur10.ik_path`) -> `chain_segments` with those
sample times as minimum segment durations. With 0.25 s between waypoints (5 cm at 0.2 m/s)
the joint-space segments stay within about 2 mm of the Cartesian path; much closer
waypoints make the via states too tight for the jerk limits and Ruckig stretches segments.

Shapes: S samples, M path points, W waypoints, D arm joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from planner.ur10 import LIMITS, NUM_JOINTS, ArmLimits, ik_path

_OK = (Result.Working, Result.Finished)

WAYPOINT_DT: float = 0.25
"""Time between IK waypoints of a Cartesian push [s]."""
CORNER_RADIUS: float = 0.10
"""Default fillet radius of push-path corners [m]."""


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """A time-stamped joint trajectory sampled at a fixed step.

    Shapes: t (S,), q (S, D), qd (S, D), qdd (S, D); t[0] = 0, t[k] = k * dt
    (the last sample is the end state, at the segment's true end time).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    dt: float

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def _check_positive(**kw: float) -> None:
    for name, v in kw.items():
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a positive finite number, got {v}")


def _plan(
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    p1: np.ndarray,
    v1: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
    jmax: np.ndarray,
    min_duration: float | None = None,
    a1: np.ndarray | None = None,
) -> Trajectory:
    """One offline state-to-state Ruckig plan (target acceleration `a1`, default zero).

    Shapes: every array (n,).
    """
    n = len(p0)
    inp = InputParameter(n)
    inp.current_position = p0.tolist()
    inp.current_velocity = v0.tolist()
    inp.current_acceleration = a0.tolist()
    inp.target_position = p1.tolist()
    inp.target_velocity = v1.tolist()
    inp.target_acceleration = [0.0] * n if a1 is None else a1.tolist()
    inp.max_velocity = vmax.tolist()
    inp.max_acceleration = amax.tolist()
    inp.max_jerk = jmax.tolist()
    if min_duration is not None:
        inp.minimum_duration = float(min_duration)
    traj = Trajectory(n)
    res = Ruckig(n).calculate(inp, traj)
    if res not in _OK:
        raise ValueError(f"ruckig: state-to-state plan failed ({res})")
    return traj


def time_cartesian_path(
    xy: np.ndarray, speed: float, accel: float, jerk: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Time a planar polyline with a 1-DoF jerk-limited profile along its length.

    Rest to rest; the path is followed exactly (sampled points lie on the polyline), with
    the speed along it limited by `speed` [m/s], `accel` [m/s^2] and `jerk` [m/s^3].

    Shapes: xy (M, 2) -> t (S,), xy (S, 2); t[k] = k * dt except the last (the end time).
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"xy: expected shape (M, 2) with M >= 2, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("xy: must be finite")
    _check_positive(speed=speed, accel=accel, jerk=jerk, dt=dt)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s_knots[-1])
    if length <= 0:
        return np.zeros(1), xy[:1].copy()
    z = np.zeros(1)
    traj = _plan(
        z, z, z, np.array([length]), z,
        np.array([speed]), np.array([accel]), np.array([jerk]),
    )  # fmt: skip
    t = _sample_times(traj.duration, dt)
    s = np.array([traj.at_time(float(tk))[0][0] for tk in t])
    s = np.clip(s, 0.0, length)
    out = np.stack([np.interp(s, s_knots, xy[:, 0]), np.interp(s, s_knots, xy[:, 1])], axis=1)
    return t, out


def _sample_times(duration: float, dt: float) -> np.ndarray:
    """Times 0, dt, 2 dt, ... below `duration`, then `duration` itself.

    Shapes: -> (S,).
    """
    n = int(np.floor(duration / dt + 1e-9))
    t = np.arange(n + 1) * dt
    if duration - t[-1] > 1e-9:
        t = np.append(t, duration)
    return t


def via_velocities(
    waypoints_q: np.ndarray, durations: np.ndarray, qd_max: np.ndarray, stop_at_reversal: bool
) -> np.ndarray:
    """Via velocity per joint at each waypoint: (W[i+1] - W[i-1]) / (T[i-1] + T[i]), zero at
    both ends (and where the joint reverses if `stop_at_reversal`, for sparse waypoints),
    clipped to the velocity limit.

    Shapes: waypoints_q (W, D), durations (W - 1,), qd_max (D,) -> (W, D).
    """
    W = len(waypoints_q)
    v = np.zeros_like(waypoints_q)
    if W < 3:
        return v
    d_prev = waypoints_q[1:-1] - waypoints_q[:-2]
    d_next = waypoints_q[2:] - waypoints_q[1:-1]
    span = (durations[:-1] + durations[1:])[:, None]
    v_mid = (waypoints_q[2:] - waypoints_q[:-2]) / np.maximum(span, 1e-9)
    if stop_at_reversal:
        v_mid[(d_prev * d_next) <= 0] = 0.0
    v[1:-1] = np.clip(v_mid, -qd_max, qd_max)
    return v


def chain_segments(
    waypoints_q: np.ndarray,
    limits: ArmLimits = LIMITS,
    dt: float = 1.0 / 240.0,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
    qdd0: np.ndarray | None = None,
    durations: np.ndarray | None = None,
) -> JointTrajectory:
    """Time a joint-space waypoint path as chained Ruckig state-to-state segments.

    The trajectory starts at (q0, qd0, qdd0) (default: the first waypoint at rest), passes
    every waypoint with a via velocity and stops at the last. `durations` (W - 1,), when
    given, are minimum segment durations (e.g. the Cartesian timing of the points) and set
    the via velocities; otherwise the time-optimal rest-to-rest durations are used.
    Every segment respects `limits` (velocity, acceleration, jerk); positions are checked.

    Shapes: waypoints_q (W, D), durations (W - 1,) -> JointTrajectory with q (S, D).
    """
    W_q = np.asarray(waypoints_q, dtype=float)
    if W_q.ndim != 2 or W_q.shape[1] != NUM_JOINTS or len(W_q) < 1:
        raise ValueError(f"waypoints_q: expected shape (W, {NUM_JOINTS}), got {W_q.shape}")
    if not np.all(np.isfinite(W_q)):
        raise ValueError("waypoints_q: must be finite")
    if np.any(W_q < limits.q_min - 1e-9) or np.any(W_q > limits.q_max + 1e-9):
        raise ValueError("waypoints_q: outside the joint position limits")
    _check_positive(dt=dt)
    zeros = np.zeros(NUM_JOINTS)
    q_start = W_q[0] if q0 is None else np.asarray(q0, dtype=float)
    v_start = zeros if qd0 is None else np.asarray(qd0, dtype=float)
    a_start = zeros if qdd0 is None else np.asarray(qdd0, dtype=float)
    for name, v in (("q0", q_start), ("qd0", v_start), ("qdd0", a_start)):
        if v.shape != (NUM_JOINTS,):
            raise ValueError(f"{name}: expected shape ({NUM_JOINTS},), got {v.shape}")
    if np.any(np.abs(v_start) > limits.qd_max + 1e-9):
        raise ValueError("qd0: above the velocity limit")
    # Targets: skip the first waypoint when the start state is on it.
    targets = W_q[1:] if q0 is None or np.allclose(q_start, W_q[0], atol=1e-9) else W_q
    if len(targets) == 0:
        targets = W_q[:1]
    pts = np.vstack([q_start[None], targets])
    if durations is None:
        seg_T = np.array(
            [
                _plan(pts[i], zeros, zeros, pts[i + 1], zeros,
                      limits.qd_max, limits.qdd_max, limits.qddd_max).duration
                for i in range(len(targets))
            ]
        )  # fmt: skip
        min_T: np.ndarray | None = None
    else:
        seg_T = np.asarray(durations, dtype=float).reshape(-1)
        if len(seg_T) != len(targets):
            raise ValueError(f"durations: expected {len(targets)} values, got {len(seg_T)}")
        if np.any(seg_T < 0) or not np.all(np.isfinite(seg_T)):
            raise ValueError("durations: must be finite and non-negative")
        min_T = seg_T
    dense = min_T is not None  # timed, closely spaced points: pass them smoothly
    v_via = via_velocities(pts, seg_T, limits.qd_max, stop_at_reversal=not dense)
    a_via = via_velocities(v_via, seg_T, limits.qdd_max, False) if dense else 0 * v_via
    trajs: list[Trajectory] = []
    p, v, a = q_start, v_start, a_start
    for i in range(len(targets)):
        T_min = None if min_T is None else float(min_T[i])
        try:
            tr = _plan(
                p, v, a, pts[i + 1], v_via[i + 1], limits.qd_max, limits.qdd_max,
                limits.qddd_max, T_min, a_via[i + 1],
            )  # fmt: skip
        except ValueError:  # a via acceleration Ruckig cannot meet: pass the point at a = 0
            a_via[i + 1] = 0.0
            tr = _plan(
                p, v, a, pts[i + 1], v_via[i + 1], limits.qd_max, limits.qdd_max,
                limits.qddd_max, T_min,
            )  # fmt: skip
        trajs.append(tr)
        p, v, a = pts[i + 1], v_via[i + 1], a_via[i + 1]
    return _sample_chain(trajs, dt, limits)


def _sample_chain(trajs: list[Trajectory], dt: float, limits: ArmLimits) -> JointTrajectory:
    """Sample consecutive segments on one global clock.

    Shapes: -> JointTrajectory with q (S, D).
    """
    ends = np.cumsum([tr.duration for tr in trajs])
    starts = np.concatenate([[0.0], ends[:-1]])
    t = _sample_times(float(ends[-1]), dt)
    idx = np.clip(np.searchsorted(ends, t, side="left"), 0, len(trajs) - 1)
    S = len(t)
    q = np.empty((S, NUM_JOINTS))
    qd = np.empty((S, NUM_JOINTS))
    qdd = np.empty((S, NUM_JOINTS))
    for k in range(S):
        tr = trajs[idx[k]]
        local = min(max(t[k] - starts[idx[k]], 0.0), tr.duration)
        pk, vk, ak = tr.at_time(float(local))
        q[k], qd[k], qdd[k] = pk, vk, ak
    if np.any(q < limits.q_min - 1e-6) or np.any(q > limits.q_max + 1e-6):
        raise ValueError("waypoints_q: the timed trajectory leaves the joint position limits")
    return JointTrajectory(t=t, q=q, qd=qd, qdd=qdd, dt=dt)


def fillet_polyline(xy: np.ndarray, radius: float, step: float = 0.005) -> np.ndarray:
    """Round every corner of a polyline with a circular arc (tangent to both legs).

    The radius shrinks where a leg is too short (at most half of each adjacent leg is used).
    Arcs are sampled every `step` metres; straight legs keep only their end points.

    Shapes: xy (M, 2) -> (M', 2).
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"xy: expected shape (M, 2) with M >= 2, got {xy.shape}")
    _check_positive(step=step)
    if radius < 0:
        raise ValueError(f"radius: must be non-negative, got {radius}")
    out = [xy[0]]
    for k in range(1, len(xy) - 1):
        a, b, c = xy[k - 1], xy[k], xy[k + 1]
        u, w = b - a, c - b
        lu, lw = np.linalg.norm(u), np.linalg.norm(w)
        if lu < 1e-9 or lw < 1e-9:
            continue
        u, w = u / lu, w / lw
        turn = np.arccos(np.clip(u @ w, -1.0, 1.0))  # deflection angle
        if turn < 1e-6 or radius == 0:
            out.append(b)
            continue
        tan_len = radius * np.tan(turn / 2)
        tan_len = min(tan_len, 0.5 * lu, 0.5 * lw)
        r = tan_len / np.tan(turn / 2)
        p_in, p_out = b - u * tan_len, b + w * tan_len
        normal = np.array([-u[1], u[0]]) * np.sign(u[0] * w[1] - u[1] * w[0])
        centre = p_in + normal * r
        a0 = np.arctan2(*(p_in - centre)[::-1])
        a1 = np.arctan2(*(p_out - centre)[::-1])
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        n = max(2, int(np.ceil(abs(da) * r / step)) + 1)
        ang = a0 + np.linspace(0.0, da, n)
        out.extend(centre + r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    out.append(xy[-1])
    return np.asarray(out)


@dataclass(frozen=True, eq=False)
class TimedPush:
    """A Cartesian push turned into a joint trajectory.

    Shapes: path_t (M,), path_xy (M, 2) (the timed, filleted Cartesian waypoints),
    waypoints_q (M, D), joints: JointTrajectory with q (S, D).
    """

    joints: JointTrajectory
    path_t: np.ndarray
    path_xy: np.ndarray
    waypoints_q: np.ndarray
    ik_error_m: float


def time_push(
    xy: np.ndarray,
    z: float,
    q_seed: np.ndarray,
    speed: float = 0.2,
    accel: float = 0.5,
    jerk: float = 2.0,
    dt: float = 1.0 / 240.0,
    corner_radius: float = CORNER_RADIUS,
    limits: ArmLimits = LIMITS,
) -> TimedPush:
    """Cartesian push polyline at tool height `z` -> jerk-limited UR10 joint trajectory.

    The trajectory starts at rest at the IK solution of the first point (seeded from
    `q_seed`) and ends at rest at the last point.

    Raises:
        ValueError: if a point is unreachable (the IK reason names it) or Ruckig fails.

    Shapes: xy (M, 2), q_seed (D,) -> TimedPush.
    """
    path = fillet_polyline(xy, corner_radius)
    t, pts = time_cartesian_path(path, speed, accel, jerk, WAYPOINT_DT)
    ik = ik_path(pts, z, q_seed, limits)
    if not ik.ok:
        raise ValueError(f"xy: no IK solution ({ik.reason})")
    joints = chain_segments(ik.q, limits, dt, durations=np.diff(t))
    return TimedPush(joints=joints, path_t=t, path_xy=pts, waypoints_q=ik.q,
                     ik_error_m=ik.max_error_m)  # fmt: skip
