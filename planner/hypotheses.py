"""Joint hypotheses drawn from a pairwise belief, and the uncertainty that matters for a goal.

A belief is a (N, N, C) array of per-pair class probabilities (symmetric, diagonal "none").
A *hypothesis* is one joint assignment for every pair, a symmetric (N, N) int array of
classes. Pairs are treated as independent (the belief is a product over pairs), so the
probability of an assignment is the product of its pairs' probabilities.

Shapes: N objects, C joint classes, H hypotheses.
"""

from __future__ import annotations

import numpy as np

__all__ = ["one_hot", "pair_entropy", "relevant_entropy", "sample_hypotheses"]


def _check_belief(belief: np.ndarray) -> np.ndarray:
    b = np.asarray(belief, dtype=np.float64)
    if b.ndim != 3 or b.shape[0] != b.shape[1]:
        raise ValueError(f"belief: expected shape (N, N, C), got {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b < 0):
        raise ValueError("belief: probabilities must be finite and >= 0")
    return b / np.clip(b.sum(-1, keepdims=True), 1e-12, None)


def pair_entropy(belief: np.ndarray) -> np.ndarray:
    """Entropy (nats) of each pair's class distribution.

    Shapes: belief (N, N, C) -> (N, N), zero on the diagonal.
    """
    b = _check_belief(belief)
    ent = -(b * np.log(np.clip(b, 1e-12, None))).sum(-1)
    np.fill_diagonal(ent, 0.0)
    return ent


def relevant_entropy(belief: np.ndarray, objects: tuple[int, ...] | None) -> float:
    """Largest pair entropy (nats) among pairs that touch one of ``objects`` (all when None).

    This is the uncertainty that matters for a goal: a target object's attachments decide
    what a push does to it. Shapes: belief (N, N, C) -> scalar.
    """
    ent = pair_entropy(belief)
    n = ent.shape[0]
    mask = np.zeros((n, n), dtype=bool)
    if objects is None:
        mask[:] = True
    else:
        idx = np.asarray(objects, dtype=int)
        mask[idx, :] = True
        mask[:, idx] = True
    np.fill_diagonal(mask, False)
    return float(ent[mask].max()) if mask.any() else 0.0


def sample_hypotheses(
    belief: np.ndarray, n: int, rng: np.random.Generator, certain: float = 0.999
) -> tuple[np.ndarray, np.ndarray]:
    """Draw up to ``n`` distinct joint assignments from the belief, most likely first.

    The first hypothesis is the most likely assignment (argmax per pair); the other n-1 are
    sampled pair by pair from the belief through ``rng``; pairs whose top class has
    probability >= ``certain`` always take it. Duplicates are merged, and each distinct
    assignment is weighted by its probability under the belief, normalised over the set
    (so a certain belief gives one hypothesis of weight 1).

    Shapes: belief (N, N, C) -> hypotheses (H, N, N) int64 (H <= n), weights (H,).
    """
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    b = _check_belief(belief)
    N, _, C = b.shape
    iu, ju = np.triu_indices(N, k=1)
    if len(iu) == 0:  # one object: nothing to be uncertain about
        return np.zeros((1, N, N), dtype=np.int64), np.ones(1)
    p = b[iu, ju]  # (P, C) upper-triangle pairs
    top = p.argmax(-1)
    fixed = p.max(-1) >= certain
    u = rng.random((n - 1, len(iu)))  # one uniform per sampled pair: the only randomness
    cdf = np.cumsum(p, axis=-1)
    draws = np.minimum((u[..., None] > cdf[None]).sum(-1), C - 1)  # (n-1, P)
    draws[:, fixed] = top[fixed]
    rows = np.concatenate([top[None], draws], axis=0)  # (n, P)
    _, first = np.unique(rows, axis=0, return_index=True)
    rows = rows[np.sort(first)]  # distinct, in order of first appearance
    logp = np.log(np.clip(p[np.arange(len(iu))[None], rows], 1e-300, None)).sum(-1)
    w = np.exp(logp - logp.max())
    hyps = np.zeros((len(rows), N, N), dtype=np.int64)
    hyps[:, iu, ju] = rows
    hyps[:, ju, iu] = rows
    return hyps, w / w.sum()


def one_hot(hypotheses: np.ndarray, n_classes: int) -> np.ndarray:
    """Shapes: hypotheses (H, N, N) int -> (H, N, N, C) float32 one-hot relations."""
    return np.eye(n_classes, dtype=np.float32)[np.asarray(hypotheses, dtype=np.int64)]
