"""Scores of predicted push outcomes: the task cost, its risk, and the information gain.

Pure functions of predicted trajectories. ``traj[h, k, t]`` is the predicted object
positions at frame t (frame 0: the state before the push) when candidate k is executed
and hypothesis h holds; ``weights[h]`` is the belief's weight of hypothesis h.

Shapes: H hypotheses, K candidates, T frames, N objects, G targets, R regions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.api import Goal
from planner.config import ScoreConfig

__all__ = [
    "GoalArrays",
    "coverage_gain",
    "goal_arrays",
    "goal_met_now",
    "info_gain",
    "relevant_info_gain",
    "risk",
    "task_cost",
]


@dataclass(frozen=True)
class GoalArrays:
    """A `Goal` as arrays: G targets, groups as (object, region) rows, R keep-out boxes."""

    target_idx: np.ndarray  # (G,) int
    target_pos: np.ndarray  # (G, 2)
    target_tol: np.ndarray  # (G,)
    group_idx: np.ndarray  # (Q,) int: object of each (object, region) row
    group_lo: np.ndarray  # (Q, 2)
    group_hi: np.ndarray  # (Q, 2)
    keep_lo: np.ndarray  # (R, 2)
    keep_hi: np.ndarray  # (R, 2)
    still_idx: np.ndarray  # (S,) int
    still_tol: float


def goal_arrays(goal: Goal | None) -> GoalArrays:
    """Flatten a goal (None: the empty goal) into arrays for the vectorised cost."""
    goal = goal or Goal()
    rows = [(i, g.region.lo, g.region.hi) for g in goal.groups for i in g.indices]
    return GoalArrays(
        target_idx=np.array([t.index for t in goal.targets], dtype=int),
        target_pos=np.array([t.position for t in goal.targets], dtype=float).reshape(-1, 2),
        target_tol=np.array([t.tolerance for t in goal.targets], dtype=float),
        group_idx=np.array([r[0] for r in rows], dtype=int),
        group_lo=np.array([r[1] for r in rows], dtype=float).reshape(-1, 2),
        group_hi=np.array([r[2] for r in rows], dtype=float).reshape(-1, 2),
        keep_lo=np.array([r.lo for r in goal.keep_out], dtype=float).reshape(-1, 2),
        keep_hi=np.array([r.hi for r in goal.keep_out], dtype=float).reshape(-1, 2),
        still_idx=np.array(goal.still, dtype=int),
        still_tol=float(goal.still_tolerance),
    )


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from points to boxes, 0 inside. Shapes: p (..., 2), lo/hi (2,) -> (...)."""
    d = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.sqrt((d * d).sum(-1))


