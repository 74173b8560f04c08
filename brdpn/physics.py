"""Physics predictor: a propagation network that predicts every node's next displacement.

Encode, then propagate L times with shared weights, then decode (Li et al. 2019; the
BRDPN release):

    c_r = relu(f_R^enc(edge_in)),  c_o = relu(f_O^enc(object_in))          (dropout)
    p^0 = 0
    e^l_k = f_R([c_r_k, p^{l-1}_{s(k)}, p^{l-1}_{r(k)}])                    (E, effect)
    a^l_i = tanh(sum_{k: r(k) = i} e^l_k)                                  (index_add_)
    o^l_i = f_O([c_o_i, a^l_i, p^{l-1}_i]);  p^l_i = tanh(o^l_i[2:] + p^{l-1}_i)
    output = o^L[:, :2]                     (scaled next displacement, see brdpn.features)

The first layer of f_R is applied block-wise (``c_r W_c`` once, ``p W_s`` and ``p W_r``
per node, then gathered), which is the same function at a fraction of the cost.

Shapes: V nodes, E edges (only the active ones), L propagation steps.
"""

from __future__ import annotations

import functools
import logging
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import nn

from brdpn.configio import config_from_dict, config_to_dict
from brdpn.features import (
    EDGE_EXTRA_FIELDS,
    EDGE_FIELDS,
    OBJECT_FIELDS,
    Scaler,
    n_edge_features,
)
from brdpn.nets import MLP, InputNorm

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PhysicsConfig:
    """Architecture of the physics predictor (defaults: the release's sizes).

    Attributes:
        n_classes: joint classes on the edge input (4 mixed, 2 fixed: none/fixed).
        relation_encoder: f_R^enc layer sizes.
        object_encoder: f_O^enc layer sizes.
        relation_propagator: f_R layer sizes; the last one is the effect size.
        object_hidden: f_O hidden layer sizes (its output is 2 + state_size).
        state_size: size of the propagated object state p.
        steps: propagation steps L.
        dropout: dropout on the encodings during training.
        layernorm: LayerNorm on encoder and propagator outputs.
        edge_extra: add centre distance and surface gap to the edge input.
        standardise: zero-mean/unit-variance inputs and targets (statistics from data).
        cutoff: edge gating distance in metres.
        scaler: multiply-only feature scaler.
    """

    n_classes: int = 4
    relation_encoder: tuple[int, ...] = (150, 150, 150, 150)
    object_encoder: tuple[int, ...] = (100, 100)
    relation_propagator: tuple[int, ...] = (150, 150, 100)
    object_hidden: tuple[int, ...] = (100,)
    state_size: int = 100
    steps: int = 5
    dropout: float = 0.1
    layernorm: bool = False
    edge_extra: bool = False
    standardise: bool = False
    cutoff: float = 0.35
    scaler: Scaler = field(default_factory=Scaler)

    def __post_init__(self) -> None:
        if self.n_classes not in (2, 4):
            raise ValueError(f"PhysicsConfig.n_classes must be 2 or 4, got {self.n_classes}")
        if self.steps < 1:
            raise ValueError(f"PhysicsConfig.steps must be >= 1, got {self.steps}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PhysicsConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.cutoff <= 0:
            raise ValueError(f"PhysicsConfig.cutoff must be positive, got {self.cutoff}")

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PhysicsConfig:
        return config_from_dict(cls, d)


class PhysicsNet(nn.Module):
    """Propagation network over an edge index list (see the module docstring)."""

    def __init__(self, config: PhysicsConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        n_edge = n_edge_features(c.n_classes, c.edge_extra)
        self.edge_norm = InputNorm(n_edge)
        self.object_norm = InputNorm(len(OBJECT_FIELDS))
        self.target_norm = InputNorm(2)  # stores target mean/std; used as out * std + mean
        self.relation_encoder = MLP(n_edge, c.relation_encoder, c.layernorm)
        self.object_encoder = MLP(len(OBJECT_FIELDS), c.object_encoder, c.layernorm)
        self._rel_widths = (c.relation_encoder[-1], c.state_size, c.state_size)
        self.relation_propagator = MLP(sum(self._rel_widths), c.relation_propagator, c.layernorm)
        effect = c.relation_propagator[-1]
        self.object_propagator = MLP(
            c.object_encoder[-1] + effect + c.state_size, (*c.object_hidden, 2 + c.state_size)
        )
        self.dropout = nn.Dropout(c.dropout)

    def forward(
        self,
        object_in: torch.Tensor,
        edge_in: torch.Tensor,
        senders: torch.Tensor,
        receivers: torch.Tensor,
    ) -> torch.Tensor:
        """Predict every node's scaled next displacement (standardised if configured).

        Shapes:
            object_in (V, 4), edge_in (E, C + 8 [+ 2]), senders (E,), receivers (E,) -> (V, 2)
        """
        c = self.config
        V = object_in.shape[0]
        c_r = self.dropout(torch.relu(self.relation_encoder(self.edge_norm(edge_in))))
        c_o = self.dropout(torch.relu(self.object_encoder(self.object_norm(object_in))))
        w_c, w_s, w_r = self.relation_propagator.split_first(self._rel_widths)
        base = c_r @ w_c.T + self.relation_propagator.layers[0].bias  # (E, H), once
        p = object_in.new_zeros(V, c.state_size)
        out = object_in.new_zeros(V, 2 + c.state_size)
        for _ in range(c.steps):
            ps, pr = p @ w_s.T, p @ w_r.T  # (V, H) per node, then gathered per edge
            first = torch.add(base, ps.index_select(0, senders)).add_(pr.index_select(0, receivers))
            e = self.relation_propagator(None, first=first)
            agg = torch.tanh(e.new_zeros(V, e.shape[1]).index_add_(0, receivers, e))
            out = self.object_propagator(torch.cat([c_o, agg, p], dim=-1))
            p = torch.tanh(out[:, 2:] + p)
        return out[:, :2]

    @torch.no_grad()
    def fast(self) -> FastPhysics:
        """The eval-mode function with input scaling folded into the weights (a snapshot).

        See `FastPhysics`; dropout is not applied (use it only in eval mode).
        """
        c = self.config
        sc = c.scaler
        fields = [f"rel{k}" for k in range(c.n_classes)] + list(EDGE_FIELDS)
        if c.edge_extra:
            fields += list(EDGE_EXTRA_FIELDS)
        col = {f: i for i, f in enumerate(fields)}
        # standardisation folded: W (x - m) / s + b = (W / s) x + (b - (W / s) m)
        l0 = self.relation_encoder.layers[0]
        w = l0.weight / self.edge_norm.std
        b = l0.bias - w @ self.edge_norm.mean
        scale = {"dx": sc.position, "dy": sc.position, "dvx": sc.velocity, "dvy": sc.velocity}
        scale |= {"r_diameter": sc.diameter, "s_diameter": sc.diameter}
        scaled = {f: w[:, col[f]] * scale.get(f, 1.0) for f in fields if f != "gap"}
        if c.edge_extra:  # gap = distance - (r_d + s_d) / 2, all scaled by position
            g = w[:, col["gap"]] * sc.position
            scaled["distance"] = w[:, col["distance"]] * sc.position + g
            scaled["r_diameter"] = scaled["r_diameter"] - 0.5 * g
            scaled["s_diameter"] = scaled["s_diameter"] - 0.5 * g
        order = [f"rel{k}" for k in range(c.n_classes)] + list(FAST_EDGE_STATIC)
        order += list(FAST_EDGE_DYNAMIC) + (["distance"] if c.edge_extra else [])
        edge_in = _Dense(torch.stack([scaled[f] for f in order], 1).t().contiguous(), b.clone())
        o0 = self.object_encoder.layers[0]
        wo = o0.weight / self.object_norm.std
        bo = o0.bias - wo @ self.object_norm.mean
        ocol = {f: i for i, f in enumerate(OBJECT_FIELDS)}
        obj_disp = torch.stack([wo[:, ocol["vx"]], wo[:, ocol["vy"]]], 1) * sc.velocity
        obj_static = torch.stack([wo[:, ocol["diameter"]] * sc.diameter, wo[:, ocol["is_hand"]]], 1)
        w_c, w_s, w_r = self.relation_propagator.split_first(self._rel_widths)
        p0 = self.relation_propagator.layers[0]
        op = self.object_propagator.layers
        wo_c, wo_a, wo_p = torch.split(
            op[0].weight, [c.object_encoder[-1], c.relation_propagator[-1], c.state_size], dim=1
        )
        last = op[-1]
        # output: (o * std + mean) / velocity, folded into the last layer's first two rows
        t_std, t_mean = self.target_norm.std, self.target_norm.mean
        w_disp = last.weight[:2] * (t_std / sc.velocity).unsqueeze(1)
        b_disp = (last.bias[:2] * t_std + t_mean) / sc.velocity
        hidden = tuple(_dense(layer) for layer in op[1:-1])
        return FastPhysics(
            edge_in=edge_in,
            edge_layers=tuple(_dense(layer) for layer in self.relation_encoder.layers[1:]),
            edge_norm=_norm_args(self.relation_encoder),
            obj_disp=obj_disp.t().contiguous(),
            obj_static=_Dense(obj_static.t().contiguous(), bo.clone()),
            obj_layers=tuple(_dense(layer) for layer in self.object_encoder.layers[1:]),
            obj_norm=_norm_args(self.object_encoder),
            prop_c=_Dense(w_c.t().contiguous(), p0.bias.detach().clone()),
            prop_layers=tuple(_dense(layer) for layer in self.relation_propagator.layers[1:]),
            prop_norm=_norm_args(self.relation_propagator),
            p_proj=torch.cat([w_s, w_r, wo_p], 0).t().contiguous(),
            widths=(w_s.shape[0], w_r.shape[0], wo_p.shape[0]),
            op_c=_Dense(wo_c.t().contiguous(), op[0].bias.detach().clone()),
            op_a=wo_a.t().contiguous(),
            op_hidden=hidden,
            op_out_state=_Dense(last.weight[2:].t().contiguous(), last.bias[2:].clone()),
            op_out_disp=_Dense(w_disp.t().contiguous(), b_disp.clone()),
            steps=c.steps,
            cutoff=c.cutoff,
            extra=c.edge_extra,
        )

    def denormalise_output(self, out: torch.Tensor) -> torch.Tensor:
        """Standardised output -> scaled displacement (identity without standardisation).

        Shapes:
            (V, 2) -> (V, 2)
        """
        return out * self.target_norm.std + self.target_norm.mean


# ---------------------------------------------------------------------- inference

FAST_EDGE_STATIC: tuple[str, ...] = ("r_diameter", "r_is_hand", "s_diameter", "s_is_hand")
"""`FastPhysics` edge columns after the relation classes that are constant over a rollout."""
FAST_EDGE_DYNAMIC: tuple[str, ...] = ("dx", "dy", "dvx", "dvy")
"""`FastPhysics` edge columns that change every frame (then ``distance`` if edge_extra)."""


@dataclass(frozen=True)
class _Dense:
    """One linear layer as (weight^T, bias) for ``torch.addmm``.

    Shapes: wt (in, out), b (out,)
    """

    wt: torch.Tensor
    b: torch.Tensor

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.b, x, self.wt)


def _dense(layer: nn.Linear) -> _Dense:
    return _Dense(layer.weight.detach().t().contiguous(), layer.bias.detach().clone())


def _norm_args(mlp: MLP) -> tuple[tuple[int, ...], torch.Tensor, torch.Tensor, float] | None:
    n = mlp.norm
    if n is None:
        return None
    return (n.normalized_shape, n.weight.detach().clone(), n.bias.detach().clone(), n.eps)


@dataclass(frozen=True)
class FastPhysics:
    """The physics net's eval-mode function with its input handling folded into its weights.

    Made by `PhysicsNet.fast` from the net's current weights (call it again after changing
    them). The same function as ``PhysicsNet.forward`` followed by ``denormalise_output``
    and ``brdpn.features.displacement_from_output`` (equal to float32 rounding), with fewer
    operations:

    - the input standardisation and the feature scaler are folded into the first layers
      of both encoders, and an edge's input is split into what is constant over a
      rollout (`edge_static`: relation, diameters, is_hand) and what changes (`edge_dynamic`:
      position and velocity differences, centre distance);
    - the gap (distance minus radii) is linear in those, so it is folded away;
    - propagation step 1 starts from p = 0 (its per-node projections are skipped) and the
      last step computes only the two output columns, output scaling folded in;
    - the per-node projections of p (sender, receiver, object propagator) are one matmul.

    Attributes:
        edge_in: first relation-encoder layer over ``[edge_static, edge_dynamic]``.
        edge_layers, edge_norm: the rest of the relation encoder (LayerNorm args or None).
        obj_disp: first object-encoder layer's displacement columns (disp in m/frame).
        obj_static: first object-encoder layer's diameter/is_hand columns, bias included.
        obj_layers, obj_norm: the rest of the object encoder.
        prop_c: first relation-propagator layer, c_r block (bias included).
        prop_layers, prop_norm: the rest of the relation propagator.
        p_proj: (S, 3 H') p -> [sender block, receiver block, object-propagator p block].
        op_c: object propagator's first layer, c_o block (bias included).
        op_a: its agg block (no bias).
        op_hidden: its hidden layers after the first.
        op_out_state: last layer, state columns; op_out_disp: last layer, displacement
            columns (output denormalised to m/frame).
        steps: propagation steps L.
        cutoff: edge gating distance in metres.
        extra: whether edges carry the centre distance (edge_extra).
    """

    edge_in: _Dense
    edge_layers: tuple[_Dense, ...]
    edge_norm: tuple | None
    obj_disp: torch.Tensor
    obj_static: _Dense
    obj_layers: tuple[_Dense, ...]
    obj_norm: tuple | None
    prop_c: _Dense
    prop_layers: tuple[_Dense, ...]
    prop_norm: tuple | None
    p_proj: torch.Tensor
    widths: tuple[int, int, int]
    op_c: _Dense
    op_a: torch.Tensor
    op_hidden: tuple[_Dense, ...]
    op_out_state: _Dense
    op_out_disp: _Dense
    steps: int
    cutoff: float
    extra: bool

    @staticmethod
    def edge_static(
        relations: torch.Tensor,
        diameter: torch.Tensor,
        is_hand: torch.Tensor,
        senders: torch.Tensor,
        receivers: torch.Tensor,
    ) -> torch.Tensor:
        """The rollout-constant edge inputs ``[relation (C), r_d, r_h, s_d, s_h]`` (raw units).

        Shapes:
            relations (P, C), diameter (V,), is_hand (V,), senders (P,), receivers (P,)
            -> (P, C + 4)
        """
        cols = torch.stack(
            [diameter[receivers], is_hand[receivers], diameter[senders], is_hand[senders]], 1
        )
        return torch.cat([relations.to(diameter.dtype), cols.to(diameter.dtype)], 1)

    def object_static(self, diameter: torch.Tensor, is_hand: torch.Tensor) -> torch.Tensor:
        """The object encoder's first-layer pre-activation without the displacement part.

        Shapes:
            diameter (V,), is_hand (V,) -> (V, H_o)
        """
        x = torch.stack([diameter, is_hand.to(diameter.dtype)], 1)
        return self.obj_static(x)

    @functools.cached_property
    def packed(self) -> FastWeights:
        """The same weights as one `FastWeights` value, as the TorchScript code takes them."""
        return FastWeights(
            edge_in_wt=self.edge_in.wt,
            edge_in_b=self.edge_in.b,
            edge=_tail(self.edge_layers, self.edge_norm),
            obj_disp=self.obj_disp,
            obj=_tail(self.obj_layers, self.obj_norm),
            prop_c_wt=self.prop_c.wt,
            prop_c_b=self.prop_c.b,
            prop=_tail(self.prop_layers, self.prop_norm),
            p_proj=self.p_proj,
            op_c_wt=self.op_c.wt,
            op_c_b=self.op_c.b,
            op_a=self.op_a,
            op_hidden=_tail(self.op_hidden, None),
            out_state_wt=self.op_out_state.wt,
            out_state_b=self.op_out_state.b,
            out_disp_wt=self.op_out_disp.wt,
            out_disp_b=self.op_out_disp.b,
            steps=self.steps,
            cut2=self.cutoff * self.cutoff,
            extra=self.extra,
        )

    def __call__(
        self,
        edge_x: torch.Tensor,
        obj_pre: torch.Tensor,
        disp: torch.Tensor,
        senders: torch.Tensor,
        receivers: torch.Tensor,
    ) -> torch.Tensor:
        """Predict every node's next displacement in m/frame (the hand's is meaningless).

        Shapes:
            edge_x (E, C + 4 + 4 [+ 1]) ``[edge_static, dx, dy, dvx, dvy (, distance)]`` in
            metres and m/frame, receiver minus sender; obj_pre (V, H_o) from
            `object_static`; disp (V, 2) m/frame; senders (E,), receivers (E,) -> (V, 2)
        """
        with torch.jit.optimized_execution(False):  # see `SCRIPTED`
            return _compiled()[0](self.packed, edge_x, obj_pre, disp, senders, receivers)

    def roll(
        self,
        traj: torch.Tensor,
        disp: torch.Tensor,
        hand_nodes: torch.Tensor,
        hand_step: torch.Tensor,
        edge_x: torch.Tensor,
        n_static: int,
        senders: torch.Tensor,
        receivers: torch.Tensor,
        obj_pre: torch.Tensor,
    ) -> None:
        """Run T frames in place: ``traj[t + 1] = traj[t] + predicted displacement``.

        Every frame: the hand's displacement ``hand_step[t]`` is imposed on its nodes, the
        pair differences of ``[pos, disp]`` are written into the dynamic columns of
        ``edge_x`` (after ``n_static`` static ones; then the centre distance if ``extra``),
        the pairs closer than the cutoff become the edges and the net predicts every node's
        next displacement, which is the next frame's ``disp``. One TorchScript call (no
        Python, no GIL between ops) unless TorchScript is unavailable (`SCRIPTED`).

        Shapes:
            traj (T + 1, V, 2) with traj[0] set (m), disp (V, 2) m/frame (overwritten),
            hand_nodes (B,), hand_step (T, B, 2) m/frame, edge_x (P, n_static + 4 [+ 1]),
            senders (P,), receivers (P,) over all ordered pairs, obj_pre (V, H_o)
        """
        with torch.jit.optimized_execution(False):  # see `SCRIPTED`
            _compiled()[1](
                self.packed, traj, disp, hand_nodes, hand_step, edge_x, n_static, senders,
                receivers, obj_pre,
            )  # fmt: skip


class MlpTail(NamedTuple):
    """An MLP after its first layer: (weight^T, bias) per layer, relu before each, then an
    optional LayerNorm (``norm`` is [] or [weight, bias])."""

    wt: list[torch.Tensor]
    b: list[torch.Tensor]
    norm: list[torch.Tensor]
    eps: float


class FastWeights(NamedTuple):
    """`FastPhysics` as one value for TorchScript (fields as `FastPhysics`; ``cut2`` is
    the squared cutoff)."""

    edge_in_wt: torch.Tensor
    edge_in_b: torch.Tensor
    edge: MlpTail
    obj_disp: torch.Tensor
    obj: MlpTail
    prop_c_wt: torch.Tensor
    prop_c_b: torch.Tensor
    prop: MlpTail
    p_proj: torch.Tensor
    op_c_wt: torch.Tensor
    op_c_b: torch.Tensor
    op_a: torch.Tensor
    op_hidden: MlpTail
    out_state_wt: torch.Tensor
    out_state_b: torch.Tensor
    out_disp_wt: torch.Tensor
    out_disp_b: torch.Tensor
    steps: int
    cut2: float
    extra: bool


def _tail(layers: tuple[_Dense, ...], norm: tuple | None) -> MlpTail:
    if norm is None:
        return MlpTail([d.wt for d in layers], [d.b for d in layers], [], 0.0)
    return MlpTail([d.wt for d in layers], [d.b for d in layers], [norm[1], norm[2]], norm[3])


def _mlp_tail(m: MlpTail, h: torch.Tensor, activated: bool) -> torch.Tensor:
    """Rest of an MLP from its first layer's pre-activation ``h`` (relu in place).

    ``activated``: ``h`` is already relu'd (then a one-layer MLP must not get it).

    Shapes: h (M, sizes[0]) -> (M, sizes[-1])
    """
    for i in range(len(m.wt)):
        if not (activated and i == 0):
            h = torch.relu_(h)
        h = torch.addmm(m.b[i], h, m.wt[i])
    if len(m.norm) == 2:
        h = torch.nn.functional.layer_norm(h, [m.norm[0].shape[0]], m.norm[0], m.norm[1], m.eps)
    return h


def _net(
    w: FastWeights,
    edge_x: torch.Tensor,
    obj_pre: torch.Tensor,
    disp: torch.Tensor,
    senders: torch.Tensor,
    receivers: torch.Tensor,
) -> torch.Tensor:
    """`FastPhysics.__call__` (TorchScript-compatible).

    The f_R input of step l is ``base + p W_s [sender] + p W_r [receiver]``: the rows
    ``[p W_s, p W_r (, p W_o)]`` of every node are one matmul written into one table
    (node i's rows are 3i, 3i + 1, 3i + 2 when the object propagator's p block is as wide
    as f_R's first layer, else 2i, 2i + 1), ``base`` is appended, and each edge's input is
    one ``embedding_bag`` sum of its three rows.

    Shapes: as `FastPhysics.__call__`
    """
    V = disp.shape[0]
    c_r = torch.relu_(_mlp_tail(w.edge, torch.addmm(w.edge_in_b, edge_x, w.edge_in_wt), False))
    c_o = torch.relu_(_mlp_tail(w.obj, torch.addmm(obj_pre, disp, w.obj_disp), False))
    E, H = c_r.shape[0], w.prop_c_b.shape[0]
    fused = w.p_proj.shape[1] == 3 * H
    n = 3 if fused else 2  # table rows per node
    table = torch.empty([n * V + E, H], dtype=c_r.dtype, device=c_r.device)
    base = torch.addmm(w.prop_c_b, c_r, w.prop_c_wt, out=table[n * V :])
    ar = torch.arange(n * V, n * V + E, device=c_r.device)
    bags = torch.stack([ar, senders * n, receivers * n + 1], 1).reshape(-1)
    offsets = torch.arange(0, 3 * E, 3, device=c_r.device)
    co = torch.addmm(w.op_c_b, c_o, w.op_c_wt)  # (V, H_op): f_O's c_o block, once
    has_layers = len(w.prop.wt) > 0
    p = co  # p^0 = 0: its blocks vanish in step 0 (p is first set at its end)
    out = co
    for step in range(w.steps):
        pp = co
        if step == 0:
            first = torch.relu(base) if has_layers else base
        else:
            if fused:
                torch.mm(p, w.p_proj, out=table[: 3 * V].view(V, 3 * H))
                pp = table[: 3 * V].view(V, 3, H)[:, 2]
            else:
                torch.mm(p, w.p_proj[:, : 2 * H], out=table[: 2 * V].view(V, 2 * H))
                pp = torch.mm(p, w.p_proj[:, 2 * H :])
            first = torch.nn.functional.embedding_bag(bags, table, offsets, mode="sum")
        e = _mlp_tail(w.prop, first, step == 0 and has_layers)
        agg = torch.zeros([V, e.shape[1]], dtype=e.dtype, device=e.device)
        agg = torch.tanh_(agg.index_add_(0, receivers, e))
        h = torch.addmm(co, agg, w.op_a)
        if step > 0:
            h.add_(pp)
        for i in range(len(w.op_hidden.wt)):
            h = torch.addmm(w.op_hidden.b[i], torch.relu_(h), w.op_hidden.wt[i])
        h = torch.relu_(h)
        if step == w.steps - 1:
            out = torch.addmm(w.out_disp_b, h, w.out_disp_wt)
        else:
            o = torch.addmm(w.out_state_b, h, w.out_state_wt)
            p = torch.tanh_(o if step == 0 else o.add_(p))
    return out


def _frames(
    w: FastWeights,
    traj: torch.Tensor,
    disp: torch.Tensor,
    hand_nodes: torch.Tensor,
    hand_step: torch.Tensor,
    edge_x: torch.Tensor,
    n_static: int,
    senders: torch.Tensor,
    receivers: torch.Tensor,
    obj_pre: torch.Tensor,
) -> None:
    """`FastPhysics.roll` (TorchScript-compatible). Shapes: as `FastPhysics.roll`"""
    V = traj.shape[1]
    state = torch.empty([V, 4], dtype=traj.dtype, device=traj.device)  # [pos, disp] per node
    dyn = edge_x[:, n_static : n_static + 4]
    for t in range(hand_step.shape[0]):
        disp.index_copy_(0, hand_nodes, hand_step[t])
        state[:, :2] = traj[t]
        state[:, 2:] = disp
        torch.sub(state.index_select(0, receivers), state.index_select(0, senders), out=dyn)
        d2 = dyn[:, 0].square() + dyn[:, 1].square()
        if w.extra:
            torch.sqrt(d2, out=edge_x[:, -1])
        e = torch.nonzero(d2 < w.cut2).squeeze(1)
        pred = _net(w, edge_x.index_select(0, e), obj_pre, disp, senders[e], receivers[e])
        pred.index_copy_(0, hand_nodes, hand_step[t])
        torch.add(traj[t], pred, out=traj[t + 1])
        disp = pred


SCRIPTED: bool = True
"""Run `FastPhysics` through TorchScript (the same operations in the same order, so the
same numbers, without Python between them); False, or TorchScript failing to compile
(logged once), runs the same functions eagerly. The scripted functions run without the
graph executor's optimisation (``torch.jit.optimized_execution(False)``): on CPU it fuses
nothing here, it splits ``addmm`` into ``mm`` + ``add``, and its shape profiling, re-run
as the edge count changes every frame, serialised rollouts on parallel threads (9 rows on
2 threads: 1.0x with it, 1.4x without)."""

_COMPILED: dict[bool, tuple[Callable[..., Any], Callable[..., Any]]] = {}
_COMPILE_LOCK = threading.Lock()


def _compiled() -> tuple[Callable[..., Any], Callable[..., Any]]:
    """(`_net`, `_frames`), TorchScript-compiled once per process when `SCRIPTED`."""
    want = SCRIPTED
    fns = _COMPILED.get(want)
    if fns is not None:
        return fns
    with _COMPILE_LOCK:
        if want not in _COMPILED:
            fns = (_net, _frames)
            if want:
                try:
                    with warnings.catch_warnings():  # torch.jit is deprecated, not removed
                        warnings.simplefilter("ignore", DeprecationWarning)
                        fns = (torch.jit.script(_net), torch.jit.script(_frames))
                except Exception as e:  # no source, or a torch without TorchScript
                    log.warning("TorchScript unavailable (%s); FastPhysics runs eagerly", e)
            _COMPILED[want] = fns
        return _COMPILED[want]
