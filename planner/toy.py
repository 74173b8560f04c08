"""A toy quasi-static push model with the planner's dynamics contract, for tests and benches.

It is not a BRDPN stand-in: it lets the optimiser and the scoring be checked on a problem
whose answer is known by hand. Each frame the pusher (a disc) pushes every object it
overlaps straight out of contact; objects joined by any joint class other than "none"
move as one rigid group, by the largest push any member got (translation only); objects
do not push each other.

Dynamics contract (the planner's, see planner.shell):
    dynamics(pos0 (H, N, 2), vel0 (H, N, 2), hand (K, T+1, 2), hypotheses (H, N, N) int)
        -> (H, K, T+1, N, 2) positions, frame 0 = pos0
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["components", "toy_dynamics"]


def components(hypotheses: np.ndarray) -> np.ndarray:
    """Whether two objects are in the same jointed group under each hypothesis.

    Shapes: hypotheses (H, N, N) int -> (H, N, N) bool (reflexive, transitive closure).
    """
    hyp = np.asarray(hypotheses)
    N = hyp.shape[-1]
    reach = (hyp != 0) | np.eye(N, dtype=bool)[None]
    for _ in range(max(int(np.ceil(np.log2(max(N, 2)))), 1)):  # repeated squaring
        reach = (reach.astype(np.int64) @ reach.astype(np.int64)) > 0
    return reach


def toy_dynamics(
    diameters: np.ndarray, hand_diameter: float
) -> Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """Build the toy dynamics for objects of ``diameters`` (N,) and a ``hand_diameter`` pusher."""
    reach = 0.5 * (np.asarray(diameters, dtype=float) + hand_diameter)  # (N,) contact distance

    def dynamics(
        pos0: np.ndarray, vel0: np.ndarray, hand: np.ndarray, hypotheses: np.ndarray
    ) -> np.ndarray:
        """Shapes: pos0 (H, N, 2), vel0 (H, N, 2) (unused), hand (K, T+1, 2),
        hypotheses (H, N, N) -> (H, K, T+1, N, 2)."""
        del vel0  # quasi-static: nothing coasts
        H, N = pos0.shape[:2]
        K, T1 = hand.shape[:2]
        same = components(hypotheses)[:, None]  # (H, 1, N, N)
        x = np.broadcast_to(pos0[:, None], (H, K, N, 2)).astype(float).copy()
        out = np.empty((H, K, T1, N, 2))
        out[:, :, 0] = x
        for t in range(1, T1):
            rel = x - hand[None, :, t, None]  # (H, K, N, 2)
            d = np.linalg.norm(rel, axis=-1)
            push = np.maximum(reach - d, 0.0)  # (H, K, N)
            unit = rel / np.maximum(d, 1e-9)[..., None]
            delta = push[..., None] * unit  # (H, K, N, 2)
            norm = np.where(same, push[:, :, None, :], -1.0)  # (H, K, N_i, N_j)
            j = norm.argmax(-1)  # (H, K, N): the group's most-pushed member
            x = x + np.take_along_axis(delta, np.repeat(j[..., None], 2, -1), axis=2)
            out[:, :, t] = x
        return out

    return dynamics
