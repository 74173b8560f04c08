"""The UR10 with its pusher as a URDF built from the DH table, and its control in PyBullet.

URDF link i is DH frame i-1 rotated by q_i about its z axis, so joint i+1's origin is
xyz = (a_i, 0, d_i), rpy = (alpha_i, 0, 0) (SIM_NOTES: matches analytic DH to 1e-7 m).
Links are primitive cylinders; only the pusher has a collision shape, so nothing but the
pusher can touch the objects or the table. Masses are the published UR10 link masses.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet as p

from planner import ur10

ASSET_DIR = Path(__file__).resolve().parent / "assets"
URDF_NAME = "ur10_pusher.urdf"
_LINK_MASS = (7.1, 12.7, 4.27, 2.0, 2.0, 0.365)
_LINK_RADIUS = (0.075, 0.06, 0.05, 0.045, 0.045, 0.045)
_PUSHER_MASS = 0.3


def _inertial(mass: float, xyz: tuple[float, float, float], r: float) -> str:
    i = max(mass * r * r / 2, 1e-5)
    return (
        f'    <inertial><origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}"/>'
        f'<mass value="{mass}"/>'
        f'<inertia ixx="{i:.6g}" ixy="0" ixz="0" iyy="{i:.6g}" iyz="0" izz="{i:.6g}"/>'
        "</inertial>\n"
    )


def _segment_visual(a: float, d: float, r: float) -> str:
    """A cylinder from the link origin to (a, 0, d)."""
    length = float(np.hypot(a, d))
    if length < 1e-6:
        return ""
    pitch = float(np.arctan2(a, d))  # rotate the cylinder's z axis towards (a, 0, d)
    return (
        f'    <visual><origin xyz="{a / 2:.6f} 0 {d / 2:.6f}" rpy="0 {pitch:.6f} 0"/>'
        f'<geometry><cylinder radius="{r}" length="{length:.6f}"/></geometry>'
        '<material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>\n'
    )


def urdf_text() -> str:
    """The URDF of the arm on a fixed base with the pusher and a tool-point link."""
    d, a, alpha = ur10.DH["d"], ur10.DH["a"], ur10.DH["alpha"]
    lo, hi, vmax = ur10.LIMITS.q_min, ur10.LIMITS.q_max, ur10.LIMITS.qd_max
    effort = (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)
    parts = ['<?xml version="1.0"?>\n<robot name="ur10_pusher">\n']
    parts.append('  <link name="base_link">\n' + _inertial(4.0, (0, 0, 0.03), 0.08))
    parts.append(_segment_visual(0.0, 0.04, 0.08) + "  </link>\n")
    for i in range(6):
        link = f"link_{i + 1}"
        parent = "base_link" if i == 0 else f"link_{i}"
        if i == 0:
            origin = 'xyz="0 0 0" rpy="0 0 0"'
        else:
            origin = f'xyz="{a[i - 1]:.6f} 0 {d[i - 1]:.6f}" rpy="{alpha[i - 1]:.9f} 0 0"'
        parts.append(
            f'  <joint name="{ur10.JOINT_NAMES[i]}" type="revolute">'
            f'<parent link="{parent}"/><child link="{link}"/><origin {origin}/>'
            f'<axis xyz="0 0 1"/><limit lower="{lo[i]:.6f}" upper="{hi[i]:.6f}" '
            f'effort="{effort[i]}" velocity="{vmax[i]:.6f}"/></joint>\n'
        )
        com = (a[i] / 2, 0.0, d[i] / 2)
        parts.append(f'  <link name="{link}">\n' + _inertial(_LINK_MASS[i], com, _LINK_RADIUS[i]))
        parts.append(_segment_visual(a[i], d[i], _LINK_RADIUS[i]) + "  </link>\n")
    L = ur10.TOOL_LENGTH
    r = ur10.PUSHER_DIAMETER / 2
    parts.append(
        '  <joint name="flange_joint" type="fixed"><parent link="link_6"/>'
        f'<child link="pusher"/><origin xyz="0 0 {d[5]:.6f}"/></joint>\n'
        '  <link name="pusher">\n' + _inertial(_PUSHER_MASS, (0, 0, L / 2), r)
        + f'    <visual><origin xyz="0 0 {L / 2}"/><geometry><cylinder radius="{r}" '
        f'length="{L}"/></geometry><material name="orange"><color rgba="0.95 0.5 0.1 1"/>'
        "</material></visual>\n"
        f'    <collision><origin xyz="0 0 {L / 2}"/><geometry><cylinder radius="{r}" '
        f'length="{L}"/></geometry></collision>\n  </link>\n'
        '  <joint name="tool_joint" type="fixed"><parent link="pusher"/>'
        f'<child link="tool_point"/><origin xyz="0 0 {L}"/></joint>\n'
        '  <link name="tool_point">\n' + _inertial(0.001, (0, 0, 0), 0.01) + "  </link>\n"
    )  # fmt: skip
    parts.append("</robot>\n")
    return "".join(parts)


def write_ur10_urdf(path: Path | None = None) -> Path:
    """Write the URDF (default: the package's assets file, only if it differs).

    Each writer goes through its own temporary file, renamed into place, so that parallel
    workers (data generation) never see a half-written or missing file. The committed
    asset equals `urdf_text` (a test checks it), so normally nothing is written.
    """
    path = Path(path) if path is not None else ASSET_DIR / URDF_NAME
    text = urdf_text()
    if not path.exists() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return path


class Arm:
    """The UR10 loaded into a PyBullet client, driven by joint position control.

    Link indices: 0..5 are the arm joints, 6 the pusher, 7 the tool point.
    """

    PUSHER_LINK = 6
    TOOL_LINK = 7

    def __init__(self, client: int, position_gain: float = 0.3, velocity_gain: float = 1.0):
        self.client = client
        self.body = p.loadURDF(
            str(write_ur10_urdf()),
            [ur10.BASE_XY[0], ur10.BASE_XY[1], ur10.BASE_Z],
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        self._joints = list(range(ur10.NUM_JOINTS))
        self._forces = [330.0, 330.0, 150.0, 56.0, 56.0, 56.0]
        self._kp = [position_gain] * ur10.NUM_JOINTS
        self._kd = [velocity_gain] * ur10.NUM_JOINTS
        for j in self._joints:
            p.changeDynamics(self.body, j, linearDamping=0, angularDamping=0,
                             jointDamping=0.0, physicsClientId=client)  # fmt: skip
        p.changeDynamics(self.body, self.PUSHER_LINK, lateralFriction=0.3,
                         physicsClientId=client)  # fmt: skip

    def reset(self, q: np.ndarray) -> None:
        """Teleport the arm to `q` at rest. Shapes: q (D,)."""
        for j in self._joints:
            p.resetJointState(self.body, j, float(q[j]), 0.0, physicsClientId=self.client)
        self.command(q, np.zeros(ur10.NUM_JOINTS))

    def command(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Joint position control towards `q` with feed-forward velocity `qd`.

        Shapes: q (D,), qd (D,).
        """
        p.setJointMotorControlArray(
            self.body, self._joints, p.POSITION_CONTROL,
            targetPositions=q.tolist(), targetVelocities=qd.tolist(), forces=self._forces,
            positionGains=self._kp, velocityGains=self._kd, physicsClientId=self.client,
        )  # fmt: skip

    def tool_xyz(self) -> np.ndarray:
        """Tool point position in the table frame. Shapes: -> (3,)."""
        st = p.getLinkState(self.body, self.TOOL_LINK, computeForwardKinematics=True,
                            physicsClientId=self.client)  # fmt: skip
        return np.asarray(st[4])

    def joint_positions(self) -> np.ndarray:
        """Shapes: -> (D,)."""
        st = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        return np.array([s[0] for s in st])
