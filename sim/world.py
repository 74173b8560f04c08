"""The PyBullet world: table, jointed cylinders and the UR10 that pushes them.

Physics at 240 Hz, observations every `FRAME_DT` = 50 ms (every 12th step). A push is a
planar tool-point path at `PUSH_Z`: corners filleted, timed by a 1-DoF Ruckig profile,
IK at waypoints, chained Ruckig joint segments under the UR10 limits, then joint position
control of the simulated arm (`planner.timing.time_push`). The realised tool point is
the recorded "hand" track. A kinematic pusher (a constrained free cylinder, no arm) is
available for fast tests (`WorldConfig(arm=False)`); data sets are made with the arm.

Each connected group of jointed objects is one multibody: the root object is the base,
every other object a link whose joint is fixed, revolute (vertical axis through the
pivot) or prismatic (along the initial line between the centres, limited). The world is
rebuilt by `reset` (resetSimulation) so every episode replays exactly.

Shapes: N objects, T frames, S control steps, D arm joints, M path points.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from brdpn.joints import JointType
from planner import timing, ur10
from sim.arm import Arm
from sim.scenes import OBJECT_HEIGHT, Scene, orient_forest

log = logging.getLogger(__name__)

PHYSICS_HZ: int = 240
FRAME_DT: float = 0.05
STEPS_PER_FRAME: int = 12
PUSH_Z: float = 0.005
"""Height of the tool point (bottom of the pusher) while pushing [m]."""
SAFE_Z: float = 0.20
"""Tool-point height for moves above the objects [m]."""
DESCENT_STEPS: int = 4
"""IK points on the vertical of the lift approach's way down (and up): the pusher comes
down onto the push's start from rest above it, near its vertical line."""
MAX_PUSH_S: float = 600.0
"""Longest push `execute_push` simulates (s of simulated time; path length / speed)."""
PARK_Q: tuple[float, ...] = (0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0)
"""The arm straight up, its pusher far above everything (where a teleport starts)."""
DEFAULT_FRICTION: float = 0.4
"""Object lateral friction; the table's is 1 and Bullet multiplies the two."""


