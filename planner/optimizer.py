"""A cross-entropy-method minimiser over parameter vectors, with elites and warm starts.

The sampling distribution is a mixture of Gaussians centred on the current elites with a
shared diagonal std that shrinks each iteration (the elites are kept across iterations,
as in iCEM), plus a share of fresh samples from a prior. Everything problem-specific is
injected, with these shape contracts (K candidates, P parameters):

    prior(rng, K)   -> U (K, P)        fresh samples
    project(U)      -> U (K, P)        back into bounds (wrap angles, clip lengths)
    score(U)        -> {"score": (K,), other: (K,) ...}   lower is better, inf = infeasible
    allowance(K)    -> int in 0..K     how many of the next K may still be scored (budget)

All randomness comes from the one ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner.config import OptimiserConfig

__all__ = ["Elites", "Search", "minimise", "sample", "update"]

log = logging.getLogger(__name__)

Prior = Callable[[np.random.Generator, int], np.ndarray]
Project = Callable[[np.ndarray], np.ndarray]
Score = Callable[[np.ndarray], dict[str, np.ndarray]]


@dataclass(frozen=True)
class Elites:
    """The best vectors so far and the std to sample around them.

    Shapes: params (E, P), scores (E,), std (P,).
    """

    params: np.ndarray
    scores: np.ndarray
    std: np.ndarray


@dataclass(frozen=True)
class Search:
    """Everything a search scored, in order, and the best of it.

    Shapes: params (M, P), values: name -> (M,), history (iterations,) best score so far.
    """

    params: np.ndarray
    values: dict[str, np.ndarray]
    best: int
    iterations: int
    history: np.ndarray

    @property
    def scores(self) -> np.ndarray:
        """(M,) the minimised scores."""
        return self.values["score"]


def sample(
    elites: Elites, n: int, rng: np.random.Generator, prior: Prior, fresh_fraction: float
) -> np.ndarray:
    """Draw n vectors: perturbed elites (uniform parents) and a share of prior samples.

    Shapes: -> (n, P).
    """
    n_elite = 0 if len(elites.params) == 0 else n - round(fresh_fraction * n)
    parents = rng.integers(0, max(len(elites.params), 1), size=n_elite)
    noise = rng.standard_normal((n_elite, elites.std.shape[0])) * elites.std
    around = elites.params[parents] + noise if n_elite else np.zeros((0, elites.std.shape[0]))
    fresh = prior(rng, n - n_elite)
    return np.concatenate([around, fresh], axis=0)


def update(
    elites: Elites, params: np.ndarray, scores: np.ndarray, cfg: OptimiserConfig, decay: float
) -> Elites:
    """Keep the ``cfg.n_elites`` best finite-scored vectors of old elites and new samples.

    The std shrinks by ``decay`` (floored at ``cfg.min_std``). Ties keep the older vector.
    Shapes: params (K, P), scores (K,).
    """
    pool_p = np.concatenate([elites.params, params], axis=0)
    pool_s = np.concatenate([elites.scores, scores], axis=0)
    keep = np.flatnonzero(np.isfinite(pool_s))
    keep = keep[np.argsort(pool_s[keep], kind="stable")[: cfg.n_elites]]
    min_std = _expand(cfg.min_std, elites.std.shape[0])
    return Elites(pool_p[keep], pool_s[keep], np.maximum(elites.std * decay, min_std))


def _expand(per_kind: tuple[float, ...], p: int) -> np.ndarray:
    """(x0, y0, heading, length, via) stds -> (P,), the last one repeated for every via."""
    head = np.asarray(per_kind[:-1], dtype=float)[: min(p, len(per_kind) - 1)]
    return np.concatenate([head, np.full(p - len(head), per_kind[-1])])


def minimise(
    score: Score,
    prior: Prior,
    project: Project,
    n_params: int,
    cfg: OptimiserConfig,
    rng: np.random.Generator,
    allowance: Callable[[int], int],
    warm: np.ndarray | None = None,
) -> Search:
    """Minimise ``score`` by elite-mixture CEM until the budget, the iterations or patience end.

    ``warm`` rows (W, P) (earlier solutions) are scored in the first population with
    perturbed copies of themselves. At least one candidate is scored when the allowance
    permits any.

    Shapes: warm (W, P) -> Search with params (M, P).
    """
    std0 = _expand(cfg.init_std, n_params)
    elites = Elites(np.zeros((0, n_params)), np.zeros(0), std0)
    decay = (np.max(_expand(cfg.min_std, n_params) / std0)) ** (1.0 / max(cfg.max_iterations, 1))
    decay = max(decay, 0.5)
    all_p: list[np.ndarray] = []
    all_v: list[dict[str, np.ndarray]] = []
    history: list[float] = []
    best, stale = np.inf, 0
    for it in range(cfg.max_iterations):
        n = allowance(cfg.n_candidates)
        if n <= 0:
            break
        if it == 0 and warm is not None and len(warm):
            w = np.asarray(warm, dtype=float).reshape(-1, n_params)[:n]
            seeds = Elites(w, np.zeros(len(w)), std0 * 0.5)
            rest = sample(seeds, n - len(w), rng, prior, cfg.fresh_fraction)
            U = np.concatenate([w, rest], axis=0)
        else:
            U = sample(elites, n, rng, prior, cfg.fresh_fraction)
        U = project(U)
        values = score(U)
        s = np.asarray(values["score"], dtype=float)
        all_p.append(U)
        all_v.append(values)
        elites = update(elites, U, s, cfg, decay)
        now = float(elites.scores[0]) if len(elites.scores) else np.inf
        history.append(now)
        stale = 0 if now < best - 1e-9 else stale + 1
        best = min(best, now)
        log.debug("cem iteration %d: %d scored, best %.4g", it, n, now)
        if stale >= cfg.patience:
            break
    if not all_p:
        return Search(np.zeros((0, n_params)), {"score": np.zeros(0)}, -1, 0, np.zeros(0))
    params = np.concatenate(all_p, axis=0)
    values = {k: np.concatenate([v[k] for v in all_v], axis=0) for k in all_v[0]}
    scores = values["score"]
    finite = np.isfinite(scores)
    best_i = int(np.flatnonzero(finite)[np.argmin(scores[finite])]) if finite.any() else -1
    return Search(params, values, best_i, len(history), np.asarray(history))
