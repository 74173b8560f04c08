"""Metrics and evaluation protocols of the paper's experiments, as functions over arrays.

Metrics (pure numpy):

- ``euclidean_errors``: per frame and object, ``e[t, i] = |p_hat[t, i] - p[t, i]|`` (m).
- ``mean_euclidean`` / ``rmse``: pooled over every valid (trajectory, frame, object) entry
  of the rollouts, ``mean(e)`` and ``sqrt(mean(e**2))``; every entry weighs the same, so a
  trajectory with more objects or more remaining frames weighs more.
- ``object_motion``: per trajectory and object, the distance between its position at
  the query frame and at the rollout's last frame; the normalised error is
  ``mean(e) / mean(motion)`` over the same rows.
- ``pair_accuracy`` / ``expected_calibration_error``: joint-class argmax accuracy over
  unordered object pairs and top-label ECE with equal-width confidence bins.

Protocols (``evaluate_set``), all starting from the *true* state at the query frame and
imposing the true pusher path for the remaining frames:

- physics with true joints (paper Fig. 3): query frame 0, ``horizon`` frames;
- belief over time (Fig. 4): the belief after frames 0..t (``BRDPN.observe`` one frame
  at a time), argmax per unordered object pair (hand pairs excluded), aligned on the
  first contact of the hand with any object; calibration over all pairs and frames from
  first contact on;
- relation choices at several query frames (Figs. 6-7): the remaining trajectory is
  predicted under each ``VARIANTS`` relation assignment;
- final-position error (sim-to-real stand-in): query frames relative to first contact,
  error at the last frame only.

Relation choices (``VARIANTS``): ``brdpn`` thresholded belief (release rule: fixed
models p(fixed) >= 0.7; mixed models the likeliest joint class c if p(c) >= 0.4 and
p(none) < 0.5), ``brdpn_ml`` per-pair argmax, ``brdpn_prob`` the probabilities
themselves, ``brdpn_rs`` / ``brdpn_rs_ml`` the same as ``brdpn`` / ``brdpn_ml`` on the
belief rescored by reconstruction of the observed history (``brdpn.rescore``),
``brdpn_1step`` thresholded belief from the previous frame only (a fresh
belief that observed frames t-1 and t), ``propnet_gt`` true joints, ``propnet_f`` every
pair whose surfaces are closer than 2.5 cm at the query frame fixed, ``propnet_n`` none,
``propnet_obs`` BRDPN with the true joints substituted for every pair of which an object
has moved (more than 1 cm from where it started) by t: a reference for what the
observations up to t could reveal.

Shapes: M trajectories, T frames, N objects (padded), C joint classes (4), Q query
frames, R rollout rows, V relation variants, B bins.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from brdpn.api import BRDPN
from brdpn.data import TrajectorySet
from brdpn.joints import NUM_JOINT_CLASSES, JointType
from brdpn.rescore import RescoreConfig, pair_posterior
from brdpn.system import rollout as system_rollout

log = logging.getLogger(__name__)

CM: float = 100.0
"""Metres to centimetres."""

CONTACT_GAP: float = 0.025
"""PropNet_f: pairs whose surfaces are closer than this at the query frame are fixed [m]."""

CONTACT_TOL: float = 0.005
"""First contact: the hand's surface is within this of an object's surface [m]."""

FIXED_THRESHOLD: float = 0.7
MIXED_JOINT_THRESHOLD: float = 0.4
MIXED_NONE_THRESHOLD: float = 0.5

VARIANTS: tuple[str, ...] = (
    "brdpn",
    "brdpn_ml",
    "brdpn_prob",
    "brdpn_rs",
    "brdpn_rs_ml",
    "brdpn_1step",
    "propnet_gt",
    "propnet_f",
    "propnet_n",
    "propnet_obs",
)
VARIANT_LABELS: dict[str, str] = {
    "brdpn": "BRDPN",
    "brdpn_ml": "BRDPN most-likely",
    "brdpn_prob": "BRDPN probabilities",
    "brdpn_rs": "BRDPN + rescoring",
    "brdpn_rs_ml": "BRDPN + rescoring, most-likely",
    "brdpn_1step": "1-step BRDPN",
    "propnet_gt": "PropNet_gt",
    "propnet_f": "PropNet_f",
    "propnet_n": "PropNet_n",
    "propnet_obs": "PropNet_obs (true joints of moved pairs)",
}

OBSERVED_MOVE: float = 0.01
"""PropNet_obs: an object has been seen moving once it is this far from its start [m]."""


def variant_id(name: str) -> str:
    """The variant id of ``name``: an id (``propnet_gt``) or its label (``PropNet_gt``,
    ``1-step BRDPN``), case, spaces, hyphens and underscores aside.

    Raises:
        ValueError: no such variant.
    """

    def squash(text: str) -> str:
        return "".join(ch for ch in text.lower() if ch.isalnum())

    key = squash(str(name))
    for v, label in VARIANT_LABELS.items():
        if key in (squash(v), squash(label)):
            return v
    raise ValueError(
        f"variants: unknown variant {name!r}; expected one of {VARIANTS} or their labels "
        f"{tuple(VARIANT_LABELS.values())}"
    )


# --------------------------------------------------------------------------- metrics
def euclidean_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Euclidean distance per frame and object.

    Shapes:
        pred (..., 2), true (..., 2) -> (...)
    """
    pred, true = np.asarray(pred, dtype=float), np.asarray(true, dtype=float)
    if pred.shape != true.shape or pred.shape[-1:] != (2,):
        raise ValueError(f"pred {pred.shape} and true {true.shape} must agree and end in 2")
    return np.linalg.norm(pred - true, axis=-1)


