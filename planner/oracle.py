"""PyBullet itself as the planner's dynamics: the oracle of the evaluation.

`PyBulletDynamics` holds a second, arm-less `sim.world.World` built from the same scene
(the same bodies in the same order, so body ids and link indices agree), copies the state
of the world being evaluated into it (`sync`), and answers the planner's dynamics contract
by simulating every candidate's pusher frames there with the kinematic pusher, from the
synced state each time. The true joints are in the simulation, so the hypotheses it is
given are ignored (the oracle plans with a certain belief: one hypothesis).

The copy goes through PyBullet's public calls only (base and joint states of the object
bodies, which `World.reset` creates right after the table: body ids 1..R for R jointed
groups); `sim.world` has no state-copy API.

Dynamics contract (K candidates, H hypotheses, T frames, N objects):
    dynamics(pos0 (H, N, 2), vel0 (H, N, 2), hand (K, T+1, 2), hypotheses (H, N, N))
        -> (H, K, T+1, N, 2) positions, frame 0 = the synced state
"""

from __future__ import annotations

import logging

import numpy as np
import pybullet as p

from sim.scenes import Scene
from sim.world import World, WorldConfig

__all__ = ["PyBulletDynamics", "WorldState", "read_state", "write_state"]

log = logging.getLogger(__name__)

_TABLE_BODIES = 1  # World.reset creates the table plane first (body 0)

WorldState = list[tuple[tuple, tuple, tuple, tuple, list[tuple[float, float]]]]
"""Per object body: base position, base orientation, linear and angular velocity, and
(position, velocity) of each joint."""


def _object_bodies(scene: Scene) -> range:
    """Body ids of the object multibodies (one per jointed group)."""
    return range(_TABLE_BODIES, _TABLE_BODIES + scene.n - len(scene.joints))


def read_state(client: int, scene: Scene) -> WorldState:
    """The object bodies' full state in a PyBullet client holding ``scene``."""
    out: WorldState = []
    for b in _object_bodies(scene):
        pos, orn = p.getBasePositionAndOrientation(b, physicsClientId=client)
        lin, ang = p.getBaseVelocity(b, physicsClientId=client)
        n = p.getNumJoints(b, physicsClientId=client)
        joints = [tuple(p.getJointState(b, j, physicsClientId=client)[:2]) for j in range(n)]
        out.append((pos, orn, lin, ang, joints))
    return out


def write_state(client: int, scene: Scene, state: WorldState) -> None:
    """Put a state read by `read_state` into another client holding the same scene."""
    for b, (pos, orn, lin, ang, joints) in zip(_object_bodies(scene), state, strict=True):
        p.resetBasePositionAndOrientation(b, pos, orn, physicsClientId=client)
        p.resetBaseVelocity(b, lin, ang, physicsClientId=client)
        for j, (q, qd) in enumerate(joints):
            p.resetJointState(b, j, q, qd, physicsClientId=client)


def _dedupe(path: np.ndarray) -> np.ndarray:
    """Drop repeated points (the batch padding holds the last frame). Shapes: (M, 2)."""
    keep = np.ones(len(path), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6
    out = path[keep]
    return out if len(out) >= 2 else np.stack([path[0], path[0] + [1e-4, 0.0]])


class PyBulletDynamics:
    """The simulator as the planner's dynamics (see the module docstring).

    Use as a context manager (it owns a PyBullet client); `sync(world)` before planning.
    """

    def __init__(self, scene: Scene, speed: float, solver_iterations: int = 10) -> None:
        self.scene, self.speed = scene, float(speed)
        self.world = World(WorldConfig(arm=False, solver_iterations=solver_iterations))
        self.world.reset(scene)
        self._state = read_state(self.world.client, scene)
        self.calls = 0

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> PyBulletDynamics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def sync(self, world: World) -> None:
        """Copy the object state of ``world`` (same scene, arm or not) into the inner copy."""
        if world.scene is not self.scene:
            raise ValueError("world: holds another scene than this oracle's")
        self._state = read_state(world.client, self.scene)

    def __call__(
        self, pos0: np.ndarray, vel0: np.ndarray, hand: np.ndarray, hypotheses: np.ndarray
    ) -> np.ndarray:
        """Simulate each pusher path from the synced state.

        Shapes: pos0 (H, N, 2), vel0 (H, N, 2), hand (K, T+1, 2), hypotheses (H, N, N)
        -> (H, K, T+1, N, 2) (the same for every hypothesis).
        """
        H = pos0.shape[0]
        K, T1 = hand.shape[:2]
        out = np.empty((K, T1, self.scene.n, 2))
        c = self.world.client
        for k in range(K):
            write_state(c, self.scene, self._state)
            try:
                rec = self.world.execute_push(_dedupe(hand[k]), self.speed, frames=T1)
            except ValueError as err:  # a start inside an object: the planner rejects it too
                log.debug("oracle: candidate %d not simulated (%s)", k, err)
                out[k] = np.nan
                continue
            out[k] = rec.pos
        self.calls += K
        return np.broadcast_to(out[None], (H, *out.shape)).copy()
