"""Belief regulator: a temporal propagation network that infers joint types per object pair.

Per frame t (positions ``pos_t`` and displacements ``pos_{t+1} - pos_t`` of all nodes, hand
included), a propagation network without joint input runs over all ordered pairs; pairs
farther apart than the cutoff exchange no messages (their propagated states are zeroed,
exactly as the release's masked incidence matrices do):

    c_r = relu(f_R^enc(edge_in)),  c_o = relu(f_O^enc(object_in))          (dropout)
    p^0 = 0;  for l = 1..L:  x^l_k = relu(f_R([c_r_k, a_k p^{l-1}_{s(k)}, a_k p^{l-1}_{r(k)}]))
                             p^l_i = relu(f_O([c_o_i, sum_{k: r(k)=i} a_k x^l_k, p^{l-1}_i]))
    (h_k, m_k) = LSTM(x^L_k, (h_k, m_k))     one shared LSTM over time, per ordered pair
    logits_k = W h_k + b                     softmax over the model's joint classes

``a_k`` is 1 for active (gated-in) pairs. With ``symmetric_logits`` the logits of (i, j)
and (j, i) are averaged before the softmax (NRI).

Shapes: T frames, V nodes, P ordered pairs, C joint classes of the model, S LSTM size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from brdpn.configio import config_from_dict, config_to_dict
from brdpn.features import OBJECT_FIELDS, Scaler, n_edge_features
from brdpn.nets import MLP, InputNorm


@dataclass(frozen=True)
class BeliefConfig:
    """Architecture of the belief regulator (defaults: the release's sizes).

    Attributes:
        n_classes: joint classes predicted (4 mixed, 2 fixed: none/fixed).
        relation_encoder, object_encoder: encoder layer sizes.
        relation_propagator: f_R sizes; the last is the LSTM input size.
        object_propagator: f_O sizes; the last is the propagated state size.
        steps: propagation steps L per frame.
        lstm_size: LSTM hidden size S.
        dropout: dropout on the encodings during training.
        layernorm: LayerNorm on encoder and propagator outputs.
        edge_extra: add centre distance and surface gap to the edge input.
        standardise: zero-mean/unit-variance inputs (statistics from data).
        symmetric_logits: average the logits of (i, j) and (j, i).
        cutoff: edge gating distance in metres.
        scaler: multiply-only feature scaler.
    """

    n_classes: int = 4
    relation_encoder: tuple[int, ...] = (150, 150, 150, 150)
    object_encoder: tuple[int, ...] = (100, 100)
    relation_propagator: tuple[int, ...] = (150, 100)
    object_propagator: tuple[int, ...] = (150, 100)
    steps: int = 7
    lstm_size: int = 100
    dropout: float = 0.5
    layernorm: bool = False
    edge_extra: bool = False
    standardise: bool = False
    symmetric_logits: bool = False
    cutoff: float = 0.35
    scaler: Scaler = field(default_factory=Scaler)

    def __post_init__(self) -> None:
        if self.n_classes not in (2, 4):
            raise ValueError(f"BeliefConfig.n_classes must be 2 or 4, got {self.n_classes}")
        if self.steps < 1:
            raise ValueError(f"BeliefConfig.steps must be >= 1, got {self.steps}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"BeliefConfig.dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BeliefConfig:
        return config_from_dict(cls, d)


class BeliefNet(nn.Module):
    """Per-frame propagation network + per-pair LSTM (see the module docstring)."""

    def __init__(self, config: BeliefConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        n_edge = n_edge_features(0, c.edge_extra)
        self.edge_norm = InputNorm(n_edge)
        self.object_norm = InputNorm(len(OBJECT_FIELDS))
        self.relation_encoder = MLP(n_edge, c.relation_encoder, c.layernorm)
        self.object_encoder = MLP(len(OBJECT_FIELDS), c.object_encoder, c.layernorm)
        state = c.object_propagator[-1]
        self._rel_widths = (c.relation_encoder[-1], state, state)
        self.relation_propagator = MLP(sum(self._rel_widths), c.relation_propagator, c.layernorm)
        self.object_propagator = MLP(
            c.object_encoder[-1] + c.relation_propagator[-1] + state, c.object_propagator
        )
        self.lstm = nn.LSTM(c.relation_propagator[-1], c.lstm_size, batch_first=True)
        self.head = nn.Linear(c.lstm_size, c.n_classes)
        self.dropout = nn.Dropout(c.dropout)

    def frame_effects(
        self,
        object_in: torch.Tensor,
        edge_in: torch.Tensor,
        senders: torch.Tensor,
        receivers: torch.Tensor,
        active: torch.Tensor,
    ) -> torch.Tensor:
        """Relation effects of the last propagation step for every pair of every frame.

        Frames are independent here, so any number of frames (or scenes) is one batch:
        nodes and pairs of all frames are flattened into V and P.

        Shapes:
            object_in (V, 4), edge_in (P, 8 [+ 2]), senders (P,), receivers (P,),
            active (P,) bool -> (P, relation_propagator[-1])
        """
        c = self.config
        V = object_in.shape[0]
        a = active.to(object_in.dtype).unsqueeze(-1)
        c_r = self.dropout(torch.relu(self.relation_encoder(self.edge_norm(edge_in))))
        c_o = self.dropout(torch.relu(self.object_encoder(self.object_norm(object_in))))
        w_c, w_s, w_r = self.relation_propagator.split_first(self._rel_widths)
        base = c_r @ w_c.T + self.relation_propagator.layers[0].bias
        p = object_in.new_zeros(V, c.object_propagator[-1])
        x = base
        for step in range(c.steps):
            ps, pr = p @ w_s.T, p @ w_r.T
            msg = torch.add(ps.index_select(0, senders), pr.index_select(0, receivers)).mul_(a)
            x = torch.relu(self.relation_propagator(None, first=base + msg))
            if step == c.steps - 1:
                break  # the last object update does not reach the LSTM
            agg = x.new_zeros(V, x.shape[1]).index_add_(0, receivers, a * x)
            p = torch.relu(self.object_propagator(torch.cat([c_o, agg, p], dim=-1)))
        return x

    def temporal(
        self,
        effects: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """Run the per-pair LSTM over time and return per-frame logits.

        Shapes:
            effects (P, T, F), state ((1, P, S), (1, P, S)) or None
            -> logits (P, T, C), new state ((1, P, S), (1, P, S))
        """
        h, new_state = self.lstm(effects, state)
        return self.head(h), new_state

    @staticmethod
    def symmetrise(logits: torch.Tensor, partner: torch.Tensor) -> torch.Tensor:
        """Average each pair's logits with those of its reverse pair.

        Shapes:
            logits (P, ..., C), partner (P,) index of the reverse pair -> (P, ..., C)
        """
        return 0.5 * (logits + logits[partner])
