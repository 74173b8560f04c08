"""Frozen-dataclass configs to and from JSON-able dicts (the form stored in checkpoints),
and the one conversion of a new setting (command-line text or a JSON value) to the type a
config field declares (``coerce_fields``, ``parse_assignments``)."""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Iterable
from typing import Any, TypeVar

from brdpn.features import Scaler

C = TypeVar("C")

_TRUE: frozenset[str] = frozenset({"true", "1"})
_FALSE: frozenset[str] = frozenset({"false", "0"})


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


def _json(text: str, want: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise ValueError(f"expected {want}, got {text!r}") from None


def _convert(tp: Any, value: Any) -> Any:
    """``value`` as type ``tp``: text is parsed (bool: true/false/1/0 in any case; int:
    an integer literal, never 1.5; float: any finite-or-infinite number, e.g. .001, not
    NaN; tuple[int, ...]: a JSON list of integers such as [64,64]; dict and dataclass
    fields: a JSON object; str: as given, or a JSON string literal); other values must
    already be of that type (an int for a float, 0/1 for a bool are accepted).

    Raises:
        ValueError: describing what was expected (without the field's name).
    """
    text = value if isinstance(value, str) else None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        none = value is None or (text is not None and text.strip().lower() in ("none", "null"))
        if none and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise ValueError(f"unsupported field type {tp!r}")
        return _convert(rest[0], value)
    if tp is bool:
        if text is not None:
            key = text.strip().lower()
            if key in _TRUE | _FALSE:
                return key in _TRUE
        elif isinstance(value, bool) or (type(value) is int and value in (0, 1)):
            return bool(value)
        raise ValueError(f"expected true/false/1/0, got {value!r}")
    if tp is int:
        if text is not None:
            try:
                return int(text.strip())
            except ValueError:
                pass
        elif type(value) is int:
            return value
        raise ValueError(f"expected an integer, got {value!r}")
    if tp is float:
        out: float | None = None
        if text is not None:
            try:
                out = float(text.strip())
            except ValueError:
                out = None
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out = float(value)
        if out is None or math.isnan(out):
            raise ValueError(f"expected a number, got {value!r}")
        return out
    if tp is str:
        if text is not None and len(text) >= 2 and text[0] == text[-1] == '"':
            text = _json(text, "a string")
        if isinstance(text, str):
            return text
        raise ValueError(f"expected a string, got {value!r}")
    if origin is tuple and args == (int, Ellipsis):
        items = _json(text, "a JSON list of integers, e.g. [64,64]") if text is not None else value
        if isinstance(items, (list, tuple)) and all(type(x) is int for x in items):
            return tuple(items)
        raise ValueError(f"expected a JSON list of integers, e.g. [64,64], got {value!r}")
    is_dataclass = isinstance(tp, type) and dataclasses.is_dataclass(tp)
    if origin is dict or tp is dict or is_dataclass:
        obj = _json(text, "a JSON object") if text is not None else value
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            obj = dataclasses.asdict(obj)
        if not isinstance(obj, dict):
            raise ValueError(f"expected a JSON object, got {value!r}")
        if is_dataclass and hasattr(tp, "from_dict"):
            tp.from_dict(obj)  # its own checks (unknown keys, values)
        return obj
    raise ValueError(f"unsupported field type {tp!r}")


def field_types(cls: type) -> dict[str, Any]:
    """The declared type of every field of config dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def coerce_fields(cls: type, d: dict[str, Any], what: str | None = None) -> dict[str, Any]:
    """``d`` (new settings of some fields of config dataclass ``cls``, as command-line text
    or JSON values) with each value converted to the type its field declares (see
    ``_convert``). ``what`` names the source in messages (default: the class name).

    Raises:
        ValueError: one line naming the first unknown field or ill-typed value.
    """
    types_ = field_types(cls)
    label = what or cls.__name__
    out: dict[str, Any] = {}
    for name, value in d.items():
        if name not in types_:
            raise ValueError(
                f"{label} {name}: not a {cls.__name__} field (fields: {', '.join(types_)})"
            )
        try:
            out[name] = _convert(types_[name], value)
        except ValueError as e:
            raise ValueError(f"{label} {name}: {e}") from None
    return out


def parse_assignments(cls: type, items: Iterable[str], what: str) -> dict[str, Any]:
    """``key=value`` command-line items as typed settings of fields of ``cls``
    (``coerce_fields``); ``what`` is the flag, named in messages.

    Raises:
        ValueError: one line naming the item without ``=``, or the key that is unknown or
        whose value is not of its field's type.
    """
    raw: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"{what}: expected key=value, got {item!r}")
        k, v = item.split("=", 1)
        raw[k.strip()] = v
    return coerce_fields(cls, raw, what)
