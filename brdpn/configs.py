"""Named configurations: the release's architecture and this project's session defaults.

``release_*``: layer sizes, steps, dropout and scaler exactly as in the original release
(used by the Keras importer). ``session_*``: the smaller nets this project trains on CPU
within a session, with the improvements from later work switched on (LayerNorm,
standardised inputs and targets, distance/gap edge features, symmetric edge logits).
"""

from __future__ import annotations

from brdpn.belief_net import BeliefConfig
from brdpn.features import RELEASE_SCALERS, Scaler
from brdpn.physics import PhysicsConfig

JOINT_VARIANTS: tuple[str, ...] = ("fixed", "mixed")


def n_model_classes(joints: str) -> int:
    """Joint classes a model of this variant distinguishes: 2 (none, fixed) or 4."""
    if joints not in JOINT_VARIANTS:
        raise ValueError(f"joints must be one of {JOINT_VARIANTS}, got {joints!r}")
    return 2 if joints == "fixed" else 4


def release_physics_config(joints: str, scaler: Scaler | None = None) -> PhysicsConfig:
    """The released PN_fixed / PN_mixed architecture."""
    return PhysicsConfig(
        n_classes=n_model_classes(joints), scaler=scaler or RELEASE_SCALERS[joints]
    )


def release_belief_config(joints: str, scaler: Scaler | None = None) -> BeliefConfig:
    """The released TPN_fixed / TPN_mixed architecture."""
    return BeliefConfig(n_classes=n_model_classes(joints), scaler=scaler or RELEASE_SCALERS[joints])


def session_physics_config(joints: str, scaler: Scaler | None = None) -> PhysicsConfig:
    """The physics net trained on CPU in a session (about 0.1 M parameters)."""
    return PhysicsConfig(
        n_classes=n_model_classes(joints),
        relation_encoder=(96, 96, 96),
        object_encoder=(64, 64),
        relation_propagator=(96, 64),
        object_hidden=(96,),
        state_size=64,
        steps=4,
        dropout=0.0,
        layernorm=True,
        edge_extra=True,
        standardise=True,
        scaler=scaler or RELEASE_SCALERS[joints],
    )


def session_belief_config(joints: str, scaler: Scaler | None = None) -> BeliefConfig:
    """The belief net trained on CPU in a session."""
    return BeliefConfig(
        n_classes=n_model_classes(joints),
        relation_encoder=(64, 64),
        object_encoder=(48, 48),
        relation_propagator=(64, 48),
        object_propagator=(64, 48),
        steps=2,
        lstm_size=48,
        dropout=0.1,
        layernorm=True,
        edge_extra=True,
        standardise=True,
        symmetric_logits=True,
        scaler=scaler or RELEASE_SCALERS[joints],
    )
