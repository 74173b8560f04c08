"""The model as the service sees it: a small adapter over `brdpn.api.BRDPN`.

The server talks only to `Backend`; `load_backend` picks the model by name and falls
back, with a loud warning, to an untrained model when no shipped weights exist (so the
demo and the tests run while the default weights are being trained).

Shapes (dims legend in docs/ARCHITECTURE.md): N objects, T frames, K candidates,
H hypotheses, C joint classes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from brdpn.joints import JOINT_NAMES
from service import wire

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Prediction:
    """Rollouts of K candidate paths.

    Shapes: mean, std, most_likely (K, T, N, 2); hypotheses (H, N, N) int; weights (H,).
    """

    mean: np.ndarray
    std: np.ndarray
    most_likely: np.ndarray
    hypotheses: np.ndarray
    weights: np.ndarray


class Backend:
    """One loaded model and the operations the service needs from it."""

    def __init__(self, model: Any, name: str, trained: bool) -> None:
        self.model = model
        self.name = name
        self.trained = trained
        self.frame_dt = float(model.frame_dt)
        self.joint_classes: tuple[str, ...] = tuple(model.joint_classes)
        self.supported: tuple[str, ...] = tuple(
            getattr(model, "supported_classes", self.joint_classes)
        )
        unknown = set(self.joint_classes) - set(JOINT_NAMES)
        if unknown:
            raise ValueError(f"model.joint_classes: unknown names {sorted(unknown)}")

    @property
    def rollout_workers(self) -> int:
        """Threads a predict's rollout batch is split over (1 for a model without the option)."""
        return int(getattr(self.model, "rollout_workers", 1))

    def set_rollout_workers(self, n: int) -> None:
        """``n`` threads per rollout batch (0: `brdpn.system.auto_workers`, resolved now)."""
        if hasattr(self.model, "rollout_workers"):
            self.model.rollout_workers = n

    def warm_up(self) -> None:
        """One small rollout, so that the first predict does not pay for compiling the
        TorchScript inference loop (about 0.3 s) and its first profiled runs."""
        rollout = getattr(self.model, "rollout", None)
        if rollout is None:
            return
        pos = np.array([[0.0, 0.0], [0.12, 0.0]])
        paths = np.stack([np.linspace(-0.2, 0.1, 4), np.zeros(4)], 1)[None].repeat(4, 0)
        rel = np.zeros((1, 2, 2, len(JOINT_NAMES)))
        rel[..., 0] = 1.0
        for _ in range(3):
            rollout(pos, np.zeros((2, 2)), paths, np.full(2, 0.1), rel)

    @property
    def state_id(self) -> str:
        """What a checkpointed belief state must have been made by: the model's version,
        its belief net's digest (`brdpn.api.BRDPN.belief_net_id`) and the version of the
        rules that build the state (`brdpn.api.BELIEF_STATE_VERSION`)."""
        from brdpn.api import BELIEF_STATE_VERSION

        net = getattr(self.model, "belief_net_id", "")
        return f"{self.model.version}/{net}/rules-{BELIEF_STATE_VERSION}"

    @property
    def info(self) -> wire.ModelInfo:
        return wire.ModelInfo(
            self.name, str(self.model.version), self.supported, self.frame_dt, self.trained
        )

    def new_state(self, scene: wire.Scene) -> Any:
        """A fresh belief for ``scene`` with its priors applied."""
        return self.model.new_belief(
            np.asarray(scene.diameters, dtype=np.float64),
            hand_diameter=float(scene.pusher_diameter),
            allowed=scene.allowed(self.joint_classes),
        )

    def observe(self, state: Any, pos: np.ndarray, hand: np.ndarray, new_push: bool = False) -> Any:
        """Fold grid frames into ``state`` (pure); ``new_push``: they begin a new push
        (see `brdpn.api.BRDPN.observe`).

        Shapes: pos (T, N, 2), hand (T, 2) on the frame grid -> new state.
        """
        return self.model.observe(state, pos, hand, new_push=new_push)

    def belief(self, state: Any) -> np.ndarray:
        """Shapes: -> (N, N, C) probabilities."""
        return np.asarray(self.model.belief(state), dtype=np.float64)

    def predict(
        self, state: Any, hand_paths: np.ndarray, n_hypotheses: int, seed: int, pos0: np.ndarray
    ) -> Prediction:
        """Roll out from the last observed frame, or from ``pos0`` at rest before any frame.

        Shapes: hand_paths (K, T+1, 2), pos0 (N, 2) -> `Prediction` with (K, T, N, 2) rollouts.
        """
        if getattr(state, "last_pos", None) is None:
            state = replace(state, last_pos=np.asarray(pos0, dtype=np.float64))
        p = self.model.predict(state, hand_paths, n_hypotheses, np.random.default_rng(seed))
        return Prediction(
            np.asarray(p.mean, dtype=np.float64),
            np.asarray(p.std, dtype=np.float64),
            np.asarray(p.most_likely, dtype=np.float64),
            np.asarray(p.hypotheses, dtype=np.int64),
            np.asarray(p.weights, dtype=np.float64),
        )


