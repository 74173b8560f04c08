"""The model as the service and the planner see it: ``BRDPN``, ``BeliefState``, ``Prediction``.

SI units at this boundary (metres, seconds, table frame); nothing here exposes scaled
features. Joint distributions always have C = 4 classes indexed by ``JointType``
(none, fixed, prismatic, revolute); a fixed-joint model gives prismatic and revolute
probability 0 and refuses relations that use them.

``BeliefState`` is an immutable value: ``observe`` returns a new state and never changes
the one it was given, so a caller may keep old states (e.g. to branch or roll back).
Observing frames one at a time or all at once gives the same belief (the LSTM state is
carried), and one new frame costs the same whatever the history length.

Shapes: N objects (hand not counted), T frames, K candidate pushes, H joint hypotheses,
C joint classes (4).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from brdpn import checkpoint
from brdpn.belief_net import BeliefConfig, BeliefNet
from brdpn.configs import n_model_classes, session_belief_config, session_physics_config
from brdpn.joints import JOINT_NAMES, NUM_JOINT_CLASSES, JointType
from brdpn.physics import PhysicsConfig, PhysicsNet
from brdpn.rescore import MAX_WINDOW, RescoreConfig, hypothesis_weights, pair_posterior
from brdpn.system import auto_workers, belief_logits, pair_matrix, rollout

log = logging.getLogger(__name__)

FRAME_DT: float = 0.05
"""Seconds per model frame (20 Hz)."""

MODELS_DIR = Path(__file__).resolve().parent / "models"
"""Where the shipped checkpoints live (``default-fixed.*``, ``default-mixed.*``)."""

_PROB_TOL = 1e-6

HISTORY_FRAMES: int = MAX_WINDOW + 2
"""Observed frames a ``BeliefState`` keeps for rescoring (``brdpn.rescore``)."""

BELIEF_STATE_VERSION: int = 1
"""The rules that build a `BeliefState` (``observe``'s constants and steps): bump it when
they change, so that a state saved by the old rules (a service's session checkpoint) is
not continued by the new ones."""

SEGMENT_MOVE_M: float = 0.01
"""An object that moved more than this (m) from where a push segment began makes the
segment evidence about every pair it belongs to (see ``BRDPN.observe``'s ``new_push``)."""

EVIDENCE_FLOOR: float = 1e-6
"""Probabilities are floored here before a segment's log-evidence is taken (so one push
shifts a class's log-odds by at most log(1e6))."""

EVIDENCE_WEIGHT: float = 1.0
"""Default `BRDPN.evidence_weight`."""

PRIOR_CORRECTION: float = 0.0
"""Default `BRDPN.prior_correction` (0: the belief net's probabilities as trained)."""

REST_FRAMES: int = 2
"""Frames at rest (objects still, pusher out of range) a new push segment starts with."""

FIXED_VETO_M: float = 0.025
"""Default `BRDPN.fixed_veto_m`: a pair whose smoothed centre distance has spanned more
than this (m) over the observed frames cannot be fixed."""

DISTANCE_SMOOTHING: float = 0.1
"""Weight of each new frame in the exponential average of the pair distances that
`FIXED_VETO_M` is checked on (time constant about 10 frames; it damps observation noise:
4 mm of independent noise per coordinate gives a distance noise of 5.7 mm, averaged to
about 1.3 mm once the average has settled, see `DISTANCE_WARMUP`)."""

DISTANCE_WARMUP: int = 10
"""Frames the distance average runs before its min and max are tracked (and the veto can
act): the average starts at the first frame's noisy distance and needs about
1 / `DISTANCE_SMOOTHING` frames to settle, and a span that included that start would
carry the first frame's noise whole."""


@dataclass(frozen=True, eq=False)
class BeliefState:
    """What the belief regulator knows about one scene after some observed frames.

    Immutable by contract: ``BRDPN.observe`` returns a new value. Arrays are read-only.

    Attributes:
        diameters: (N,) object diameters in metres.
        hand_diameter: pusher diameter in metres.
        allowed: (N, N, C) bool, classes allowed per pair (prior mask), symmetric.
        n_frames: frames observed so far.
        last_pos: (N, 2) object positions at the last observed frame (None before any).
        last_hand: (2,) hand position at the last observed frame (None before any).
        last_disp: (N, 2) objects' last displacement pos[t] - pos[t-1] in m/frame (zeros
            before two frames).
        raw: (N, N, C) symmetric belief of the net before the prior mask (None before two
            frames: the model's class prior is used then).
        lstm: the belief net's per-pair LSTM state (torch tensors; None before two frames).
        recent_pos: (F, N, 2) the last F <= ``HISTORY_FRAMES`` observed object positions
            (None before any), for rescoring hypotheses by reconstruction.
        recent_hand: (F, 2) the hand positions of the same frames.
        evidence: (N, N, C) log-evidence of the closed push segments (None until a
            ``new_push`` closes a segment in which some object moved): per pair, the sum
            over the segments in which an object of the pair moved of
            ``log belief_at_segment_end - log belief_at_rest``.
        segment_start: (N, 2) object positions where the current push segment began
            (None before any frame).
        segment_moved: (N,) bool, objects that moved more than `SEGMENT_MOVE_M` from
            ``segment_start`` during the current segment.
        n_segments: push segments so far (1 from the first observed frame on).
        distance: (N, N) exponential average (`DISTANCE_SMOOTHING`) of the observed
            centre distances of every pair (None before any frame).
        distance_lo, distance_hi: (N, N) min and max of ``distance`` over the observed
            frames from frame `DISTANCE_WARMUP` - 1 on, push segments included (None
            before). ``distance_span`` is their difference: a fixed joint keeps it at 0
            up to noise, see `BRDPN.fixed_veto_m`.
    """

    diameters: np.ndarray
    hand_diameter: float
    allowed: np.ndarray
    n_frames: int = 0
    last_pos: np.ndarray | None = None
    last_hand: np.ndarray | None = None
    last_disp: np.ndarray | None = None
    raw: np.ndarray | None = None
    lstm: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, repr=False)
    recent_pos: np.ndarray | None = field(default=None, repr=False)
    recent_hand: np.ndarray | None = field(default=None, repr=False)
    evidence: np.ndarray | None = field(default=None, repr=False)
    segment_start: np.ndarray | None = field(default=None, repr=False)
    segment_moved: np.ndarray | None = field(default=None, repr=False)
    n_segments: int = 0
    distance: np.ndarray | None = field(default=None, repr=False)
    distance_lo: np.ndarray | None = field(default=None, repr=False)
    distance_hi: np.ndarray | None = field(default=None, repr=False)
    belief_net_id: str = field(default="", repr=False)  # the belief net that made it
    # (`BRDPN.belief_net_id`; "" unknown): its LSTM state means nothing to another net

    @property
    def distance_span(self) -> np.ndarray | None:
        """(N, N) max minus min of the smoothed pair distances so far, a new array (None
        before `DISTANCE_WARMUP` frames)."""
        if self.distance_hi is None or self.distance_lo is None:
            return None
        return self.distance_hi - self.distance_lo

    @property
    def n_objects(self) -> int:
        return int(self.diameters.shape[0])


@dataclass(frozen=True, eq=False)
class Prediction:
    """Predicted object positions for K candidate pushes under H joint hypotheses.

    Attributes:
        mean: (K, T, N, 2) weighted mean over hypotheses (m).
        std: (K, T, N, 2) weighted standard deviation over hypotheses (m).
        most_likely: (K, T, N, 2) rollout under the most likely joint assignment (m).
        hypotheses: (H, N, N) int joint class per pair of each sampled hypothesis.
        weights: (H,) hypothesis weights (sum to 1).
        samples: (K, H, T, N, 2) rollout under each hypothesis (m).
        most_likely_joints: (N, N) int the most likely joint assignment.
    """

    mean: np.ndarray
    std: np.ndarray
    most_likely: np.ndarray
    hypotheses: np.ndarray
    weights: np.ndarray
    samples: np.ndarray
    most_likely_joints: np.ndarray


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def distance_span(frames: Any) -> np.ndarray:
    """The span (max minus min) of the smoothed centre distance of every pair over
    ``frames``: ``BeliefState.distance_span`` after observing them from a fresh state.

    Shapes: frames (T, N, 2), T >= 1 -> (N, N)
    """
    f = _as_float_array("frames", frames, (None, None, 2))
    N = f.shape[1]
    _, lo, hi = _distance_track(None, None, None, 0, f)
    return np.zeros((N, N)) if lo is None or hi is None else hi - lo


def _distance_track(
    ema: np.ndarray | None,
    lo: np.ndarray | None,
    hi: np.ndarray | None,
    seen: int,
    frames: np.ndarray,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Smoothed pair distances and their running min / max (tracked from frame
    `DISTANCE_WARMUP` - 1 on) after ``frames``, from the values after ``seen`` frames
    (None: not yet).

    Shapes: ema, lo, hi (N, N) or None, frames (T, N, 2) -> (N, N) or None each, read-only
    """
    a = DISTANCE_SMOOTHING
    for k, d in enumerate(np.linalg.norm(frames[:, :, None] - frames[:, None], axis=-1), seen):
        ema = d if ema is None else ema + a * (d - ema)
        if lo is None or hi is None:
            if k >= DISTANCE_WARMUP - 1:
                lo, hi = ema, ema
        else:
            lo, hi = np.minimum(lo, ema), np.maximum(hi, ema)
    return (
        None if ema is None else _readonly(ema),
        None if lo is None else _readonly(lo),
        None if hi is None else _readonly(hi),
    )


def _as_float_array(name: str, x: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:  # ragged lists, strings, objects
        raise ValueError(f"{name} must be an array of numbers: {e}") from None
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
    ):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    if a.size and float(np.abs(a).max()) > MAX_ABS_VALUE:
        raise ValueError(
            f"{name} has values beyond +-{MAX_ABS_VALUE:g} (metres or m/frame: far off any "
            "table; the nets' float32 arithmetic would overflow)"
        )
    return a


MAX_ABS_VALUE: float = 1e6
"""Largest magnitude `BRDPN` takes in a position, size or path (m): squares of it stay
finite in float32 (1e20 turned the belief state to NaN for good)."""


def _rescore_config(name: str, config: Any) -> RescoreConfig | None:
    """``config`` if it is a `RescoreConfig` or None (ValueError naming ``name``)."""
    if config is not None and not isinstance(config, RescoreConfig):
        raise ValueError(
            f"{name} must be a RescoreConfig (brdpn.rescore) or None, got {type(config).__name__}"
        )
    return config


MAX_DIAMETER_M: float = 1.0
"""Largest object or pusher diameter `BRDPN` takes (m, as the service's wire limit):
larger ones are sizes in centimetres or millimetres, which the nets would read as
objects far apart that never touch."""


def _diameters(name: str, x: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Diameters in metres: positive and at most `MAX_DIAMETER_M` (ValueError naming ``name``)."""
    d = _as_float_array(name, x, shape)
    if np.any(d <= 0):
        raise ValueError(f"{name} must be positive (metres)")
    if np.any(d > MAX_DIAMETER_M):
        raise ValueError(
            f"{name}: {float(d.max()):g} m is more than {MAX_DIAMETER_M:g} m; are these "
            "metres? (positions, sizes and paths are all in metres)"
        )
    return d


def _positive_number(name: str, x: Any) -> float:
    """``x`` as a finite float > 0 (a number or a 0-d array; not a string or a bool).

    Raises:
        ValueError: naming ``name``.
    """
    try:
        if isinstance(x, (str, bytes, bool, np.bool_)):
            raise TypeError
        v = float(x)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number, got {x!r}")
    return v


def _net_id(net: torch.nn.Module) -> str:
    """16 hex digits of SHA-256 over a net's parameter names, shapes and float32 bytes."""
    h = hashlib.sha256()
    for name, t in net.state_dict().items():
        h.update(f"{name}{tuple(t.shape)}".encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _check_relations(r: np.ndarray) -> None:
    """Refuse relations that are not a symmetric distribution over the classes per pair.

    Shapes: r (K, N, N, C); the diagonal (an object with itself) is not checked.
    """
    if np.any(r < -_PROB_TOL):
        raise ValueError("relations: probabilities must be >= 0")
    N = r.shape[1]
    off = ~np.eye(N, dtype=bool)
    if N > 1 and np.any(np.abs(r[:, off].sum(-1) - 1.0) > 1e-4):
        raise ValueError("relations: each pair's class probabilities must sum to 1")
    if np.any(np.abs(r - r.transpose(0, 2, 1, 3)) > 1e-4):
        raise ValueError("relations must be symmetric: relations[:, i, j] == relations[:, j, i]")


def loss_weighting_prior(meta: dict[str, Any], n_classes: int) -> np.ndarray | None:
    """The class frequencies a model's belief net's loss was weighted by, from its
    metadata (``TrainConfig.class_weighting``: w_c = 1 / sqrt(prior_c), floored at 1e-3 as
    in training), padded to the 4 classes with ones; None when its training recorded no
    class weighting. ``prior ** (alpha / 2)`` is `BRDPN.prior_correction`'s factor.

    Shapes: -> (4,)
    """
    training = meta.get("belief_training") or {}
    if not (training.get("train_config") or {}).get("class_weighting"):
        return None
    prior = (training.get("recipe") or {}).get("class_prior") or meta.get("class_prior")
    if prior is None or len(prior) < n_classes:
        return None
    out = np.ones(NUM_JOINT_CLASSES)
    out[:n_classes] = np.maximum(np.asarray(prior[:n_classes], dtype=float), 1e-3)
    return out


def prior_correction_factor(prior: np.ndarray | None, alpha: float) -> np.ndarray | None:
    """`BRDPN.prior_correction`'s factor prior ** (alpha / 2) for the frequencies
    `loss_weighting_prior` read; None where it changes nothing (alpha 0, or no prior).

    Shapes: prior (4,) -> (4,)
    """
    return None if prior is None or alpha == 0 else prior ** (alpha / 2.0)


class BRDPN:
    """Physics predictor + belief regulator behind a numpy, SI-unit interface."""

    frame_dt: float = FRAME_DT
    joint_classes: tuple[str, ...] = JOINT_NAMES
    n_classes: int = NUM_JOINT_CLASSES

    def __init__(
        self,
        physics: PhysicsNet,
        belief: BeliefNet,
        meta: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
        rollout_workers: int = 1,
    ) -> None:
        if physics.config.n_classes != belief.config.n_classes:
            raise ValueError(
                "physics and belief nets disagree on n_classes "
                f"({physics.config.n_classes} vs {belief.config.n_classes})"
            )
        self.device = torch.device(device)
        self.physics = physics.to(self.device).eval()
        self.belief_net = belief.to(self.device).eval()
        self.meta: dict[str, Any] = dict(meta or {})
        self.model_classes: int = physics.config.n_classes
        self.joints: str = "fixed" if self.model_classes == 2 else "mixed"
        self.version: str = str(self.meta.get("version", "untrained"))
        prior = self.meta.get("class_prior")
        if prior is None:
            prior = [0.9, 0.1] if self.model_classes == 2 else [0.85, 0.05, 0.05, 0.05]
        prior4 = np.zeros(NUM_JOINT_CLASSES)
        prior4[: self.model_classes] = prior
        self.class_prior: np.ndarray = prior4 / prior4.sum()
        self.rollout_workers = rollout_workers
        self.evidence_weight = float(self.meta.get("evidence_weight", EVIDENCE_WEIGHT))
        veto = self.meta.get("fixed_veto_m", FIXED_VETO_M)
        self.fixed_veto_m = math.inf if veto is None else float(veto)
        self._loss_prior = loss_weighting_prior(self.meta, self.model_classes)
        self.belief_net_id: str = _net_id(self.belief_net)
        """A digest of the belief net's classes and weights: the beliefs it made carry it."""
        alpha = self.meta.get("prior_correction")  # absent or null: the default
        self.prior_correction = float(PRIOR_CORRECTION if alpha is None else alpha)

    @property
    def fixed_veto_m(self) -> float:
        """A pair whose smoothed centre distance has spanned more than this (m) over the
        observed frames is not fixed: ``belief`` gives it p(fixed) = 0 and renormalises
        (unless the prior allows it no other class). Rigid bodies joined by a fixed joint
        keep their centres at one distance, so this is a law of the motion, not a learnt
        rule; the belief net alone called some such pairs fixed (two clusters pushed
        together, then apart). The default `FIXED_VETO_M` is four times the largest span of
        a truly fixed pair in the validation sets (0.62 cm, in the shifted set's noisy
        observations; docs/MODEL.md, "The fixed veto"); ``inf`` turns it off; a model's
        ``meta["fixed_veto_m"]`` overrides the default (null: off). Positive. A pair once
        ruled out stays ruled out for the session, so a tracker glitch that moves an
        object by more than this (or swaps two ids) rules out "fixed" for its pairs from
        then on; so can noise, rarely, in very long sessions."""
        return self._fixed_veto_m

    @fixed_veto_m.setter
    def fixed_veto_m(self, m: float) -> None:
        if not (m > 0):  # inf allowed (off); nan refused
            raise ValueError(f"fixed_veto_m must be > 0 (inf: off), got {m!r}")
        self._fixed_veto_m = float(m)

    @property
    def evidence_weight(self) -> float:
        """Weight of the closed push segments' evidence in ``belief`` (1: the plain product
        of per-push likelihood ratios; below 1 tempers it, since pushes are not truly
        independent looks at the joints); a model's ``meta["evidence_weight"]`` overrides
        the default `EVIDENCE_WEIGHT`. Finite and >= 0."""
        return self._evidence_weight

    @evidence_weight.setter
    def evidence_weight(self, w: float) -> None:
        if not (np.isfinite(w) and w >= 0):
            raise ValueError(f"evidence_weight must be finite and >= 0, got {w!r}")
        self._evidence_weight = float(w)

    @property
    def prior_correction(self) -> float:
        """How much of the class weighting of the belief net's training loss ``belief``
        takes back out, from 0 (none: the net's probabilities as trained) to 1 (all).

        A net trained with the loss weight w_c = 1 / sqrt(prior_c) of class c
        (``TrainConfig.class_weighting``) learns p_w(c | x) proportional to
        w_c p(c | x): it over-calls the rare jointed classes wherever the motion says
        little, e.g. on pairs that have not moved. ``belief`` multiplies the net's
        probabilities by w_c ** -alpha = prior_c ** (alpha / 2) and renormalises, so 1
        gives the posterior under the training set's class frequencies (Menon et al.,
        "Long-tail learning via logit adjustment", 2021). The prior fallback (no frames
        yet) is left alone: it is the frequencies themselves. No effect on a net trained
        without class weighting. A model's ``meta["prior_correction"]`` overrides the
        default `PRIOR_CORRECTION`. In [0, 1]."""
        return self._prior_correction

    @prior_correction.setter
    def prior_correction(self, alpha: float) -> None:
        if not (0.0 <= alpha <= 1.0):  # nan refused
            raise ValueError(f"prior_correction must be in [0, 1], got {alpha!r}")
        self._prior_correction = float(alpha)
        self._correction = prior_correction_factor(self._loss_prior, alpha)

    @property
    def rollout_workers(self) -> int:
        """Threads a batched rollout (``rollout``, ``predict``) is split over (1: serial).

        0 when set means `brdpn.system.auto_workers` (the available cores divided by
        torch's intra-op threads), resolved when set; batches of fewer than
        `brdpn.system.PARALLEL_MIN_ROWS` scenes run serially. Results equal the serial
        ones to float32 rounding.
        """
        return self._rollout_workers

    @rollout_workers.setter
    def rollout_workers(self, n: int) -> None:
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ValueError(f"rollout_workers must be an integer >= 0, got {n!r}")
        self._rollout_workers = int(n) if n else auto_workers()

    @property
    def supported_classes(self) -> tuple[str, ...]:
        """Names of the classes this model distinguishes (fixed models: none, fixed)."""
        return JOINT_NAMES[: self.model_classes]

    # ----------------------------------------------------------------- construction
    @classmethod
    def untrained(cls, joints: str = "mixed", seed: int = 0, device: str = "cpu") -> BRDPN:
        """Randomly initialised nets of the session architecture (for tests and wiring)."""
        n_model_classes(joints)
        gen_state = torch.random.get_rng_state()
        try:
            torch.manual_seed(seed)
            physics = PhysicsNet(session_physics_config(joints))
            belief = BeliefNet(session_belief_config(joints))
        finally:
            torch.random.set_rng_state(gen_state)
        return cls(physics, belief, {"version": f"untrained-{joints}-seed{seed}"}, device)

    @classmethod
    def load(cls, name_or_path: str | os.PathLike = "default-mixed", device: str = "cpu") -> BRDPN:
        """Load a shipped model by name (``default-mixed``, ``default-fixed``) or a path stem.

        A bare name (no folder, no suffix) is a shipped model unless a checkpoint of that
        stem is in the working directory (its weights, ``name.safetensors``); any other
        file or folder there, a stray ``name.json`` included, does not count.

        Raises:
            FileNotFoundError: if no such checkpoint exists.
            ValueError: if the checkpoint does not hold both nets.
        """
        p = Path(name_or_path)
        if p.parent == Path(".") and not p.suffix and not checkpoint.weights_path(p).is_file():
            p = MODELS_DIR / p.name
        tensors, meta = checkpoint.load(p)
        return cls.from_checkpoint(tensors, meta, device)

    @classmethod
    def from_checkpoint(
        cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any], device: str = "cpu"
    ) -> BRDPN:
        """Build from checkpoint tensors (``physics.*``, ``belief.*``) and metadata."""
        for key in ("physics_config", "belief_config"):
            if key not in meta:
                raise ValueError(f"checkpoint metadata lacks {key!r}")
        physics = PhysicsNet(PhysicsConfig.from_dict(meta["physics_config"]))
        belief = BeliefNet(BeliefConfig.from_dict(meta["belief_config"]))
        physics.load_state_dict(checkpoint.unprefixed("physics", tensors))
        belief.load_state_dict(checkpoint.unprefixed("belief", tensors))
        return cls(physics, belief, meta, device)

    def save(self, stem: str | os.PathLike, **extra: Any) -> Path:
        """Write this model as ``stem.safetensors`` + ``stem.json``."""
        tensors = {
            **checkpoint.prefixed("physics", self.physics.state_dict()),
            **checkpoint.prefixed("belief", self.belief_net.state_dict()),
        }
        meta = {
            **self.meta,
            **extra,
            "physics_config": self.physics.config.to_dict(),
            "belief_config": self.belief_net.config.to_dict(),
            "class_prior": self.class_prior[: self.model_classes].tolist(),
        }
        for rule in ("evidence_weight", "fixed_veto_m", "prior_correction"):
            meta.pop(rule, None)  # written below only where not the default
        if self.evidence_weight != EVIDENCE_WEIGHT:
            meta["evidence_weight"] = self.evidence_weight
        if self.prior_correction != PRIOR_CORRECTION:
            meta["prior_correction"] = self.prior_correction
        if self.fixed_veto_m != FIXED_VETO_M:  # off (inf) is null: JSON has no infinity
            meta["fixed_veto_m"] = None if math.isinf(self.fixed_veto_m) else self.fixed_veto_m
        return checkpoint.save(stem, tensors, meta)

    # ----------------------------------------------------------------- belief
    def new_belief(
        self,
        diameters: Any,
        hand_diameter: float = 0.10,
        allowed: Any | None = None,
    ) -> BeliefState:
        """A belief before any observation.

        Shapes:
            diameters (N,), allowed (N, N, C) bool or None -> BeliefState
        """
        d = _diameters("diameters", diameters, (None,))
        N = d.shape[0]
        if N < 1:
            raise ValueError("diameters: need at least one object")
        _diameters("hand_diameter", _positive_number("hand_diameter", hand_diameter), ())
        mask = np.zeros((N, N, NUM_JOINT_CLASSES), dtype=bool)
        mask[..., : self.model_classes] = True
        if allowed is not None:
            a = np.asarray(allowed)
            if a.shape != (N, N, NUM_JOINT_CLASSES) or a.dtype != np.bool_:
                raise ValueError(
                    f"allowed must be a bool array of shape {(N, N, 4)}, got {a.dtype} {a.shape}"
                )
            mask &= a & a.transpose(1, 0, 2)
        off = ~np.eye(N, dtype=bool)
        if np.any(~mask[off].any(-1)):
            raise ValueError("allowed leaves some pair with no class this model supports")
        mask[~off] = False
        mask[~off, 0] = True
        return BeliefState(
            diameters=_readonly(d),
            hand_diameter=float(hand_diameter),
            allowed=_readonly(mask),
            last_disp=_readonly(np.zeros((N, 2))),
            belief_net_id=self.belief_net_id,
        )

    @torch.inference_mode()
    def observe(
        self, state: BeliefState, pos: Any, hand: Any, new_push: bool = False
    ) -> BeliefState:
        """Fold T newly observed frames into the belief and return the new state.

        Cost is linear in T and independent of the frames observed before.

        ``new_push``: these frames begin a new push (the pusher left the objects after the
        last observed frame, and the gap between the two frames is not motion to learn
        from). The current *push segment* is closed: for every pair with an object that
        moved more than `SEGMENT_MOVE_M` in it, its evidence ``log belief_at_end -
        log belief_at_rest`` (the net's belief at the segment's end against its belief
        for the same objects at rest where the segment began) is added to
        ``state.evidence``. The belief net then restarts from `REST_FRAMES` frames of the
        objects at rest where the new push's first frame shows them, the pusher out of
        range, so its recurrent state never sees the jump between pushes nor an ever
        longer history (the rescoring history and ``last_disp`` restart there too);
        ``belief`` multiplies the current segment's belief by the kept evidence (a product
        of per-push likelihood ratios, raised to `evidence_weight`). On
        the first frames of a state the flag changes nothing. Without it a state is one
        segment and its belief is the net's output over the whole history.

        Shapes:
            pos (T, N, 2) m, hand (T, 2) m -> BeliefState

        Raises:
            ValueError: bad frames, or a state another belief net made.
        """
        self._check_state(state)
        N = state.n_objects
        p = _as_float_array("pos", pos, (None, N, 2))
        h = _as_float_array("hand", hand, (p.shape[0], 2))
        if p.shape[0] == 0:
            return state
        segment = new_push and state.last_pos is not None
        if state.recent_pos is not None and not segment:  # a new push starts a new history
            recent_pos = np.concatenate([state.recent_pos, p])[-HISTORY_FRAMES:]
            recent_hand = np.concatenate([state.recent_hand, h])[-HISTORY_FRAMES:]
        else:
            recent_pos, recent_hand = p[-HISTORY_FRAMES:], h[-HISTORY_FRAMES:]
        raw, lstm, evidence = state.raw, state.lstm, state.evidence
        seg_start, moved, n_seg = state.segment_start, state.segment_moved, state.n_segments
        new_frames = p
        if state.last_pos is None:
            seg_start, moved, n_seg = p[0], np.zeros(N, dtype=bool), 1
        elif segment:  # the objects rest where the push begins, the pusher out of range
            evidence = self._closed_evidence(state)
            rest_hand = self._rest_hand(p[0], state.diameters)
            p = np.concatenate([np.repeat(p[:1], REST_FRAMES, 0), p])
            h = np.concatenate([np.tile(rest_hand, (REST_FRAMES, 1)), h])
            raw, lstm = None, None
            seg_start, moved, n_seg = p[0], np.zeros(N, dtype=bool), n_seg + 1
        else:
            p = np.concatenate([state.last_pos[None], p])
            h = np.concatenate([state.last_hand[None], h])
        if p.shape[0] >= 2:
            raw4, lstm = self._run_belief(p, h, state.diameters, state.hand_diameter, lstm)
            raw = _readonly(raw4)
        moved = moved | (np.linalg.norm(new_frames - seg_start, axis=-1) > SEGMENT_MOVE_M).any(0)
        disp = p[-1] - p[-2] if p.shape[0] >= 2 else state.last_disp  # 0 at a push's 1st frame
        dist, lo, hi = _distance_track(
            state.distance, state.distance_lo, state.distance_hi, state.n_frames, new_frames
        )
        return BeliefState(
            diameters=state.diameters,
            hand_diameter=state.hand_diameter,
            allowed=state.allowed,
            n_frames=state.n_frames + int(new_frames.shape[0]),
            last_pos=_readonly(p[-1]),
            last_hand=_readonly(h[-1]),
            last_disp=_readonly(disp),
            raw=raw,
            lstm=lstm,
            recent_pos=_readonly(recent_pos),
            recent_hand=_readonly(recent_hand),
            evidence=evidence,
            segment_start=_readonly(seg_start),
            segment_moved=_readonly(moved),
            n_segments=n_seg,
            distance=dist,
            distance_lo=lo,
            distance_hi=hi,
            belief_net_id=self.belief_net_id,
        )

    def _run_belief(
        self,
        p: np.ndarray,
        h: np.ndarray,
        diameters: np.ndarray,
        hand_diameter: float,
        lstm: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> tuple[np.ndarray, tuple[torch.Tensor, torch.Tensor]]:
        """The belief net over consecutive frames from ``lstm`` (None: a fresh state).

        Shapes:
            p (T, N, 2), h (T, 2), T >= 2 -> symmetric raw belief (N, N, C), LSTM state
        """
        N = p.shape[1]
        dev = self.device
        logits, lstm, graph = belief_logits(
            self.belief_net,
            torch.tensor(p[None], dtype=torch.float32, device=dev),
            torch.tensor(h[None], dtype=torch.float32, device=dev),
            torch.tensor(diameters[None], dtype=torch.float32, device=dev),
            torch.tensor([hand_diameter], dtype=torch.float32, device=dev),
            None,
            lstm,
        )
        probs = torch.softmax(logits[:, -1], dim=-1)
        m = pair_matrix(graph, probs, N)[0].double().cpu().numpy()  # (N, N, Cm)
        m = 0.5 * (m + m.transpose(1, 0, 2))
        raw4 = np.zeros((N, N, NUM_JOINT_CLASSES))
        raw4[..., : self.model_classes] = m
        return raw4, lstm

    def _rest_hand(self, pos: np.ndarray, diameters: np.ndarray) -> np.ndarray:
        """A pusher position out of every object's interaction range. Shapes: pos (N, 2)."""
        centre = pos.mean(0)
        reach = float(np.linalg.norm(pos - centre, axis=-1).max() + diameters.max())
        return centre + np.array([reach + self.belief_net.config.cutoff + 1.0, 0.0])

    def _closed_evidence(self, state: BeliefState) -> np.ndarray | None:
        """``state.evidence`` plus the current segment's (see ``observe``'s ``new_push``).

        Shapes: -> (N, N, C) or None (no segment with evidence yet)
        """
        if state.raw is None or state.segment_moved is None or not state.segment_moved.any():
            return state.evidence
        N = state.n_objects
        start = state.segment_start
        rest = self._rest_hand(start, state.diameters)
        ref, _ = self._run_belief(
            np.repeat(start[None], REST_FRAMES, 0), np.tile(rest, (REST_FRAMES, 1)),
            state.diameters, state.hand_diameter, None,
        )  # fmt: skip
        moved = state.segment_moved
        informative = (moved[:, None] | moved[None, :]) & ~np.eye(N, dtype=bool)
        ev = np.log(np.clip(state.raw, EVIDENCE_FLOOR, 1.0)) - np.log(
            np.clip(ref, EVIDENCE_FLOOR, 1.0)
        )
        total = np.zeros_like(ev) if state.evidence is None else np.array(state.evidence)
        total[informative] += ev[informative]
        return _readonly(total)

    def _check_state(self, state: BeliefState) -> None:
        """Refuse what is not a `BeliefState`, or one made by another belief net (or for
        classes this model lacks)."""
        if not isinstance(state, BeliefState):
            raise ValueError(
                f"state must be a BeliefState (from new_belief or observe), got "
                f"{type(state).__name__}"
            )
        if state.belief_net_id and state.belief_net_id != self.belief_net_id:
            raise ValueError(
                f"state: made by another belief net ({state.belief_net_id}, this model's is "
                f"{self.belief_net_id}); start it with this model's new_belief"
            )
        if np.any(state.allowed[..., self.model_classes :]):
            raise ValueError(
                f"state: allows classes {self.joint_classes[self.model_classes :]} that this "
                f"{self.joints}-joint model does not support"
            )

    def belief(self, state: BeliefState) -> np.ndarray:
        """Joint-class probabilities per object pair, prior (``allowed``) applied.

        Symmetric in the pair; the diagonal is "none" with probability 1.

        Shapes:
            -> (N, N, C)
        """
        self._check_state(state)
        N = state.n_objects
        raw = state.raw if state.raw is not None else np.broadcast_to(self.class_prior, (N, N, 4))
        if state.evidence is not None:  # closed push segments (see ``observe``'s new_push)
            lp = np.log(np.maximum(raw, 1e-300)) + self.evidence_weight * state.evidence
            fused = np.exp(lp - lp.max(-1, keepdims=True)) * (raw > 0)
            total = fused.sum(-1, keepdims=True)  # 0 on the diagonal (no belief there)
            raw = np.where(total > 0, fused / np.where(total > 0, total, 1.0), raw)
        if self._correction is not None and state.raw is not None:
            raw = raw * self._correction  # the loss weighting out (``prior_correction``);
            # the segments' evidence is a ratio of two net outputs, so it carries none.
            # Renormalised here, so the fallback test below sees the mass it saw before
            total = raw.sum(-1, keepdims=True)
            raw = np.where(total > 0, raw / np.where(total > 0, total, 1.0), raw)
        allowed = self._allowed_now(state)
        b = raw * allowed
        total = b.sum(-1, keepdims=True)
        # a pair whose net belief lies entirely on disallowed classes falls back to the prior
        fallback = self.class_prior * allowed
        b = np.where(total > _PROB_TOL, b, fallback)
        b = b / b.sum(-1, keepdims=True)
        return b

    def _allowed_now(self, state: BeliefState) -> np.ndarray:
        """``state.allowed`` without "fixed" for the pairs `fixed_veto_m` rules out (kept
        where the prior allows a pair nothing else). Shapes: -> (N, N, C) bool"""
        span = state.distance_span
        if span is None or not np.isfinite(self.fixed_veto_m):
            return state.allowed
        a = np.array(state.allowed)
        a[..., JointType.FIXED] &= ~(span > self.fixed_veto_m)
        return np.where(a.any(-1, keepdims=True), a, state.allowed)

    def rescored_belief(
        self, state: BeliefState, config: RescoreConfig | None = None
    ) -> np.ndarray:
        """``belief(state)`` rescored by how well the physics net reconstructs the last
        observed frames under each joint class of each pair (``brdpn.rescore.pair_posterior``).

        Before three observed frames it equals ``belief(state)``.

        Shapes:
            -> (N, N, C)
        """
        config = _rescore_config("config", config) or RescoreConfig()
        b = self.belief(state)
        if state.recent_pos is None:
            return b
        return pair_posterior(
            self.physics, b, state.recent_pos, state.recent_hand, state.diameters,
            state.hand_diameter, config,
        )  # fmt: skip

    def hypothesis_weights(
        self,
        state: BeliefState,
        hypotheses: Any,
        config: RescoreConfig | None = None,
    ) -> np.ndarray:
        """Posterior weights of joint hypotheses drawn from ``belief(state)``, by how well
        the physics net reconstructs the last observed frames under each
        (``brdpn.rescore.hypothesis_weights``); uniform before three observed frames.

        Shapes:
            hypotheses (H, N, N) int classes -> (H,) summing to 1
        """
        self._check_state(state)
        config = _rescore_config("config", config) or RescoreConfig()
        N = state.n_objects
        h = _as_float_array("hypotheses", hypotheses, (None, N, N))
        if h.shape[0] < 1:
            raise ValueError(f"hypotheses must have shape (H, {N}, {N}) with H >= 1, got {h.shape}")
        if np.any(h != np.round(h)) or np.any((h < 0) | (h >= self.model_classes)):
            raise ValueError(
                f"hypotheses must hold joint classes 0..{self.model_classes - 1} "
                f"({', '.join(self.joint_classes[: self.model_classes])})"
            )
        h = h.astype(np.int64)
        if np.any(h != h.transpose(0, 2, 1)):
            raise ValueError("hypotheses must be symmetric: one class per unordered pair")
        if state.recent_pos is None:
            return np.full(h.shape[0], 1.0 / h.shape[0])
        return hypothesis_weights(
            self.physics, h, self.belief(state), state.recent_pos, state.recent_hand,
            state.diameters, state.hand_diameter, config,
        )  # fmt: skip

    # ----------------------------------------------------------------- physics
    def _relations_to_model(self, relations: np.ndarray) -> np.ndarray:
        extra = relations[..., self.model_classes :]
        if extra.size and np.any(extra > _PROB_TOL):
            raise ValueError(
                f"relations put mass on classes {self.joint_classes[self.model_classes :]} "
                f"that this {self.joints}-joint model does not support"
            )
        return relations[..., : self.model_classes]

    @torch.inference_mode()
    def rollout(
        self,
        pos0: Any,
        vel0: Any,
        hand_paths: Any,
        diameters: Any,
        relations: Any,
        hand_diameter: float = 0.10,
    ) -> np.ndarray:
        """Predict object positions along K hand paths under given joint relations.

        Args:
            pos0: object positions at the current frame (m).
            vel0: objects' current velocity (pos[t] - pos[t-1]) / frame_dt in m/s.
            hand_paths: ``hand_paths[:, 0]`` is the pusher's current position; frame t+1
                is predicted with the displacement ``hand_paths[:, t+1] - hand_paths[:, t]``.
            relations: joint class distribution per pair (one-hot or probabilities), for
                each candidate or one shared by all.

        Shapes:
            pos0 (N, 2), vel0 (N, 2), hand_paths (K, T+1, 2), diameters (N,),
            relations (K or 1, N, N, C) -> (K, T, N, 2)
        """
        p0 = _as_float_array("pos0", pos0, (None, 2))
        N = p0.shape[0]
        v0 = _as_float_array("vel0", vel0, (N, 2))
        hp = _as_float_array("hand_paths", hand_paths, (None, None, 2))
        d = _diameters("diameters", diameters, (N,))
        r = _as_float_array("relations", relations, (None, N, N, NUM_JOINT_CLASSES))
        K = hp.shape[0]
        if K < 1 or hp.shape[1] < 1:
            raise ValueError(f"hand_paths: need at least one path of one point, got {hp.shape}")
        _diameters("hand_diameter", _positive_number("hand_diameter", hand_diameter), ())
        if r.shape[0] not in (1, K):
            raise ValueError(f"relations must have 1 or K={K} rows, got {r.shape[0]}")
        _check_relations(r)
        return self._rollout(
            p0, v0 * self.frame_dt, hp, d, self._relations_to_model(r), hand_diameter
        )

    def _rollout(
        self,
        p0: np.ndarray,
        disp0: np.ndarray,
        hp: np.ndarray,
        d: np.ndarray,
        rel: np.ndarray,
        hand_diameter: float,
    ) -> np.ndarray:
        """Batched rollout; ``rel`` in the model's classes, 1 or K rows.

        Shapes:
            p0 (N, 2), disp0 (N, 2), hp (K, T+1, 2), d (N,), rel (1 or K, N, N, Cm)
            -> (K, T, N, 2)
        """
        K, T1, _ = hp.shape
        N = p0.shape[0]
        if T1 < 2:
            raise ValueError(f"hand_paths needs at least 2 points per path, got {T1}")
        dev, f32 = self.device, torch.float32
        rel_t = torch.tensor(rel, dtype=f32, device=dev)
        if rel_t.shape[0] == 1 and K > 1:
            rel_t = rel_t.expand(K, -1, -1, -1)
        out = rollout(
            self.physics,
            torch.tensor(p0, dtype=f32, device=dev).expand(K, N, 2),
            torch.tensor(disp0, dtype=f32, device=dev).expand(K, N, 2),
            torch.tensor(hp, dtype=f32, device=dev),
            torch.tensor(d, dtype=f32, device=dev).expand(K, N),
            torch.full((K,), float(hand_diameter), dtype=f32, device=dev),
            rel_t,
            workers=self.rollout_workers,
        )
        return out.double().cpu().numpy()

    @torch.inference_mode()
    def predict(
        self,
        state: BeliefState,
        hand_paths: Any,
        n_hypotheses: int,
        rng: np.random.Generator,
        rescore: RescoreConfig | None = None,
    ) -> Prediction:
        """Roll K candidate pushes out under H joint hypotheses sampled from the belief.

        The objects start at ``state.last_pos`` with ``state.last_disp``; ``hand_paths[:,
        0]`` is taken as the pusher's position at that frame, whatever ``state.last_hand``
        was (a push planned from elsewhere starts where the pusher comes down), and frame
        t+1 is predicted with the displacement ``hand_paths[:, t+1] - hand_paths[:, t]``.
        Hypotheses are drawn independently per unordered pair from ``belief(state)``
        (with ``rescore``: from ``rescored_belief(state, rescore)``); identical hypotheses
        are rolled out once. ``most_likely`` uses the per-pair argmax.

        Shapes:
            hand_paths (K, T+1, 2) -> Prediction (see its attributes; T frames)
        """
        self._check_state(state)
        rescore = _rescore_config("rescore", rescore)
        if state.last_pos is None:
            raise ValueError("state: observe at least one frame before predicting")
        if (
            isinstance(n_hypotheses, (bool, np.bool_))
            or not isinstance(n_hypotheses, (int, np.integer))
            or n_hypotheses < 1
        ):
            raise ValueError(f"n_hypotheses must be a positive integer, got {n_hypotheses!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        N = state.n_objects
        hp = _as_float_array("hand_paths", hand_paths, (None, None, 2))
        K, T1, _ = hp.shape
        if K < 1 or T1 < 2:
            raise ValueError(
                f"hand_paths must hold at least one path of at least 2 points, got {hp.shape}"
            )
        b = self.belief(state) if rescore is None else self.rescored_belief(state, rescore)
        iu, ju = np.triu_indices(N, 1)
        pu = b[iu, ju]  # (U, C)
        cdf = np.cumsum(pu, -1)
        u = rng.random((int(n_hypotheses), len(iu), 1))
        cls_u = np.minimum((u > cdf[None]).sum(-1), NUM_JOINT_CLASSES - 1)  # (H, U)
        hyps = np.zeros((int(n_hypotheses), N, N), dtype=np.int64)
        hyps[:, iu, ju] = cls_u
        hyps[:, ju, iu] = cls_u
        ml = np.zeros((N, N), dtype=np.int64)
        ml[iu, ju] = pu.argmax(-1)
        ml[ju, iu] = ml[iu, ju]
        uniq, inverse = np.unique(np.concatenate([ml[None], hyps]), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        U = uniq.shape[0]
        onehot = np.eye(self.model_classes)[
            np.minimum(uniq, self.model_classes - 1)
        ]  # (U, N, N, Cm)
        hp_rep = np.repeat(hp[None], U, axis=0).reshape(U * K, T1, 2)  # (U*K, T+1, 2), u-major
        rel_rep = np.repeat(onehot, K, axis=0)  # (U*K, N, N, Cm)
        traj = self._rollout(
            state.last_pos, state.last_disp, hp_rep, state.diameters, rel_rep, state.hand_diameter
        ).reshape(U, K, T1 - 1, N, 2)
        samples = traj[inverse[1:]].transpose(1, 0, 2, 3, 4)  # (K, H, T, N, 2)
        w = np.full(int(n_hypotheses), 1.0 / n_hypotheses)
        mean = np.einsum("h,khtnd->ktnd", w, samples)
        var = np.einsum("h,khtnd->ktnd", w, (samples - mean[:, None]) ** 2)
        return Prediction(
            mean=mean,
            std=np.sqrt(var),
            most_likely=traj[inverse[0]],
            hypotheses=hyps,
            weights=w,
            samples=samples,
            most_likely_joints=ml,
        )
