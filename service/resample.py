"""The one place where timed observations and pusher paths meet the model's frame grid.

The model steps in frames of ``frame_dt`` (0.05 s, 20 Hz). Callers send frames with
their own timestamps, at any rate and any jitter. Here:

* Observed frames: a session's grid starts at the timestamp of its first frame
  (``t0``) and has points ``t0 + k * frame_dt``. Each grid point is the linear
  interpolation, per coordinate, of the two received frames around it (the last frame of
  the previous call bridges call boundaries). A grid point is emitted once a frame at or
  after it has arrived, so frames arriving in small calls give exactly the same grid
  frames as one big call. Gaps are interpolated too (a robot pausing between pushes
  keeps streaming; a stream that stops simply emits nothing until it resumes), except
  where a call begins a new push (``restart``): the grid then restarts at that call's
  first frame, which is emitted as is, and nothing is interpolated across the gap.
* Pusher paths for predict: a straight push moves from ``start`` to ``end`` at constant
  ``speed`` (the last frame lands on ``end``); a timed path is interpolated on
  ``t[0] + k * frame_dt`` up to the first grid point at or after ``t[-1]`` (held at the
  last point). Frame 0 of a path is the pusher's position at prediction start.

Shapes: N objects, T frames, M points, G grid frames emitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GridState:
    """Where a session's observation grid stands (immutable; `resample_frames` returns a new one).

    Attributes:
        t0: time of grid frame 0 (the first observed frame, or the first frame of the last
            restart), None before any frame.
        next_k: index of the next grid frame to emit (counted from ``t0``).
        last_t: timestamp of the last received frame.
        last_pos: (N, 2) object positions of the last received frame.
        last_hand: (2,) pusher position of the last received frame.
    """

    t0: float | None = None
    next_k: int = 0
    last_t: float | None = None
    last_pos: np.ndarray | None = None
    last_hand: np.ndarray | None = None

    def grid_time(self, k: int, frame_dt: float) -> float:
        """Time of grid frame ``k`` (requires ``t0``)."""
        assert self.t0 is not None
        return self.t0 + k * frame_dt

    def last_grid_time(self, frame_dt: float) -> float | None:
        """Time of the last emitted grid frame (None before any)."""
        if self.t0 is None or self.next_k == 0:
            return None
        return self.grid_time(self.next_k - 1, frame_dt)


def grid_frames_completed(
    state: GridState, t: np.ndarray, frame_dt: float, restart: bool = False
) -> int:
    """How many grid frames `resample_frames` would emit for received times ``t`` (the
    work an observe call makes: a long gap since the last frame makes many).

    Shapes: t (T,) strictly increasing, after ``state.last_t``.
    """
    if len(t) == 0:
        return 0
    _, next_k, k_end = _grid_span(state, t, frame_dt, restart)
    return max(0, k_end + 1 - next_k)


def _grid_span(
    state: GridState, t: np.ndarray, frame_dt: float, restart: bool
) -> tuple[float, int, int]:
    """(t0, first grid index not yet emitted, last grid index that ``t`` completes): grid
    frames k with t0 + k dt <= t[-1], with a small tolerance so exact multiples count.

    Shapes: t (T,), T >= 1.
    """
    if state.t0 is None or restart:
        t0, next_k = float(t[0]), 0
    else:
        t0, next_k = state.t0, state.next_k
    return t0, next_k, math.floor((float(t[-1]) - t0) / frame_dt + 1e-9)


def resample_frames(
    state: GridState,
    t: np.ndarray,
    pos: np.ndarray,
    hand: np.ndarray,
    frame_dt: float,
    restart: bool = False,
) -> tuple[GridState, np.ndarray, np.ndarray, np.ndarray]:
    """Append received frames and emit the grid frames they complete.

    ``restart``: these frames begin a new push; the grid restarts at ``t[0]`` (grid frame
    0 of the new grid is exactly frame 0 of ``t``) and the last frame before them bridges
    nothing. Before any frame it changes nothing.

    Shapes:
        t (T,) strictly increasing, after ``state.last_t``; pos (T, N, 2); hand (T, 2)
        -> grid_t (G,), grid_pos (G, N, 2), grid_hand (G, 2); G may be 0.

    Raises:
        ValueError: if ``t`` does not strictly increase past ``state.last_t``.
    """
    if len(t) == 0:
        return state, np.zeros(0), pos[:0], hand[:0]
    if state.last_t is not None and not t[0] > state.last_t:
        raise ValueError(f"t[0] = {t[0]} is not after the last frame's t = {state.last_t}")
    t0, next_k, k_end = _grid_span(state, t, frame_dt, restart)
    if state.t0 is None or restart:
        ts, ps, hs = t, pos, hand
    else:
        ts = np.concatenate([[state.last_t], t])
        ps = np.concatenate([state.last_pos[None], pos])
        hs = np.concatenate([state.last_hand[None], hand])
    ks = np.arange(next_k, k_end + 1)
    grid_t = t0 + ks * frame_dt
    grid_t = np.minimum(grid_t, ts[-1])  # tolerance may put the last point a hair past t[-1]
    grid_pos, grid_hand = _interp(ts, ps, grid_t), _interp(ts, hs, grid_t)
    new = GridState(
        t0=t0,
        next_k=int(k_end + 1) if len(ks) else next_k,
        last_t=float(t[-1]),
        last_pos=np.array(pos[-1], dtype=np.float64),
        last_hand=np.array(hand[-1], dtype=np.float64),
    )
    return new, grid_t, grid_pos, grid_hand


def _interp(ts: np.ndarray, vs: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Linear interpolation of values ``vs`` (len(ts), ...) at times ``tq`` (within ts)."""
    if len(tq) == 0:
        return np.zeros((0, *vs.shape[1:]))
    if len(ts) == 1:
        return np.repeat(vs[:1], len(tq), axis=0).astype(np.float64)
    i = np.clip(np.searchsorted(ts, tq, side="right") - 1, 0, len(ts) - 2)
    w = (tq - ts[i]) / (ts[i + 1] - ts[i])
    w = np.clip(w, 0.0, 1.0).reshape(-1, *([1] * (vs.ndim - 1)))
    return (1 - w) * vs[i] + w * vs[i + 1]


