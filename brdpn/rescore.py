"""Rescoring joint hypotheses by how well the physics net reconstructs the observed history.

The belief net reads joints off the motion it has seen; the physics net can check a
hypothesis directly: under the right joints its one-step predictions of the frames just
observed should be close to what was observed. With a Gaussian error model of standard
deviation ``noise_m`` per coordinate, the log-likelihood of a joint hypothesis h over
the last W observed frames is

    l(h) = - sum_{k, i, d} (p_hat[k, i, d](h) - p[k, i, d])**2 / (2 noise_m**2),

where ``p_hat[k](h)`` is the physics net's prediction of frame k from the *observed*
frames k-1 and k-2 (teacher forcing: one step each, so errors do not compound) with the
observed hand displacement. Two ways to use it:

- ``pair_posterior``: per unordered pair (i, j), every allowed class c is scored with the
  other pairs at their most likely class, and the belief is tempered with it:
  ``q_ij(c) ~ p_ij(c)**prior_power * exp(l(h_ijc) - l(h_ml))``. Pairs whose centres
  never came within the physics net's edge cutoff during the window are left as they
  are (the physics net never sees their relation, so the history says nothing).
- ``hypothesis_weights``: self-normalised importance weights for joint hypotheses drawn
  from the belief: ``w_h ~ exp(l(h)) * p(h)**(prior_power - 1)`` (with prior_power 1, the
  likelihood alone: the belief is already in the sampling frequency).

Everything works on numpy arrays in SI units (metres, frames); ``brdpn.api`` exposes it
through ``BRDPN.rescored_belief``, ``BRDPN.hypothesis_weights`` and
``BRDPN.predict(..., rescore=...)``.

Shapes: N objects, F observed frames (F = W + 2 for W scored steps), H hypotheses,
S one-step reconstructions (S = F - 2), C joint classes (4), Cm the model's classes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from brdpn.joints import NUM_JOINT_CLASSES
from brdpn.physics import PhysicsNet
from brdpn.system import rollout

log = logging.getLogger(__name__)

MAX_WINDOW: int = 32
"""The longest reconstruction window; ``BeliefState`` keeps ``MAX_WINDOW + 2`` frames."""

_TINY = 1e-12


@dataclass(frozen=True)
class RescoreConfig:
    """How hypotheses are rescored.

    Attributes:
        window: W, observed frames reconstructed (the last W; fewer when fewer have been
            observed).
        segment: frames per open-loop reconstruction segment (1: teacher-forced one-step
            predictions, which the objects' momentum makes nearly blind to joints;
            ``window``: one rollout over the whole window).
        noise_m: standard deviation of a one-step reconstruction error per coordinate
            (metres); chosen on validation data (docs/MODEL.md).
        prior_power: exponent of the belief prior (1: plain Bayes; < 1 trusts the
            reconstruction more).
        min_motion_m: a pair is scored only if one of its objects moved at least this far
            (metres, from the window's first frame) during the window; a pair that did not
            move carries no evidence about its joint, and skipping it saves most of the cost.
        chunk: scenes per batched physics call.
    """

    window: int = 8
    segment: int = 8
    noise_m: float = 0.032
    prior_power: float = 1.0
    min_motion_m: float = 0.002
    chunk: int = 4096

    def __post_init__(self) -> None:
        if not 1 <= self.window <= MAX_WINDOW:
            raise ValueError(
                f"RescoreConfig.window must be in [1, {MAX_WINDOW}], got {self.window}"
            )
        if not 1 <= self.segment <= self.window:
            raise ValueError(
                f"RescoreConfig.segment must be in [1, window={self.window}], got {self.segment}"
            )
        if not (np.isfinite(self.noise_m) and self.noise_m > 0):
            raise ValueError(f"RescoreConfig.noise_m must be positive, got {self.noise_m!r}")
        if not (np.isfinite(self.prior_power) and self.prior_power >= 0):
            raise ValueError(f"RescoreConfig.prior_power must be >= 0, got {self.prior_power!r}")
        if not (np.isfinite(self.min_motion_m) and self.min_motion_m >= 0):
            raise ValueError(f"RescoreConfig.min_motion_m must be >= 0, got {self.min_motion_m!r}")
        if self.chunk < 1:
            raise ValueError(f"RescoreConfig.chunk must be >= 1, got {self.chunk}")


def _check_history(
    pos: np.ndarray, hand: np.ndarray, diameters: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pos = np.asarray(pos, dtype=np.float64)
    hand = np.asarray(hand, dtype=np.float64)
    diameters = np.asarray(diameters, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"pos must have shape (F, N, 2), got {pos.shape}")
    F, N = pos.shape[:2]
    if hand.shape != (F, 2):
        raise ValueError(f"hand must have shape ({F}, 2), got {hand.shape}")
    if diameters.shape != (N,):
        raise ValueError(f"diameters must have shape ({N},), got {diameters.shape}")
    for name, a in (("pos", pos), ("hand", hand), ("diameters", diameters)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains non-finite values")
    return pos, hand, diameters


def _check_hypotheses(hypotheses: np.ndarray, N: int, n_model_classes: int) -> np.ndarray:
    h = np.asarray(hypotheses)
    if h.ndim != 3 or h.shape[1:] != (N, N) or not np.issubdtype(h.dtype, np.integer):
        raise ValueError(f"hypotheses must be an int array of shape (H, {N}, {N}), got {h.shape}")
    if h.shape[0] < 1:
        raise ValueError("hypotheses: need at least one")
    if np.any(h < 0) or np.any(h >= n_model_classes):
        raise ValueError(f"hypotheses hold classes outside the model's 0..{n_model_classes - 1}")
    if np.any(h != h.transpose(0, 2, 1)):
        raise ValueError("hypotheses must be symmetric in each pair")
    return h.astype(np.int64)


@torch.inference_mode()
def reconstruction_errors(
    physics: PhysicsNet,
    hypotheses: np.ndarray,
    pos: np.ndarray,
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    segment: int = 1,
    chunk: int = 4096,
) -> np.ndarray:
    """Squared reconstruction error of the observed frames under each hypothesis.

    The last ``S = segment * ((F - 2) // segment)`` frames are reconstructed in
    consecutive segments of ``segment`` frames: each segment starts from an observed frame
    (its position, and the displacement from the frame before) and rolls the physics net
    out open-loop along the observed hand path. ``segment`` 1 is teacher forcing (every
    frame predicted from the two observed frames before it).

    Shapes:
        hypotheses (H, N, N) int, pos (F, N, 2), hand (F, 2), diameters (N,)
        -> (H, S) sum over objects and coordinates of the squared error (m^2)
    """
    pos, hand, diameters = _check_history(pos, hand, diameters)
    F, N = pos.shape[:2]
    Cm = physics.config.n_classes
    hyps = _check_hypotheses(hypotheses, N, Cm)
    if segment < 1:
        raise ValueError(f"segment must be >= 1, got {segment}")
    R = segment
    n_seg = (F - 2) // R
    if n_seg < 1:
        raise ValueError(f"pos: need at least {R + 2} frames for segments of {R}, got {F}")
    starts = F - 1 - R * np.arange(n_seg, 0, -1)  # (n_seg,) increasing, last ends at F-1
    H = hyps.shape[0]
    dev = next(physics.parameters()).device
    f32 = torch.float32
    frames = starts[:, None] + np.arange(R + 1)[None]  # (n_seg, R+1)
    pos0 = torch.tensor(pos[starts], dtype=f32, device=dev)  # (n_seg, N, 2)
    disp0 = torch.tensor(pos[starts] - pos[starts - 1], dtype=f32, device=dev)
    hp = torch.tensor(hand[frames], dtype=f32, device=dev)  # (n_seg, R+1, 2)
    target = torch.tensor(pos[frames[:, 1:]], dtype=f32, device=dev)  # (n_seg, R, N, 2)
    d = torch.tensor(diameters, dtype=f32, device=dev)
    onehot = torch.nn.functional.one_hot(torch.tensor(hyps, device=dev), Cm).to(f32)
    out = torch.empty(H, n_seg, R, dtype=torch.float64)
    per = max(1, chunk // n_seg)  # hypotheses per call
    for h0 in range(0, H, per):
        h1 = min(H, h0 + per)
        k = h1 - h0
        B = k * n_seg
        rel = onehot[h0:h1, None].expand(-1, n_seg, -1, -1, -1).reshape(B, N, N, Cm)
        pred = rollout(
            physics,
            pos0.repeat(k, 1, 1),
            disp0.repeat(k, 1, 1),
            hp.repeat(k, 1, 1),
            d.expand(B, N),
            torch.full((B,), float(hand_diameter), dtype=f32, device=dev),
            rel,
        )  # (B, R, N, 2)
        err = (pred - target.repeat(k, 1, 1, 1)).double().square().sum((-1, -2))
        out[h0:h1] = err.reshape(k, n_seg, R).cpu()
    return out.numpy().reshape(H, n_seg * R)


def log_likelihood(sq_err: np.ndarray, config: RescoreConfig) -> np.ndarray:
    """Gaussian log-likelihood (up to a constant) of the reconstructed frames.

    Shapes:
        sq_err (H, S) -> (H,)
    """
    return -sq_err.sum(-1) / (2.0 * config.noise_m**2)


def _window(pos: np.ndarray, hand: np.ndarray, config: RescoreConfig) -> tuple[np.ndarray, ...]:
    """The last W + 2 frames (all of them when fewer were observed)."""
    F = min(pos.shape[0], config.window + 2)
    return pos[-F:], hand[-F:]


def _check_belief(belief: np.ndarray, N: int) -> np.ndarray:
    b = np.asarray(belief, dtype=np.float64)
    if b.shape != (N, N, NUM_JOINT_CLASSES):
        raise ValueError(f"belief must have shape ({N}, {N}, {NUM_JOINT_CLASSES}), got {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b < 0):
        raise ValueError("belief must hold finite, non-negative probabilities")
    if not np.allclose(b.sum(-1), 1.0, atol=1e-6):
        raise ValueError("belief must sum to 1 over the classes of every pair")
    return b


def near_pairs(pos: np.ndarray, cutoff: float) -> np.ndarray:
    """Unordered pairs whose centres came closer than ``cutoff`` in any of the frames.

    Shapes:
        pos (F, N, 2) -> (N, N) bool, symmetric, False on the diagonal
    """
    d2 = np.square(pos[:, :, None] - pos[:, None, :]).sum(-1)  # (F, N, N)
    near = (d2 < cutoff * cutoff).any(0)
    np.fill_diagonal(near, False)
    return near


def _segment(F: int, config: RescoreConfig) -> int:
    """The segment length for F observed frames (shorter when fewer were observed)."""
    return max(1, min(config.segment, F - 2))


def pair_gains(
    physics: PhysicsNet,
    belief: np.ndarray,
    pos: np.ndarray,
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    config: RescoreConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Log-likelihood gain of each class of each pair over the most likely assignment.

    ``gain[i, j, c] = l(h_ijc) - l(h_ml)``, where ``h_ml`` is the per-pair argmax of
    ``belief`` and ``h_ijc`` the same with pair (i, j) set to class c; only pairs that
    came within the physics net's edge cutoff during the window and of which one object
    moved (``min_motion_m``) are scored (``scored``), and only classes the belief gives
    positive probability (others stay 0).

    Shapes:
        belief (N, N, C), pos (F, N, 2), hand (F, 2), diameters (N,)
        -> gain (N, N, C), scored (N, N) bool (both symmetric)
    """
    pos, hand, diameters = _check_history(pos, hand, diameters)
    N = pos.shape[1]
    b = _check_belief(belief, N)
    gain = np.zeros((N, N, NUM_JOINT_CLASSES))
    scored = np.zeros((N, N), dtype=bool)
    if pos.shape[0] < 3 or N < 2:
        return gain, scored
    pos, hand = _window(pos, hand, config)
    Cm = physics.config.n_classes
    iu, ju = np.triu_indices(N, 1)
    ml = np.zeros((N, N), dtype=np.int64)
    ml[iu, ju] = b[iu, ju].argmax(-1)
    ml[ju, iu] = ml[iu, ju]
    if np.any(ml >= Cm):
        raise ValueError(f"belief: most likely classes beyond the model's {Cm}")
    near = near_pairs(pos[1:-1], physics.config.cutoff)
    moved = np.linalg.norm(pos - pos[:1], axis=-1).max(0) >= config.min_motion_m  # (N,)
    near &= moved[:, None] | moved[None, :]
    cand = [
        (i, j, c)
        for i, j in zip(iu, ju, strict=True)
        if near[i, j]
        for c in range(Cm)
        if c != ml[i, j] and b[i, j, c] > 0
    ]
    if not cand:
        return gain, scored
    hyps = np.repeat(ml[None], len(cand) + 1, axis=0)
    for k, (i, j, c) in enumerate(cand, start=1):
        hyps[k, i, j] = hyps[k, j, i] = c
    seg = _segment(pos.shape[0], config)
    ll = log_likelihood(
        reconstruction_errors(
            physics, hyps, pos, hand, diameters, hand_diameter, seg, config.chunk
        ),
        config,
    )
    for k, (i, j, c) in enumerate(cand, start=1):
        gain[i, j, c] = gain[j, i, c] = ll[k] - ll[0]
        scored[i, j] = scored[j, i] = True
    log.debug("scored %d pairs with %d hypotheses", int(scored.sum()) // 2, len(hyps))
    return gain, scored


def combine(
    belief: np.ndarray, gain: np.ndarray, scored: np.ndarray, prior_power: float
) -> np.ndarray:
    """``q_ij(c) ~ p_ij(c)**prior_power * exp(gain[i, j, c])`` on scored pairs, the belief
    elsewhere; classes with ``p_ij(c) = 0`` stay 0.

    Shapes:
        belief (N, N, C), gain (N, N, C), scored (N, N) -> (N, N, C)
    """
    b = np.asarray(belief, dtype=np.float64)
    logq = np.where(b > 0, prior_power * np.log(np.where(b > 0, b, 1.0)) + gain, -np.inf)
    logq = logq - logq.max(-1, keepdims=True)
    q = np.exp(logq)
    q /= q.sum(-1, keepdims=True)
    return np.where(scored[..., None], q, b)


def pair_posterior(
    physics: PhysicsNet,
    belief: np.ndarray,
    pos: np.ndarray,
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    config: RescoreConfig,
) -> np.ndarray:
    """The per-pair belief rescored by reconstruction of the observed history.

    Each allowed class of each pair that came within the edge cutoff is scored with
    all other pairs at their most likely class (``pair_gains``) and combined with the
    tempered belief (``combine``); classes the belief gives probability 0 (disallowed,
    or beyond the model's classes) stay at 0. With fewer than 3 observed frames the
    belief is returned unchanged.

    Shapes:
        belief (N, N, C), pos (F, N, 2), hand (F, 2), diameters (N,) -> (N, N, C)
    """
    gain, scored = pair_gains(physics, belief, pos, hand, diameters, hand_diameter, config)
    return combine(belief, gain, scored, config.prior_power)


def hypothesis_weights(
    physics: PhysicsNet,
    hypotheses: np.ndarray,
    belief: np.ndarray,
    pos: np.ndarray,
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    config: RescoreConfig,
) -> np.ndarray:
    """Posterior weights of joint hypotheses drawn from ``belief``, by reconstruction.

    ``w_h ~ exp(l(h)) * p(h)**(prior_power - 1)`` with ``p(h)`` the product over
    unordered pairs of the belief of the hypothesis' class; identical hypotheses get
    identical weights, and the weights do not depend on the hypotheses' order. With
    fewer than 3 observed frames every hypothesis weighs the same.

    Shapes:
        hypotheses (H, N, N) int, belief (N, N, C), pos (F, N, 2), hand (F, 2),
        diameters (N,) -> (H,) summing to 1
    """
    pos, hand, diameters = _check_history(pos, hand, diameters)
    N = pos.shape[1]
    b = _check_belief(belief, N)
    hyps = _check_hypotheses(hypotheses, N, physics.config.n_classes)
    H = hyps.shape[0]
    if pos.shape[0] < 3:
        return np.full(H, 1.0 / H)
    pos, hand = _window(pos, hand, config)
    uniq, inverse = np.unique(hyps, axis=0, return_inverse=True)
    seg = _segment(pos.shape[0], config)
    ll = log_likelihood(
        reconstruction_errors(
            physics, uniq, pos, hand, diameters, hand_diameter, seg, config.chunk
        ),
        config,
    )[inverse.reshape(-1)]
    iu, ju = np.triu_indices(N, 1)
    logp = np.log(np.maximum(b[iu, ju][np.arange(len(iu))[None], hyps[:, iu, ju]], _TINY)).sum(-1)
    logw = ll + (config.prior_power - 1.0) * logp
    w = np.exp(logw - logw.max())
    return w / w.sum()


# --------------------------------------------------------------------------- calibration
def calibrate(
    model: Any,
    data: Any,
    trajectories: Sequence[int],
    windows: Sequence[tuple[int, int]] = ((8, 8), (16, 16), (24, 8)),
    noises_m: Sequence[float] = (0.004, 0.008, 0.016, 0.032, 0.064),
    prior_powers: Sequence[float] = (1.0, 0.5),
    offsets: Sequence[int] = (10, 30, 60, 100),
) -> dict[str, dict[str, float]]:
    """Pair accuracy and mean log score of the rescored belief over a grid of settings.

    The belief of ``model`` (a ``brdpn.api.BRDPN``) is read at first contact + each of
    ``offsets`` and at the last frame of each trajectory of ``data`` (a
    ``brdpn.data.TrajectorySet``); the likelihood gains are computed once per (window,
    segment) and rescaled for each noise (they scale with 1 / noise^2).

    Returns:
        {setting: {"acc", "logscore", "pairs"}}, with "belief" for the belief net alone and
        settings named like ``W8R8s32a1`` (window, segment, noise in mm, prior power).
    """
    from brdpn import eval as ev

    stats: dict[str, list[float]] = {}

    def score(q: np.ndarray, key: str, iu: np.ndarray, ju: np.ndarray, truth: np.ndarray) -> None:
        pu = q[iu, ju]
        s = stats.setdefault(key, [0.0, 0.0, 0.0])
        s[0] += float((pu.argmax(-1) == truth).sum())
        s[1] += float(np.log(np.maximum(pu[np.arange(len(iu)), truth], 1e-6)).sum())
        s[2] += len(iu)

    sub = data.subset(np.asarray(trajectories, dtype=int))
    contact = ev.contact_frames(sub)
    for m in range(len(sub)):
        n, L, c = int(sub.counts[m]), int(sub.lengths[m]), int(contact[m])
        frames = sorted({min(L - 1, c + k) for k in offsets} | {L - 1})
        trace = ev.belief_trace(model, sub, m, stride=L + 1, needed=frames)
        iu, ju = np.triu_indices(n, 1)
        truth = sub.joint_type[m, :n, :n][iu, ju]
        for t in frames:
            b = trace[t]
            score(b, "belief", iu, ju, truth)
            for W, R in windows:
                F = min(t + 1, W + 2)
                g, sc = pair_gains(
                    model.physics, b, sub.pos[m, t + 1 - F : t + 1, :n],
                    sub.hand[m, t + 1 - F : t + 1], sub.diameters[m, :n],
                    float(sub.hand_diameter[m]), RescoreConfig(window=W, segment=R, noise_m=1.0),
                )  # fmt: skip
                for sg in noises_m:
                    for a in prior_powers:
                        key = f"W{W}R{R}s{sg * 1000:g}a{a:g}"
                        score(combine(b, g / sg**2, sc, a), key, iu, ju, truth)
    return {
        k: {"acc": v[0] / v[2], "logscore": v[1] / v[2], "pairs": v[2]} for k, v in stats.items()
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m brdpn.rescore --model default-fixed --val data/val/sparse-fixed-9
    --trajectories 40:80``: print the calibration grid (``calibrate``) as JSON."""
    import argparse
    import json

    from brdpn.api import BRDPN
    from brdpn.data import load_dataset

    ap = argparse.ArgumentParser(prog="python -m brdpn.rescore", description=main.__doc__)
    ap.add_argument("--model", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--trajectories", default="40:80", help="LO:HI indices of the set")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    lo, _, hi = a.trajectories.partition(":")
    data = load_dataset(a.val)
    idx = np.arange(int(lo), min(int(hi), len(data)))
    res = calibrate(BRDPN.load(a.model), data, idx)
    print(json.dumps(dict(sorted(res.items(), key=lambda kv: -kv[1]["acc"])), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
