"""Trajectory sets as padded arrays, and the samplers that cut training batches from them.

A data set on disk is read with ``sim.dataset.load`` (the simulator's format, imported
lazily so that the model library needs no simulator at run time). Anything with the
``Trajectory`` attributes ``diameters (N,)``, ``pos (T, N, 2)``, ``hand (T, 2)``,
``hand_diameter`` and ``joint_type (N, N)`` can be packed, e.g. ``Record`` below.

Shapes: M trajectories, T frames (padded; ``lengths`` gives the real ones), N objects
(padded; ``counts``), S samples in a batch, W belief-window steps, C joint classes.

Symmetry augmentation (``augment_physics``, ``augment_belief``): the table's physics
(isotropic friction, disks, joints that move with the bodies) is invariant under rotations
of the whole scene about the vertical axis and under mirroring, and the nets only see
table-frame vectors (differences and displacements), so each training sample may be
rotated by a uniform random angle and mirrored with probability 1/2: every position of
the sample (objects, hand, targets) goes through the same orthogonal map, joint classes
are unchanged.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

AUGMENT_MODES: tuple[str, ...] = ("none", "rotate_mirror")


@dataclass(frozen=True)
class Record:
    """A minimal trajectory (the fields of ``sim.dataset.Trajectory`` that the model uses).

    Shapes:
        diameters (N,), pos (T, N, 2), hand (T, 2), joint_type (N, N) int symmetric
    """

    diameters: np.ndarray
    pos: np.ndarray
    hand: np.ndarray
    joint_type: np.ndarray
    hand_diameter: float = 0.10


@dataclass(frozen=True)
class TrajectorySet:
    """Padded arrays of M trajectories (positions in metres, table frame).

    Attributes:
        pos: (M, T, N, 2) object positions (0 beyond ``counts`` / ``lengths``).
        hand: (M, T, 2) hand positions.
        diameters: (M, N) object diameters (0 padding).
        hand_diameter: (M,) hand diameters.
        joint_type: (M, N, N) int64 joint class per pair (``JointType``), symmetric.
        counts: (M,) objects per trajectory.
        lengths: (M,) frames per trajectory.
    """

    pos: np.ndarray
    hand: np.ndarray
    diameters: np.ndarray
    hand_diameter: np.ndarray
    joint_type: np.ndarray
    counts: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return int(self.pos.shape[0])

    @property
    def max_objects(self) -> int:
        return int(self.pos.shape[2])

    @classmethod
    def from_trajectories(cls, trajs: Sequence[Any]) -> TrajectorySet:
        """Pack trajectories (``Record`` or ``sim.dataset.Trajectory``) into padded arrays.

        Raises:
            ValueError: naming the trajectory and field that is malformed.
        """
        if len(trajs) == 0:
            raise ValueError("trajs: need at least one trajectory")
        counts = np.array([len(np.asarray(t.diameters)) for t in trajs])
        lengths = np.array([len(np.asarray(t.pos)) for t in trajs])
        M, N, T = len(trajs), int(counts.max()), int(lengths.max())
        pos = np.zeros((M, T, N, 2))
        hand = np.zeros((M, T, 2))
        diam = np.zeros((M, N))
        joints = np.zeros((M, N, N), dtype=np.int64)
        hand_d = np.zeros(M)
        for m, t in enumerate(trajs):
            n, L = counts[m], lengths[m]
            p, h, j = np.asarray(t.pos), np.asarray(t.hand), np.asarray(t.joint_type)
            if p.shape != (L, n, 2) or h.shape != (L, 2) or j.shape != (n, n):
                raise ValueError(
                    f"trajectory {m}: pos {p.shape}, hand {h.shape}, joint_type {j.shape} "
                    f"do not agree with {n} objects and {L} frames"
                )
            if L < 3:
                raise ValueError(f"trajectory {m}: needs at least 3 frames, has {L}")
            if not np.array_equal(j, j.T):
                raise ValueError(f"trajectory {m}: joint_type must be symmetric")
            pos[m, :L, :n] = p
            pos[m, L:, :n] = p[-1]  # hold the last frame in the padding
            hand[m, :L] = h
            hand[m, L:] = h[-1]
            diam[m, :n] = np.asarray(t.diameters)
            joints[m, :n, :n] = j
            hand_d[m] = float(getattr(t, "hand_diameter", 0.10))
        return cls(pos, hand, diam, hand_d, joints, counts, lengths)

    def joint_one_hot(self, idx: np.ndarray, n_classes: int) -> np.ndarray:
        """One-hot joints of trajectories ``idx`` in a model's classes.

        Shapes:
            idx (S,) -> (S, N, N, n_classes)

        Raises:
            ValueError: if a 2-class (fixed) model meets prismatic or revolute joints.
        """
        j = self.joint_type[idx]
        if j.max(initial=0) >= n_classes:
            raise ValueError(f"joint_type: class {int(j.max())} found, model has {n_classes}")
        return np.eye(n_classes)[j]

    def class_frequencies(self, n_classes: int) -> np.ndarray:
        """Frequency of each joint class over object pairs (the belief's prior)."""
        counts = np.zeros(n_classes)
        for m in range(len(self)):
            n = self.counts[m]
            j = self.joint_type[m, :n, :n][~np.eye(n, dtype=bool)]
            counts += np.bincount(j, minlength=n_classes)[:n_classes]
        return counts / counts.sum()

    def subset(self, idx: np.ndarray) -> TrajectorySet:
        """The trajectories ``idx`` as a new set."""
        return TrajectorySet(
            self.pos[idx],
            self.hand[idx],
            self.diameters[idx],
            self.hand_diameter[idx],
            self.joint_type[idx],
            self.counts[idx],
            self.lengths[idx],
        )


def load_dataset(path: str | os.PathLike, allow_partial: bool = False) -> TrajectorySet:
    """Read a data set written by the simulator (``sim.dataset.load``) into arrays."""
    from sim import dataset as sim_dataset  # training-time only

    ds = sim_dataset.load(path, allow_partial=allow_partial, load_arm=False)
    trajs = list(ds)
    log.info("loaded %d trajectories from %s", len(trajs), path)
    return TrajectorySet.from_trajectories(trajs)


@dataclass(frozen=True)
class PhysicsBatch:
    """S training samples of the physics net: start frame + R-step targets.

    Shapes:
        pos0 (S, N, 2), disp0 (S, N, 2), hand (S, R+1, 2), target (S, R, N, 2) positions,
        diameters (S, N), hand_diameter (S,), relations (S, N, N, C), counts (S,)
    """

    pos0: np.ndarray
    disp0: np.ndarray
    hand: np.ndarray
    target: np.ndarray
    diameters: np.ndarray
    hand_diameter: np.ndarray
    relations: np.ndarray
    counts: np.ndarray


def physics_batch(
    data: TrajectorySet, rng: np.random.Generator, size: int, steps: int, n_classes: int
) -> PhysicsBatch:
    """Random (trajectory, frame) samples with ``steps`` frames of future.

    The start frame t has a previous frame (t >= 1) and t + steps < length.
    """
    m = rng.integers(0, len(data), size)
    hi = data.lengths[m] - steps  # exclusive upper bound of t
    if np.any(hi <= 1):
        raise ValueError(f"steps={steps}: some trajectories are too short")
    t = 1 + (rng.random(size) * (hi - 1)).astype(np.int64)
    ar = np.arange(steps + 1)
    frames = t[:, None] + ar[None]  # (S, R+1)
    pos = data.pos[m[:, None], frames]  # (S, R+1, N, 2)
    prev = data.pos[m, t - 1]
    return PhysicsBatch(
        pos0=pos[:, 0],
        disp0=pos[:, 0] - prev,
        hand=data.hand[m[:, None], frames],
        target=pos[:, 1:],
        diameters=data.diameters[m],
        hand_diameter=data.hand_diameter[m],
        relations=data.joint_one_hot(m, n_classes),
        counts=data.counts[m],
    )


@dataclass(frozen=True)
class BeliefBatch:
    """S windows of W+1 frames for the belief net, with per-pair labels.

    Shapes:
        pos (S, W+1, N, 2), hand (S, W+1, 2), diameters (S, N), hand_diameter (S,),
        joint_type (S, N, N), counts (S,)
    """

    pos: np.ndarray
    hand: np.ndarray
    diameters: np.ndarray
    hand_diameter: np.ndarray
    joint_type: np.ndarray
    counts: np.ndarray


def belief_batch(
    data: TrajectorySet,
    rng: np.random.Generator,
    size: int,
    window: int,
    start0_prob: float = 0.25,
) -> BeliefBatch:
    """Random windows of ``window`` steps; with ``start0_prob`` a window starts at frame 0."""
    m = rng.integers(0, len(data), size)
    hi = data.lengths[m] - window  # exclusive upper bound of the start
    if np.any(hi < 1):
        raise ValueError(f"window={window}: some trajectories are too short")
    start = (rng.random(size) * hi).astype(np.int64)
    start = np.where(rng.random(size) < start0_prob, 0, start)
    frames = start[:, None] + np.arange(window + 1)[None]
    return BeliefBatch(
        pos=data.pos[m[:, None], frames],
        hand=data.hand[m[:, None], frames],
        diameters=data.diameters[m],
        hand_diameter=data.hand_diameter[m],
        joint_type=data.joint_type[m],
        counts=data.counts[m],
    )


# ---------------------------------------------------------------------- augmentation
def random_orthogonal(rng: np.random.Generator, size: int) -> np.ndarray:
    """Per-sample random 2-D orthogonal maps: a uniform rotation, preceded by a mirror
    (y -> -y) with probability 1/2.

    Shapes:
        -> (S, 2, 2), each ``rot(theta) @ diag(1, +-1)``
    """
    theta = rng.uniform(0.0, 2.0 * np.pi, size)
    flip = np.where(rng.random(size) < 0.5, -1.0, 1.0)
    c, s = np.cos(theta), np.sin(theta)
    # columns: rot @ e_x, rot @ (flip * e_y)
    return np.stack([np.stack([c, -s * flip], -1), np.stack([s, c * flip], -1)], -2)


def transform_vectors(x: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """Apply sample s's map to every 2-vector of sample s (about the table origin).

    Shapes:
        x (S, ..., 2), maps (S, 2, 2) -> (S, ..., 2)
    """
    flat = x.reshape(x.shape[0], -1, 2)  # (S, K, 2)
    return np.matmul(flat, maps.transpose(0, 2, 1)).reshape(x.shape)


def _augment_maps(mode: str, rng: np.random.Generator, size: int) -> np.ndarray | None:
    """The per-sample maps of ``mode`` (None for "none", drawing nothing from ``rng``)."""
    if mode not in AUGMENT_MODES:
        raise ValueError(f"augment must be one of {AUGMENT_MODES}, got {mode!r}")
    return None if mode == "none" else random_orthogonal(rng, size)


def augment_physics(b: PhysicsBatch, mode: str, rng: np.random.Generator) -> PhysicsBatch:
    """The batch under one random rotation/mirror per sample (``"none"``: ``b`` itself,
    and ``rng`` is not touched). Positions, previous displacements, the hand path and the
    targets go through the same map; diameters, joints and counts are unchanged.

    Shapes:
        as ``PhysicsBatch``
    """
    maps = _augment_maps(mode, rng, len(b.counts))
    if maps is None:
        return b
    return replace(
        b,
        pos0=transform_vectors(b.pos0, maps),
        disp0=transform_vectors(b.disp0, maps),
        hand=transform_vectors(b.hand, maps),
        target=transform_vectors(b.target, maps),
    )


def noisy_belief(b: BeliefBatch, max_std_m: float, rng: np.random.Generator) -> BeliefBatch:
    """The windows as a noisy sensor would report them: each window draws a standard
    deviation sigma ~ U(0, max_std_m) and every observed object centre and hand position
    of every frame gets independent N(0, sigma) per coordinate (padding slots stay as they
    are). Clean windows (sigma near 0) stay in the mix; labels are unchanged.

    Shapes:
        as ``BeliefBatch``
    """
    if max_std_m <= 0.0:
        return b
    s = len(b.counts)
    sigma = rng.uniform(0.0, max_std_m, s)
    n = b.pos.shape[2]
    real = (np.arange(n)[None, :] < b.counts[:, None]).astype(b.pos.dtype)  # (S, N)
    eps = rng.normal(0.0, 1.0, b.pos.shape) * sigma[:, None, None, None] * real[:, None, :, None]
    eps_hand = rng.normal(0.0, 1.0, b.hand.shape) * sigma[:, None, None]
    pos = (b.pos + eps).astype(b.pos.dtype)
    return replace(b, pos=pos, hand=(b.hand + eps_hand).astype(b.hand.dtype))


def augment_belief(b: BeliefBatch, mode: str, rng: np.random.Generator) -> BeliefBatch:
    """The windows under one random rotation/mirror per window (see ``augment_physics``);
    joint labels are unchanged.

    Shapes:
        as ``BeliefBatch``
    """
    maps = _augment_maps(mode, rng, len(b.counts))
    if maps is None:
        return b
    return replace(b, pos=transform_vectors(b.pos, maps), hand=transform_vectors(b.hand, maps))