@dataclass(frozen=True)
class WorldConfig:
    """World settings. `solver_iterations` trades accuracy for speed (Bullet default 50)."""

    gui: bool = False
    arm: bool = True
    solver_iterations: int = 10
    speed: float = 0.2
    accel: float = 0.5
    jerk: float = 2.0
    corner_radius: float = timing.CORNER_RADIUS
    pusher_diameter: float = ur10.PUSHER_DIAMETER

    def __post_init__(self) -> None:
        if self.solver_iterations < 1:
            raise ValueError(f"solver_iterations: must be >= 1, got {self.solver_iterations}")
        for name in ("speed", "accel", "jerk", "pusher_diameter"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite positive number, got {v}")
        if not (math.isfinite(self.corner_radius) and self.corner_radius >= 0):
            raise ValueError(f"corner_radius: must be finite and >= 0, got {self.corner_radius}")
        if self.arm and self.pusher_diameter != ur10.PUSHER_DIAMETER:
            raise ValueError(
                f"pusher_diameter: the arm's pusher is {ur10.PUSHER_DIAMETER} m (its URDF); "
                f"other diameters ({self.pusher_diameter}) need arm=False"
            )


@dataclass(frozen=True, eq=False)
class Recording:
    """What one push produced.

    Shapes: t (T,) frame times from the push start; pos (T, N, 2), z (T, N), yaw (T, N),
    tilt (T, N) [rad from upright]; hand (T, 2) realised tool point; hand_cmd (T, 2)
    commanded tool point (FK of the commanded joints); arm_t (S,), arm_q (S, D) the
    commanded joint trajectory (Ruckig, 240 Hz); arm_q_meas (T, D) measured joints.
    """

    t: np.ndarray
    pos: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    tilt: np.ndarray
    hand: np.ndarray
    hand_cmd: np.ndarray
    arm_t: np.ndarray
    arm_q: np.ndarray
    arm_q_meas: np.ndarray
    hand_diameter: float
    ik_error_m: float


def _frames_arg(frames: object) -> int | None:
    """``frames`` as an int >= 1, or None (ValueError otherwise)."""
    if frames is None:
        return None
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames: must be an integer >= 1 or None, got {frames!r}")
    return int(frames)


def _yaw_tilt(quat: tuple[float, float, float, float]) -> tuple[float, float]:
    x, y, z, w = quat
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    # angle between the body z axis and the world z axis
    cz = 1 - 2 * (x * x + y * y)
    return yaw, math.acos(min(1.0, max(-1.0, cz)))


class World:
    """A PyBullet client holding one scene at a time."""

    def __init__(self, config: WorldConfig | None = None):
        self.config = config or WorldConfig()
        self.client = p.connect(p.GUI if self.config.gui else p.DIRECT)
        self.scene: Scene | None = None
        self.arm: Arm | None = None
        self._pusher: int | None = None
        self._pusher_cid: int | None = None
        self._handles: list[tuple[int, int]] = []  # object -> (body, link or -1)
        self._bodies: list[tuple[int, list[int], list[int]]] = []  # body, link ids, objects
        self._pushed = False

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(self.client)
            self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ building
    def reset(self, scene: Scene) -> None:
        """Rebuild the world from scratch with `scene` (deterministic replay)."""
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=c)
        p.setPhysicsEngineParameter(
            numSolverIterations=self.config.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        table = p.createMultiBody(0, plane, physicsClientId=c)
        p.changeDynamics(table, -1, lateralFriction=1.0, physicsClientId=c)
        self.scene = scene
        self._pushed = False  # no push since the rebuild: no pusher contact to go stale
        self._build_objects(scene)
        if self.config.arm:
            self.arm = Arm(c)
            self.arm.reset(ur10.REST_Q)
            friction = scene.physics.pusher_friction
            p.changeDynamics(self.arm.body, Arm.PUSHER_LINK, lateralFriction=friction,
                             physicsClientId=c)  # fmt: skip
            self._pusher = None
        else:
            self.arm = None
            self._build_kinematic_pusher(scene)

    def _build_objects(self, scene: Scene) -> None:
        c = self.client
        ph = scene.physics
        N = scene.n
        r = scene.diameters / 2
        mass = ph.density * np.pi * r**2 * OBJECT_HEIGHT
        if ph.mass_scale is not None:
            mass = mass * np.asarray(ph.mass_scale)
        fric = np.full(N, DEFAULT_FRICTION) if ph.friction is None else np.asarray(ph.friction)
        spec = {frozenset((js.i, js.j)): js for js in scene.joints}
        children: dict[int, list[tuple[int, object]]] = {}
        parent_of: dict[int, int] = {}
        for a, b in orient_forest(N, [(js.i, js.j) for js in scene.joints]):
            children.setdefault(a, []).append((b, spec[frozenset((a, b))]))
            parent_of[b] = a
        self._handles = [(-1, -1)] * N
        self._bodies = []
        z = OBJECT_HEIGHT / 2
        x0 = scene.positions
        for root in range(N):
            if root in parent_of:
                continue
            # depth-first pre-order: PyBullet renumbers the links of createMultiBody this
            # way, so any other order would mismatch link indices
            order: list[tuple[int, int, object]] = []  # (object, parent link index, spec)
            frame_of: dict[int, np.ndarray] = {root: x0[root]}  # link frame origin (xy)
            link_of: dict[int, int] = {root: 0}  # 0 is the base, k + 1 is link k
            stack = [(b, root, js) for b, js in reversed(children.get(root, []))]
            while stack:
                b, a, js = stack.pop()
                order.append((b, link_of[a], js))
                link_of[b] = len(order)
                stack.extend((c, b, jc) for c, jc in reversed(children.get(b, [])))
            L = len(order)
            col = [self._cyl(r[root], (0, 0, 0))]
            masses, cols, pos, inert, parents, types, axes = [], [], [], [], [], [], []
            for b, parent_link, js in order:
                frame = js.pivot if js.type == JointType.REVOLUTE else x0[b]
                parent_obj = next(k for k, v in link_of.items() if v == parent_link)
                rel = frame - frame_of[parent_obj]
                off = x0[b] - frame
                frame_of[b] = frame
                masses.append(float(mass[b]))
                cols.append(self._cyl(r[b], (off[0], off[1], 0.0)))
                pos.append([rel[0], rel[1], 0.0])
                inert.append([off[0], off[1], 0.0])
                parents.append(parent_link)
                if js.type == JointType.FIXED:
                    types.append(p.JOINT_FIXED)
                    axes.append([0, 0, 1])
                elif js.type == JointType.REVOLUTE:
                    types.append(p.JOINT_REVOLUTE)
                    axes.append([0, 0, 1])
                else:
                    types.append(p.JOINT_PRISMATIC)
                    # the axis points from the parent to b (JointSpec's is from i to j, and
                    # the forest may make j the parent): the slide coordinate is then the
                    # change of the centre distance, which `limits` bound
                    ax = js.axis if js.j == b else -np.asarray(js.axis)
                    axes.append([float(ax[0]), float(ax[1]), 0.0])
            body = p.createMultiBody(
                baseMass=float(mass[root]),
                baseCollisionShapeIndex=col[0],
                basePosition=[x0[root][0], x0[root][1], z],
                linkMasses=masses,
                linkCollisionShapeIndices=cols,
                linkVisualShapeIndices=[-1] * L,
                linkPositions=pos,
                linkOrientations=[[0, 0, 0, 1]] * L,
                linkInertialFramePositions=inert,
                linkInertialFrameOrientations=[[0, 0, 0, 1]] * L,
                linkParentIndices=parents,
                linkJointTypes=types,
                linkJointAxis=axes,
                flags=p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_INCLUDE_PARENT,
                physicsClientId=c,
            )
            objs = [root] + [b for b, _, _ in order]
            for k, obj in enumerate(objs):
                link = k - 1
                self._handles[obj] = (body, link)
                p.changeDynamics(
                    body, link, lateralFriction=float(fric[obj]), spinningFriction=0.002,
                    rollingFriction=0.0, linearDamping=ph.linear_damping,
                    angularDamping=ph.angular_damping, physicsClientId=c,
                )  # fmt: skip
            for k, (_b, _pl, js) in enumerate(order):
                if js.type == JointType.FIXED:
                    continue
                # free joint: no motor, a little viscous friction
                p.setJointMotorControl2(body, k, p.VELOCITY_CONTROL, force=0.0, physicsClientId=c)
                p.changeDynamics(body, k, jointDamping=ph.joint_damping, physicsClientId=c)
                if js.type == JointType.PRISMATIC:
                    p.changeDynamics(
                        body, k, jointLowerLimit=float(js.limits[0]),
                        jointUpperLimit=float(js.limits[1]), jointLimitForce=500.0,
                        physicsClientId=c,
                    )  # fmt: skip
            self._bodies.append((body, list(range(L)), objs))

    def _cyl(self, radius: float, offset: tuple[float, float, float]) -> int:
        return p.createCollisionShape(
            p.GEOM_CYLINDER, radius=float(radius), height=OBJECT_HEIGHT,
            collisionFramePosition=list(offset), physicsClientId=self.client,
        )  # fmt: skip

    def _build_kinematic_pusher(self, scene: Scene) -> None:
        c = self.client
        r = self.config.pusher_diameter / 2
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=0.16, physicsClientId=c)
        self._pusher = p.createMultiBody(1.0, col, basePosition=[0, 0, 0.4], physicsClientId=c)
        p.changeDynamics(self._pusher, -1, lateralFriction=scene.physics.pusher_friction,
                         physicsClientId=c)  # fmt: skip
        self._pusher_cid = p.createConstraint(
            self._pusher, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0.4],
            physicsClientId=c,
        )  # fmt: skip

    # ------------------------------------------------------------------ state
    def object_states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Object centres, yaw and tilt now.

        Shapes: -> xyz (N, 3), yaw (N,), tilt (N,).
        """
        if self.scene is None:
            raise ValueError("scene: call reset(scene) first")
        c = self.client
        N = self.scene.n
        xyz = np.empty((N, 3))
        yaw = np.empty(N)
        tilt = np.empty(N)
        for body, links, objs in self._bodies:
            bp, bq = p.getBasePositionAndOrientation(body, physicsClientId=c)
            xyz[objs[0]] = bp
            yaw[objs[0]], tilt[objs[0]] = _yaw_tilt(bq)
            if links:
                states = p.getLinkStates(body, links, physicsClientId=c)
                for k, st in enumerate(states):
                    o = objs[k + 1]
                    xyz[o] = st[0]
                    yaw[o], tilt[o] = _yaw_tilt(st[1])
        return xyz, yaw, tilt

    def hand_xyz(self) -> np.ndarray:
        """Tool point (bottom centre of the pusher). Shapes: -> (3,)."""
        if self.arm is not None:
            return self.arm.tool_xyz()
        pos, _ = p.getBasePositionAndOrientation(self._pusher, physicsClientId=self.client)
        return np.asarray(pos) - [0, 0, 0.08]

    def _check_start(self, xy0: np.ndarray) -> None:
        xyz, _, _ = self.object_states()
        gap = np.linalg.norm(xyz[:, :2] - xy0, axis=1) - self.scene.diameters / 2
        gap -= self.config.pusher_diameter / 2
        if np.any(gap < 0):
            k = int(np.argmin(gap))
            raise ValueError(f"path_xy: the start point overlaps object {k} by {-gap[k]:.3f} m")

    # ------------------------------------------------------------------ pushing
    def execute_push(
        self,
        path_xy: np.ndarray,
        speed: float | None = None,
        frames: int | None = None,
        approach: str = "teleport",
    ) -> Recording:
        """Push along a planar tool-point polyline and record it.

        approach: "teleport" puts the arm at the start pose instantly (data generation);
        "lift" moves there physically at `SAFE_Z` above the objects (robot-cell use). The
        start point must not overlap an object. `frames` fixes the number of recorded
        frames (holding the last pose, or cutting the push short); by default the whole
        push is recorded.

        Raises:
            ValueError: no scene, a bad path, an unreachable point, an overlapping start.

        Shapes: path_xy (M, 2) -> Recording with T frames.
        """
        if self.scene is None:
            raise ValueError("scene: call reset(scene) first")
        path_xy = np.asarray(path_xy, dtype=float)
        if path_xy.ndim != 2 or path_xy.shape[1] != 2 or len(path_xy) < 2:
            raise ValueError(f"path_xy: expected shape (M, 2) with M >= 2, got {path_xy.shape}")
        if not np.all(np.isfinite(path_xy)):
            raise ValueError("path_xy: must be finite")
        if approach not in ("teleport", "lift"):
            raise ValueError(f"approach: expected 'teleport' or 'lift', got {approach!r}")
        frames = _frames_arg(frames)
        speed = self.config.speed if speed is None else float(speed)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed: must be a finite positive number, got {speed}")
        length = float(np.linalg.norm(np.diff(path_xy, axis=0), axis=1).sum())
        if length / speed > MAX_PUSH_S:
            raise ValueError(
                f"speed: {speed} m/s over {length:.3f} m would take {length / speed:.0f} s of "
                f"simulated time (at most {MAX_PUSH_S:.0f})"
            )
        self._check_start(path_xy[0])
        cfg = self.config
        if self.arm is None:
            t, pts = timing.time_cartesian_path(
                timing.fillet_polyline(path_xy, cfg.corner_radius), speed, cfg.accel,
                cfg.jerk, 1.0 / PHYSICS_HZ,
            )  # fmt: skip
            return self._run_kinematic(t, pts, frames)
        q_now = self.arm.joint_positions()
        if approach == "lift":
            # up from where the tool is, across at SAFE_Z, then down onto the path start
            here = self.arm.tool_xyz()
            above_here = ur10.ik_path(here[None, :2], SAFE_Z, q_now)
            above_start = ur10.ik_path(path_xy[:1], SAFE_Z, above_here.q[-1])
            if not (above_here.ok and above_start.ok):
                reason = above_here.reason or above_start.reason
                raise ValueError(f"path_xy: no IK for the approach ({reason})")
            seed = above_start.q[-1]
        else:
            seed = ur10.REST_Q
        tp = timing.time_push(path_xy, PUSH_Z, seed, speed, cfg.accel, cfg.jerk,
                              1.0 / PHYSICS_HZ, cfg.corner_radius)  # fmt: skip
        if approach == "teleport":
            self._drop_pusher_contacts()
            self.arm.reset(tp.waypoints_q[0])
        else:
            # up, across at SAFE_Z and stop above the start; then down from rest near the
            # vertical (chained into the traverse, the descent kept its sideways velocity
            # and swept the pusher up to 5 cm past the start at object height)
            up = self._vertical(here[:2], here[2], SAFE_Z, q_now)
            W = np.vstack([q_now, *up, above_here.q, above_start.q])
            self._run_joint_moves(timing.chain_segments(W, ur10.LIMITS, 1.0 / PHYSICS_HZ))
            down = self._vertical(path_xy[0], SAFE_Z, PUSH_Z, above_start.q[-1])
            W = np.vstack([above_start.q[-1], *down, tp.waypoints_q[0]])
            self._run_joint_moves(timing.chain_segments(W, ur10.LIMITS, 1.0 / PHYSICS_HZ))
        return self._run_arm(tp, frames)

    def _vertical(self, xy: np.ndarray, z0: float, z1: float, seed: np.ndarray) -> list:
        """IK poses at the `DESCENT_STEPS` - 1 heights strictly between z0 and z1 above
        ``xy`` (none when the two are within 1 cm). Shapes: xy (2,), seed (D,) -> [(D,)]"""
        if abs(z1 - z0) < 0.01:
            return []
        out: list[np.ndarray] = []
        for z in np.linspace(z0, z1, DESCENT_STEPS + 1)[1:-1]:
            r = ur10.ik_path(np.asarray(xy, dtype=float)[None], float(z), out[-1] if out else seed)
            if not r.ok:
                raise ValueError(f"path_xy: no IK for the approach ({r.reason})")
            out.append(r.q[-1])
        return out

    def _drop_pusher_contacts(self) -> None:
        """Before a teleport of the pusher: park it far above everything and let Bullet
        drop its contacts. Teleported along a contact's normal, the pusher kept the
        contact point of the last push, read as a deep penetration at the new place, and
        the next step threw the object (4 cm in 0.3 % of chained pushes). A no-op until
        the first push after `reset`, so freshly built scenes replay as before."""
        if not self._pushed:
            return
        if self.arm is not None:
            for j, q in enumerate(PARK_Q):
                p.resetJointState(self.arm.body, j, q, 0.0, physicsClientId=self.client)
        else:
            p.resetBasePositionAndOrientation(
                self._pusher, [0.0, 0.0, 5.0], [0, 0, 0, 1], physicsClientId=self.client
            )
        p.performCollisionDetection(physicsClientId=self.client)

    def execute_trajectory(
        self,
        t: np.ndarray,
        q: np.ndarray,
        qd: np.ndarray,
        contact: tuple[float, float],
        frames: int | None = None,
        start_tol_rad: float = 0.02,
    ) -> Recording:
        """Run a planner's joint trajectory with the arm, recording from its contact phase.

        This is what a robot controller does with a plan (`planner.api.PlanResult`): the
        whole trajectory, approach, contact and retreat, is commanded (position control
        with feed-forward velocity, linearly interpolated to the physics rate). Frames are
        recorded every `FRAME_DT` from ``contact[0]``, on the clock of the plan's
        prediction (``pred_t = contact[0] + k FRAME_DT``): ``frames`` of them (pass
        ``len(pred_t)`` to cover the whole prediction, which runs on a few frames after
        the contact ends; the arm holds its last pose if they outlast the trajectory),
        by default those up to ``contact[1]``. The recording's ``arm_t`` is on its ``t``
        clock (negative during the approach).

        Raises:
            ValueError: no scene or arm, bad shapes, a trajectory not starting within
                ``start_tol_rad`` of the arm's joints, or a contact window outside it.

        Shapes: t (S,) s, q (S, D) rad, qd (S, D) rad/s -> Recording with T frames.
        """
        if self.scene is None:
            raise ValueError("scene: call reset(scene) first")
        if self.arm is None:
            raise ValueError("arm: a joint trajectory needs the arm (WorldConfig(arm=True))")
        t, q, qd = (np.asarray(a, dtype=float) for a in (t, q, qd))
        S = len(t)
        if t.ndim != 1 or S < 2 or q.shape != (S, ur10.NUM_JOINTS) or qd.shape != q.shape:
            raise ValueError(f"t, q, qd: expected (S,), (S, 6), (S, 6); got {t.shape}, "
                             f"{q.shape}, {qd.shape}")  # fmt: skip
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.diff(t) > 0)):
            raise ValueError("t, q, qd: must be finite, with t increasing")
        off = float(np.abs(q[0] - self.arm.joint_positions()).max())
        if off > start_tol_rad:
            raise ValueError(f"q: starts {off:.3f} rad from the arm's joints (max {start_tol_rad})")
        c0, c1 = (float(x) for x in contact)
        if not t[0] <= c0 <= c1 <= t[-1]:
            raise ValueError(f"contact: ({c0}, {c1}) must lie within [{t[0]}, {t[-1]}]")
        frames = _frames_arg(frames)
        T = int(np.floor((c1 - c0) / FRAME_DT + 1e-9)) + 1 if frames is None else frames
        rec_at = {round((c0 - t[0] + k * FRAME_DT) * PHYSICS_HZ): k for k in range(T)}
        steps = max(int(np.ceil((t[-1] - t[0]) * PHYSICS_HZ)), max(rec_at))
        buf = self._new_buffers(T)
        tau = t[0] + np.arange(steps + 1) / PHYSICS_HZ
        qs = np.stack([np.interp(tau, t, q[:, j]) for j in range(ur10.NUM_JOINTS)], 1)
        qds = np.stack([np.interp(tau, t, qd[:, j]) for j in range(ur10.NUM_JOINTS)], 1)
        qds[tau > t[-1]] = 0.0  # held at the last pose
        if 0 in rec_at:
            self._record_frame(rec_at[0], buf)
        for s_ in range(1, steps + 1):
            self.arm.command(qs[s_], qds[s_])
            p.stepSimulation(physicsClientId=self.client)
            if s_ in rec_at:
                self._record_frame(rec_at[s_], buf)
        buf["hand_cmd"][:] = ur10.fk(qs[sorted(rec_at)])[:, :2, 3]  # steps >= every key
        return self._finish(buf, T, tau - c0, qs, 0.0)

    def settle(self, max_s: float = 2.0, speed_tol: float = 0.002) -> float:
        """Step the world, the pusher held where it is, until every object is slower than
        `speed_tol` m/s (checked once per frame) or `max_s` seconds pass; returns the
        simulated time spent (``max_s`` or more: not at rest yet). The arm is commanded to
        its measured joint positions at zero velocity, so an arm still moving stops within
        a few steps. Chained data-set pushes start from objects at rest with it.
        """
        if self.scene is None:
            raise ValueError("scene: call reset(scene) first")
        q = self.arm.joint_positions() if self.arm is not None else None
        zero = np.zeros(ur10.NUM_JOINTS)
        last = self.object_states()[0]
        frames = max(1, round(max_s / FRAME_DT))
        for f in range(1, frames + 1):
            for _ in range(STEPS_PER_FRAME):
                if q is not None:
                    self.arm.command(q, zero)
                p.stepSimulation(physicsClientId=self.client)
            now = self.object_states()[0]
            if np.max(np.linalg.norm(now - last, axis=1)) < speed_tol * FRAME_DT:
                return f * FRAME_DT
            last = now
        return frames * FRAME_DT

    def _run_joint_moves(self, jt: timing.JointTrajectory) -> None:
        """Execute a joint trajectory without recording (approach moves)."""
        for k in range(len(jt.t)):
            self.arm.command(jt.q[k], jt.qd[k])
            p.stepSimulation(physicsClientId=self.client)

    def _record_frame(self, k: int, buf: dict[str, np.ndarray]) -> None:
        xyz, yaw, tilt = self.object_states()
        buf["pos"][k] = xyz[:, :2]
        buf["z"][k] = xyz[:, 2]
        buf["yaw"][k] = yaw
        buf["tilt"][k] = tilt
        buf["hand"][k] = self.hand_xyz()[:2]
        if self.arm is not None:
            buf["q_meas"][k] = self.arm.joint_positions()

    def _new_buffers(self, T: int) -> dict[str, np.ndarray]:
        N = self.scene.n
        return {
            "pos": np.empty((T, N, 2)), "z": np.empty((T, N)), "yaw": np.empty((T, N)),
            "tilt": np.empty((T, N)), "hand": np.empty((T, 2)), "hand_cmd": np.empty((T, 2)),
            "q_meas": np.zeros((T, ur10.NUM_JOINTS)),
        }  # fmt: skip

    def _run_arm(self, tp: timing.TimedPush, frames: int | None) -> Recording:
        jt = tp.joints
        S = len(jt.t)
        T = frames if frames is not None else (S - 1 + STEPS_PER_FRAME - 1) // STEPS_PER_FRAME + 1
        steps = (T - 1) * STEPS_PER_FRAME
        buf = self._new_buffers(T)
        tool_cmd = ur10.fk(jt.q[np.minimum(np.arange(T) * STEPS_PER_FRAME, S - 1)])[:, :2, 3]
        buf["hand_cmd"][:] = tool_cmd
        zero = np.zeros(ur10.NUM_JOINTS)
        self._record_frame(0, buf)
        for s in range(1, steps + 1):
            k = min(s, S - 1)
            self.arm.command(jt.q[k], jt.qd[k] if s < S else zero)
            p.stepSimulation(physicsClientId=self.client)
            if s % STEPS_PER_FRAME == 0:
                self._record_frame(s // STEPS_PER_FRAME, buf)
        return self._finish(buf, T, jt.t, jt.q, tp.ik_error_m)

    def _run_kinematic(self, t: np.ndarray, pts: np.ndarray, frames: int | None) -> Recording:
        S = len(t)
        T = frames if frames is not None else (S - 1 + STEPS_PER_FRAME - 1) // STEPS_PER_FRAME + 1
        steps = (T - 1) * STEPS_PER_FRAME
        buf = self._new_buffers(T)
        buf["hand_cmd"][:] = pts[np.minimum(np.arange(T) * STEPS_PER_FRAME, S - 1)]
        z_c = PUSH_Z + 0.08
        self._drop_pusher_contacts()
        p.resetBasePositionAndOrientation(self._pusher, [pts[0, 0], pts[0, 1], z_c],
                                          [0, 0, 0, 1], physicsClientId=self.client)  # fmt: skip
        p.changeConstraint(self._pusher_cid, [pts[0, 0], pts[0, 1], z_c], maxForce=2000,
                           physicsClientId=self.client)  # fmt: skip
        self._record_frame(0, buf)
        for s in range(1, steps + 1):
            x = pts[min(s, S - 1)]
            p.changeConstraint(self._pusher_cid, [x[0], x[1], z_c], maxForce=2000,
                               physicsClientId=self.client)  # fmt: skip
            p.stepSimulation(physicsClientId=self.client)
            if s % STEPS_PER_FRAME == 0:
                self._record_frame(s // STEPS_PER_FRAME, buf)
        empty = np.zeros((0, ur10.NUM_JOINTS))
        return self._finish(buf, T, np.zeros(0), empty, 0.0)

    def _finish(
        self, buf: dict[str, np.ndarray], T: int, arm_t: np.ndarray, arm_q: np.ndarray,
        ik_err: float,
    ) -> Recording:  # fmt: skip
        self._pushed = True
        return Recording(
            t=np.arange(T) * FRAME_DT, pos=buf["pos"], z=buf["z"], yaw=buf["yaw"],
            tilt=buf["tilt"], hand=buf["hand"], hand_cmd=buf["hand_cmd"], arm_t=arm_t,
            arm_q=arm_q, arm_q_meas=buf["q_meas"], hand_diameter=self.config.pusher_diameter,
            ik_error_m=ik_err,
        )  # fmt: skip