def _box_depth(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Penetration depth of points into boxes, 0 outside. Shapes: p (..., 2) -> (...)."""
    inside = np.minimum(p - lo, hi - p).min(-1)
    return np.maximum(inside, 0.0)


def _goal_terms(final: np.ndarray, g: GoalArrays) -> tuple[np.ndarray, np.ndarray]:
    """Target + group distance beyond tolerance and whether both are met.

    Shapes: final (..., N, 2) -> cost (...), met (...) bool.
    """
    cost = np.zeros(final.shape[:-2])
    met = np.ones(final.shape[:-2], dtype=bool)
    if len(g.target_idx):
        d = np.linalg.norm(final[..., g.target_idx, :] - g.target_pos, axis=-1)  # (..., G)
        cost = cost + np.maximum(d - g.target_tol, 0.0).sum(-1)
        met &= (d <= g.target_tol).all(-1)
    if len(g.group_idx):
        d = _box_distance(final[..., g.group_idx, :], g.group_lo, g.group_hi)  # (..., Q)
        cost = cost + d.sum(-1)
        met &= (d <= 0.0).all(-1)
    return cost, met


def goal_met_now(pos: np.ndarray, goal: Goal | None) -> bool:
    """Whether positions already meet the goal's targets and regions (False without any).

    Shapes: pos (N, 2).
    """
    if goal is None or not goal.has_target:
        return False
    return bool(_goal_terms(np.asarray(pos, dtype=float), goal_arrays(goal))[1])


def task_cost(
    traj: np.ndarray,
    hand: np.ndarray,
    lengths: np.ndarray,
    goal: GoalArrays,
    cfg: ScoreConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Task cost (metres, weighted) of each predicted outcome and whether it meets the goal.

    cost = sum over targets of max(0, |p_T - target| - tol)
         + centre_weight * sum over targets of min(|p_T - target|, tol)
         + sum over group members of the distance of p_T to the region
         + keep_out_weight * max over frames of penetration (objects and pusher) into keep-out
         + still_weight * sum over still objects of max(0, max_t |p_t - p_0| - tol)
         + effort_weight * push length

    Shapes: traj (H, K, T+1, N, 2), hand (K, T+1, 2), lengths (K,) -> cost (H, K),
    met (H, K) bool.
    """
    traj = np.asarray(traj, dtype=float)
    cost, met = _goal_terms(traj[:, :, -1], goal)
    if cfg.centre_weight and len(goal.target_idx):
        d = np.linalg.norm(traj[:, :, -1, goal.target_idx] - goal.target_pos, axis=-1)
        cost = cost + cfg.centre_weight * np.minimum(d, goal.target_tol).sum(-1)
    for lo, hi in zip(goal.keep_lo, goal.keep_hi, strict=True):
        obj = _box_depth(traj, lo, hi).max(2).sum(-1)  # (H, K)
        pusher = _box_depth(np.asarray(hand, dtype=float), lo, hi).max(-1)  # (K,)
        pen = obj + pusher[None]
        cost = cost + cfg.keep_out_weight * pen
        met &= pen <= 0.0
    if len(goal.still_idx):
        s = traj[:, :, :, goal.still_idx]  # (H, K, T+1, S, 2)
        moved = np.linalg.norm(s - s[:, :, :1], axis=-1).max(2)  # (H, K, S)
        excess = np.maximum(moved - goal.still_tol, 0.0).sum(-1)
        cost = cost + cfg.still_weight * excess
        met &= excess <= 0.0
    cost = cost + cfg.effort_weight * np.asarray(lengths, dtype=float)[None]
    return cost, met


def risk(
    cost: np.ndarray, weights: np.ndarray, aversion: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expected cost over hypotheses, its spread, and the risk-aware score mean + aversion*std.

    Shapes: cost (H, K), weights (H,) -> mean (K,), std (K,), score (K,).
    """
    w = np.asarray(weights, dtype=float)[:, None]
    mean = (w * cost).sum(0)
    std = np.sqrt(np.maximum((w * (cost - mean) ** 2).sum(0), 0.0))
    return mean, std, mean + aversion * std


def _outcome_frames(traj: np.ndarray, n_frames: int, lengths: np.ndarray | None) -> np.ndarray:
    """Each push's predicted positions at ``n_frames`` evenly spaced frames of its own
    horizon (``lengths[k]`` frames, the last included; default the whole T+1): the outcome
    the information estimates compare.

    Shapes: traj (H, K, T+1, N, 2), lengths (K,) int -> (H, K, n_frames, N, 2)
    """
    K, T1 = traj.shape[1:3]
    L = np.full(K, T1) if lengths is None else np.asarray(lengths, dtype=int)
    frac = np.linspace(0.0, 1.0, n_frames + 1)[1:]
    idx = np.round(frac[None] * (L[:, None] - 1)).astype(int)  # (K, F)
    return traj[:, np.arange(K)[:, None], idx]


def info_gain(
    traj: np.ndarray,
    weights: np.ndarray,
    sigma: float,
    n_frames: int,
    lengths: np.ndarray | None = None,
) -> np.ndarray:
    """Expected information (nats) a push gives about which hypothesis holds.

    The outcome under hypothesis h is modelled as the predicted positions of every object at
    ``n_frames`` evenly spaced frames of the push's own horizon (``lengths[k]`` frames, the
    last included; default the whole T+1) plus isotropic Gaussian noise of std ``sigma``;
    the mutual information between the hypothesis and that observation is estimated with
    the pairwise Bhattacharyya bound of Kolchinsky & Tracey (2017):

        I_k = -sum_h w_h log sum_h' w_h' exp(-|y_kh - y_kh'|^2 / (8 sigma^2))

    It is 0 when every hypothesis predicts the same outcome (a certain belief), and reaches
    the hypotheses' entropy -sum w log w when every pair of outcomes is well separated.

    Shapes: traj (H, K, T+1, N, 2), weights (H,), lengths (K,) int -> (K,).
    """
    traj = np.asarray(traj, dtype=float)
    H, K = traj.shape[:2]
    if H == 1:
        return np.zeros(K)
    y = _outcome_frames(traj, n_frames, lengths)  # (H, K, F, N, 2)
    y = y.transpose(1, 0, 2, 3, 4).reshape(K, H, -1)  # (K, H, F*N*2)
    d2 = ((y[:, :, None] - y[:, None, :]) ** 2).sum(-1)  # (K, H, H), exact zeros kept
    w = np.asarray(weights, dtype=float)
    kernel = (w[None, None, :] * np.exp(-d2 / (8.0 * sigma**2))).sum(-1)  # (K, H)
    return np.maximum(-(w[None] * np.log(kernel)).sum(-1), 0.0)


def pair_info_gain(
    traj: np.ndarray,
    weights: np.ndarray,
    hypotheses: np.ndarray,
    sigma: float,
    n_frames: int,
    lengths: np.ndarray | None = None,
    skip: tuple[int, ...] = (),
) -> np.ndarray:
    """Expected information (nats) a push gives about each pair's joint, summed over pairs.

    Per unordered pair (i, j), the information that the motion of its own two objects
    gives about its class alone: the outcome ``y^ij_kh`` is the displacements of objects i
    and j from the push's first frame (under hypothesis h: a later push of a sequence
    starts from each hypothesis' own predicted positions) at ``n_frames`` evenly spaced
    frames of the push's own horizon, plus isotropic Gaussian noise of std ``sigma``,
    and the hypotheses are grouped by their class of that
    pair (as in `relevant_info_gain`), with `info_gain`'s pairwise bound:

        I_k = sum_{i<j} -sum_h w_h [log sum_h' w_h' e_khh' - log (sum_{h' ~ h} w_h' e_khh'
              / sum_{h' ~ h} w_h')],   e_khh' = exp(-|y^ij_kh - y^ij_kh'|^2 / (8 sigma^2))

    where h' ~ h means the two agree on (i, j). The outcome is the pair's own because the
    whole scene's would tell apart hypotheses that differ in any pair, so that every pair
    would seem told whatever the push does to it (`info_gain` saturates so). It is 0 for
    pairs on whose class the hypotheses agree and for pairs the push leaves at rest under
    every hypothesis; each pair's term is at most the entropy of its class among them.
    Pairs with an object in ``skip`` (a goal's "still" objects) do not count.

    Shapes: traj (H, K, T+1, N, 2), weights (H,), hypotheses (H, N, N) int, lengths (K,)
    int -> (K,).
    """
    traj = np.asarray(traj, dtype=float)
    H, K, _, N = traj.shape[:4]
    if H == 1:
        return np.zeros(K)
    hyp = np.asarray(hypotheses)[:H]
    iu, ju = np.triu_indices(N, 1)
    cls = hyp[:, iu, ju].T  # (P, H) class of every pair under every hypothesis
    counted = ~(np.isin(iu, skip) | np.isin(ju, skip))
    open_pairs = np.flatnonzero((cls != cls[:, :1]).any(1) & counted)
    if len(open_pairs) == 0:
        return np.zeros(K)
    y = _outcome_frames(traj, n_frames, lengths) - traj[:, :, :1]  # (H, K, F, N, 2) motion
    d2n = ((y[:, None] - y[None]) ** 2).sum((3, 5))  # (H, H, K, N): per object, over frames
    i, j = iu[open_pairs], ju[open_pairs]
    e = np.exp(-(d2n[..., i] + d2n[..., j]) / (8.0 * sigma**2))  # (H, H, K, P')
    w = np.asarray(weights, dtype=float)
    same = (cls[open_pairs, :, None] == cls[open_pairs, None, :]).astype(float)  # (P', H, H)
    total = np.einsum("hjkp,j->khp", e, w)  # (K, H, P')
    within = np.einsum("hjkp,phj,j->khp", e, same, w) / (same @ w).T[None]  # (K, H, P')
    per_pair = -(w[None, :, None] * (np.log(total) - np.log(within))).sum(1)  # (K, P')
    return np.maximum(per_pair, 0.0).sum(-1)


def coverage_gain(
    traj: np.ndarray,
    weights: np.ndarray,
    entropy: np.ndarray,
    move: float,
    lengths: np.ndarray | None = None,
    relative: bool = False,
) -> np.ndarray:
    """The belief's uncertainty a push puts in motion (nats): the entropy of every pair,
    times the probability that one of its objects moves (``relative``: that the two move
    relative to each other, the offset between their centres changing by more than
    ``move``).

    A pair's joint shows only in how its objects move, so a pair neither of whose
    objects moves keeps its entropy whatever the belief net makes of the push. Per
    candidate k: ``C_k = sum_{i<j} H_ij sum_h w_h [object i or j is more than move from
    its start at some frame of the push, under hypothesis h]``. An upper bound on what the
    push can tell about the pairs one by one; `info_gain` estimates what it tells about
    the sampled joint hypotheses, and misses the pairs that those few samples happen to
    agree on.

    Shapes: traj (H, K, T+1, N, 2), weights (H,), entropy (N, N) nats (symmetric, zero
    diagonal), lengths (K,) int (frames of each push's own horizon; default all) -> (K,).
    ``relative`` builds an (H, K, T+1, N, N, 2) array of pair offsets.
    """
    traj = np.asarray(traj, dtype=float)
    K, T1 = traj.shape[1:3]
    L = np.full(K, T1) if lengths is None else np.asarray(lengths, dtype=int)
    inside = np.arange(T1)[None, :] < L[:, None]  # (K, T+1): frames of the push's horizon
    if relative:
        off = traj[:, :, :, None, :] - traj[:, :, :, :, None]  # (H, K, T+1, N, N, 2)
        d = np.linalg.norm(off - off[:, :, :1], axis=-1)  # change of each pair's offset
        seen = (np.where(inside[None, :, :, None, None], d, 0.0) > move).any(2)  # (H, K, N, N)
    else:
        dist = np.linalg.norm(traj - traj[:, :, :1], axis=-1)  # (H, K, T+1, N)
        moved = (np.where(inside[None, :, :, None], dist, 0.0) > move).any(2)  # (H, K, N)
        seen = moved[..., :, None] | moved[..., None, :]  # (H, K, N, N)
    ent = np.triu(np.asarray(entropy, dtype=float), 1)
    w = np.asarray(weights, dtype=float)
    return np.einsum("h,hkij,ij->k", w, seen.astype(float), ent)


def relevant_info_gain(
    traj: np.ndarray,
    weights: np.ndarray,
    classes: np.ndarray,
    sigma: float,
    n_frames: int,
    lengths: np.ndarray | None = None,
) -> np.ndarray:
    """Expected information (nats) a push gives about which *class* of hypotheses holds.

    Hypotheses with the same ``classes`` label agree on everything that matters (e.g. on
    every pair touching a goal object); telling them apart is worth nothing. By the chain
    rule I(Y; Z) = I(Y; H) - sum_z W_z I(Y; H | Z = z), each term by `info_gain`'s pairwise
    bound (within a class: its hypotheses with renormalised weights); clipped at 0. It
    equals `info_gain` when every hypothesis is its own class and is 0 with one class.

    Shapes: traj (H, K, T+1, N, 2), weights (H,), classes (H,) int, lengths (K,) int -> (K,).
    """
    w = np.asarray(weights, dtype=float)
    classes = np.asarray(classes)
    total = info_gain(traj, w, sigma, n_frames, lengths)
    for z in np.unique(classes):
        members = np.flatnonzero(classes == z)
        if len(members) < 2:
            continue
        wz = w[members]
        within = info_gain(traj[members], wz / wz.sum(), sigma, n_frames, lengths)
        total = total - wz.sum() * within
    return np.maximum(total, 0.0)
