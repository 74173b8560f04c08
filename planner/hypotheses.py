"""Joint hypotheses drawn from a pairwise belief, and the uncertainty that matters for a goal.

A belief is a (N, N, C) array of per-pair class probabilities (symmetric, diagonal "none").
A *hypothesis* is one joint assignment for every pair, a symmetric (N, N) int array of
classes. Pairs are treated as independent (the belief is a product over pairs), so the
probability of an assignment is the product of its pairs' probabilities.

Shapes: N objects, C joint classes, H hypotheses.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "one_hot",
    "pair_entropy",
    "relevant_classes",
    "relevant_entropy",
    "sample_hypotheses",
]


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


def _relevant_pairs(n: int, objects: tuple[int, ...] | None) -> np.ndarray:
    """Shapes: -> (n, n) bool, the pairs touching one of ``objects`` (all when None)."""
    mask = np.ones((n, n), dtype=bool)
    if objects is not None:
        mask[:] = False
        idx = np.asarray(objects, dtype=int)
        mask[idx, :] = True
        mask[:, idx] = True
    np.fill_diagonal(mask, False)
    return mask


def relevant_entropy(belief: np.ndarray, objects: tuple[int, ...] | None) -> float:
    """Largest pair entropy (nats) among pairs that touch one of ``objects`` (all when None).

    This is the uncertainty that matters for a goal: a target object's attachments decide
    what a push does to it. Shapes: belief (N, N, C) -> scalar.
    """
    ent = pair_entropy(belief)
    mask = _relevant_pairs(ent.shape[0], objects)
    return float(ent[mask].max()) if mask.any() else 0.0


def relevant_classes(hypotheses: np.ndarray, objects: tuple[int, ...] | None) -> np.ndarray:
    """Label hypotheses by their classes on the pairs that touch one of ``objects`` (all
    pairs when None): hypotheses with one label agree on every goal-relevant pair.

    Labels are 0, 1, ... in order of first appearance. Shapes: hypotheses (H, N, N) -> (H,).
    """
    hyp = np.asarray(hypotheses)
    H, N = hyp.shape[:2]
    rows = hyp[:, np.triu(_relevant_pairs(N, objects), k=1)].reshape(H, -1)
    _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))  # unique rows -> order of first appearance
    return rank[inverse.reshape(-1)].astype(np.int64)


def sample_hypotheses(
    belief: np.ndarray, n: int, rng: np.random.Generator, certain: float = 0.999
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` distinct joint assignments with weights that approximate the belief.

    Pairs whose top class has probability >= ``certain`` take it. If the other pairs admit
    at most ``n`` assignments (classes of non-zero probability), all are enumerated and
    weighted exactly by their probability (normalised); otherwise ``n`` assignments are
    drawn pair by pair through ``rng`` and weighted by how often each was drawn (Monte
    Carlo: unbiased, where weighting draws by their probability would put nearly all the
    weight on the mode of a wide belief). Either way the result is sorted by weight, most
    likely first (ties: enumeration or draw order), and a certain belief gives one
    hypothesis of weight 1.

    Shapes: belief (N, N, C) -> hypotheses (H, N, N) int64 (H <= n), weights (H,).
    """
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    b = _check_belief(belief)
    N, _, C = b.shape
    iu, ju = np.triu_indices(N, k=1)
    p = b[iu, ju]  # (P, C) upper-triangle pairs
    top = p.argmax(-1)
    open_pairs = np.flatnonzero(p.max(-1) < certain)
    support = [np.flatnonzero(p[k] > 1e-12) for k in open_pairs]
    count = 1
    for s in support:
        count *= len(s)
        if count > n:
            break
    if count <= n:  # few assignments: enumerate them, exact weights
        rows = np.repeat(top[None], count, axis=0)  # (H, P)
        if len(open_pairs):
            grid = np.stack(np.meshgrid(*support, indexing="ij"), -1).reshape(-1, len(support))
            rows[:, open_pairs] = grid
        logp = np.log(np.clip(p[np.arange(len(iu))[None], rows], 1e-300, None)).sum(-1)
        w = np.exp(logp - logp.max()) if len(rows) else np.ones(0)
    else:  # Monte Carlo: n draws, merged, weighted by their counts
        u = rng.random((n, len(iu)))  # one uniform per pair and draw: the only randomness
        cdf = np.cumsum(p, axis=-1)
        rows = np.minimum((u[..., None] > cdf[None]).sum(-1), C - 1)  # (n, P)
        fixed = np.setdiff1d(np.arange(len(iu)), open_pairs)
        rows[:, fixed] = top[fixed]
        uniq, first, counts = np.unique(rows, axis=0, return_index=True, return_counts=True)
        order = np.argsort(first)  # order of first appearance
        rows, w = uniq[order], counts[order].astype(float)
    order = np.argsort(-w, kind="stable")
    rows, w = rows[order], w[order]
    hyps = np.zeros((len(rows), N, N), dtype=np.int64)
    hyps[:, iu, ju] = rows
    hyps[:, ju, iu] = rows
    return hyps, w / w.sum()


def one_hot(hypotheses: np.ndarray, n_classes: int) -> np.ndarray:
    """Shapes: hypotheses (H, N, N) int -> (H, N, N, C) float32 one-hot relations."""
    return np.eye(n_classes, dtype=np.float32)[np.asarray(hypotheses, dtype=np.int64)]
