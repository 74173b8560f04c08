"""The one place that turns physical state into network features and network outputs back.

Physical state (SI, table frame, velocities as displacements per frame):

- node ``diameter`` (V,) m, ``is_hand`` (V,) {0, 1}, ``pos`` (V, 2) m, ``disp`` (V, 2) m/frame.
  Node 0 of every scene is the pusher ("hand"), nodes 1..N are the objects.

Canonical feature layouts (every net in this package uses exactly these; the Keras importer
permutes the released weights into them):

- object input  ``OBJECT_FIELDS``: ``[vx, vy, diameter, is_hand]`` (no absolute position),
- edge input    ``relation one-hot (C) + EDGE_FIELDS (+ EDGE_EXTRA_FIELDS if enabled)``:
  ``[dx, dy, dvx, dvy]`` = receiver - sender, ``[r_diameter, r_is_hand, s_diameter, s_is_hand]``,
  optional ``[distance, gap]`` (centre distance and surface gap, scaled like positions).

Scaling is the release's multiply-only scaler (``Scaler``); standardisation to zero mean and
unit variance, where enabled, happens inside the nets (``brdpn.nets.InputNorm``) on top of it.

Shapes: V nodes (all scenes flattened), E edges, C joint classes of the model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

OBJECT_FIELDS: tuple[str, ...] = ("vx", "vy", "diameter", "is_hand")
EDGE_FIELDS: tuple[str, ...] = (
    "dx",
    "dy",
    "dvx",
    "dvy",
    "r_diameter",
    "r_is_hand",
    "s_diameter",
    "s_is_hand",
)
EDGE_EXTRA_FIELDS: tuple[str, ...] = ("distance", "gap")


@dataclass(frozen=True)
class Scaler:
    """Multiply-only feature scaler (as released): scaled = raw * multiplier.

    Attributes:
        diameter: multiplier of diameters (release: 6.0).
        position: multiplier of positions and position differences (1/std of positions).
        velocity: multiplier of per-frame displacements (1/std of the hand's non-zero
            displacement components); also scales the physics net's target.
    """

    diameter: float = 6.0
    position: float = 3.4244942973754435
    velocity: float = 133.8586629690735

    def __post_init__(self) -> None:
        for name in ("diameter", "position", "velocity"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"Scaler.{name} must be a positive number, got {value!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Scaler:
        unknown = set(d) - {"diameter", "position", "velocity"}
        if unknown:
            raise ValueError(f"Scaler: unknown fields {sorted(unknown)}")
        return cls(**{k: float(v) for k, v in d.items()})


RELEASE_SCALERS: dict[str, Scaler] = {
    "fixed": Scaler(6.0, 4.781418159559851, 135.66170352444223),
    "mixed": Scaler(6.0, 3.4244942973754435, 133.8586629690735),
}
"""The scalers of the original release (``reference/brdpn-original/scalers.json``)."""


def n_edge_features(n_classes: int, extra: bool) -> int:
    """Width of the edge input: relation classes + geometric fields (+ extras)."""
    return n_classes + len(EDGE_FIELDS) + (len(EDGE_EXTRA_FIELDS) if extra else 0)


def object_features(
    diameter: torch.Tensor, is_hand: torch.Tensor, disp: torch.Tensor, scaler: Scaler
) -> torch.Tensor:
    """Object-encoder input in the canonical layout ``OBJECT_FIELDS``.

    Shapes:
        diameter (V,), is_hand (V,), disp (V, 2) -> (V, 4)
    """
    return torch.cat(
        [
            disp * scaler.velocity,
            (diameter * scaler.diameter).unsqueeze(-1),
            is_hand.unsqueeze(-1).to(disp.dtype),
        ],
        dim=-1,
    )


def edge_features(
    diameter: torch.Tensor,
    is_hand: torch.Tensor,
    pos: torch.Tensor,
    disp: torch.Tensor,
    senders: torch.Tensor,
    receivers: torch.Tensor,
    scaler: Scaler,
    relations: torch.Tensor | None,
    extra: bool = False,
) -> torch.Tensor:
    """Edge input in the canonical layout: relations, ``EDGE_FIELDS``, optional extras.

    Shapes:
        diameter (V,), is_hand (V,), pos (V, 2), disp (V, 2), senders (E,), receivers (E,),
        relations (E, C) or None -> (E, C + 8 [+ 2])
    """
    pr, ps = pos.index_select(0, receivers), pos.index_select(0, senders)
    dpos = (pr - ps) * scaler.position
    dvel = (disp.index_select(0, receivers) - disp.index_select(0, senders)) * scaler.velocity
    d = diameter * scaler.diameter
    h = is_hand.to(pos.dtype)
    parts = [] if relations is None else [relations.to(pos.dtype)]
    parts += [
        dpos,
        dvel,
        d[receivers].unsqueeze(-1),
        h[receivers].unsqueeze(-1),
        d[senders].unsqueeze(-1),
        h[senders].unsqueeze(-1),
    ]
    if extra:
        dist = torch.linalg.vector_norm(pr - ps, dim=-1, keepdim=True)
        gap = dist - 0.5 * (diameter[receivers] + diameter[senders]).unsqueeze(-1)
        parts += [dist * scaler.position, gap * scaler.position]
    return torch.cat(parts, dim=-1)


def displacement_from_output(out: torch.Tensor, scaler: Scaler) -> torch.Tensor:
    """Physics-net output (scaled displacement) -> displacement in m/frame.

    Shapes:
        out (V, 2) -> (V, 2)
    """
    return out / scaler.velocity


def displacement_to_target(disp: torch.Tensor, scaler: Scaler) -> torch.Tensor:
    """Displacement in m/frame -> the physics net's target (scaled displacement).

    Shapes:
        disp (V, 2) -> (V, 2)
    """
    return disp * scaler.velocity