def _masked(err: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    err = np.asarray(err, dtype=float)
    if mask is None:
        return err.reshape(-1)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != err.shape:
        raise ValueError(f"mask {mask.shape} must have the shape of err {err.shape}")
    return err[mask]


def mean_euclidean(err: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of the per-entry Euclidean errors (NaN when nothing is valid).

    Shapes:
        err (...), mask (...) bool or None -> float
    """
    e = _masked(err, mask)
    return float(e.mean()) if e.size else float("nan")


def rmse(err: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Root of the mean squared Euclidean error (NaN when nothing is valid).

    Shapes:
        err (...), mask (...) bool or None -> float
    """
    e = _masked(err, mask)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def object_motion(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Distance each object travelled between two frames (net displacement).

    Shapes:
        start (..., N, 2), end (..., N, 2) -> (..., N)
    """
    return euclidean_errors(end, start)


def pair_accuracy(belief: np.ndarray, joint_type: np.ndarray) -> tuple[int, int]:
    """Correct argmax classes and number of unordered object pairs (i < j).

    Shapes:
        belief (N, N, C), joint_type (N, N) int -> (correct, pairs)
    """
    b = np.asarray(belief)
    N = b.shape[0]
    if b.shape[:2] != (N, N) or np.asarray(joint_type).shape != (N, N):
        raise ValueError(f"belief {b.shape} and joint_type must be (N, N, C) and (N, N)")
    iu, ju = np.triu_indices(N, 1)
    pred = b[iu, ju].argmax(-1)
    return int((pred == np.asarray(joint_type)[iu, ju]).sum()), len(iu)


def rigid_closure(labels: np.ndarray) -> np.ndarray:
    """Joint labels with every unjointed pair inside a rigid cluster relabelled fixed.

    Objects linked by a chain of fixed joints move as one rigid body, so a "none" pair
    of the same cluster (A-B and B-C fixed, A-C "none") has exactly the motion of a fixed
    pair: no observation can tell the two labellings apart. Only chains of *fixed*
    joints are closed: a "none" pair linked through a prismatic or revolute joint (A-B
    fixed, B-C revolute) moves like a jointed pair too but keeps its label, so for mixed
    joints the closure removes only part of the ambiguity. Pairs with a prismatic or
    revolute label keep it.

    Shapes:
        labels (N, N) int, symmetric -> (N, N) int, symmetric
    """
    lab = np.asarray(labels)
    n = lab.shape[0]
    if lab.shape != (n, n):
        raise ValueError(f"labels must be (N, N), got {lab.shape}")
    root = np.arange(n)

    def find(x: int) -> int:
        while root[x] != x:
            root[x] = root[root[x]]
            x = int(root[x])
        return x

    for i, j in zip(*np.nonzero(np.triu(lab == int(JointType.FIXED), 1)), strict=True):
        root[find(int(i))] = find(int(j))
    comp = np.array([find(i) for i in range(n)])
    same = (comp[:, None] == comp[None, :]) & ~np.eye(n, dtype=bool)
    return np.where(same & (lab == int(JointType.NONE)), int(JointType.FIXED), lab)


@dataclass(frozen=True)
class Reliability:
    """A reliability diagram: per confidence bin, mean confidence, accuracy and count.

    Shapes: edges (B+1,), confidence (B,), accuracy (B,) (NaN for empty bins), count (B,).
    """

    edges: np.ndarray
    confidence: np.ndarray
    accuracy: np.ndarray
    count: np.ndarray
    ece: float


def expected_calibration_error(
    confidence: np.ndarray, correct: np.ndarray, n_bins: int = 10
) -> Reliability:
    """Top-label ECE: ``sum_b n_b / n * |acc_b - conf_b|`` over equal-width bins of [0, 1].

    A confidence of exactly 1 falls into the last bin; bins are (lo, hi] except the first,
    which also holds 0.

    Shapes:
        confidence (S,) in [0, 1], correct (S,) bool -> Reliability with B = n_bins
    """
    c = np.asarray(confidence, dtype=float).reshape(-1)
    ok = np.asarray(correct, dtype=bool).reshape(-1)
    if c.shape != ok.shape:
        raise ValueError(f"confidence {c.shape} and correct {ok.shape} must agree")
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    if c.size and (c.min() < 0 or c.max() > 1):
        raise ValueError("confidence must lie in [0, 1]")
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, c, side="left") - 1, 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins).astype(float)
    conf_sum = np.bincount(idx, weights=c, minlength=n_bins)
    acc_sum = np.bincount(idx, weights=ok.astype(float), minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf_b = np.where(count > 0, conf_sum / count, np.nan)
        acc_b = np.where(count > 0, acc_sum / count, np.nan)
    n = max(c.size, 1)
    gap = np.where(count > 0, np.abs(acc_b - conf_b), 0.0)
    ece = float((count / n * gap).sum()) if c.size else float("nan")
    return Reliability(edges, conf_b, acc_b, count.astype(np.int64), ece)


def first_contact_frame(
    pos: np.ndarray,
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    tol: float = CONTACT_TOL,
) -> int:
    """First frame at which the hand's surface comes within ``tol`` of an object's surface.

    Returns the last frame if the hand never touches anything.

    Shapes:
        pos (T, N, 2), hand (T, 2), diameters (N,) -> int
    """
    gap = np.linalg.norm(pos - hand[:, None], axis=-1) - 0.5 * (diameters[None] + hand_diameter)
    hit = np.nonzero((gap <= tol).any(-1))[0]
    return int(hit[0]) if hit.size else int(pos.shape[0] - 1)


# --------------------------------------------------------------------------- relations
def true_relations(joint_type: np.ndarray) -> np.ndarray:
    """One-hot of the true joints.

    Shapes:
        joint_type (N, N) int -> (N, N, C)
    """
    return np.eye(NUM_JOINT_CLASSES)[np.asarray(joint_type, dtype=np.int64)]


def no_joint_relations(n: int) -> np.ndarray:
    """Every pair unjointed. Shapes: -> (N, N, C)"""
    r = np.zeros((n, n, NUM_JOINT_CLASSES))
    r[..., JointType.NONE] = 1.0
    return r


def contact_fixed_relations(
    pos: np.ndarray, diameters: np.ndarray, gap: float = CONTACT_GAP
) -> np.ndarray:
    """PropNet_f: every pair whose surfaces are closer than ``gap`` is fixed.

    Shapes:
        pos (N, 2), diameters (N,) -> (N, N, C)
    """
    n = len(diameters)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    surface = d - 0.5 * (diameters[:, None] + diameters[None])
    touch = (surface < gap) & ~np.eye(n, dtype=bool)
    return true_relations(np.where(touch, int(JointType.FIXED), int(JointType.NONE)))


def seen_pairs(pos: np.ndarray, move: float = OBSERVED_MOVE) -> np.ndarray:
    """Pairs of which an object has been more than ``move`` from its first position.

    Shapes: pos (t + 1, N, 2) frames 0..t -> (N, N) bool
    """
    moved = (np.linalg.norm(pos - pos[:1], axis=-1) > move).any(0)  # (N,)
    return moved[:, None] | moved[None, :]


def observed_relations(
    relations: np.ndarray, pos: np.ndarray, joint_type: np.ndarray, move: float = OBSERVED_MOVE
) -> np.ndarray:
    """PropNet_obs: the true joints of every pair of which an object has moved, the given
    relations (the evaluation passes BRDPN's thresholded belief) elsewhere.

    An object has moved once it has been more than ``move`` from its first position. A
    pair none of whose objects has moved has shown nothing of its joint. So this is the
    full system with its belief made right on every pair seen moving: a reference for
    how much of the gap to PropNet_gt (which knows every joint from frame 0) the
    observations up to t could close. It is not a bound: it is optimistic about pairs
    that moved only a little, and the true joints need not give the better rollout.

    Shapes:
        relations (N, N, C), pos (t + 1, N, 2) frames 0..t, joint_type (N, N) -> (N, N, C)
    """
    seen = seen_pairs(pos, move)
    return np.where(seen[..., None], true_relations(joint_type), np.asarray(relations, float))


def most_likely_relations(belief: np.ndarray) -> np.ndarray:
    """One-hot of the per-pair argmax (diagonal none).

    Shapes:
        belief (N, N, C) -> (N, N, C)
    """
    cls = np.asarray(belief).argmax(-1)
    np.fill_diagonal(cls, int(JointType.NONE))
    return true_relations(cls)


def thresholded_relations(belief: np.ndarray, n_model_classes: int) -> np.ndarray:
    """The full system's one-hot joints from a belief (the release's thresholds).

    Fixed-joint models (2 classes): fixed where p(fixed) >= 0.7. Mixed models: the
    likeliest joint class c where p(c) >= 0.4 and p(none) < 0.5; none elsewhere.

    Shapes:
        belief (N, N, C) -> (N, N, C)
    """
    b = np.asarray(belief, dtype=float)
    if n_model_classes == 2:
        cls = np.where(b[..., JointType.FIXED] >= FIXED_THRESHOLD, int(JointType.FIXED), 0)
    else:
        joint = b[..., 1:].argmax(-1) + 1
        p_joint = np.take_along_axis(b, joint[..., None], -1)[..., 0]
        ok = (p_joint >= MIXED_JOINT_THRESHOLD) & (b[..., JointType.NONE] < MIXED_NONE_THRESHOLD)
        cls = np.where(ok, joint, int(JointType.NONE))
    np.fill_diagonal(cls, int(JointType.NONE))
    return true_relations(cls)


# --------------------------------------------------------------------------- beliefs
def belief_trace(
    model: BRDPN,
    data: TrajectorySet,
    m: int,
    stride: int = 1,
    anchor: int = 0,
    needed: Sequence[int] = (),
) -> np.ndarray:
    """The belief after observing frames 0..t, for frames t of trajectory ``m``.

    Frames are folded in causally through ``BRDPN.observe``, in chunks that end at every
    frame ``t`` with ``(t - anchor) % stride == 0``, at every frame in ``needed`` and at
    the last frame; the belief is read at the end of each chunk (rows of other frames are
    NaN). ``stride`` 1 reads every frame; larger strides only save the per-call overhead
    (every frame is still observed). Frame 0's belief is the prior.

    Shapes:
        -> (L, n, n, C) with L = data.lengths[m], n = data.counts[m]
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    n, L = int(data.counts[m]), int(data.lengths[m])
    pos, hand = data.pos[m, :L, :n], data.hand[m, :L]
    ends = np.zeros(L, dtype=bool)
    ends[(np.arange(L) - anchor) % stride == 0] = True
    ends[[t for t in needed if 0 <= t < L]] = True
    ends[L - 1] = True
    state = model.new_belief(data.diameters[m, :n], float(data.hand_diameter[m]))
    out = np.full((L, n, n, NUM_JOINT_CLASSES), np.nan)
    start = 0
    for t in np.nonzero(ends)[0]:
        state = model.observe(state, pos[start : t + 1], hand[start : t + 1])
        out[t] = model.belief(state)
        start = t + 1
    return out


def one_step_belief(model: BRDPN, data: TrajectorySet, m: int, t: int) -> np.ndarray:
    """1-step BRDPN: the belief of a fresh state that observed frames t-1 and t only.

    Shapes:
        -> (n, n, C)
    """
    n = int(data.counts[m])
    state = model.new_belief(data.diameters[m, :n], float(data.hand_diameter[m]))
    lo = max(t - 1, 0)
    state = model.observe(state, data.pos[m, lo : t + 1, :n], data.hand[m, lo : t + 1])
    return model.belief(state)


def rescored_belief_at(
    model: BRDPN,
    data: TrajectorySet,
    m: int,
    t: int,
    belief: np.ndarray,
    config: RescoreConfig,
) -> np.ndarray:
    """The belief after frames 0..t rescored on the last observed frames (``brdpn.rescore``).

    Shapes:
        belief (n, n, C) -> (n, n, C)
    """
    n = int(data.counts[m])
    lo = max(0, t - config.window - 1)
    return pair_posterior(
        model.physics, belief, data.pos[m, lo : t + 1, :n], data.hand[m, lo : t + 1],
        data.diameters[m, :n], float(data.hand_diameter[m]), config,
    )  # fmt: skip


@dataclass(frozen=True)
class BeliefResult:
    """Belief accuracy and calibration over one data set.

    Attributes:
        offsets: (K,) frames relative to first contact.
        accuracy_vs_contact: (K,) pair accuracy at each offset (NaN where no trajectory
            reaches it).
        pairs_vs_contact: (K,) pairs (summed over trajectories) behind each offset.
        accuracy_vs_frame: (T,) pair accuracy at each absolute frame.
        at_contact: accuracy at the first-contact frame.
        final: accuracy at every trajectory's last frame.
        pairs: unordered object pairs per frame, summed over trajectories.
        reliability: calibration over all pairs and frames from first contact on.
        n_trajectories: trajectories evaluated.
        paper_style: (first contact, last frame) accuracy counted as the paper does, over
            ordered pairs with the hand included; the hand's pairs (never jointed, not
            predicted by this API) are counted as right.
        final_rigid: accuracy at the last frame with predicted and true labels both taken
            up to rigid clusters (``rigid_closure`` of the argmax and of the truth).
        rigid_ambiguous: unordered pairs labelled "none" that lie inside a true rigid
            cluster (their motion is that of a fixed pair), summed over trajectories.
    """

    offsets: np.ndarray
    accuracy_vs_contact: np.ndarray
    pairs_vs_contact: np.ndarray
    accuracy_vs_frame: np.ndarray
    at_contact: float
    final: float
    pairs: int
    reliability: Reliability
    n_trajectories: int
    paper_style: tuple[float, float] = (float("nan"), float("nan"))
    final_rigid: float = float("nan")
    rigid_ambiguous: int = 0


def belief_metrics(
    beliefs: Sequence[np.ndarray],
    data: TrajectorySet,
    contact: np.ndarray,
    pre_contact: int = 20,
    n_bins: int = 10,
) -> BeliefResult:
    """Pair accuracy over time (absolute and from first contact) and calibration.

    Frames whose belief rows are NaN (not read, see ``belief_trace``) are left out; the
    last frame of every trajectory must be read.

    Shapes:
        beliefs M x (L_m, n_m, n_m, C), contact (M,) int first-contact frames
    """
    M = len(beliefs)
    T = int(max(b.shape[0] for b in beliefs))
    K0 = pre_contact
    K = K0 + T
    ok_c, n_c = np.zeros(K), np.zeros(K)
    ok_t, n_t = np.zeros(T), np.zeros(T)
    confs, hits = [], []
    final_ok = final_n = 0
    rigid_ok = ambiguous = 0
    hand_ok = np.zeros(2)  # (first contact, last frame), ordered pairs incl. the hand's
    hand_n = 0
    for m, b in enumerate(beliefs):
        L, n = b.shape[0], b.shape[1]
        iu, ju = np.triu_indices(n, 1)
        if len(iu) == 0:
            continue
        truth_full = data.joint_type[m, :n, :n]  # (n, n)
        truth = truth_full[iu, ju]  # (U,)
        pu = b[:, iu, ju]  # (L, U, C)
        read = np.isfinite(pu[:, 0, 0])  # (L,) frames whose belief was read
        correct = np.nan_to_num(pu, nan=-1.0).argmax(-1) == truth[None]  # (L, U)
        right = np.where(read, correct.sum(1), 0)
        ok_t[:L] += right
        n_t[:L] += read * len(iu)
        k = np.arange(L) - int(contact[m]) + K0
        keep = (k >= 0) & read
        np.add.at(ok_c, k[keep], right[keep])
        np.add.at(n_c, k[keep], len(iu))
        after = (np.arange(L) >= int(contact[m])) & read
        confs.append(pu[after].max(-1).reshape(-1))
        hits.append(correct[after].reshape(-1))
        final_ok += int(correct[-1].sum())
        final_n += len(iu)
        truth_rigid = rigid_closure(truth_full)
        pred_rigid = rigid_closure(b[-1].argmax(-1))
        rigid_ok += int((pred_rigid[iu, ju] == truth_rigid[iu, ju]).sum())
        ambiguous += int((truth_rigid[iu, ju] != truth_full[iu, ju]).sum())
        at_c = np.nonzero(read & (np.arange(L) >= min(int(contact[m]), L - 1)))[0][0]
        hand_ok += 2 * correct[[at_c, -1]].sum(1) + 2 * n
        hand_n += 2 * len(iu) + 2 * n
    with np.errstate(invalid="ignore", divide="ignore"):
        acc_c = np.where(n_c > 0, ok_c / np.maximum(n_c, 1), np.nan)
        acc_t = np.where(n_t > 0, ok_t / np.maximum(n_t, 1), np.nan)
    rel = expected_calibration_error(
        np.concatenate(confs) if confs else np.zeros(0),
        np.concatenate(hits) if hits else np.zeros(0, bool),
        n_bins,
    )
    return BeliefResult(
        offsets=np.arange(K) - K0,
        accuracy_vs_contact=acc_c,
        pairs_vs_contact=n_c.astype(np.int64),
        accuracy_vs_frame=acc_t,
        at_contact=float(acc_c[K0]) if n_c[K0] > 0 else float("nan"),
        final=final_ok / final_n if final_n else float("nan"),
        pairs=int(final_n),
        reliability=rel,
        n_trajectories=M,
        paper_style=(
            (float(hand_ok[0] / hand_n), float(hand_ok[1] / hand_n))
            if hand_n
            else (float("nan"), float("nan"))
        ),
        final_rigid=rigid_ok / final_n if final_n else float("nan"),
        rigid_ambiguous=ambiguous,
    )


# --------------------------------------------------------------------------- rollouts
@dataclass(frozen=True)
class ErrorStats:
    """Pooled rollout error of one relation variant at one query setting (cm).

    Attributes:
        mean_cm: mean Euclidean error over all valid (trajectory, frame, object) entries.
        rmse_cm: root mean squared Euclidean error over the same entries.
        motion_cm: mean object motion (query frame to last rollout frame) of the rows.
        n_rows: trajectories (rollouts) that contributed.
        n_entries: (frame, object) error entries pooled.
        n_motion: (trajectory, object) motion entries averaged.
        per_step_cm: (T,) mean error at each rollout step (NaN beyond the longest row).
    """

    mean_cm: float
    rmse_cm: float
    motion_cm: float
    n_rows: int
    n_entries: int = 0
    n_motion: int = 0
    per_step_cm: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def normalised(self) -> float:
        """Mean error divided by the mean object motion."""
        return self.mean_cm / self.motion_cm if self.motion_cm > 0 else float("nan")


def pool_stats(stats: Sequence[ErrorStats]) -> ErrorStats:
    """The statistics of the union of the entries behind several ``ErrorStats``.

    Means are weighted by entries (error) and by motion entries (motion); the per-step
    curve is dropped.
    """
    st = [s for s in stats if s.n_entries > 0]
    n = sum(s.n_entries for s in st)
    nm = sum(s.n_motion for s in st)
    if n == 0:
        return ErrorStats(float("nan"), float("nan"), float("nan"), 0)
    return ErrorStats(
        mean_cm=sum(s.mean_cm * s.n_entries for s in st) / n,
        rmse_cm=float(np.sqrt(sum(s.rmse_cm**2 * s.n_entries for s in st) / n)),
        motion_cm=sum(s.motion_cm * s.n_motion for s in st) / nm if nm else float("nan"),
        n_rows=sum(s.n_rows for s in st),
        n_entries=n,
        n_motion=nm,
    )


@dataclass(frozen=True)
class RolloutRow:
    """One rollout to run: trajectory ``m`` from frame ``t0`` for ``horizon`` frames.

    Shapes: relations (n, n, C) in the four classes.
    """

    m: int
    t0: int
    horizon: int
    relations: np.ndarray
    key: tuple


class _Accumulator:
    """Sums of errors per key, pooled over entries (and per rollout step)."""

    def __init__(self) -> None:
        self.sum: dict[tuple, float] = {}
        self.sq: dict[tuple, float] = {}
        self.count: dict[tuple, int] = {}
        self.motion: dict[tuple, list[float]] = {}
        self.rows: dict[tuple, int] = {}
        self.step_sum: dict[tuple, np.ndarray] = {}
        self.step_n: dict[tuple, np.ndarray] = {}

    def add(self, key: tuple, err: np.ndarray, motion: np.ndarray) -> None:
        """err (H, n) of one row, motion (n,)."""
        self.sum[key] = self.sum.get(key, 0.0) + float(err.sum())
        self.sq[key] = self.sq.get(key, 0.0) + float((err**2).sum())
        self.count[key] = self.count.get(key, 0) + err.size
        self.motion.setdefault(key, []).extend(motion.tolist())
        self.rows[key] = self.rows.get(key, 0) + 1
        H = err.shape[0]
        s = self.step_sum.setdefault(key, np.zeros(0))
        c = self.step_n.setdefault(key, np.zeros(0))
        if s.size < H:
            s = np.concatenate([s, np.zeros(H - s.size)])
            c = np.concatenate([c, np.zeros(H - c.size)])
        s[:H] += err.sum(1)
        c[:H] += err.shape[1]
        self.step_sum[key], self.step_n[key] = s, c

    def stats(self, key: tuple) -> ErrorStats:
        n = self.count.get(key, 0)
        if n == 0:
            return ErrorStats(float("nan"), float("nan"), float("nan"), 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = CM * self.step_sum[key] / self.step_n[key]
        return ErrorStats(
            mean_cm=CM * self.sum[key] / n,
            rmse_cm=CM * float(np.sqrt(self.sq[key] / n)),
            motion_cm=CM * float(np.mean(self.motion[key])),
            n_rows=self.rows[key],
            n_entries=n,
            n_motion=len(self.motion[key]),
            per_step_cm=step,
        )

    def row_keys(self) -> list[tuple]:
        return list(self.count)


def run_rollouts(
    model: BRDPN,
    data: TrajectorySet,
    rows: Sequence[RolloutRow],
    final_only: bool = False,
    chunk: int = 64,
    keep: set[tuple] | None = None,
) -> tuple[dict[tuple, ErrorStats], dict[tuple, np.ndarray]]:
    """Run rollouts from true states with the true pusher path and pool their errors.

    Rows are batched across trajectories (``brdpn.system.rollout`` over padded scenes);
    rows that differ only in their key (same trajectory, start, horizon and relations,
    e.g. two relation choices that agree) are rolled out once. ``final_only`` scores only
    each row's last frame. Rows whose ``(*key, m)`` is in ``keep`` also return their
    predicted positions.

    Shapes:
        rows R x RolloutRow -> {key: ErrorStats}, {key: (horizon, n, 2) predicted positions}
    """
    acc = _Accumulator()
    kept: dict[tuple, np.ndarray] = {}
    Cm = model.model_classes
    T_data, N = data.pos.shape[1], data.pos.shape[2]
    groups: dict[tuple, list[RolloutRow]] = {}
    for r in rows:
        rel = np.ascontiguousarray(r.relations, dtype=np.float64)
        groups.setdefault((r.m, r.t0, r.horizon, rel.shape, rel.tobytes()), []).append(r)
    unique = sorted(groups.values(), key=lambda g: -g[0].horizon)
    log.debug("%d rollouts, %d distinct", len(rows), len(unique))
    dev, f32 = model.device, torch.float32
    for c0 in range(0, len(unique), chunk):
        same = unique[c0 : c0 + chunk]
        batch = [g[0] for g in same]
        H = max(r.horizon for r in batch)
        if H < 1:
            continue
        ms = np.array([r.m for r in batch])
        t0 = np.array([r.t0 for r in batch])
        frames = np.minimum(t0[:, None] + np.arange(H + 1)[None], T_data - 1)  # (B, H+1)
        pos0 = data.pos[ms, t0]
        disp0 = pos0 - data.pos[ms, np.maximum(t0 - 1, 0)]
        hand = data.hand[ms[:, None], frames]
        rel = np.zeros((len(batch), N, N, Cm))
        for b, r in enumerate(batch):
            n = r.relations.shape[0]
            extra = r.relations[..., Cm:]
            if extra.size and np.any(extra > 1e-6):
                raise ValueError(f"relations for row {r.key}: classes beyond the model's {Cm}")
            rel[b, :n, :n] = r.relations[..., :Cm]
        with torch.inference_mode():
            pred = system_rollout(
                model.physics,
                torch.tensor(pos0, dtype=f32, device=dev),
                torch.tensor(disp0, dtype=f32, device=dev),
                torch.tensor(hand, dtype=f32, device=dev),
                torch.tensor(data.diameters[ms], dtype=f32, device=dev),
                torch.tensor(data.hand_diameter[ms], dtype=f32, device=dev),
                torch.tensor(rel, dtype=f32, device=dev),
                torch.tensor(data.counts[ms], dtype=torch.long, device=dev),
            )
        pred = pred.double().cpu().numpy()  # (B, H, N, 2)
        truth = data.pos[ms[:, None], frames[:, 1:]]  # (B, H, N, 2)
        for b, r in enumerate(batch):
            n, h = int(data.counts[r.m]), r.horizon
            if h < 1:
                continue
            err = euclidean_errors(pred[b, :h, :n], truth[b, :h, :n])  # (h, n)
            if final_only:
                err = err[-1:]
            motion = object_motion(data.pos[r.m, r.t0, :n], truth[b, h - 1, :n])
            for twin in same[b]:
                acc.add(twin.key, err, motion)
                if keep is not None and (*twin.key, r.m) in keep:
                    kept[(*twin.key, r.m)] = pred[b, :h, :n]
    return {k: acc.stats(k) for k in acc.row_keys()}, kept


# --------------------------------------------------------------------------- protocols
@dataclass(frozen=True)
class Protocol:
    """How one test set is evaluated.

    Attributes:
        family: "sparse", "dense" or "shifted".
        horizon: rollout length of the true-joint physics test (paper: 200 sparse, 50 dense).
        query_frames: absolute query frames of the relation comparison (sparse, dense).
        contact_offsets: query frames relative to first contact (shifted: final-position
            error).
        final_only: score only the last frame (shifted).
    """

    family: str
    horizon: int
    query_frames: tuple[int, ...] = ()
    contact_offsets: tuple[int, ...] = ()
    final_only: bool = False

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if any(q < 0 for q in self.query_frames):
            raise ValueError(f"query_frames must be >= 0, got {self.query_frames}")


PROTOCOLS: dict[str, Protocol] = {
    "sparse": Protocol("sparse", 200, query_frames=(0, 50, 100, 150, 200)),
    "dense": Protocol("dense", 50, query_frames=(0, 10, 20, 30, 40)),
    "shifted": Protocol("shifted", 400, contact_offsets=tuple(range(0, 80, 5)), final_only=True),
}


@dataclass(frozen=True)
class SetResult:
    """Everything measured on one (model, data set).

    Attributes:
        physics_gt: PropNet_gt from frame 0 over ``protocol.horizon`` frames.
        belief: belief accuracy and calibration.
        queries: {(query, variant): ErrorStats}; ``query`` is an absolute frame, or for
            ``contact_offsets`` protocols a frame offset from first contact.
        examples: {(query, variant, m): (H, n, 2) predicted positions} for the plots.
        trajectories: indices into the loaded set that were evaluated.
        n_query: how many of them (the first) ran the relation comparison.
        data: the evaluated trajectories (``examples`` index into it).
        contact: (M,) first-contact frame of each evaluated trajectory.
        rescored: pair accuracy of the belief and of the rescored belief over the first
            ``n_query`` trajectories: (belief at first contact + 50 frames, rescored there,
            belief at the last frame, rescored there); NaN when not measured.
    """

    protocol: Protocol
    physics_gt: ErrorStats
    belief: BeliefResult
    queries: dict[tuple, ErrorStats]
    examples: dict[tuple, np.ndarray]
    trajectories: np.ndarray
    n_query: int
    data: TrajectorySet = field(repr=False)
    contact: np.ndarray = field(repr=False)
    rescored: tuple[float, float, float, float] = (float("nan"),) * 4


def physics_true_joints(
    model: BRDPN,
    data: TrajectorySet,
    protocol: Protocol,
    trajectories: Sequence[int] | None = None,
) -> ErrorStats:
    """PropNet_gt from frame 0 over ``protocol.horizon`` frames (paper Fig. 3)."""
    idx = np.arange(len(data)) if trajectories is None else np.asarray(trajectories, dtype=int)
    sub = data if trajectories is None else data.subset(idx)
    rows = [
        RolloutRow(
            m, 0, min(protocol.horizon, int(sub.lengths[m]) - 1),
            true_relations(sub.joint_type[m, : sub.counts[m], : sub.counts[m]]), ("gt",),
        )
        for m in range(len(sub))
    ]  # fmt: skip
    stats, _ = run_rollouts(model, sub, rows)
    return stats[("gt",)]


def variant_relations(
    model: BRDPN,
    data: TrajectorySet,
    m: int,
    t: int,
    belief: np.ndarray,
    variants: Sequence[str] = VARIANTS,
    rescore: RescoreConfig | None = None,
) -> dict[str, np.ndarray]:
    """The relation assignment of each variant at query frame ``t`` of trajectory ``m``.

    ``rescore`` configures the ``brdpn_rs*`` variants (None: ``RescoreConfig()``).

    Shapes:
        belief (n, n, C) the belief after frames 0..t -> {variant: (n, n, C)}
    """
    variants = tuple(variant_id(v) for v in variants)
    n = int(data.counts[m])
    Cm = model.model_classes
    out: dict[str, np.ndarray] = {}
    rescored = None
    if any(v.startswith("brdpn_rs") for v in variants):
        rescored = rescored_belief_at(model, data, m, t, belief, rescore or RescoreConfig())
    for v in variants:
        if v == "brdpn":
            out[v] = thresholded_relations(belief, Cm)
        elif v == "brdpn_ml":
            out[v] = most_likely_relations(belief)
        elif v == "brdpn_prob":
            out[v] = np.array(belief, copy=True)
        elif v == "brdpn_rs":
            out[v] = thresholded_relations(rescored, Cm)
        elif v == "brdpn_rs_ml":
            out[v] = most_likely_relations(rescored)
        elif v == "brdpn_1step":
            out[v] = thresholded_relations(one_step_belief(model, data, m, t), Cm)
        elif v == "propnet_gt":
            out[v] = true_relations(data.joint_type[m, :n, :n])
        elif v == "propnet_f":
            out[v] = contact_fixed_relations(data.pos[m, t, :n], data.diameters[m, :n])
        elif v == "propnet_n":
            out[v] = no_joint_relations(n)
        elif v == "propnet_obs":
            out[v] = observed_relations(
                thresholded_relations(belief, Cm), data.pos[m, : t + 1, :n],
                data.joint_type[m, :n, :n],
            )  # fmt: skip
        else:
            raise ValueError(f"variants: unknown variant {v!r}; expected one of {VARIANTS}")
    return out


def evaluate_set(
    model: BRDPN,
    data: TrajectorySet,
    protocol: Protocol,
    trajectories: Sequence[int] | None = None,
    variants: Sequence[str] = VARIANTS,
    example_trajectories: int = 1,
    query_trajectories: int | None = None,
    belief_stride: int = 1,
    rescore: RescoreConfig | None = None,
) -> SetResult:
    """Run every protocol of the paper on one data set with one model.

    Args:
        trajectories: indices of the trajectories to evaluate (None: all).
        example_trajectories: how many of them keep their predicted positions for plots.
        query_trajectories: only the first this many of ``trajectories`` run the relation
            comparison (the costly part); None: all. The true-joint physics test and the
            belief metrics always use all of them.
        belief_stride: read the belief every this many frames from first contact (plus
            the query frames, first contact + 50 and the last frame), see ``belief_trace``.
        rescore: configures the ``brdpn_rs*`` variants and the rescored belief accuracy
            (measured on the relation-comparison trajectories whenever a ``brdpn_rs*``
            variant is asked for; None: the default).

    Raises:
        ValueError: if the data holds joints the model cannot represent, or an unknown
            variant (ids or labels, `variant_id`).
    """
    variants = tuple(variant_id(v) for v in variants)
    idx = np.arange(len(data)) if trajectories is None else np.asarray(trajectories, dtype=int)
    if idx.size == 0:
        raise ValueError("trajectories: nothing to evaluate")
    sub = data.subset(idx)
    if int(sub.joint_type.max(initial=0)) >= model.model_classes:
        raise ValueError(
            f"data: joint class {int(sub.joint_type.max())} found but the model is "
            f"{model.joints}-joint ({model.model_classes} classes)"
        )
    M = len(sub)
    contact = contact_frames(sub)
    queries = protocol.contact_offsets if protocol.contact_offsets else protocol.query_frames
    beliefs = []
    for m in range(M):
        c = int(contact[m])
        needed = [c, c + 50, *(c + q if protocol.contact_offsets else q for q in queries)]
        beliefs.append(belief_trace(model, sub, m, belief_stride, c, needed))
    belief = belief_metrics(beliefs, sub, contact)

    rows: list[RolloutRow] = []
    keep: set[tuple] = set()
    n_query = M if query_trajectories is None else max(0, min(M, query_trajectories))
    rescored = (float("nan"),) * 4
    if any(v.startswith("brdpn_rs") for v in variants):
        rescored = _rescored_accuracy(
            model, sub, beliefs[:n_query], contact, rescore or RescoreConfig()
        )
    for m in range(n_query):
        L = int(sub.lengths[m])
        for q in queries:
            t = int(contact[m]) + q if protocol.contact_offsets else q
            if t < 0 or t > L - 2:
                continue
            horizon = L - 1 - t
            rels = variant_relations(model, sub, m, t, beliefs[m][t], variants, rescore)
            for v, rel in rels.items():
                rows.append(RolloutRow(m, t, horizon, rel, (q, v)))
                if m < example_trajectories:
                    keep.add((q, v, m))
    physics_gt = physics_true_joints(model, sub, protocol)
    q_stats, examples = run_rollouts(model, sub, rows, protocol.final_only, keep=keep)
    return SetResult(
        protocol=protocol,
        physics_gt=physics_gt,
        belief=belief,
        queries=q_stats,
        examples=examples,
        trajectories=idx,
        n_query=n_query,
        data=sub,
        contact=contact,
        rescored=rescored,
    )


def _rescored_accuracy(
    model: BRDPN,
    data: TrajectorySet,
    beliefs: Sequence[np.ndarray],
    contact: np.ndarray,
    config: RescoreConfig,
) -> tuple[float, float, float, float]:
    """Pair accuracy of the belief and of the rescored belief at first contact + 50 frames
    and at the last frame, pooled over the given trajectories (unordered object pairs, as
    ``belief_metrics``): (belief +50, rescored +50, belief last, rescored last)."""
    hits, total = np.zeros(4), np.zeros(4)
    for m, b in enumerate(beliefs):
        L, n = b.shape[0], b.shape[1]
        if n < 2:
            continue
        iu, ju = np.triu_indices(n, 1)
        truth = data.joint_type[m, :n, :n][iu, ju]
        for k, t in enumerate((int(contact[m]) + 50, L - 1)):
            if t >= L or not np.isfinite(b[t, 0, 0, 0]):
                continue
            q = rescored_belief_at(model, data, m, t, b[t], config)
            hits[2 * k] += int((b[t][iu, ju].argmax(-1) == truth).sum())
            hits[2 * k + 1] += int((q[iu, ju].argmax(-1) == truth).sum())
            total[2 * k : 2 * k + 2] += len(iu)
    acc = np.where(total > 0, hits / np.maximum(total, 1), np.nan)
    return float(acc[0]), float(acc[1]), float(acc[2]), float(acc[3])


def contact_frames(data: TrajectorySet) -> np.ndarray:
    """First-contact frame of every trajectory. Shapes: -> (M,)"""
    return np.array(
        [
            first_contact_frame(
                data.pos[m, : data.lengths[m], : data.counts[m]],
                data.hand[m, : data.lengths[m]],
                data.diameters[m, : data.counts[m]],
                float(data.hand_diameter[m]),
            )
            for m in range(len(data))
        ]
    )