SHIPPED_MODELS: tuple[str, ...] = ("default-mixed", "default-fixed")
"""The names whose missing weights may fall back to an untrained model (a checkout whose
default weights are being trained); any other name that cannot be loaded is an error."""


def load_backend(name: str, *, allow_untrained: bool = True, seed: int = 0) -> Backend:
    """Load model ``name`` (a shipped name or a path) or ``"untrained[:joints]"``.

    When a shipped model (`SHIPPED_MODELS`) cannot be loaded and ``allow_untrained`` is
    set, an untrained model (same joint set) is served instead and a warning is logged;
    `Backend.trained` and ``info``/``health`` say so. Any other name must load: a typo
    never serves an untrained model.

    Raises:
        ValueError: (field ``model``) when the model cannot be loaded and no fallback is
            allowed (``allow_untrained`` off, or not a shipped name).
    """
    from brdpn.api import BRDPN

    if name.startswith("untrained"):
        joints = name.partition(":")[2] or "mixed"
        return Backend(BRDPN.untrained(joints=joints, seed=seed), name, trained=False)
    try:
        return Backend(BRDPN.load(name), name, trained=True)
    except Exception as e:
        if not allow_untrained or name not in SHIPPED_MODELS:
            raise ValueError(f"model: cannot load {name!r}: {e}") from e
        joints = "fixed" if "fixed" in name else "mixed"
        log.warning(
            "model %r could not be loaded (%s); SERVING AN UNTRAINED %s MODEL: beliefs and "
            "predictions are meaningless until trained weights exist",
            name,
            e,
            joints,
        )
        return Backend(BRDPN.untrained(joints=joints, seed=seed), f"untrained:{joints}", False)


def compile_physics(backend: Backend) -> bool:
    """``--compile-model``: kept for old settings files; predictions stay on the eager path.

    Rollouts for ``predict`` and ``plan`` run `brdpn.system.fast_rollout` (the physics net
    with its input handling folded into the weights and per-rollout constants computed
    once). Its ``torch.compile`` version measured slower on this 2-core machine (1 thread,
    default model, 50 frames: 29 -> 37 ms for 1 rollout, 91 -> 117 ms for 9, 508 -> 637 ms
    for 64), and compiling ``PhysicsNet.forward`` no longer touches the inference path, so
    this logs that and changes nothing. (The inference loop itself runs as TorchScript,
    always: `brdpn.physics.FastPhysics.roll`.) Returns False (nothing compiled).
    """
    log.warning(
        "compile_model: ignored; the eager inference rollout (brdpn.system.fast_rollout) "
        "is faster than its torch.compile'd form on CPU (docs/SERVICE.md)"
    )
    return False
