"""Push paths for the scene families (planar tool-point polylines, table frame).

- sparse: the paper's trajectory, 8 chained straight 30 cm motions from one approach
  direction, each chosen greedily to keep the pusher in contact with as many objects as
  possible (objects the pusher sweeps are assumed to be carried along to the end of the
  motion, a crude forward model that is good enough to keep contact going).
- dense: one straight push through the group, from a random direction.
- straight: a straight push of a given length aimed at an object (shifted family).

Every path starts outside all objects and stays in the arm's workspace disc.

Shapes: N objects, M path points.
"""

from __future__ import annotations

import math

import numpy as np

from planner.ur10 import PUSHER_DIAMETER
from sim.scenes import WORKSPACE_RADIUS, Scene

PUSHER_R: float = PUSHER_DIAMETER / 2
MAX_TURN: float = np.deg2rad(100.0)


def _swept(a: np.ndarray, b: np.ndarray, x: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Which objects a pusher moving from a to b touches.

    Shapes: a (2,), b (2,), x (N, 2), reach (N,) (object radius + pusher radius) -> (N,) bool.
    """
    ab = b - a
    u = np.clip(((x - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    d = np.linalg.norm(x - (a + u[:, None] * ab), axis=1)
    return d < reach


def _start_point(scene: Scene, angle: float, rng: np.random.Generator) -> np.ndarray:
    """A start point on the workspace rim side `angle`, clear of every object."""
    r = scene.diameters / 2
    for k in range(60):
        ang = angle + (rng.uniform(-0.3, 0.3) if k else 0.0)
        for rad in (0.40, 0.42, 0.44):
            p0 = rad * np.array([np.cos(ang), np.sin(ang)])
            gap = np.linalg.norm(scene.positions - p0, axis=1) - r - PUSHER_R
            if np.all(gap > 0.01):
                return p0
    raise ValueError("scene: no clear start point on the workspace rim")


def sparse_trajectory(
    scene: Scene,
    rng: np.random.Generator,
    approach: float,
    n_motions: int = 8,
    motion_length: float = 0.30,
    n_candidates: int = 24,
) -> np.ndarray:
    """The paper's sparse trajectory: `n_motions` chained straight motions.

    The pusher starts on the workspace rim at bearing `approach` (radians, from the table
    centre) and first heads inwards. Each motion is the best of `n_candidates` headings
    (within 100 degrees of the previous one, ending inside the workspace): most objects
    swept, objects not touched in the last motions counting double, fewer carried out to
    the rim, ending close to an object, ties broken at random.

    Shapes: -> (n_motions + 1, 2).
    """
    if n_motions < 1 or not (math.isfinite(motion_length) and motion_length > 0):
        raise ValueError("n_motions, motion_length: must be positive (and finite)")
    if not math.isfinite(approach):
        raise ValueError(f"approach: must be finite, got {approach}")
    x = scene.positions.copy()
    reach = scene.diameters / 2 + PUSHER_R
    pts = [_start_point(scene, approach, rng)]
    heading = np.arctan2(-pts[0][1], -pts[0][0])
    last_touch = np.full(scene.n, -10)
    limit = WORKSPACE_RADIUS - 0.005
    for m in range(n_motions):
        a = pts[-1]
        best, best_score = None, -np.inf
        # candidate headings: towards each object, plus evenly spread ones
        to_obj = np.arctan2(x[:, 1] - a[1], x[:, 0] - a[0])
        spread = heading + np.linspace(-MAX_TURN, MAX_TURN, n_candidates)
        for ang in np.concatenate([to_obj + rng.normal(0, 0.05, size=len(to_obj)), spread]):
            turn = (ang - heading + np.pi) % (2 * np.pi) - np.pi
            if abs(turn) > MAX_TURN:
                continue
            b = a + motion_length * np.array([np.cos(ang), np.sin(ang)])
            if np.linalg.norm(b) > limit:
                continue
            hit = _swept(a, b, x, reach)
            fresh = hit & (m - last_touch > 2)
            # objects carried towards the rim would leave the arm's reach
            carried_out = hit & (np.linalg.norm(b + 0.1 * (b - a) / motion_length) > 0.38)
            near = float(np.min(np.linalg.norm(x - b, axis=1) - reach))
            score = (hit.sum() + fresh.sum() - 0.5 * carried_out.sum() - 0.2 * abs(turn)
                     - 2.0 * max(near, 0.0) + rng.uniform(0, 0.1))  # fmt: skip
            if score > best_score:
                best, best_score = (ang, b, hit), score
        if best is None:  # boxed in at the rim: head back towards the centre
            ang = np.arctan2(-a[1], -a[0])
            b = a + motion_length * np.array([np.cos(ang), np.sin(ang)])
            best = (ang, b, _swept(a, b, x, reach))
        ang, b, hit = best
        direction = np.array([np.cos(ang), np.sin(ang)])
        # crude forward model: swept objects end up just ahead of the pusher
        for k in np.flatnonzero(hit):
            lateral = (x[k] - a) - ((x[k] - a) @ direction) * direction
            x[k] = b + direction * reach[k] + 0.5 * lateral
        last_touch[hit] = m
        heading = ang
        pts.append(b)
    return np.asarray(pts)


def dense_push(
    scene: Scene, rng: np.random.Generator, approach: float, length: float = 0.45
) -> np.ndarray:
    """A straight push through a dense group from bearing `approach`, aimed near its
    centre (lateral offset up to half the group's half-width).

    Shapes: -> (2, 2).
    """
    if not math.isfinite(approach):
        raise ValueError(f"approach: must be finite, got {approach}")
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"length: must be positive and finite, got {length}")
    c = scene.positions.mean(axis=0)
    r = scene.diameters / 2
    u = np.array([np.cos(approach), np.sin(approach)])  # from the centre towards the start
    n = np.array([-u[1], u[0]])
    half = float(np.max(np.abs((scene.positions - c) @ n) + r))
    offset = rng.uniform(-0.5, 0.5) * half
    along = float(np.max((scene.positions - c) @ u + r)) + PUSHER_R + 0.02
    p0 = c + along * u + offset * n
    # the start must be clear of every object (an off-centre object may stick out)
    for _ in range(20):
        gap = np.linalg.norm(scene.positions - p0, axis=1) - r - PUSHER_R
        if np.all(gap > 0.005):
            break
        p0 = p0 + 0.01 * u
    p1 = p0 - length * u
    return _clip_to_workspace(np.stack([p0, p1]))


def straight_push(
    scene: Scene,
    rng: np.random.Generator,
    length: float,
    target: int | None = None,
    positions: np.ndarray | None = None,
) -> np.ndarray:
    """A straight push of `length` m towards object `target` (random by default), from a
    random bearing, starting 2-5 cm before contact. With a random target, objects that
    cannot be pushed from inside the workspace (e.g. pushed out of it) are skipped.

    `positions` are where the objects are now (default: the scene's initial positions),
    e.g. a state read back from the simulator, whose contacts may interpenetrate by more
    than `Scene` accepts of a layout.

    Raises:
        ValueError: no clear start for `target` (or for any object); `length` not positive
        and finite; `target` not an object index (0 to N - 1); `positions` not finite or
        of another shape.

    Shapes: positions (N, 2) -> (2, 2).
    """
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"length: must be positive and finite, got {length}")
    if target is not None and not 0 <= target < scene.n:
        raise ValueError(f"target: must be an object index in [0, {scene.n - 1}], got {target}")
    x = scene.positions if positions is None else np.asarray(positions, dtype=float)
    if x.shape != (scene.n, 2) or not np.all(np.isfinite(x)):
        raise ValueError(f"positions: expected finite values of shape ({scene.n}, 2), "
                         f"got shape {x.shape}")  # fmt: skip
    first = int(rng.integers(scene.n)) if target is None else target
    others = [] if target is not None else [k for k in range(scene.n) if k != first]
    r = scene.diameters / 2
    for k in [first, *others]:
        for _ in range(100):
            ang = rng.uniform(0, 2 * np.pi)
            u = np.array([np.cos(ang), np.sin(ang)])
            p0 = x[k] + u * (r[k] + PUSHER_R + rng.uniform(0.02, 0.05))
            p0 = p0 + np.array([-u[1], u[0]]) * rng.uniform(-0.5, 0.5) * r[k]
            gap = np.linalg.norm(x - p0, axis=1) - r - PUSHER_R
            if np.linalg.norm(p0) < WORKSPACE_RADIUS - 0.02 and np.all(gap > 0.005):
                return _clip_to_workspace(np.stack([p0, p0 - length * u]))
    raise ValueError(f"target: no clear straight push found for object {first}"
                     + (" or any other object" if others else ""))  # fmt: skip


def _clip_to_workspace(path: np.ndarray) -> np.ndarray:
    """Shorten the last leg so it ends inside the workspace disc. Shapes: (M, 2)."""
    a, b = path[-2], path[-1]
    lim = WORKSPACE_RADIUS - 0.005
    if np.linalg.norm(b) <= lim:
        return path
    d = b - a
    # largest s in [0, 1] with |a + s d| <= lim
    qa, qb, qc = d @ d, 2 * a @ d, a @ a - lim**2
    disc = max(qb * qb - 4 * qa * qc, 0.0)
    s = float(np.clip((-qb + np.sqrt(disc)) / (2 * qa), 0.0, 1.0))
    out = path.copy()
    out[-1] = a + s * d
    return out
