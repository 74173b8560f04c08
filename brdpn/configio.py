"""Frozen-dataclass configs to and from JSON-able dicts (the form stored in checkpoints)."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from brdpn.features import Scaler

C = TypeVar("C")


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as a plain dict (nested ``Scaler`` included)."""
    return dataclasses.asdict(config)


def config_from_dict(cls: type[C], d: dict[str, Any]) -> C:
    """Rebuild a config dataclass from ``config_to_dict`` output.

    Tuple fields come back as tuples of ints and a ``scaler`` entry as a ``Scaler``.

    Raises:
        ValueError: on unknown fields (naming them) or invalid values.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected a dict, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kw: dict[str, Any] = {}
    for name, value in d.items():
        if name == "scaler":
            kw[name] = Scaler.from_dict(value)
        elif isinstance(value, list):
            kw[name] = tuple(int(x) for x in value)
        else:
            kw[name] = value
    return cls(**kw)
