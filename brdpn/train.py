"""Training of the physics predictor and the belief regulator, with validation and resume.

``train(config, train_set, val_set, out_dir)`` runs one net within a time budget and
writes, under ``out_dir``:

- ``last.safetensors`` / ``last.json``: weights, optimiser and scheduler state, RNG
  states, step and history; ``resume=True`` continues from it exactly.
- ``best.safetensors`` / ``best.json``: the selected weights (physics: lowest long-rollout
  error on validation; belief: highest validation accuracy) with their figures.
- ``metrics.jsonl``: one line per evaluation.

Every improvement over the release is a switch in ``TrainConfig`` or in the net configs
(``arch`` + ``overrides``), so that an ablation is one flag.

Shapes: S samples per batch, R training-rollout steps, W belief-window steps.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from brdpn import checkpoint
from brdpn.belief_net import BeliefConfig, BeliefNet
from brdpn.configio import coerce_fields, config_from_dict, config_to_dict
from brdpn.configs import (
    n_model_classes,
    release_belief_config,
    release_physics_config,
    session_belief_config,
    session_physics_config,
)
from brdpn.data import (
    AUGMENT_MODES,
    BeliefBatch,
    PhysicsBatch,
    TrajectorySet,
    augment_belief,
    augment_physics,
    belief_batch,
    noisy_belief,
    physics_batch,
)
from brdpn.features import EDGE_EXTRA_FIELDS, EDGE_FIELDS, OBJECT_FIELDS, Scaler
from brdpn.graph import reverse_pairs
from brdpn.physics import PhysicsConfig, PhysicsNet
from brdpn.system import (
    belief_features,
    belief_logits,
    physics_features,
    prepare_nodes,
    rollout,
)

log = logging.getLogger(__name__)

NETS: tuple[str, ...] = ("physics", "belief")
ARCHS: tuple[str, ...] = ("session", "release")
NOISE_MODES: tuple[str, ...] = ("none", "release", "consistent")


@dataclass(frozen=True)
class TrainConfig:
    """How one net is trained. Stored in every checkpoint.

    Attributes:
        net: "physics" or "belief".
        joints: "fixed" or "mixed".
        arch: "session" (small CPU nets with later-work improvements) or "release".
        overrides: net-config fields to replace (e.g. ``{"layernorm": False}``).
        data_scaler: fit the multiply-only scaler to the training data (else the release's).
        seed: seeds numpy and torch.
        batch_size: samples (physics) or windows (belief) per step.
        lr, weight_decay, grad_clip: Adam(W) settings.
        lr_factor, lr_patience, min_lr: ReduceLROnPlateau on the validation metric.
        budget_min: wall-clock budget of this run in minutes (counted from its start).
        max_steps: optional step limit.
        eval_every: steps between validations.
        loss: "mse" or "l1" on standardised displacement errors (physics).
        rollout_steps: training rollout length R (physics; 1 = the release's one step).
        noise: input noise of the physics net: "none"; "release" (each of x, y, vx, vy of
            each object is perturbed with probability noise_prob by N(0, noise_scale * std
            of that quantity in the data), targets uncorrected); "consistent" (GNS-style:
            object positions get N(0, noise_pos_m) and the previous displacement is
            recomputed from the noisy position, as after a drifting rollout step).
        noise_prob, noise_scale: the "release" noise.
        noise_pos_m: the "consistent" noise (metres).
        noise_corrected: targets are measured from the noisy input position (GNS), so
            the net learns to undo drift; off, they are the true displacements.
        augment: symmetry augmentation of every training sample (physics samples and
            belief windows): "none", or "rotate_mirror" (a uniform random rotation about
            the vertical axis and a mirror with probability 1/2, the same for every
            position, displacement, hand position and target of the sample; see
            ``brdpn.data.augment_physics``). The default for new runs, because at matched
            steps it beat the unaugmented control for all four nets (fixed/mixed physics
            and belief; docs/MODEL.md, recipe step 6). Configs saved before this field
            load as "none" (what those runs did).
        val_horizon: frames of the validation rollouts (physics).
        val_max_traj: validation trajectories used.
        window, loss_from: belief windows of ``window`` steps, loss on steps >= loss_from.
        start0_prob: probability that a belief window starts at frame 0.
        class_weighting: weight the belief loss by inverse class frequency (sqrt).
        belief_noise_m: observation noise of the belief windows (metres): each window's
            object centres and hand positions get N(0, sigma), sigma ~ U(0, belief_noise_m)
            per window (``brdpn.data.noisy_belief``), after augmentation; in [0, 0.05);
            0 (the default, and what runs saved before this field did) leaves them clean.
        init: start from existing weights: "" (random), a training checkpoint stem of the
            same net kind, or "release:DIR" (the released Keras weights in DIR, with the
            release architecture and scaler; ``arch`` must be "release").
    """

    net: str = "physics"
    joints: str = "mixed"
    arch: str = "session"
    overrides: dict[str, Any] = field(default_factory=dict)
    data_scaler: bool = True
    seed: int = 0
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    lr_factor: float = 0.8
    lr_patience: int = 2
    min_lr: float = 1e-5
    budget_min: float = 10.0
    max_steps: int | None = None
    eval_every: int = 400
    loss: str = "mse"
    rollout_steps: int = 1
    noise: str = "consistent"
    noise_prob: float = 0.2
    noise_scale: float = 0.05
    noise_pos_m: float = 0.0005
    noise_corrected: bool = True
    augment: str = "rotate_mirror"
    val_horizon: int = 100
    val_max_traj: int = 48
    window: int = 30
    loss_from: int = 6
    start0_prob: float = 0.25
    class_weighting: bool = True
    belief_noise_m: float = 0.0
    init: str = ""

    def __post_init__(self) -> None:
        if self.net not in NETS:
            raise ValueError(f"TrainConfig.net must be one of {NETS}, got {self.net!r}")
        if self.arch not in ARCHS:
            raise ValueError(f"TrainConfig.arch must be one of {ARCHS}, got {self.arch!r}")
        n_model_classes(self.joints)
        if self.noise not in NOISE_MODES:
            raise ValueError(f"TrainConfig.noise must be one of {NOISE_MODES}, got {self.noise!r}")
        if self.noise == "release" and self.noise_corrected:
            raise ValueError(
                "TrainConfig.noise_corrected: the release's noise (1.5 cm position jumps) is "
                "meant for uncorrected targets; set noise_corrected=false with noise=release"
            )
        if self.augment not in AUGMENT_MODES:
            raise ValueError(
                f"TrainConfig.augment must be one of {AUGMENT_MODES}, got {self.augment!r}"
            )
        if self.loss not in ("mse", "l1"):
            raise ValueError(f"TrainConfig.loss must be 'mse' or 'l1', got {self.loss!r}")
        if self.seed < 0:
            raise ValueError(f"TrainConfig.seed must be >= 0 (numpy's seeds are), got {self.seed}")
        for name in ("batch_size", "rollout_steps", "eval_every", "window", "val_horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1")
        if not 0 <= self.loss_from < self.window:
            raise ValueError("TrainConfig.loss_from must be in [0, window)")
        if self.init.startswith("release:") and self.arch != "release":
            raise ValueError("TrainConfig.init: release weights need arch='release'")
        steps_only = self.budget_min == math.inf and self.max_steps  # ends on max_steps
        if not (self.budget_min > 0 and (math.isfinite(self.budget_min) or steps_only)):
            raise ValueError(
                "TrainConfig.budget_min must be > 0 and finite (inf only with max_steps),"
                f" got {self.budget_min}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(
                f"TrainConfig.max_steps must be >= 1 (or unset: the budget alone), got "
                f"{self.max_steps}"
            )
        if not (np.isfinite(self.belief_noise_m) and 0.0 <= self.belief_noise_m < 0.05):
            raise ValueError(
                "TrainConfig.belief_noise_m must be in [0, 0.05) metres, "
                f"got {self.belief_noise_m!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], saved: bool = True) -> TrainConfig:
        """A config from a dict: ``saved`` (a checkpoint's config) fills fields added
        since with what older runs did (``_LEGACY_DEFAULTS``); otherwise (a new run's
        settings) missing fields take the dataclass defaults, every value is converted
        to its field's declared type (``brdpn.configio.coerce_fields``: text such as
        "false" or ".001" as from the command line, or JSON values), ``overrides`` to
        the net config's field types, and the net config they give is built once, so
        that a bad override is refused here rather than when training starts.

        Raises:
            ValueError: one line naming the unknown field or the ill-typed or invalid value.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {sorted(unknown)}")
        if saved:
            # fields added later, with the value that runs saved before them actually used
            d = {**_LEGACY_DEFAULTS, **d}
            if d.get("max_steps") == 0:  # runs before session 15: 0 meant no limit
                d["max_steps"] = None
            return cls(**d)
        d = coerce_fields(cls, d)
        net = d.get("net", cls.net)
        if "overrides" in d and net in NETS:
            net_cls = PhysicsConfig if net == "physics" else BeliefConfig
            d["overrides"] = coerce_fields(net_cls, d["overrides"], "overrides")
        tc = cls(**d)
        net_config(tc, None)  # ValueError: overrides that make no valid net config
        return tc


_LEGACY_DEFAULTS: dict[str, Any] = {"augment": "none"}


# ---------------------------------------------------------------------- construction
def fit_scaler(data: TrajectorySet) -> Scaler:
    """The release's scaler recipe on our data: 1/std of positions, 1/std of the hand's
    non-zero per-frame displacement components, diameters x6."""
    mask = np.arange(data.pos.shape[2])[None, :] < data.counts[:, None]  # (M, N)
    pos = data.pos.transpose(0, 2, 1, 3)[mask]  # (objects, T, 2)
    hd = np.diff(data.hand, axis=1).reshape(-1)
    hd = hd[np.abs(hd) > 1e-9]
    if hd.size == 0:
        raise ValueError("data: the hand never moves; cannot fit the velocity scaler")
    return Scaler(diameter=6.0, position=float(1.0 / pos.std()), velocity=float(1.0 / hd.std()))


def net_config(tc: TrainConfig, scaler: Scaler | None) -> PhysicsConfig | BeliefConfig:
    """The architecture for a training run (``arch`` + ``overrides``)."""
    if tc.net == "physics":
        base = (session_physics_config if tc.arch == "session" else release_physics_config)(
            tc.joints, scaler
        )
    else:
        base = (session_belief_config if tc.arch == "session" else release_belief_config)(
            tc.joints, scaler
        )
    if not tc.overrides:
        return base
    return config_from_dict(type(base), {**config_to_dict(base), **tc.overrides})


def build_net(config: PhysicsConfig | BeliefConfig) -> PhysicsNet | BeliefNet:
    return PhysicsNet(config) if isinstance(config, PhysicsConfig) else BeliefNet(config)


def _t(
    x: np.ndarray, dtype: torch.dtype = torch.float32, device: torch.device | None = None
) -> torch.Tensor:
    return torch.tensor(x, dtype=dtype, device=device)


def _device(net: nn.Module) -> torch.device:
    return next(net.parameters()).device


def _keep_columns(n_classes: int, extra: bool, with_relations: bool) -> torch.Tensor:
    """Columns left unstandardised: one-hot relations and is_hand flags."""
    names = [f"rel{c}" for c in range(n_classes if with_relations else 0)]
    names += list(EDGE_FIELDS) + (list(EDGE_EXTRA_FIELDS) if extra else [])
    return torch.tensor([n.startswith("rel") or n.endswith("is_hand") for n in names])


@torch.no_grad()
def fit_physics_norms(net: PhysicsNet, data: TrajectorySet, rng: np.random.Generator) -> None:
    """Set the physics net's input and target standardisation from training samples."""
    dev = _device(net)
    t = partial(_t, device=dev)
    c = net.config
    objs, edges, targets = [], [], []
    for _ in range(8):
        b = physics_batch(data, rng, 64, 1, c.n_classes)
        graph, nodes = prepare_nodes(
            t(b.pos0), t(b.disp0), t(b.hand), t(b.diameters), t(b.hand_diameter),
            t(b.relations), t(b.counts, torch.long),
        )  # fmt: skip
        obj_in, edge_in, _, _ = physics_features(
            net, graph, nodes["diameter"], nodes["is_hand"], nodes["pos"], nodes["disp"],
            nodes["rel"],
        )  # fmt: skip
        objs.append(obj_in[~nodes["is_hand"].bool()])
        edges.append(edge_in)
        valid = np.arange(b.pos0.shape[1])[None] < b.counts[:, None]  # (S, N)
        targets.append(t((b.target[:, 0] - b.pos0)[valid]) * c.scaler.velocity)
    keep_obj = torch.tensor([f == "is_hand" for f in OBJECT_FIELDS], device=dev)
    net.object_norm.fit(torch.cat(objs), keep=keep_obj)
    net.edge_norm.fit(torch.cat(edges), keep=_keep_columns(c.n_classes, c.edge_extra, True).to(dev))
    net.target_norm.fit(torch.cat(targets), isotropic=True)


@torch.no_grad()
def fit_belief_norms(net: BeliefNet, data: TrajectorySet, rng: np.random.Generator) -> None:
    """Set the belief net's input standardisation from training windows."""
    dev = _device(net)
    t = partial(_t, device=dev)
    c = net.config
    b = belief_batch(data, rng, 64, 4)
    obj_in, edge_in, _, big, _ = belief_features(
        net, t(b.pos), t(b.hand), t(b.diameters), t(b.hand_diameter), t(b.counts, torch.long)
    )
    objects = big.node_object >= 0
    net.object_norm.fit(
        obj_in[objects], keep=torch.tensor([f == "is_hand" for f in OBJECT_FIELDS], device=dev)
    )
    net.edge_norm.fit(edge_in, keep=_keep_columns(0, c.edge_extra, False).to(dev))


# ---------------------------------------------------------------------- losses
def _noisy(
    b: PhysicsBatch, tc: TrainConfig, rng: np.random.Generator, pos_std: float, disp_std: float
) -> tuple[np.ndarray, np.ndarray]:
    """Input noise on object positions and previous displacements (see ``TrainConfig``)."""
    if tc.noise == "none":
        return b.pos0, b.disp0
    if tc.noise == "consistent":
        eps = rng.normal(0.0, tc.noise_pos_m, b.pos0.shape)
        return b.pos0 + eps, b.disp0 + eps

    def perturb(x: np.ndarray, std: float) -> np.ndarray:
        hit = rng.random(x.shape) < tc.noise_prob
        return x + hit * rng.normal(0.0, tc.noise_scale * std, x.shape)

    return perturb(b.pos0, pos_std), perturb(b.disp0, disp_std)


def physics_loss(
    net: PhysicsNet,
    b: PhysicsBatch,
    tc: TrainConfig,
    rng: np.random.Generator,
    stds: tuple[float, float],
) -> torch.Tensor:
    """Loss on standardised per-step displacement errors over an R-step rollout.

    With ``noise_corrected`` the target of step k is measured from the net's own
    (noisy or predicted) position at step k-1, so the net learns to undo drift.
    """
    dev = _device(net)
    t = partial(_t, device=dev)
    pos0, disp0 = _noisy(b, tc, rng, *stds)
    p0 = t(pos0)
    pred = rollout(
        net, p0, t(disp0), t(b.hand), t(b.diameters), t(b.hand_diameter),
        t(b.relations), t(b.counts, torch.long),
    )  # fmt: skip
    true = t(b.target)  # (S, R, N, 2)
    prev_pred = torch.cat([p0[:, None], pred[:, :-1]], 1)
    prev_true = torch.cat([t(b.pos0)[:, None], true[:, :-1]], 1)
    pred_disp = pred - prev_pred
    ref = prev_pred.detach() if tc.noise_corrected else prev_true
    err = (pred_disp - (true - ref)) * net.config.scaler.velocity / net.target_norm.std
    mask = t(np.arange(b.pos0.shape[1])[None] < b.counts[:, None])[:, None, :, None]
    err = err * mask
    per = err.square() if tc.loss == "mse" else err.abs()
    return per.sum() / (mask.sum() * err.shape[1] * 2)


def belief_loss(
    net: BeliefNet, b: BeliefBatch, tc: TrainConfig, class_weights: torch.Tensor | None
) -> torch.Tensor:
    """Cross-entropy over object pairs on window steps >= loss_from."""
    dev = _device(net)
    t = partial(_t, device=dev)
    logits, _, graph = belief_logits(
        net, t(b.pos), t(b.hand), t(b.diameters), t(b.hand_diameter),
        t(b.counts, torch.long),
    )  # fmt: skip
    keep = (graph.pair_i >= 0) & (graph.pair_j >= 0)
    joint_type = torch.tensor(b.joint_type, device=dev)
    labels = joint_type[graph.pair_scene, graph.pair_i, graph.pair_j][keep]
    lg = logits[keep][:, tc.loss_from :]  # (P', W', C)
    lab = labels[:, None].expand(-1, lg.shape[1])
    return nn.functional.cross_entropy(
        lg.reshape(-1, lg.shape[-1]), lab.reshape(-1), weight=class_weights
    )


# ---------------------------------------------------------------------- validation
@torch.no_grad()
def evaluate_physics(
    net: PhysicsNet, val: TrajectorySet, horizon: int, max_traj: int, chunk: int = 16
) -> dict[str, float]:
    """Long rollouts from frame 1 with the true joints: error of object positions in cm.

    Returns mean Euclidean error, RMSE, the error at the last frame, and the error of
    predicting that nothing moves (``static_cm``, the reference any useful model beats).
    """
    dev = _device(net)
    t = partial(_t, device=dev)
    net.eval()
    idx = np.arange(min(len(val), max_traj))
    H = int(min(horizon, val.lengths[idx].min() - 2))
    sq, eu, last, n, static = 0.0, 0.0, 0.0, 0, 0.0
    for s in range(0, len(idx), chunk):
        m = idx[s : s + chunk]
        counts = val.counts[m]
        rel = t(val.joint_one_hot(m, net.config.n_classes))
        pred = rollout(
            net, t(val.pos[m, 1]), t(val.pos[m, 1] - val.pos[m, 0]), t(val.hand[m, 1 : H + 2]),
            t(val.diameters[m]), t(val.hand_diameter[m]), rel, t(counts, torch.long),
        ).double().cpu().numpy()  # fmt: skip
        true = val.pos[m, 2 : H + 2]
        mask = (np.arange(val.max_objects)[None] < counts[:, None])[:, None, :]
        d = np.linalg.norm(pred - true, axis=-1) * 100.0  # (S, H, N) cm
        eu += float((d * mask).sum())
        moved = np.linalg.norm(true - val.pos[m, 1][:, None], axis=-1) * 100.0
        static += float((moved * mask).sum())
        sq += float((d**2 * mask).sum())
        last += float((d[:, -1] * mask[:, 0]).sum())
        n += int(mask.sum())  # objects in this chunk
    return {
        "rollout_cm": eu / (n * H),
        "rollout_rmse_cm": math.sqrt(sq / (n * H)),
        "rollout_final_cm": last / n,
        "static_cm": static / (n * H),
        "horizon": float(H),
    }


@torch.no_grad()
def belief_trajectory_probs(
    net: BeliefNet, val: TrajectorySet, idx: np.ndarray, chunk_t: int = 60
) -> tuple[torch.Tensor, Any]:
    """Causal belief over whole trajectories (all start at frame 0), in time chunks.

    Shapes:
        -> probs (P, L-1, C) for the pairs of ``graph`` (one frame of the batch), graph
    """
    dev = _device(net)
    t = partial(_t, device=dev)
    L = int(val.lengths[idx].min())
    state = None
    out = []
    graph = None
    for t0 in range(0, L - 1, chunk_t):
        t1 = min(L - 1, t0 + chunk_t)
        logits, state, graph = belief_logits(
            net, t(val.pos[idx, t0 : t1 + 1]), t(val.hand[idx, t0 : t1 + 1]),
            t(val.diameters[idx]), t(val.hand_diameter[idx]), t(val.counts[idx], torch.long),
            state,
        )  # fmt: skip
        out.append(torch.softmax(logits, -1))
    return torch.cat(out, 1), graph


@torch.no_grad()
def evaluate_belief(
    net: BeliefNet,
    val: TrajectorySet,
    max_traj: int,
    chunk: int = 8,
    class_scale: np.ndarray | None = None,
) -> dict[str, float]:
    """Accuracy of the causal belief (argmax of the symmetrised probabilities).

    ``class_scale`` (C,) multiplies the probabilities before they are renormalised and
    read (`brdpn.api.BRDPN.prior_correction`'s factor; None: as the net gives them).
    ``nll_mean``: the mean negative log-likelihood (nats, probabilities floored at 1e-6)
    of the true class over object pairs and frames, a calibration figure.

    ``acc_mean``: object pairs, averaged over all frames; ``acc_final``: at the last
    frame; ``acc_jointed_mean`` / ``acc_unjointed_mean``: jointed / unjointed pairs only,
    ``acc_balanced_mean`` their mean; ``acc_paper_final``: all ordered
    pairs with the hand included (the paper's measure), at the last frame; the hand's
    pairs are known to be unjointed (the API never asks about them) and count as correct.
    """
    dev = _device(net)
    net.eval()
    idx_all = np.arange(min(len(val), max_traj))
    hit = tot = hit_j = tot_j = hit_f = tot_f = hit_p = tot_p = 0.0
    hit0 = tot0 = nll = 0.0
    scale = None if class_scale is None else torch.as_tensor(class_scale, dtype=torch.float32)
    for s in range(0, len(idx_all), chunk):
        idx = idx_all[s : s + chunk]
        probs, graph = belief_trajectory_probs(net, val, idx)
        probs = 0.5 * (probs + probs[reverse_pairs(graph)])
        if scale is not None:
            probs = probs * scale.to(probs.device)[: probs.shape[-1]]
            probs = probs / probs.sum(-1, keepdim=True)
        pred = probs.argmax(-1)  # (P, W)
        obj = (graph.pair_i >= 0) & (graph.pair_j >= 0)
        lab = torch.zeros_like(graph.pair_i)
        lab[obj] = torch.tensor(val.joint_type[idx], device=dev)[
            graph.pair_scene[obj], graph.pair_i[obj], graph.pair_j[obj]
        ]
        ok = (pred == lab[:, None]).double()
        p_true = probs.gather(-1, lab[:, None, None].expand(-1, probs.shape[1], 1))[..., 0]
        nll -= float(torch.log(p_true[obj].clamp_min(1e-6)).double().sum())
        hit += float(ok[obj].sum())
        tot += float(ok[obj].numel())
        j = obj & (lab > 0)
        hit_j += float(ok[j].sum())
        tot_j += float(ok[j].numel())
        hit_f += float(ok[obj, -1].sum())
        tot_f += float(obj.sum())
        hit0 += float(ok[obj, 0].sum())
        tot0 += float(obj.sum())
        hit_p += float(ok[obj, -1].sum()) + float((~obj).sum())  # hand pairs: known "none"
        tot_p += float(ok.shape[0])
    return {
        "acc_mean": hit / tot,
        "acc_final": hit_f / tot_f,
        "acc_first": hit0 / tot0,
        "acc_jointed_mean": hit_j / max(tot_j, 1.0),
        "acc_unjointed_mean": (hit - hit_j) / max(tot - tot_j, 1.0),
        "acc_balanced_mean": 0.5
        * (hit_j / max(tot_j, 1.0) + (hit - hit_j) / max(tot - tot_j, 1.0)),
        "acc_paper_final": hit_p / tot_p,
        "nll_mean": nll / tot,
    }


# ---------------------------------------------------------------------- loop
def _selection(tc: TrainConfig, metrics: dict[str, float]) -> float:
    """Lower is better."""
    return metrics["rollout_cm"] if tc.net == "physics" else -metrics["acc_mean"]


def _save_run(
    stem: Path,
    net: nn.Module,
    tc: TrainConfig,
    extra_meta: dict[str, Any],
    opt: torch.optim.Optimizer | None = None,
    extra_tensors: dict[str, torch.Tensor] | None = None,
) -> None:
    tensors = checkpoint.prefixed("net", net.state_dict())
    meta: dict[str, Any] = {
        "kind": tc.net,
        "train_config": tc.to_dict(),
        "net_config": net.config.to_dict(),
        **extra_meta,
    }
    if opt is not None:
        t, rest = checkpoint.optimizer_to_flat(opt)
        tensors.update(t)
        meta["optimizer"] = rest
    tensors.update(extra_tensors or {})
    checkpoint.save(stem, tensors, meta)


def load_trained_net(stem: str | os.PathLike) -> tuple[PhysicsNet | BeliefNet, dict[str, Any]]:
    """A net saved by ``train`` (``best`` or ``last``) and its metadata."""
    tensors, meta = checkpoint.load(stem)
    if meta.get("kind") not in NETS:
        raise ValueError(f"{stem}: not a training checkpoint (kind={meta.get('kind')!r})")
    cls = PhysicsConfig if meta["kind"] == "physics" else BeliefConfig
    net = build_net(config_from_dict(cls, meta["net_config"]))
    net.load_state_dict(checkpoint.unprefixed("net", tensors))
    return net, meta


def average_checkpoints(
    stems: list[str | os.PathLike], out: str | os.PathLike
) -> tuple[PhysicsNet | BeliefNet, dict[str, Any]]:
    """Write the parameter average of training checkpoints of one net (Polyak / SWA-style
    averaging of checkpoints from one training trajectory) as a checkpoint ``out``.

    The checkpoints must be of the same kind and net configuration; buffers (input
    standardisation) must agree. The metadata of the first is kept, with
    ``averaged_from`` listing the stems.

    Raises:
        ValueError: if ``stems`` is empty or the checkpoints do not match.
    """
    if not stems:
        raise ValueError("stems: give at least one checkpoint to average")
    loaded = [load_trained_net(s) for s in stems]
    net, meta = loaded[0]
    for (other, m), stem in zip(loaded[1:], stems[1:], strict=True):
        if m["kind"] != meta["kind"] or m["net_config"] != meta["net_config"]:
            raise ValueError(f"stems: {stem} is not the same net as {stems[0]}")
        for (name, a), b in zip(net.named_buffers(), other.buffers(), strict=True):
            if not torch.equal(a, b):
                raise ValueError(f"stems: {stem} has a different buffer {name!r}")
    with torch.no_grad():
        params = [dict(n.named_parameters()) for n, _ in loaded]
        for name, p in net.named_parameters():
            p.copy_(sum(d[name].double() for d in params).div(len(params)).to(p.dtype))
    tc = TrainConfig.from_dict(meta["train_config"])
    extra = {k: meta[k] for k in ("recipe", "metrics", "step") if k in meta}
    extra["averaged_from"] = [str(s) for s in stems]
    _save_run(Path(out), net, tc, extra)
    return net, {"kind": meta["kind"], **extra}


def initial_net(tc: TrainConfig) -> PhysicsNet | BeliefNet:
    """The net a run with ``tc.init`` starts from (see ``TrainConfig.init``)."""
    if tc.init.startswith("release:"):
        from brdpn.keras_import import import_belief, import_physics, read_scaler

        root = Path(tc.init.split(":", 1)[1])
        scaler = read_scaler(root / "scalers.json", tc.joints)
        if tc.net == "physics":
            return import_physics(root / f"PN_{tc.joints}.hdf5", scaler, tc.joints)
        return import_belief(root / f"TPN_{tc.joints}.hdf5", scaler, tc.joints)
    net, meta = load_trained_net(tc.init)
    if meta["kind"] != tc.net:
        raise ValueError(f"init: {tc.init} is a {meta['kind']} checkpoint, not {tc.net}")
    return net


class ResumeError(ValueError):
    """A ``resume`` that cannot continue the run found in the output directory."""


RESUME_MAY_CHANGE: tuple[str, ...] = ("budget_min", "max_steps")
"""The `TrainConfig` fields a resumed run may set differently from the run it continues
(how much longer to go); any other difference is refused."""


def check_resumable(tc: TrainConfig, saved: dict[str, Any], stem: Path) -> None:
    """Refuse to continue the run saved at ``stem`` (its ``train_config`` JSON) with
    settings other than its own, but `RESUME_MAY_CHANGE`.

    Raises:
        ResumeError: naming the first setting that differs.
    """
    old = TrainConfig.from_dict(saved)
    if (old.net, old.joints, old.arch) != (tc.net, tc.joints, tc.arch):
        raise ResumeError(f"resume: {stem} is a {old.net}/{old.joints}/{old.arch} run")

    def as_saved(v: Any) -> Any:  # as the checkpoint's JSON holds it: tuples are lists
        return json.loads(json.dumps(v))

    changed = [
        f.name for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUME_MAY_CHANGE
        and as_saved(getattr(old, f.name)) != as_saved(getattr(tc, f.name))
    ]  # fmt: skip
    if changed:
        k = changed[0]
        raise ResumeError(
            f"resume: {stem} was trained with {k}={getattr(old, k)!r}, this run asks "
            f"for {getattr(tc, k)!r}; resume with the run's settings (only "
            f"{', '.join(RESUME_MAY_CHANGE)} may change) or start a new --out"
        )


def train(
    tc: TrainConfig,
    train_set: TrajectorySet,
    val_set: TrajectorySet,
    out_dir: str | os.PathLike,
    resume: bool = False,
    data_recipe: dict[str, Any] | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> dict[str, Any]:
    """Train one net within ``tc.budget_min`` minutes; returns the best validation figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    rng = np.random.default_rng(tc.seed)
    torch.manual_seed(tc.seed)
    last_stem = out / "last"
    history: list[dict[str, Any]] = []
    step, best_score, best_metrics = 0, math.inf, {}
    if resume and checkpoint.meta_path(last_stem).is_file():
        tensors, meta = checkpoint.load(last_stem)
        check_resumable(tc, meta["train_config"], last_stem)
        cfg_cls = PhysicsConfig if tc.net == "physics" else BeliefConfig
        net = build_net(config_from_dict(cfg_cls, meta["net_config"]))
        net.load_state_dict(checkpoint.unprefixed("net", tensors))
        net.to(device)
        opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        checkpoint.optimizer_from_flat(opt, tensors, meta["optimizer"])
        rng.bit_generator.state = meta["numpy_rng"]
        torch.set_rng_state(tensors["rng.torch"])
        step, history = int(meta["step"]), list(meta["history"])
        best_score, best_metrics = float(meta["best_score"]), dict(meta["best_metrics"])
        sched_state = meta["scheduler"]
        log.info("resumed %s at step %d (best %.4f)", last_stem, step, best_score)
    elif tc.init:
        net = initial_net(tc).to(device)
        opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        sched_state = None
        log.info("initialised from %s", tc.init)
    else:
        scaler = fit_scaler(train_set) if tc.data_scaler else None
        net = build_net(net_config(tc, scaler))
        if net.config.standardise:
            (fit_physics_norms if tc.net == "physics" else fit_belief_norms)(net, train_set, rng)
        net.to(device)
        opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        sched_state = None
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=tc.lr_factor, patience=tc.lr_patience, min_lr=tc.min_lr
    )
    if sched_state is not None:
        sched.load_state_dict(sched_state)
    n_classes = net.config.n_classes
    class_prior = train_set.class_frequencies(n_classes)
    class_weights = None
    if tc.net == "belief" and tc.class_weighting:
        w = 1.0 / np.sqrt(np.maximum(class_prior, 1e-3))
        class_weights = torch.tensor(w / w.mean(), dtype=torch.float32, device=device)
    mask = np.arange(train_set.max_objects)[None] < train_set.counts[:, None]
    pos_std = float(train_set.pos.transpose(0, 2, 1, 3)[mask].std())
    disp_std = float(np.diff(train_set.pos, axis=1).transpose(0, 2, 1, 3)[mask].std())
    recipe = {
        "data": data_recipe or {},
        "n_train": len(train_set),
        "n_val": len(val_set),
        "class_prior": class_prior.tolist(),
    }
    n_params = sum(p.numel() for p in net.parameters())
    log.info(
        "training %s/%s: %d parameters, budget %.1f min", tc.net, tc.joints, n_params, tc.budget_min
    )
    budget_s = tc.budget_min * 60.0
    bar = tqdm(
        total=tc.max_steps, initial=step, desc=f"{tc.net}-{tc.joints}", disable=not progress,
        mininterval=10.0, dynamic_ncols=True,
    )  # fmt: skip
    samples_seen, t_train = 0, 0.0
    running = None

    def evaluate_and_save(final: bool) -> None:
        """Validate, keep the best, save ``last``. A final evaluation between the
        ``eval_every`` grid points (a budget stop) still validates and may save ``best``
        (and the best score ``last`` carries, so ``best`` and ``last`` agree), but saves
        ``last`` with the LR scheduler and the history as they were before it: those are
        what steer the training, so a resumed run trains exactly as an uninterrupted one."""
        nonlocal best_score, best_metrics
        off_grid = final and step % tc.eval_every != 0
        kept = (sched.state_dict(), list(history))
        if tc.net == "physics":
            metrics = evaluate_physics(net, val_set, tc.val_horizon, tc.val_max_traj)
        else:
            metrics = evaluate_belief(net, val_set, tc.val_max_traj)
        score = _selection(tc, metrics)
        if not off_grid:
            sched.step(score)
        entry = {
            "step": step,
            "elapsed_s": round(time.monotonic() - t_start, 1),
            "train_loss": running,
            "lr": opt.param_groups[0]["lr"],
            "samples_per_s": samples_seen / t_train if t_train > 0 else None,
            **metrics,
        }
        history.append(entry)
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        improved = score < best_score
        if improved:
            best_score, best_metrics = score, {**metrics, "step": step}
            _save_run(
                out / "best", net, tc, {"recipe": recipe, "metrics": best_metrics, "step": step}
            )
        sched_state, hist = kept if off_grid else (sched.state_dict(), history)
        _save_run(
            last_stem, net, tc,
            {
                "recipe": recipe, "step": step, "history": hist, "best_score": best_score,
                "best_metrics": best_metrics, "scheduler": sched_state,
                "numpy_rng": rng.bit_generator.state,
            },
            opt, {"rng.torch": torch.get_rng_state()},
        )  # fmt: skip
        bar.set_postfix(loss=f"{running:.4g}" if running else None, **{
            k: f"{v:.4g}" for k, v in metrics.items() if k in ("rollout_cm", "acc_mean")
        })  # fmt: skip
        log.info("step %d %s%s", step, json.dumps(metrics), " (best)" if improved else "")

    while True:
        if time.monotonic() - t_start >= budget_s or (tc.max_steps and step >= tc.max_steps):
            break
        net.train()
        t0 = time.perf_counter()
        if tc.net == "physics":
            b = physics_batch(train_set, rng, tc.batch_size, tc.rollout_steps, n_classes)
            b = augment_physics(b, tc.augment, rng)
            loss = physics_loss(net, b, tc, rng, (pos_std, disp_std))
        else:
            bb = belief_batch(train_set, rng, tc.batch_size, tc.window, tc.start0_prob)
            bb = augment_belief(bb, tc.augment, rng)
            bb = noisy_belief(bb, tc.belief_noise_m, rng)
            loss = belief_loss(net, bb, tc, class_weights)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tc.grad_clip > 0:
            nn.utils.clip_grad_norm_(net.parameters(), tc.grad_clip)
        opt.step()
        t_train += time.perf_counter() - t0
        samples_seen += tc.batch_size
        step += 1
        v = float(loss.detach())
        running = v if running is None else 0.98 * running + 0.02 * v
        bar.update(1)
        if step % tc.eval_every == 0:
            evaluate_and_save(final=False)
    if not history or history[-1]["step"] != step:
        evaluate_and_save(final=True)
    bar.close()
    return {"best": best_metrics, "steps": step, "samples_per_s": samples_seen / max(t_train, 1e-9)}
