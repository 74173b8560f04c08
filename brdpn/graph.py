"""Scene batches as flattened graphs: node index ranges, ordered pairs and distance gating.

A batch of B scenes with variable object counts n_b is flattened into V = sum(n_b + 1)
nodes; scene b owns nodes ``offsets[b] .. offsets[b] + n_b`` and its node ``offsets[b]``
is the hand. ``pairs`` holds every ordered pair (sender, receiver) inside each scene,
hand included: P = sum((n_b + 1) n_b). Distance gating picks the pairs whose centres are
closer than the cutoff (0.35 m in the release) and is re-evaluated every rollout step.

Shapes: B scenes, N objects (padded), V nodes, P ordered pairs, E active edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SceneGraph:
    """Static structure of a flattened scene batch.

    Attributes:
        counts: (B,) objects per scene (hand not counted).
        offsets: (B,) index of each scene's hand node in the flattened node list.
        node_scene: (V,) scene index of every node.
        node_object: (V,) object index inside its scene (-1 for the hand).
        senders: (P,) sender node of every ordered pair.
        receivers: (P,) receiver node of every ordered pair.
        pair_scene: (P,) scene index of every pair.
        pair_i: (P,) sender's object index in its scene (-1 for the hand).
        pair_j: (P,) receiver's object index in its scene (-1 for the hand).
    """

    counts: torch.Tensor
    offsets: torch.Tensor
    node_scene: torch.Tensor
    node_object: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    pair_scene: torch.Tensor
    pair_i: torch.Tensor
    pair_j: torch.Tensor

    @property
    def n_nodes(self) -> int:
        return int(self.node_scene.shape[0])

    @property
    def n_scenes(self) -> int:
        return int(self.counts.shape[0])

    @property
    def hand_nodes(self) -> torch.Tensor:
        """(B,) node index of each scene's hand."""
        return self.offsets

    def object_nodes(self, n_max: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Node index of object (b, i) in a padded (B, n_max) layout, and its validity mask.

        Shapes:
            -> index (B, n_max) long (0 where invalid), mask (B, n_max) bool
        """
        ar = torch.arange(n_max, device=self.counts.device)
        mask = ar.unsqueeze(0) < self.counts.unsqueeze(1)
        index = torch.where(mask, self.offsets.unsqueeze(1) + 1 + ar.unsqueeze(0), 0)
        return index, mask


def build_scene_graph(counts: torch.Tensor) -> SceneGraph:
    """Build the flattened node and ordered-pair index lists for scenes of given sizes.

    Shapes:
        counts (B,) long -> SceneGraph with V = sum(counts + 1), P = sum((counts + 1) counts)
    """
    if counts.dim() != 1 or counts.numel() == 0:
        raise ValueError(f"counts must be a non-empty 1-D tensor, got shape {tuple(counts.shape)}")
    if bool((counts < 1).any()):
        raise ValueError("counts: every scene needs at least one object")
    device = counts.device
    counts = counts.long()
    sizes = counts + 1
    offsets = torch.cumsum(sizes, 0) - sizes
    node_scene = torch.repeat_interleave(torch.arange(len(counts), device=device), sizes)
    node_object = torch.arange(int(sizes.sum()), device=device) - offsets[node_scene] - 1
    # ordered pairs: for each scene, the (s, r) grid without the diagonal, s-major
    per_scene = sizes * (sizes - 1)
    pair_scene = torch.repeat_interleave(torch.arange(len(counts), device=device), per_scene)
    k = (
        torch.arange(int(per_scene.sum()), device=device)
        - (torch.cumsum(per_scene, 0) - per_scene)[pair_scene]
    )
    m = sizes[pair_scene] - 1  # number of receivers per sender
    s_local = torch.div(k, m, rounding_mode="floor")
    r_local = k - s_local * m
    r_local = r_local + (r_local >= s_local).long()  # skip the diagonal
    base = offsets[pair_scene]
    return SceneGraph(
        counts=counts,
        offsets=offsets,
        node_scene=node_scene,
        node_object=node_object,
        senders=base + s_local,
        receivers=base + r_local,
        pair_scene=pair_scene,
        pair_i=s_local - 1,
        pair_j=r_local - 1,
    )


def active_pairs(
    pos: torch.Tensor, senders: torch.Tensor, receivers: torch.Tensor, cutoff: float
) -> torch.Tensor:
    """Mask of the pairs whose centres are closer than ``cutoff`` (metres).

    Shapes:
        pos (V, 2), senders (P,), receivers (P,) -> (P,) bool
    """
    d2 = (pos[receivers] - pos[senders]).square().sum(-1)
    return d2 < cutoff * cutoff


def pair_relations(
    graph: SceneGraph, relations: torch.Tensor, scene_of_relations: torch.Tensor | None = None
) -> torch.Tensor:
    """Gather per-pair joint distributions from padded (B', N, N, C) relations.

    Pairs with the hand get the one-hot "none" (class 0).

    Shapes:
        relations (B', N, N, C), scene_of_relations (B,) long index into B' or None (B' = B)
        -> (P, C)
    """
    b = graph.pair_scene if scene_of_relations is None else scene_of_relations[graph.pair_scene]
    i = graph.pair_i.clamp(min=0)
    j = graph.pair_j.clamp(min=0)
    out = relations[b, i, j]
    hand = (graph.pair_i < 0) | (graph.pair_j < 0)
    if bool(hand.any()):
        none = torch.zeros_like(out[:1])
        none[0, 0] = 1.0
        out = torch.where(hand.unsqueeze(-1), none, out)
    return out


def reverse_pairs(graph: SceneGraph) -> torch.Tensor:
    """Index of the reverse pair (r, s) of every ordered pair (s, r).

    Shapes:
        -> (P,) long
    """
    V = graph.n_nodes
    key = graph.senders * V + graph.receivers
    order = torch.argsort(key)
    rev_key = graph.receivers * V + graph.senders
    return order[torch.searchsorted(key[order], rev_key)]


def object_pairs(graph: SceneGraph) -> torch.Tensor:
    """Mask of the pairs between two objects (not involving the hand).

    Shapes:
        -> (P,) bool
    """
    return (graph.pair_i >= 0) & (graph.pair_j >= 0)
