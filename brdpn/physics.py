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

from dataclasses import dataclass, field

import torch
from torch import nn

from brdpn.configio import config_from_dict, config_to_dict
from brdpn.features import OBJECT_FIELDS, Scaler, n_edge_features
from brdpn.nets import MLP, InputNorm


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

    def denormalise_output(self, out: torch.Tensor) -> torch.Tensor:
        """Standardised output -> scaled displacement (identity without standardisation).

        Shapes:
            (V, 2) -> (V, 2)
        """
        return out * self.target_norm.std + self.target_norm.mean
