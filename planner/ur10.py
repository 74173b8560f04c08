"""UR10 (CB3) kinematics: published DH parameters, limits, forward and inverse kinematics.

The arm stands on the table top at `BASE_XY` (table frame: x, y on the table top, z up,
origin at the table centre), its base frame parallel to the table frame. The tool is a
vertical cylindrical pusher hanging `TOOL_LENGTH` below the flange; the *tool point* is the
centre of the pusher's bottom face. "Tool pointing down" means the flange z axis is -z.

Standard DH convention, one row per joint: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
Values from ros-industrial `universal_robot` (ur_description/config/ur10).

Shapes: D = 6 arm joints, M path points, B batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
NUM_JOINTS: int = len(JOINT_NAMES)

DH: dict[str, tuple[float, ...]] = {
    "d": (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922),
    "a": (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0),
    "alpha": (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0),
}
"""Published CB3 UR10 DH table (metres, radians)."""

BASE_XY: tuple[float, float] = (0.0, -0.75)
"""Arm base position in the table frame (the base sits on the table top, z = 0)."""
BASE_Z: float = 0.0

TOOL_LENGTH: float = 0.16
"""Flange to tool point (bottom of the pusher), metres, along the flange z axis."""
PUSHER_DIAMETER: float = 0.10

REST_Q: np.ndarray = np.array([-1.7912, -1.3819, 1.8855, -2.0745, -np.pi / 2, 0.0])
"""Elbow-up seed pose: tool point 0.20 m above the table centre, pointing down."""
REST_Q.setflags(write=False)

TOOL_DOWN_COS: float = float(np.cos(np.deg2rad(5.0)))
"""A pose has the tool pointing down when the flange z axis is within 5 degrees of -z."""

LINK_CLEARANCE_M: float = 0.05
"""Lowest height above the table top allowed for the origin of every joint's DH frame
(joints 1-6, flange included; the tool point, which pushes at table height, is exempt).
The links run between those origins, so each link's centre line stays this high too."""

REACH_MIN: float = 0.30
REACH_MAX: float = 1.20
"""Well-conditioned horizontal reach of the tool point at table height, tool down [m]
(IK Jacobian condition number below about 16 inside; full extension is about 1.3 m)."""


@dataclass(frozen=True, eq=False)
class ArmLimits:
    """Joint limits of the arm, each (D,): positions [rad], velocity [rad/s],
    acceleration [rad/s^2], jerk [rad/s^3]."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (NUM_JOINTS,):
                raise ValueError(f"{name}: expected shape ({NUM_JOINTS},), got {v.shape}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if np.any(self.q_min >= self.q_max):
            raise ValueError("q_min: must be below q_max for every joint")
        for name in ("qd_max", "qdd_max", "qddd_max"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"{name}: must be positive")

    def scaled(self, factor: float) -> ArmLimits:
        """The same limits with velocity, acceleration and jerk scaled by `factor` (0, 1]."""
        if not 0 < factor <= 1:
            raise ValueError(f"factor: must be in (0, 1], got {factor}")
        return ArmLimits(
            self.q_min, self.q_max, self.qd_max * factor, self.qdd_max * factor,
            self.qddd_max * factor,
        )  # fmt: skip


LIMITS = ArmLimits(
    # +-360 deg for every joint, elbow effectively +-180 deg (self-collision).
    q_min=np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi]),
    q_max=np.array([2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi]),
    # Published: 120 deg/s base and shoulder, 180 deg/s elbow and wrists.
    qd_max=np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0]),
    # Not published: conservative choices (UR's own joint moves default to 80 deg/s^2).
    qdd_max=np.array([2.5, 2.5, 3.5, 5.0, 5.0, 5.0]),
    qddd_max=np.array([25.0, 25.0, 35.0, 50.0, 50.0, 50.0]),
)

_D = np.asarray(DH["d"])
_A = np.asarray(DH["a"])
_CA = np.cos(np.asarray(DH["alpha"]))
_SA = np.sin(np.asarray(DH["alpha"]))


def _base_transform() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (BASE_XY[0], BASE_XY[1], BASE_Z)
    return T


_T_BASE = _base_transform()
_T_TOOL = np.eye(4)
_T_TOOL[2, 3] = TOOL_LENGTH


def _frames(q: np.ndarray) -> np.ndarray:
    """All DH frames in the table frame, with the tool frame last.

    Shapes: q (B, D) -> (B, D + 2, 4, 4): frame 0 is the base, frame i the end of joint i,
    frame D + 1 the tool point.
    """
    B = q.shape[0]
    out = np.empty((B, NUM_JOINTS + 2, 4, 4))
    T = np.broadcast_to(_T_BASE, (B, 4, 4)).copy()
    out[:, 0] = T
    c, s = np.cos(q), np.sin(q)
    for i in range(NUM_JOINTS):
        A = np.zeros((B, 4, 4))
        ci, si = c[:, i], s[:, i]
        A[:, 0, 0] = ci
        A[:, 0, 1] = -si * _CA[i]
        A[:, 0, 2] = si * _SA[i]
        A[:, 0, 3] = _A[i] * ci
        A[:, 1, 0] = si
        A[:, 1, 1] = ci * _CA[i]
        A[:, 1, 2] = -ci * _SA[i]
        A[:, 1, 3] = _A[i] * si
        A[:, 2, 1] = _SA[i]
        A[:, 2, 2] = _CA[i]
        A[:, 2, 3] = _D[i]
        A[:, 3, 3] = 1.0
        T = T @ A
        out[:, i + 1] = T
    out[:, NUM_JOINTS + 1] = T @ _T_TOOL
    return out


def fk(q: np.ndarray) -> np.ndarray:
    """Tool-point pose in the table frame.

    Shapes: q (D,) -> (4, 4); q (B, D) -> (B, 4, 4).
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (NUM_JOINTS,) or q.ndim not in (1, 2):
        raise ValueError(f"q: expected shape (D,) or (B, D) with D={NUM_JOINTS}, got {q.shape}")
    T = _frames(q.reshape(-1, NUM_JOINTS))[:, -1]
    return T[0] if q.ndim == 1 else T


