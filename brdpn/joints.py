"""Joint types between object pairs, shared by the simulator, model, service and planner.

The class order is the one of the original release's mixed model (see MODEL_NOTES.md):
0 none, 1 fixed, 2 prismatic, 3 revolute. Fixed-only models use classes {none, fixed}.
"""

from __future__ import annotations

from enum import IntEnum


class JointType(IntEnum):
    """Type of the mechanical joint between two objects (symmetric in the pair)."""

    NONE = 0
    FIXED = 1
    PRISMATIC = 2
    REVOLUTE = 3


JOINT_NAMES: tuple[str, ...] = tuple(j.name.lower() for j in JointType)
"""Wire and report names, indexed by class: ("none", "fixed", "prismatic", "revolute")."""

NUM_JOINT_CLASSES: int = len(JointType)


def joint_from_name(name: str) -> JointType:
    """Parse a joint name ("none", "fixed", "prismatic", "revolute"), case-insensitive.

    Raises:
        ValueError: if the name is not a joint type.
    """
    try:
        return JointType[name.strip().upper()]
    except KeyError:
        raise ValueError(f"unknown joint type {name!r}; expected one of {JOINT_NAMES}") from None