def straight_path(
    start: tuple[float, float], end: tuple[float, float], speed: float, frame_dt: float
) -> np.ndarray:
    """A straight push at constant speed on the frame grid.

    Shapes: returns (T+1, 2): frame 0 at ``start``, frame T at ``end``, T = ceil(L / (speed dt)).
    """
    a, b = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    step = speed * frame_dt
    n = max(1, math.ceil(length / step - 1e-9))
    s = np.minimum(np.arange(n + 1) * step, length) / length
    return a + s[:, None] * (b - a)


def n_straight_frames(
    start: tuple[float, float], end: tuple[float, float], speed: float, frame_dt: float
) -> int:
    """Number of model frames T of `straight_path` (without building it)."""
    length = math.dist(start, end)
    return max(1, math.ceil(length / (speed * frame_dt) - 1e-9))


def timed_path(t: np.ndarray, xy: np.ndarray, frame_dt: float) -> np.ndarray:
    """A timed pusher path on the frame grid starting at ``t[0]``.

    Shapes: t (M,), xy (M, 2) -> (T+1, 2) with T = ceil((t[-1] - t[0]) / dt); the last
    grid point is held at ``xy[-1]``.
    """
    n = n_timed_frames(t, frame_dt)
    tq = np.minimum(t[0] + np.arange(n + 1) * frame_dt, t[-1])
    return _interp(np.asarray(t, np.float64), np.asarray(xy, np.float64), tq)


def n_timed_frames(t: np.ndarray, frame_dt: float) -> int:
    """Number of model frames T of `timed_path`."""
    return max(1, math.ceil((float(t[-1]) - float(t[0])) / frame_dt - 1e-9))
