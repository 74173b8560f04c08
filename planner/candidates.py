"""Candidate pushes: parametrisation, prior sampling, contact paths, cheap feasibility, timing.

A push is a vector ``u = (x0, y0, heading, length, via_1..via_V)`` (see `PushSpace`). The
pure pipeline, vectorised over K candidates:

    prior_sample(rng, K)   -> U (K, P)          object-centred samples
    project(U)             -> U (K, P)          wrap heading, clip length and vias
    polylines(U)           -> (K, V+2, 2)       start, via points, end
    smooth(polylines)      -> (K, M, 2)         rounded corners, resampled by arc length
    feasible(paths)        -> (K,) reason code  table, reach, start inside an object,
                                                pusher into a keep-out box
    hand_frames(paths)     -> (K, T+1, 2), (K,) pusher positions at the model's frame rate,
                                                timed by a 1-DoF Ruckig profile along the
                                                path, and each push's own frame count

Shapes: K candidates, P parameters, V via points, M path samples, T frames, N objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from planner.config import PushSpace

__all__ = [
    "FEASIBLE",
    "HEADING",
    "KEEP_OUT_MARGIN_M",
    "LENGTH",
    "REASONS",
    "VIA",
    "X0",
    "Y0",
    "Layout",
    "arc_profile",
    "contact_paths",
    "feasible",
    "hand_frames",
    "n_params",
    "path_box_distance",
    "path_point_distance",
    "point_box_distance",
    "polylines",
    "prior_sample",
    "project",
    "smooth",
]

X0, Y0, HEADING, LENGTH = 0, 1, 2, 3
VIA = slice(4, None)

FEASIBLE = 0
REASONS = (
    "ok", "off_table", "out_of_reach", "start_in_object", "pusher_in_keep_out",
    "pusher_touches_still",
)  # fmt: skip

KEEP_OUT_MARGIN_M: float = 0.01
"""Clearance `feasible` keeps between the pusher's disc and a keep-out box beyond the
planned contact path, before any model work: the arm's low pusher stays within about
this of the path (`build_trajectory` rejects a contact phase more than 6 mm off it and an
approach or retreat that is low more than 1 cm from the path's start or end). It is a
cheap first filter; `build_trajectory` then checks the executed pusher itself."""


def n_params(space: PushSpace) -> int:
    """P = 4 + V."""
    return 4 + space.n_via


@dataclass(frozen=True)
class Layout:
    """Where the objects are, as the prior and the feasibility check need it.

    Shapes: centres (N, 2), radii (N,); focus (N,) sampling weights of the objects to push;
    targets (N, 2) per-object target (NaN where the object has none). base_xy: UR10 base.
    keep_lo, keep_hi (R, 2): corners of the keep-out boxes the pusher must not enter.
    still (S,) int: objects (a goal's "still" ones) the pusher must not touch.
    """

    centres: np.ndarray
    radii: np.ndarray
    hand_radius: float
    focus: np.ndarray
    targets: np.ndarray
    base_xy: tuple[float, float]
    keep_lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    keep_hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    still: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


def prior_sample(rng: np.random.Generator, n: int, layout: Layout, space: PushSpace) -> np.ndarray:
    """Object-centred pushes: pick an object, a heading (towards its target if it has one),
    a contact offset across it, and start ``standoff`` behind it. A start that lands on
    another object is drawn again (up to 3 times) with any heading.

    Shapes: -> (n, P).
    """
    if n == 0:
        return np.zeros((0, n_params(space)))
    p = layout.focus / layout.focus.sum()
    obj = rng.choice(len(p), size=n, p=p)
    U = _draw(rng, obj, layout, space, aim=True)
    for _ in range(3):
        start = U[:, [X0, Y0]]
        gap = np.linalg.norm(start[:, None] - layout.centres[None], axis=-1)
        blocked = np.flatnonzero(
            (gap < layout.radii[None] + layout.hand_radius + 0.5 * space.standoff).any(-1)
        )
        if len(blocked) == 0:
            break
        U[blocked] = _draw(rng, obj[blocked], layout, space, aim=False)
    return project(U, space)


def _draw(
    rng: np.random.Generator, obj: np.ndarray, layout: Layout, space: PushSpace, aim: bool
) -> np.ndarray:
    """Push vectors behind objects ``obj`` (K,); aimed at their targets when ``aim``.

    Shapes: obj (K,) -> (K, P).
    """
    n = len(obj)
    U = np.zeros((n, n_params(space)))
    c, r = layout.centres[obj], layout.radii[obj] + layout.hand_radius
    tgt = layout.targets[obj]
    has_t = np.isfinite(tgt[:, 0]) & aim
    to_t = np.where(has_t[:, None], tgt - c, 0.0)
    heading_t = np.arctan2(to_t[:, 1], to_t[:, 0]) + rng.normal(0.0, 0.3, n)
    heading = np.where(has_t, heading_t, rng.uniform(-np.pi, np.pi, n))
    lateral = np.where(has_t, rng.normal(0.0, 0.3, n), rng.uniform(-0.9, 0.9, n)) * r
    d = np.stack([np.cos(heading), np.sin(heading)], -1)
    nrm = np.stack([-d[:, 1], d[:, 0]], -1)
    start = c - (r + space.standoff)[:, None] * d + lateral[:, None] * nrm
    dist_t = np.linalg.norm(to_t, axis=-1) + space.standoff
    length = np.where(
        has_t,
        dist_t * rng.uniform(0.85, 1.1, n),
        rng.uniform(space.length_min, space.length_max, n),
    )
    U[:, X0], U[:, Y0], U[:, HEADING], U[:, LENGTH] = start[:, 0], start[:, 1], heading, length
    bent = rng.random(n) < 0.4
    U[:, VIA] = np.where(bent[:, None], rng.uniform(-1, 1, (n, space.n_via)) * space.via_max, 0.0)
    return U


def project(U: np.ndarray, space: PushSpace) -> np.ndarray:
    """Wrap headings to [-pi, pi), clip lengths and via offsets. Shapes: (K, P) -> (K, P)."""
    U = np.array(U, dtype=float, copy=True)
    U[:, HEADING] = (U[:, HEADING] + np.pi) % (2 * np.pi) - np.pi
    U[:, LENGTH] = np.clip(U[:, LENGTH], space.length_min, space.length_max)
    U[:, VIA] = np.clip(U[:, VIA], -space.via_max, space.via_max)
    return U


def polylines(U: np.ndarray) -> np.ndarray:
    """Control points of each push: start, V via points at even fractions, end.

    Shapes: U (K, P) -> (K, V+2, 2).
    """
    U = np.asarray(U, dtype=float)
    V = U.shape[1] - 4
    d = np.stack([np.cos(U[:, HEADING]), np.sin(U[:, HEADING])], -1)  # (K, 2)
    nrm = np.stack([-d[:, 1], d[:, 0]], -1)
    frac = np.linspace(0.0, 1.0, V + 2)  # (V+2,)
    offset = np.concatenate([np.zeros((len(U), 1)), U[:, VIA], np.zeros((len(U), 1))], 1)
    start = U[:, [X0, Y0]]
    along = frac[None, :, None] * U[:, LENGTH, None, None] * d[:, None]
    return start[:, None] + along + offset[..., None] * nrm[:, None]


def smooth(points: np.ndarray, n_out: int, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Round the corners (Chaikin corner cutting, ends kept) and resample by arc length.

    Shapes: points (K, Q, 2) -> path (K, n_out, 2), length (K,).
    """
    p = np.asarray(points, dtype=float)
    for _ in range(iterations):
        q = 0.75 * p[:, :-1] + 0.25 * p[:, 1:]
        r = 0.25 * p[:, :-1] + 0.75 * p[:, 1:]
        mid = np.stack([q, r], 2).reshape(len(p), -1, 2)[:, 1:-1]
        p = np.concatenate([p[:, :1], mid, p[:, -1:]], 1)
    seg = np.linalg.norm(np.diff(p, axis=1), axis=-1)  # (K, Q'-1)
    s = np.concatenate([np.zeros((len(p), 1)), np.cumsum(seg, 1)], 1)
    length = s[:, -1]
    target = np.linspace(0.0, 1.0, n_out)[None] * length[:, None]  # (K, n_out)
    out = np.empty((len(p), n_out, 2))
    for k in range(len(p)):  # np.interp is 1-D; K is small
        out[k, :, 0] = np.interp(target[k], s[k], p[k, :, 0])
        out[k, :, 1] = np.interp(target[k], s[k], p[k, :, 1])
    return out, length


def contact_paths(U: np.ndarray, space: PushSpace) -> tuple[np.ndarray, np.ndarray]:
    """The pusher's contact path of each push. Shapes: U (K, P) -> (K, M, 2), length (K,)."""
    return smooth(polylines(U), space.path_points, space.smooth_iterations)


def feasible(paths: np.ndarray, layout: Layout, space: PushSpace) -> np.ndarray:
    """Cheap geometric checks before any model or IK work: index into `REASONS` (0 = ok).

    Off the workspace disc, out of the arm's planar reach annulus, a descent onto an
    object, or (looked for last, on the pushes that pass the others) a path that brings
    the pusher's disc within `KEEP_OUT_MARGIN_M` of a keep-out box or of a "still"
    object's disc where it stands now: such a push is never scored. A push failing
    several of the first three gets the last one's reason.
    Shapes: paths (K, M, 2) -> (K,) int.
    """
    reason = np.zeros(len(paths), dtype=int)
    start_d = np.linalg.norm(paths[:, None, 0] - layout.centres[None], axis=-1)  # (K, N)
    blocked = (start_d < layout.radii[None] + layout.hand_radius + 0.5 * space.standoff).any(-1)
    reason[blocked] = REASONS.index("start_in_object")
    rho = np.linalg.norm(paths - np.asarray(layout.base_xy), axis=-1)
    reason[((rho < space.reach_min) | (rho > space.reach_max)).any(-1)] = REASONS.index(
        "out_of_reach"
    )
    off = (np.linalg.norm(paths, axis=-1) > space.workspace_radius).any(-1)
    reason[off] = REASONS.index("off_table")
    rest = np.flatnonzero(reason == FEASIBLE)  # the keep-out check last: it costs the most
    if len(layout.keep_lo) and len(rest):
        clear = path_box_distance(paths[rest], layout.keep_lo, layout.keep_hi).min(-1)
        near = ~(clear >= layout.hand_radius + KEEP_OUT_MARGIN_M)  # a NaN path is near
        reason[rest[near]] = REASONS.index("pusher_in_keep_out")
        rest = rest[~near]
    if len(layout.still) and len(rest):
        s = np.asarray(layout.still, dtype=int)
        gap = path_point_distance(paths[rest], layout.centres[s]) - layout.radii[s]  # (K', S)
        near = ~(gap.min(-1) >= layout.hand_radius + KEEP_OUT_MARGIN_M)
        reason[rest[near]] = REASONS.index("pusher_touches_still")
    return reason


def path_point_distance(paths: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Shortest distance from each polyline to each point (exact, per segment).

    Shapes: paths (K, M, 2), points (S, 2) -> (K, S).
    """
    p = np.asarray(paths, dtype=float)
    q = np.asarray(points, dtype=float)[None, None]  # (1, 1, S, 2)
    if p.shape[1] == 1:
        return np.linalg.norm(p[:, 0, None] - q[:, 0], axis=-1)
    a, d = p[:, :-1, None], np.diff(p, axis=1)[:, :, None]  # (K, M-1, 1, 2)
    dd = (d * d).sum(-1)
    u = np.clip(((q - a) * d).sum(-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)  # (K, M-1, S)
    return np.linalg.norm(a + u[..., None] * d - q, axis=-1).min(1)


def path_box_distance(paths: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Shortest distance from each polyline to each axis-aligned box (0 where they meet).

    A segment and a box that do not meet are closest at an end of the segment or a corner
    of the box (both are convex); whether they meet is the slab test (Liang-Barsky).

    Shapes: paths (K, M, 2), lo / hi (R, 2) -> (K, R).
    """
    p = np.asarray(paths, dtype=float)
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    a, b = p[:, :-1, None], p[:, 1:, None]  # (K, S, 1, 2); one point: a zero-length segment
    if p.shape[1] == 1:
        a = b = p[:, :, None]
    end_a, end_b = (point_box_distance(x[..., 0, :], lo, hi) for x in (a, b))
    ends = np.minimum(end_a, end_b)  # (K, S, R)
    corners = np.stack([lo, np.stack([lo[:, 0], hi[:, 1]], -1), hi,
                        np.stack([hi[:, 0], lo[:, 1]], -1)], 1)  # (R, 4, 2)  # fmt: skip
    d = b - a  # (K, S, 1, 2)
    dd = np.maximum((d * d).sum(-1), 1e-300)[..., None]  # (K, S, 1, 1)
    rel = corners[None, None] - a[..., None, :]  # (K, S, R, 4, 2)
    t = np.clip((rel * d[..., None, :]).sum(-1) / dd, 0.0, 1.0)  # (K, S, R, 4)
    gap = np.linalg.norm(rel - t[..., None] * d[..., None, :], axis=-1).min(-1)  # (K, S, R)
    dist = np.minimum(ends, gap)
    # axis-parallel segments divide by 0: +-inf, handled below
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t1, t2 = (lo - a) / d, (hi - a) / d  # (K, S, R, 2)
    inside = (a >= lo) & (a <= hi)  # a parallel axis meets the slab only from inside it
    t_in = np.where(d == 0, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2)).max(-1)
    t_out = np.where(d == 0, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2)).min(-1)
    meets = np.maximum(t_in, 0.0) <= np.minimum(t_out, 1.0)
    return np.where(meets, 0.0, dist).min(1)


def point_box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance of points to axis-aligned boxes, 0 inside.

    Shapes: p (..., 2), lo / hi (R, 2) -> (..., R).
    """
    q = np.asarray(p, dtype=float)[..., None, :]
    g = np.maximum(np.maximum(lo - q, q - hi), 0.0)
    return np.sqrt((g * g).sum(-1))


def arc_profile(length: float, speed: float, accel: float, jerk: float, dt: float) -> np.ndarray:
    """Arc length along a path, sampled every dt, of a rest-to-rest 1-DoF Ruckig motion.

    Shapes: -> (S,) from 0 to ``length`` (the last sample is the end, at rest).
    """
    otg = Ruckig(1)
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [float(length)]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [speed], [accel], [jerk]
    traj = Trajectory(1)
    res = otg.calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise ValueError(f"length: Ruckig could not time a push of {length} m ({res})")
    n = int(np.ceil(traj.duration / dt))
    s = [traj.at_time(i * dt)[0][0] for i in range(n)]
    return np.asarray([*s, float(length)])


def hand_frames(
    paths: np.ndarray, length: np.ndarray, speed: float, space: PushSpace, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pusher positions at the model's frame rate: the path timed by `arc_profile`, held at
    its end for ``space.settle_frames``, all padded (held) to the longest push.

    Shapes: paths (K, M, 2), length (K,) -> hand (K, T+1, 2) with frame 0 = the contact
    start, and frames (K,) int: each push's own T+1 (the rest is padding).
    """
    prof = [arc_profile(L, speed, space.accel, space.jerk, dt) for L in length]
    frames = np.array([len(p) + space.settle_frames for p in prof], dtype=int)
    T1 = int(frames.max())
    out = np.empty((len(paths), T1, 2))
    M = paths.shape[1]
    for k, s in enumerate(prof):
        u = np.concatenate([s, np.full(T1 - len(s), s[-1])]) / max(length[k], 1e-12) * (M - 1)
        i0 = np.clip(np.floor(u).astype(int), 0, M - 2)
        f = (u - i0)[:, None]
        out[k] = (1 - f) * paths[k, i0] + f * paths[k, i0 + 1]
    return out, frames