def frame_positions(q: np.ndarray) -> np.ndarray:
    """Origins of the base, every DH frame and the tool point (for clearance checks).

    Shapes: q (D,) -> (D + 2, 3).
    """
    return _frames(np.asarray(q, dtype=float).reshape(1, NUM_JOINTS))[0, :, :3, 3]


def pose_margins(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tool point, how far the tool points down and the arm's lowest joint, per pose.

    Returns ``(tool_xyz, down, lowest)``: the tool point (table frame), the cosine of the
    angle between the flange z axis and -z (1: straight down; see `TOOL_DOWN_COS`), and
    the lowest height of the DH frame origins of joints 1-6 (see `LINK_CLEARANCE_M`).

    Shapes: q (B, D) -> tool_xyz (B, 3), down (B,), lowest (B,).
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS:
        raise ValueError(f"q: expected shape (B, {NUM_JOINTS}), got {q.shape}")
    F = _frames(q)
    return F[:, -1, :3, 3], -F[:, -1, 2, 2], F[:, 1 : NUM_JOINTS + 1, 2, 3].min(1)


@dataclass(frozen=True, eq=False)
class IKResult:
    """Joint solutions of a Cartesian path.

    Shapes: q (M, D) (rows after the first failure repeat the last good solution).
    """

    q: np.ndarray
    ok: bool
    max_error_m: float
    reason: str | None = None


def _pose_error_and_jacobian(q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Five-dimensional error (tool point xyz, tool z axis xy) and its Jacobian.

    Shapes: q (D,), target (3,) -> err (5,), J (5, D).
    """
    F = _frames(q[None])[0]
    p_tool = F[-1, :3, 3]
    z_tool = F[-1, :3, 2]
    err = np.empty(5)
    err[:3] = target - p_tool
    err[3:] = -z_tool[:2]  # want z_tool = (0, 0, -1)
    Z = F[:NUM_JOINTS, :3, 2]  # joint i rotates about the z axis of frame i (DH)
    J = np.empty((5, NUM_JOINTS))
    J[:3] = _cross(Z, p_tool[None] - F[:NUM_JOINTS, :3, 3]).T
    J[3:] = _cross(Z, np.broadcast_to(z_tool, Z.shape))[:, :2].T
    return err, J


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product (faster than np.cross for small arrays).

    Shapes: a (n, 3), b (n, 3) -> (n, 3).
    """
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def solve_point(
    xyz: np.ndarray, q_seed: np.ndarray, iters: int = 30, tol: float = 1e-6, damping: float = 1e-3
) -> tuple[np.ndarray, float]:
    """Damped least-squares IK for one tool point, tool pointing down, seeded.

    Shapes: xyz (3,), q_seed (D,) -> q (D,), position error [m].
    """
    q = np.array(q_seed, dtype=float)
    lam2 = damping**2
    for _ in range(iters):
        err, J = _pose_error_and_jacobian(q, xyz)
        if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < 1e-5:
            break
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(5), err)
        n = np.linalg.norm(dq)
        if n > 0.5:
            dq *= 0.5 / n
        q += dq
    err, _ = _pose_error_and_jacobian(q, xyz)
    return q, float(np.linalg.norm(err[:3]))


def ik_path(
    xy: np.ndarray,
    z: float,
    q_seed: np.ndarray,
    limits: ArmLimits = LIMITS,
    tol_m: float = 5e-4,
    max_step_rad: float = 1.0,
) -> IKResult:
    """Joint solutions for a planar tool-point path at height `z`, tool pointing down.

    Each point is seeded from the previous solution (the first from `q_seed`), which keeps
    the arm on the seed's branch (elbow up with `REST_Q`). A point fails if IK does not reach
    it within `tol_m` (unreachable), a joint leaves its limits, the solution jumps by more
    than `max_step_rad` in a joint from the previous point (a branch flip near a
    singularity), the tool does not point down (within 5 degrees, `TOOL_DOWN_COS`: the
    solver constrains the tool axis up to its sign, so a seed far from the branch can land
    on a pose with the tool pointing up) or a joint of the arm comes lower than
    `LINK_CLEARANCE_M` above the table.

    Shapes: xy (M, 2), q_seed (D,) -> IKResult with q (M, D).
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0:
        raise ValueError(f"xy: expected shape (M, 2) with M >= 1, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("xy: must be finite")
    q_seed = np.asarray(q_seed, dtype=float)
    if q_seed.shape != (NUM_JOINTS,):
        raise ValueError(f"q_seed: expected shape ({NUM_JOINTS},), got {q_seed.shape}")
    M = len(xy)
    out = np.empty((M, NUM_JOINTS))
    q_prev = q_seed
    max_err = 0.0
    for k in range(M):
        target = np.array([xy[k, 0], xy[k, 1], z])
        q, e = solve_point(target, q_prev, iters=60 if k == 0 else 20)
        reason = None
        if e > tol_m:
            reason = f"point {k} at {xy[k].round(4).tolist()} unreachable (error {e:.4f} m)"
        elif np.any(q < limits.q_min) or np.any(q > limits.q_max):
            reason = f"point {k}: joint limits violated"
        elif k > 0 and np.max(np.abs(q - q_prev)) > max_step_rad:
            reason = f"point {k}: joint jump {np.max(np.abs(q - q_prev)):.2f} rad (singularity)"
        if reason is not None:
            out[k:] = q_prev if k > 0 else q_seed
            return IKResult(q=out, ok=False, max_error_m=max(max_err, e), reason=reason)
        out[k] = q
        max_err = max(max_err, e)
        q_prev = q
    _, down, lowest = pose_margins(out)
    bad = np.flatnonzero((down < TOOL_DOWN_COS) | (lowest < LINK_CLEARANCE_M))
    if len(bad):
        k = int(bad[0])
        if down[k] < TOOL_DOWN_COS:
            angle = np.rad2deg(np.arccos(np.clip(down[k], -1.0, 1.0)))
            reason = f"point {k}: the tool points {angle:.0f} deg away from straight down"
        else:
            reason = f"point {k}: an arm joint only {lowest[k]:.3f} m above the table"
        out[k:] = out[k - 1] if k > 0 else q_seed
        return IKResult(q=out, ok=False, max_error_m=max_err, reason=reason)
    return IKResult(q=out, ok=True, max_error_m=max_err, reason=None)


def reach_ok(xy: np.ndarray, r_min: float = REACH_MIN, r_max: float = REACH_MAX) -> np.ndarray:
    """Cheap reachability test for tool points at table height: distance from the base axis.

    Shapes: xy (..., 2) -> (...) bool.
    """
    d = np.linalg.norm(np.asarray(xy, dtype=float) - np.asarray(BASE_XY), axis=-1)
    return (d >= r_min) & (d <= r_max)
