"""The wire schema of the BRDPN service: every message, shared by the server and every client.

Messages are msgpack maps. Every request and every reply carries ``schema_version``
(`SCHEMA_VERSION`); a request with another major version is refused. Arrays travel
either as nested lists of numbers (easy from any language) or as an ndarray map
``{"__ndarray__": true, "dtype": "<f8", "shape": [T, N, 2], "data": <bin, C order>}``;
replies always use the ndarray map. Object dtypes, pickles and msgpack extension types
are refused. The full protocol (keys, fields, units, error codes) is in docs/PROTOCOL.md.

Units: SI everywhere (metres, seconds, radians), table frame.

Shapes (dims legend in docs/ARCHITECTURE.md): N objects, T frames, M path points,
K candidate pushes, H joint hypotheses, C joint classes.

Each message is a frozen dataclass with ``to_wire() -> dict`` and a ``from_wire(obj)``
class method that validates everything and raises `WireError` naming the offending field.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

import msgpack
import numpy as np

from brdpn.joints import JOINT_NAMES
from planner.api import PlanRequest as _PlannerRequest  # one source for plan defaults

SCHEMA_VERSION = 1
"""Version of the message schema; bumped on any incompatible change."""

PROTOCOL = "brdpn/v1"
"""Protocol name, also the default key prefix."""

ENCODING = "application/msgpack;brdpn/v1"
"""Zenoh encoding of every request and successful reply."""

ERROR_ENCODING = "application/msgpack;brdpn-error/v1"
"""Zenoh encoding of every ``reply_err`` body (`ErrorReply`)."""

SESSION_ID_RE = re.compile(r"[0-9a-f]{32}")
"""Session ids are 128 random bits in lower-case hex."""
INSTANCE_ID_RE = re.compile(r"[0-9A-Za-z_-]{1,64}")
"""A fixed instance id (`ServiceConfig.instance_id`; random ones are 16 hex digits); use
``fullmatch``."""

_ALLOWED_DTYPES = frozenset("biuf")  # bool, signed, unsigned, float kinds


class ErrorCode(str, Enum):
    """Machine-readable error codes of ``reply_err`` bodies (see docs/PROTOCOL.md)."""

    BAD_REQUEST = "bad_request"  # not msgpack, not a map, unknown or missing top-level shape
    UNSUPPORTED_SCHEMA = "unsupported_schema"  # schema_version missing or not ours
    INVALID_FIELD = "invalid_field"  # wrong type, shape, unknown key, inconsistent values
    NON_FINITE = "non_finite"  # NaN or infinity in a numeric field
    OUT_OF_RANGE = "out_of_range"  # a number outside its documented range
    TOO_LARGE = "too_large"  # payload bytes or an element count over a limit
    LIMIT_REACHED = "limit_reached"  # the instance holds its maximum number of sessions
    STALE_FRAMES = "stale_frames"  # frames not after the session's last accepted frame
    NOT_FOUND = "not_found"  # unknown session (clients also map "no reply" to this)
    UNKNOWN_OPERATION = "unknown_operation"  # the key names no operation
    OVERLOADED = "overloaded"  # too many queries queued; retry later
    UNAVAILABLE = "unavailable"  # no instance answered, or it is shutting down
    TIMEOUT = "timeout"  # the caller's timeout ran out (client side)
    INTERNAL = "internal"  # a bug; the request changed nothing


class WireError(Exception):
    """A request (or reply) that breaks the schema; ``field`` is its dotted path or ""."""

    def __init__(self, code: ErrorCode, message: str, field: str = "") -> None:
        super().__init__(f"{code.value}: {field + ': ' if field else ''}{message}")
        self.code = code
        self.message = message
        self.field = field


# --------------------------------------------------------------------------- numpy codec


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """Encode a numeric array as an ndarray map (little-endian, C order).

    Raises:
        ValueError: for object, string, void or datetime dtypes.
    """
    a = np.asarray(a)
    if a.dtype.kind not in _ALLOWED_DTYPES:
        raise ValueError(f"refusing to encode an array of dtype {a.dtype} (numeric dtypes only)")
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _is_ndarray_map(obj: object) -> bool:
    return isinstance(obj, Mapping) and obj.get("__ndarray__") is True


_MAX_NDIM = 32
"""Most dimensions of an ndarray map (numpy's own bound is 64; no field needs more than 5)."""


def decode_array(obj: Mapping[str, Any], path: str = "") -> np.ndarray:
    """Decode an ndarray map; refuses non-numeric dtypes and inconsistent sizes.

    Raises:
        WireError: INVALID_FIELD naming ``path``.
    """
    if set(obj) != {"__ndarray__", "dtype", "shape", "data"}:
        raise WireError(
            ErrorCode.INVALID_FIELD, "ndarray map needs exactly __ndarray__/dtype/shape/data", path
        )
    dtype_s, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype_s, str) or not isinstance(data, bytes):
        raise WireError(ErrorCode.INVALID_FIELD, "ndarray dtype must be a str, data bytes", path)
    try:
        dtype = np.dtype(dtype_s)
    except TypeError:
        raise WireError(ErrorCode.INVALID_FIELD, f"unknown dtype {dtype_s!r}", path) from None
    if dtype.kind not in _ALLOWED_DTYPES or dtype.fields is not None or dtype.subdtype:
        raise WireError(ErrorCode.INVALID_FIELD, f"refusing non-numeric dtype {dtype_s!r}", path)
    if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape):
        raise WireError(ErrorCode.INVALID_FIELD, "ndarray shape must be a list of ints >= 0", path)
    if len(shape) > _MAX_NDIM:
        raise WireError(
            ErrorCode.INVALID_FIELD, f"ndarray has {len(shape)} dimensions (at most {_MAX_NDIM})",
            path,
        )  # fmt: skip
    if len(data) != math.prod(shape) * dtype.itemsize:
        raise WireError(
            ErrorCode.INVALID_FIELD, f"{len(data)} bytes do not fit shape {shape} of {dtype}", path
        )
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as e:  # e.g. a zero-size array with a dimension numpy cannot hold
        raise WireError(ErrorCode.INVALID_FIELD, f"bad ndarray shape {shape}: {e}", path) from None


def _default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Enum):
        return obj.value
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def packb(obj: object) -> bytes:
    """msgpack-encode ``obj``; numpy arrays become ndarray maps, numpy scalars numbers."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _refuse_ext(code: int, data: bytes) -> object:
    raise WireError(ErrorCode.BAD_REQUEST, f"msgpack extension type {code} is not accepted")


def unpackb(data: bytes, max_bytes: int = 64 << 20) -> Any:
    """Decode msgpack bytes strictly: no extension types, string map keys, bounded sizes.

    Raises:
        WireError: TOO_LARGE over ``max_bytes``, BAD_REQUEST when not valid msgpack.
    """
    if len(data) > max_bytes:
        raise WireError(
            ErrorCode.TOO_LARGE, f"payload of {len(data)} bytes exceeds {max_bytes}", "payload"
        )
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            ext_hook=_refuse_ext,
            timestamp=0,
        )
    except WireError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError)
        raise WireError(ErrorCode.BAD_REQUEST, f"payload is not valid msgpack: {e}") from None


# --------------------------------------------------------------------------- field reading


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _join(path: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


class Fields:
    """Reads one msgpack map: every access validates and names the field on failure."""

    def __init__(self, obj: object, path: str, known: Sequence[str]) -> None:
        if not isinstance(obj, Mapping):
            where = path or "request"
            raise WireError(
                ErrorCode.INVALID_FIELD, f"must be a map, got {type(obj).__name__}", where
            )
        unknown = sorted(set(obj) - set(known) - {"schema_version"}, key=repr)
        if unknown:
            what = f"known: {', '.join(known)}" if known else "this message takes no fields"
            raise WireError(
                ErrorCode.INVALID_FIELD, f"unknown field ({what})", _join(path, unknown[0])
            )
        self.obj, self.path = obj, path

    def has(self, name: str) -> bool:
        return name in self.obj and self.obj[name] is not None

    def name(self, name: str) -> str:
        return _join(self.path, name)

    def raw(self, name: str) -> Any:
        if name not in self.obj:
            raise WireError(ErrorCode.INVALID_FIELD, "missing required field", self.name(name))
        return self.obj[name]

    def float(self, name: str, lo: float, hi: float, default: float | None = None) -> float:
        """A finite number in [lo, hi] (ints accepted)."""
        if not self.has(name) and default is not None:
            return default
        v = self.raw(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise WireError(
                ErrorCode.INVALID_FIELD,
                f"must be a number, got {type(v).__name__}",
                self.name(name),
            )
        v = float(v)
        if not math.isfinite(v):
            raise WireError(ErrorCode.NON_FINITE, f"must be finite, got {v}", self.name(name))
        if not lo <= v <= hi:
            raise WireError(ErrorCode.OUT_OF_RANGE, f"{v} not in [{lo}, {hi}]", self.name(name))
        return v

    def int(self, name: str, lo: int, hi: int, default: int | None = None) -> int:
        """An integer in [lo, hi]."""
        if not self.has(name) and default is not None:
            return default
        v = self.raw(name)
        if not _is_int(v):
            raise WireError(
                ErrorCode.INVALID_FIELD,
                f"must be an integer, got {type(v).__name__}",
                self.name(name),
            )
        if not lo <= v <= hi:
            raise WireError(ErrorCode.OUT_OF_RANGE, f"{v} not in [{lo}, {hi}]", self.name(name))
        return int(v)

    def bool(self, name: str, default: bool) -> bool:
        if not self.has(name):
            return default
        v = self.raw(name)
        if not isinstance(v, bool):
            raise WireError(
                ErrorCode.INVALID_FIELD,
                f"must be a boolean, got {type(v).__name__}",
                self.name(name),
            )
        return v

    def str(self, name: str, max_len: int = 256, default: str | None = None) -> str:
        if not self.has(name) and default is not None:
            return default
        v = self.raw(name)
        if not isinstance(v, str):
            raise WireError(
                ErrorCode.INVALID_FIELD,
                f"must be a string, got {type(v).__name__}",
                self.name(name),
            )
        if len(v) > max_len:
            raise WireError(
                ErrorCode.TOO_LARGE, f"longer than {max_len} characters", self.name(name)
            )
        return v

    def list(self, name: str, max_len: int, default: list | None = None) -> list:
        if not self.has(name) and default is not None:
            return default
        v = self.raw(name)
        if not isinstance(v, list):
            raise WireError(
                ErrorCode.INVALID_FIELD, f"must be a list, got {type(v).__name__}", self.name(name)
            )
        if len(v) > max_len:
            raise WireError(
                ErrorCode.TOO_LARGE, f"{len(v)} items exceed {max_len}", self.name(name)
            )
        return v

    def array(
        self,
        name: str,
        shape: tuple[int | None, ...],
        *,
        max_abs: float = math.inf,
        lo: float = -math.inf,
        hi: float = math.inf,
        max_len: int | None = None,
    ) -> np.ndarray:
        """A finite float64 array of ``shape`` (None: any size) within bounds.

        ``max_len`` bounds the first dimension (TOO_LARGE).
        """
        return to_array(
            self.raw(name), self.name(name), shape, max_abs=max_abs, lo=lo, hi=hi, max_len=max_len
        )


def to_array(
    v: object,
    path: str,
    shape: tuple[int | None, ...],
    *,
    max_abs: float = math.inf,
    lo: float = -math.inf,
    hi: float = math.inf,
    max_len: int | None = None,
) -> np.ndarray:
    """Validate and convert a nested list or ndarray map to a float64 array.

    Shapes: returns an array of ``shape`` (None entries are free).

    Raises:
        WireError: INVALID_FIELD (type, shape), TOO_LARGE, NON_FINITE, OUT_OF_RANGE; the
            field path names the first offending element, e.g. ``frames.t[3]``.
    """
    if _is_ndarray_map(v):
        a = decode_array(v, path)
        if a.dtype.kind == "b":
            raise WireError(ErrorCode.INVALID_FIELD, "must be numbers, got booleans", path)
    elif isinstance(v, list):
        if max_len is not None and len(v) > max_len:
            raise WireError(ErrorCode.TOO_LARGE, f"{len(v)} items exceed {max_len}", path)
        _check_nested_numbers(v, path, len(shape))
        try:
            a = np.asarray(v, dtype=np.float64)
        except ValueError:
            raise WireError(ErrorCode.INVALID_FIELD, "ragged nested lists", path) from None
    else:
        raise WireError(
            ErrorCode.INVALID_FIELD,
            f"must be an array (list or ndarray map), got {type(v).__name__}",
            path,
        )
    dims_ok = a.ndim == len(shape) and all(
        s is None or s == d for s, d in zip(shape, a.shape, strict=True)
    )
    if not dims_ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise WireError(ErrorCode.INVALID_FIELD, f"shape {a.shape} does not match {want}", path)
    if max_len is not None and a.ndim and a.shape[0] > max_len:
        raise WireError(ErrorCode.TOO_LARGE, f"{a.shape[0]} items exceed {max_len}", path)
    a = a.astype(np.float64, copy=False)
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise WireError(ErrorCode.NON_FINITE, "must be finite", path + _index_str(idx))
    out = (np.abs(a) > max_abs) | (a < lo) | (a > hi)
    if out.any():
        idx = tuple(int(i) for i in np.argwhere(out)[0])
        rng = f"|x| <= {max_abs}" if math.isfinite(max_abs) else f"[{lo}, {hi}]"
        raise WireError(ErrorCode.OUT_OF_RANGE, f"{a[idx]} outside {rng}", path + _index_str(idx))
    return a


def _index_str(idx: tuple[int, ...]) -> str:
    return "".join(f"[{i}]" for i in idx)


def _check_nested_numbers(v: list, path: str, depth: int) -> None:
    """Refuse strings, booleans, maps and wrong nesting depth inside a nested list."""
    stack: list[tuple[object, str, int]] = [(v, path, depth)]
    while stack:
        x, p, d = stack.pop()
        if d == 0:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise WireError(
                    ErrorCode.INVALID_FIELD, f"must be a number, got {type(x).__name__}", p
                )
        elif isinstance(x, list):
            # scalars at the last level checked in bulk (fast path for long float lists)
            if d == 1 and all(type(e) is float for e in x):
                continue
            stack.extend((e, f"{p}[{i}]", d - 1) for i, e in enumerate(x))
        else:
            raise WireError(ErrorCode.INVALID_FIELD, f"expected a list, got {type(x).__name__}", p)


def _increasing(t: np.ndarray, path: str) -> None:
    """Raise INVALID_FIELD naming the first timestamp not after its predecessor."""
    bad = np.diff(t) <= 0
    if bad.any():
        k = int(np.argmax(bad)) + 1
        raise WireError(
            ErrorCode.INVALID_FIELD, "timestamps must strictly increase", f"{path}[{k}]"
        )


def check_schema_version(obj: object) -> None:
    """Raise UNSUPPORTED_SCHEMA unless ``obj`` is a map with our ``schema_version``."""
    if not isinstance(obj, Mapping):
        raise WireError(ErrorCode.BAD_REQUEST, f"body must be a map, got {type(obj).__name__}")
    v = obj.get("schema_version")
    if not _is_int(v):
        what = "missing" if v is None else f"must be an integer, got {type(v).__name__} {v!r:.40}"
        raise WireError(ErrorCode.UNSUPPORTED_SCHEMA, f"schema_version {what}", "schema_version")
    if v != SCHEMA_VERSION:
        raise WireError(
            ErrorCode.UNSUPPORTED_SCHEMA,
            f"schema_version {v} not supported (this service speaks {SCHEMA_VERSION})",
            "schema_version",
        )


# --------------------------------------------------------------------------- limits


@dataclass(frozen=True)
class Limits:
    """Request limits of one service instance (reported by ``info``; all configurable).

    Attributes:
        max_objects: objects per scene (N).
        max_frames_per_call: frames per observe call or frames put.
        max_candidates: candidate pushes per predict call (K).
        max_path_points: points of one timed pusher path (M).
        max_predict_frames: model frames predicted per candidate (T).
        max_hypotheses: joint hypotheses per predict (H).
        max_payload_bytes: request body size.
        max_sessions: sessions held by one instance.
        max_coordinate_m: bound on |x| and |y| of every position, metres.
        max_queued: queries waiting for a worker before new ones get OVERLOADED.
        max_plan_time_s: largest ``time_budget_s`` of a plan or explore query.
        max_plan_samples: largest ``sample_budget`` (a plan with a sample budget and no
            time budget is reproducible and not stopped by the clock, so this bounds it).
        max_predict_work: bound on K x (H + 1) x T model steps of one predict (the
            rollouts are K candidates x up to H + 1 distinct hypotheses x T frames).
    """

    max_objects: int = 32
    max_frames_per_call: int = 2000
    max_candidates: int = 256
    max_path_points: int = 4000
    max_predict_frames: int = 400
    max_hypotheses: int = 64
    max_payload_bytes: int = 16 << 20
    max_sessions: int = 256
    max_coordinate_m: float = 10.0
    max_queued: int = 256
    max_plan_time_s: float = 30.0
    max_predict_work: int = 1 << 20
    max_plan_samples: int = 4096

    def to_wire(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# --------------------------------------------------------------------------- requests


@dataclass(frozen=True)
class Prior:
    """Prior knowledge about the joint between objects ``a`` and ``b`` (object ids).

    ``known`` names the joint type when it is known; ``forbidden`` lists types it cannot be.
    """

    a: str
    b: str
    known: str | None = None
    forbidden: tuple[str, ...] = ()

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {"a": self.a, "b": self.b}
        if self.known is not None:
            d["known"] = self.known
        if self.forbidden:
            d["forbidden"] = list(self.forbidden)
        return d


@dataclass(frozen=True)
class Scene:
    """A scene to hold a belief about.

    Shapes:
        diameters (N,) metres; positions (N, 2) metres, table frame.
    """

    object_ids: tuple[str, ...]
    diameters: np.ndarray
    positions: np.ndarray
    pusher_diameter: float = 0.10
    priors: tuple[Prior, ...] = ()

    def to_wire(self) -> dict[str, Any]:
        return {
            "object_ids": list(self.object_ids),
            "diameters": np.asarray(self.diameters, dtype=np.float64),
            "positions": np.asarray(self.positions, dtype=np.float64),
            "pusher_diameter": float(self.pusher_diameter),
            "priors": [p.to_wire() for p in self.priors],
        }

    @classmethod
    def from_wire(
        cls, obj: object, limits: Limits, joint_names: Sequence[str], path: str = "scene"
    ) -> Scene:
        f = Fields(obj, path, ("object_ids", "diameters", "positions", "pusher_diameter", "priors"))
        ids_raw = f.list("object_ids", limits.max_objects)
        if len(ids_raw) < 1:
            raise WireError(
                ErrorCode.INVALID_FIELD, "needs at least one object", f.name("object_ids")
            )
        ids: list[str] = []
        for i, v in enumerate(ids_raw):
            p = f"{f.name('object_ids')}[{i}]"
            if not isinstance(v, str) or not 1 <= len(v) <= 64:
                raise WireError(ErrorCode.INVALID_FIELD, "must be a string of 1..64 characters", p)
            if v in ids:
                raise WireError(ErrorCode.INVALID_FIELD, f"duplicate object id {v!r}", p)
            ids.append(v)
        n = len(ids)
        diameters = f.array("diameters", (n,), lo=0.01, hi=1.0)
        positions = f.array("positions", (n, 2), max_abs=limits.max_coordinate_m)
        pusher_d = f.float("pusher_diameter", 0.005, 1.0, default=0.10)
        priors: list[Prior] = []
        seen: set[frozenset[str]] = set()
        for k, pr in enumerate(f.list("priors", n * n, default=[])):
            pf = Fields(pr, f"{f.name('priors')}[{k}]", ("a", "b", "known", "forbidden"))
            a, b = pf.str("a", 64), pf.str("b", 64)
            for nm, v in (("a", a), ("b", b)):
                if v not in ids:
                    raise WireError(
                        ErrorCode.INVALID_FIELD, f"unknown object id {v!r}", pf.name(nm)
                    )
            if a == b:
                raise WireError(
                    ErrorCode.INVALID_FIELD, "a prior needs two different objects", pf.name("b")
                )
            if frozenset((a, b)) in seen:
                raise WireError(ErrorCode.INVALID_FIELD, f"second prior for pair {a}-{b}", pf.path)
            seen.add(frozenset((a, b)))
            known = pf.str("known", 32) if pf.has("known") else None
            if known is not None and known not in joint_names:
                raise WireError(
                    ErrorCode.INVALID_FIELD,
                    f"unknown joint type (one of {list(joint_names)})",
                    pf.name("known"),
                )
            forb = pf.list("forbidden", len(JOINT_NAMES), default=[])
            for m, jt in enumerate(forb):
                if jt not in JOINT_NAMES:
                    raise WireError(
                        ErrorCode.INVALID_FIELD,
                        f"unknown joint type {jt!r} (one of {list(JOINT_NAMES)})",
                        f"{pf.name('forbidden')}[{m}]",
                    )
            if known is not None and forb:
                raise WireError(
                    ErrorCode.INVALID_FIELD, "give known or forbidden, not both", pf.path
                )
            if known is None and not forb:
                raise WireError(
                    ErrorCode.INVALID_FIELD, "a prior needs known or forbidden", pf.path
                )
            if set(forb) >= set(joint_names):
                raise WireError(
                    ErrorCode.INVALID_FIELD, "forbids every joint type", pf.name("forbidden")
                )
            priors.append(Prior(a, b, known, tuple(forb)))
        return cls(tuple(ids), diameters, positions, pusher_d, tuple(priors))

    def allowed(self, joint_names: Sequence[str] = JOINT_NAMES) -> np.ndarray:
        """The prior as an allowed-class mask.

        Shapes: returns (N, N, C) bool, symmetric, diagonal only "none".
        """
        n, c = len(self.object_ids), len(joint_names)
        allowed = np.ones((n, n, c), dtype=bool)
        idx = {o: i for i, o in enumerate(self.object_ids)}
        for p in self.priors:
            i, j = idx[p.a], idx[p.b]
            row = np.ones(c, dtype=bool)
            if p.known is not None:
                row[:] = False
                row[list(joint_names).index(p.known)] = True
            for jt in p.forbidden:
                row[list(joint_names).index(jt)] = False
            allowed[i, j] = allowed[j, i] = row
        diag = np.zeros(c, dtype=bool)
        diag[0] = True
        allowed[np.arange(n), np.arange(n)] = diag
        return allowed


@dataclass(frozen=True)
class CreateRequest:
    """``<prefix>/sessions/create``: start a belief session for a scene."""

    scene: Scene

    def to_wire(self) -> dict[str, Any]:
        return {"schema_version": SCHEMA_VERSION, "scene": self.scene.to_wire()}

    @classmethod
    def from_wire(cls, obj: object, limits: Limits, joint_names: Sequence[str]) -> CreateRequest:
        f = Fields(obj, "", ("scene",))
        return cls(Scene.from_wire(f.raw("scene"), limits, joint_names))


@dataclass(frozen=True)
class Frames:
    """Observed frames, in the scene's object order.

    Shapes:
        t (T,) seconds, strictly increasing (any clock, e.g. the robot's);
        positions (T, N, 2) object centres, metres; pusher (T, 2) pusher centre, metres.
    """

    t: np.ndarray
    positions: np.ndarray
    pusher: np.ndarray

    def to_wire(self) -> dict[str, Any]:
        return {
            "t": np.asarray(self.t, dtype=np.float64),
            "positions": np.asarray(self.positions, dtype=np.float64),
            "pusher": np.asarray(self.pusher, dtype=np.float64),
        }

    @classmethod
    def from_wire(cls, obj: object, n_objects: int, limits: Limits, path: str = "frames") -> Frames:
        f = Fields(obj, path, ("t", "positions", "pusher"))
        t = f.array("t", (None,), max_abs=1e12, max_len=limits.max_frames_per_call)
        T = len(t)
        if T < 1:
            raise WireError(ErrorCode.INVALID_FIELD, "needs at least one frame", f.name("t"))
        _increasing(t, f.name("t"))
        pos = f.array("positions", (T, n_objects, 2), max_abs=limits.max_coordinate_m)
        pusher = f.array("pusher", (T, 2), max_abs=limits.max_coordinate_m)
        return cls(t, pos, pusher)


@dataclass(frozen=True)
class ObserveRequest:
    """``<prefix>/session/<id>/observe`` (query) or ``.../frames`` (put): append frames.

    ``new_push`` (optional, default False): these frames begin a new push; the pusher was
    out of contact since the previous frame. The frame grid restarts at ``frames.t[0]``
    (nothing is interpolated across the gap) and the model closes the previous push
    segment, keeping its evidence (`brdpn.api.BRDPN.observe`). Sent only when True, so
    a request without it reads as before.
    """

    frames: Frames
    new_push: bool = False

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "frames": self.frames.to_wire()}
        if self.new_push:
            d["new_push"] = True
        return d

    @classmethod
    def from_wire(cls, obj: object, n_objects: int, limits: Limits) -> ObserveRequest:
        f = Fields(obj, "", ("frames", "new_push"))
        frames = Frames.from_wire(f.raw("frames"), n_objects, limits)
        return cls(frames, f.bool("new_push", False))


@dataclass(frozen=True)
class TimedPath:
    """A pusher path as timed points (resampled to the model's frame grid).

    Shapes: t (M,) seconds, strictly increasing; xy (M, 2) metres.
    """

    t: np.ndarray
    xy: np.ndarray

    def to_wire(self) -> dict[str, Any]:
        return {
            "kind": "timed",
            "t": np.asarray(self.t, np.float64),
            "xy": np.asarray(self.xy, np.float64),
        }


@dataclass(frozen=True)
class StraightPush:
    """A straight push from ``start`` to ``end`` (metres) at constant ``speed`` (m/s)."""

    start: tuple[float, float]
    end: tuple[float, float]
    speed: float

    def to_wire(self) -> dict[str, Any]:
        return {
            "kind": "straight",
            "start": list(map(float, self.start)),
            "end": list(map(float, self.end)),
            "speed": float(self.speed),
        }


Candidate = TimedPath | StraightPush


def _candidate_from_wire(obj: object, path: str, limits: Limits) -> Candidate:
    if not isinstance(obj, Mapping):
        raise WireError(ErrorCode.INVALID_FIELD, f"must be a map, got {type(obj).__name__}", path)
    kind = obj.get("kind")
    if kind == "timed":
        f = Fields(obj, path, ("kind", "t", "xy"))
        t = f.array("t", (None,), max_abs=1e12, max_len=limits.max_path_points)
        if len(t) < 2:
            raise WireError(
                ErrorCode.INVALID_FIELD, "a timed path needs at least 2 points", f.name("t")
            )
        _increasing(t, f.name("t"))
        xy = f.array("xy", (len(t), 2), max_abs=limits.max_coordinate_m)
        return TimedPath(t, xy)
    if kind == "straight":
        f = Fields(obj, path, ("kind", "start", "end", "speed"))
        start = f.array("start", (2,), max_abs=limits.max_coordinate_m)
        end = f.array("end", (2,), max_abs=limits.max_coordinate_m)
        speed = f.float("speed", 1e-3, 5.0)
        if float(np.hypot(*(end - start))) < 1e-6:
            raise WireError(ErrorCode.INVALID_FIELD, "start and end coincide", f.name("end"))
        return StraightPush(
            (float(start[0]), float(start[1])), (float(end[0]), float(end[1])), speed
        )
    raise WireError(
        ErrorCode.INVALID_FIELD,
        f"kind must be 'timed' or 'straight', got {kind!r}",
        _join(path, "kind"),
    )


@dataclass(frozen=True)
class PredictRequest:
    """``<prefix>/session/<id>/predict``: roll candidate pushes out under the belief.

    ``n_hypotheses`` joint hypotheses are drawn from the belief with ``seed``; the same
    request on the same belief gives the same answer.
    """

    candidates: tuple[Candidate, ...]
    n_hypotheses: int = 8
    seed: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "schema_version": SCHEMA_VERSION,
            "candidates": [c.to_wire() for c in self.candidates],
            "n_hypotheses": self.n_hypotheses,
            "seed": self.seed,
        }

    @classmethod
    def from_wire(cls, obj: object, limits: Limits) -> PredictRequest:
        f = Fields(obj, "", ("candidates", "n_hypotheses", "seed"))
        raw = f.list("candidates", limits.max_candidates)
        if not raw:
            raise WireError(ErrorCode.INVALID_FIELD, "needs at least one candidate", "candidates")
        cands = tuple(
            _candidate_from_wire(c, f"candidates[{k}]", limits) for k, c in enumerate(raw)
        )
        return cls(
            cands,
            f.int("n_hypotheses", 1, limits.max_hypotheses, default=8),
            f.int("seed", 0, 2**63 - 1, default=0),
        )


@dataclass(frozen=True)
class EmptyRequest:
    """Body of info, health, belief, list and close: only ``schema_version`` (may be empty)."""

    def to_wire(self) -> dict[str, Any]:
        return {"schema_version": SCHEMA_VERSION}

    @classmethod
    def from_wire(cls, obj: object) -> EmptyRequest:
        Fields(obj, "", ())
        return cls()


# --------------------------------------------------------------------------- replies


def _reply(d: dict[str, Any]) -> dict[str, Any]:
    return {"schema_version": SCHEMA_VERSION, **d}


def _arr(obj: Mapping[str, Any], name: str) -> np.ndarray:
    v = obj[name]
    return decode_array(v, name) if _is_ndarray_map(v) else np.asarray(v)


@dataclass(frozen=True)
class ErrorReply:
    """Body of every ``reply_err`` (encoding `ERROR_ENCODING`)."""

    code: str
    message: str
    field: str = ""

    def to_wire(self) -> dict[str, Any]:
        return _reply({"code": self.code, "message": self.message, "field": self.field})

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> ErrorReply:
        return cls(
            str(obj.get("code", "internal")), str(obj.get("message", "")), str(obj.get("field", ""))
        )


@dataclass(frozen=True)
class ModelInfo:
    """A model an instance serves."""

    name: str
    version: str
    joint_classes: tuple[str, ...]
    frame_dt: float
    trained: bool

    def to_wire(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "joint_classes": list(self.joint_classes),
            "frame_dt": self.frame_dt,
            "trained": self.trained,
        }

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> ModelInfo:
        return cls(
            obj["name"],
            obj["version"],
            tuple(obj["joint_classes"]),
            float(obj["frame_dt"]),
            bool(obj["trained"]),
        )


@dataclass(frozen=True)
class InfoReply:
    """``<prefix>/info`` (one instance) or ``<prefix>/instance/<iid>/info``."""

    service_version: str
    protocol: str
    instance_id: str
    models: tuple[ModelInfo, ...]
    limits: dict[str, Any]
    load: dict[str, Any]
    operations: tuple[str, ...]

    def to_wire(self) -> dict[str, Any]:
        return _reply(
            {
                "service_version": self.service_version,
                "protocol": self.protocol,
                "instance_id": self.instance_id,
                "models": [m.to_wire() for m in self.models],
                "limits": self.limits,
                "load": self.load,
                "operations": list(self.operations),
            }
        )

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> InfoReply:
        return cls(
            obj["service_version"],
            obj["protocol"],
            obj["instance_id"],
            tuple(ModelInfo.from_wire(m) for m in obj["models"]),
            dict(obj["limits"]),
            dict(obj["load"]),
            tuple(obj["operations"]),
        )


@dataclass(frozen=True)
class HealthReply:
    """``<prefix>/health``: cheap liveness and load, answered without waiting for workers."""

    status: str  # "ok" | "degraded" (model fell back to untrained) | "recovering" (stored
    # sessions still replaying at start: only info and health answer) | "stopping"
    instance_id: str
    uptime_s: float
    sessions: int
    in_flight: int
    queued: int

    def to_wire(self) -> dict[str, Any]:
        return _reply({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> HealthReply:
        return cls(
            obj["status"],
            obj["instance_id"],
            float(obj["uptime_s"]),
            int(obj["sessions"]),
            int(obj["in_flight"]),
            int(obj["queued"]),
        )


@dataclass(frozen=True)
class SessionInfo:
    """One session as ``list`` and ``create`` report it.

    ``n_frames``: model frames (20 Hz grid) fed to the belief so far; ``frames_received``:
    raw frames accepted; ``last_t``: timestamp of the last accepted frame (None before any).
    """

    session_id: str
    instance_id: str
    object_ids: tuple[str, ...]
    n_frames: int
    frames_received: int
    last_t: float | None
    created_at: float
    idle_s: float
    put_errors: int = 0
    last_put_error: str = ""

    def to_wire(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["object_ids"] = list(self.object_ids)
        return d

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> SessionInfo:
        return cls(
            obj["session_id"],
            obj["instance_id"],
            tuple(obj["object_ids"]),
            int(obj["n_frames"]),
            int(obj["frames_received"]),
            obj["last_t"],
            float(obj["created_at"]),
            float(obj["idle_s"]),
            int(obj.get("put_errors", 0)),
            str(obj.get("last_put_error", "")),
        )


@dataclass(frozen=True)
class CreateReply:
    """Reply of ``create``: the session and the keys to use for it."""

    session: SessionInfo
    keys: dict[str, str]

    def to_wire(self) -> dict[str, Any]:
        return _reply({"session": self.session.to_wire(), "keys": self.keys})

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> CreateReply:
        return cls(SessionInfo.from_wire(obj["session"]), dict(obj["keys"]))


@dataclass(frozen=True)
class PairBelief:
    """The belief about one unordered object pair (a, b: object ids)."""

    a: str
    b: str
    probabilities: tuple[float, ...]  # (C,), in joint_classes order
    entropy_bits: float
    most_likely: str


@dataclass(frozen=True)
class BeliefReply:
    """Reply of ``belief`` and ``observe``.

    Shapes: probabilities (N, N, C) symmetric, rows sum to 1; entropy_bits (N, N);
    most_likely (N, N) class index. ``pairs`` lists the same for i < j, by object id.
    """

    session_id: str
    joint_classes: tuple[str, ...]
    object_ids: tuple[str, ...]
    probabilities: np.ndarray
    entropy_bits: np.ndarray
    most_likely: np.ndarray
    pairs: tuple[PairBelief, ...]
    n_frames: int
    frames_received: int
    last_t: float | None

    @classmethod
    def from_probabilities(
        cls,
        session_id: str,
        joint_classes: Sequence[str],
        object_ids: Sequence[str],
        p: np.ndarray,
        n_frames: int,
        frames_received: int,
        last_t: float | None,
    ) -> BeliefReply:
        """Build the reply from the (N, N, C) probabilities (entropy, argmax, pair list)."""
        p = np.asarray(p, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            ent = -np.sum(np.where(p > 0, p * np.log2(p), 0.0), axis=-1) + 0.0  # no -0.0
        ml = np.argmax(p, axis=-1).astype(np.int64)
        n = len(object_ids)
        pairs = tuple(
            PairBelief(
                object_ids[i],
                object_ids[j],
                tuple(float(x) for x in p[i, j]),
                float(ent[i, j]),
                joint_classes[ml[i, j]],
            )
            for i in range(n)
            for j in range(i + 1, n)
        )
        return cls(
            session_id,
            tuple(joint_classes),
            tuple(object_ids),
            p,
            ent,
            ml,
            pairs,
            n_frames,
            frames_received,
            last_t,
        )

    def to_wire(self) -> dict[str, Any]:
        return _reply(
            {
                "session_id": self.session_id,
                "joint_classes": list(self.joint_classes),
                "object_ids": list(self.object_ids),
                "probabilities": self.probabilities,
                "entropy_bits": self.entropy_bits,
                "most_likely": self.most_likely,
                "pairs": [
                    {
                        "a": q.a,
                        "b": q.b,
                        "probabilities": list(q.probabilities),
                        "entropy_bits": q.entropy_bits,
                        "most_likely": q.most_likely,
                    }
                    for q in self.pairs
                ],
                "n_frames": self.n_frames,
                "frames_received": self.frames_received,
                "last_t": self.last_t,
            }
        )

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> BeliefReply:
        pairs = tuple(
            PairBelief(
                q["a"],
                q["b"],
                tuple(q["probabilities"]),
                float(q["entropy_bits"]),
                q["most_likely"],
            )
            for q in obj["pairs"]
        )
        return cls(
            obj["session_id"],
            tuple(obj["joint_classes"]),
            tuple(obj["object_ids"]),
            _arr(obj, "probabilities"),
            _arr(obj, "entropy_bits"),
            _arr(obj, "most_likely"),
            pairs,
            int(obj["n_frames"]),
            int(obj["frames_received"]),
            obj["last_t"],
        )

    def pair(self, a: str, b: str) -> PairBelief:
        """The belief about the pair (a, b) in either order."""
        for q in self.pairs:
            if {q.a, q.b} == {a, b}:
                return q
        raise KeyError(f"no pair {a}-{b}")


@dataclass(frozen=True)
class CandidatePrediction:
    """The prediction for one candidate push.

    Shapes: pusher (T+1, 2) the pusher path on the frame grid (frame 0: now);
    mean, std, most_likely (T, N, 2) object positions at frames 1..T (docs/PROTOCOL.md),
    std across hypotheses; most_likely under the single most likely joint assignment.
    """

    pusher: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    most_likely: np.ndarray

    def to_wire(self) -> dict[str, Any]:
        return {
            "pusher": self.pusher,
            "mean": self.mean,
            "std": self.std,
            "most_likely": self.most_likely,
        }

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> CandidatePrediction:
        return cls(
            _arr(obj, "pusher"), _arr(obj, "mean"), _arr(obj, "std"), _arr(obj, "most_likely")
        )


@dataclass(frozen=True)
class PredictReply:
    """Reply of ``predict``: one `CandidatePrediction` per candidate, in request order.

    Shapes: hypotheses (H, N, N) joint class per pair; weights (H,) summing to 1.
    ``t0`` is the time of frame 0 (the last observed frame's grid time, None before any).
    """

    session_id: str
    frame_dt: float
    t0: float | None
    object_ids: tuple[str, ...]
    joint_classes: tuple[str, ...]
    candidates: tuple[CandidatePrediction, ...]
    hypotheses: np.ndarray
    weights: np.ndarray
    seed: int

    def to_wire(self) -> dict[str, Any]:
        return _reply(
            {
                "session_id": self.session_id,
                "frame_dt": self.frame_dt,
                "t0": self.t0,
                "object_ids": list(self.object_ids),
                "joint_classes": list(self.joint_classes),
                "candidates": [c.to_wire() for c in self.candidates],
                "hypotheses": self.hypotheses,
                "weights": self.weights,
                "seed": self.seed,
            }
        )

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> PredictReply:
        return cls(
            obj["session_id"],
            float(obj["frame_dt"]),
            obj["t0"],
            tuple(obj["object_ids"]),
            tuple(obj["joint_classes"]),
            tuple(CandidatePrediction.from_wire(c) for c in obj["candidates"]),
            _arr(obj, "hypotheses"),
            _arr(obj, "weights"),
            int(obj["seed"]),
        )


@dataclass(frozen=True)
class ListReply:
    """Reply of ``<prefix>/sessions/list``: one per instance (ask with target ALL)."""

    instance_id: str
    sessions: tuple[SessionInfo, ...] = field(default_factory=tuple)

    def to_wire(self) -> dict[str, Any]:
        return _reply(
            {"instance_id": self.instance_id, "sessions": [s.to_wire() for s in self.sessions]}
        )

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> ListReply:
        return cls(obj["instance_id"], tuple(SessionInfo.from_wire(s) for s in obj["sessions"]))


@dataclass(frozen=True)
class CloseReply:
    """Reply of ``<prefix>/session/<id>/close``."""

    session_id: str
    closed: bool

    def to_wire(self) -> dict[str, Any]:
        return _reply({"session_id": self.session_id, "closed": self.closed})

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> CloseReply:
        return cls(obj["session_id"], bool(obj["closed"]))


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class Keys:
    """The key expressions under a prefix (docs/PROTOCOL.md lists them)."""

    prefix: str = PROTOCOL

    def info(self) -> str:
        return f"{self.prefix}/info"

    def health(self) -> str:
        return f"{self.prefix}/health"

    def create(self) -> str:
        return f"{self.prefix}/sessions/create"

    def list(self) -> str:
        return f"{self.prefix}/sessions/list"

    def instance(self, iid: str, op: str) -> str:
        """Per-instance form of info, health, create, list: ``<prefix>/instance/<iid>/<op>``."""
        return f"{self.prefix}/instance/{iid}/{op}"

    def session(self, sid: str, op: str) -> str:
        """``<prefix>/session/<sid>/<op>``, op: observe, belief, predict, close, frames."""
        return f"{self.prefix}/session/{sid}/{op}"

    def liveliness(self, iid: str = "*") -> str:
        """Liveliness token of an instance (``*`` to find them all)."""
        return f"{self.prefix}/instances/{iid}"


# --------------------------------------------------------------------------- planning


def _region_from_wire(obj: object, path: str, limits: Limits) -> dict[str, list[float]]:
    f = Fields(obj, path, ("lo", "hi"))
    m = limits.max_coordinate_m
    return {
        "lo": f.array("lo", (2,), max_abs=m).tolist(),
        "hi": f.array("hi", (2,), max_abs=m).tolist(),
    }


def _id(v: str, path: str, object_ids: Sequence[str]) -> str:
    if v not in object_ids:
        raise WireError(ErrorCode.INVALID_FIELD, f"unknown object id {v!r}", path)
    return v


def _ids(v: list, path: str, object_ids: Sequence[str]) -> list[str]:
    for i, o in enumerate(v):
        if o not in object_ids:
            raise WireError(ErrorCode.INVALID_FIELD, f"unknown object id {o!r}", f"{path}[{i}]")
    return list(v)


@dataclass(frozen=True)
class PlanQuery:
    """``<prefix>/session/<id>/plan`` and ``.../explore``: plan the next push (planner/).

    Attributes:
        q_start: (D,) current arm joint positions, radians.
        goal: plain map (object ids, metres), see docs/PROTOCOL.md; None for none.
        mode: "task" | "explore" | "auto" (``explore`` forces "explore").
        pushes_left: pushes the caller may still execute for this goal, this one
            included (auto mode never explores with fewer than 3 left); None: unknown.
        warm_start: (W, P) push parameter rows (``push.params`` / ``sequence[k].params``
            of an earlier reply) the optimiser starts from, e.g. the rest of the last
            plan's sequence after executing its first push; () for none.
        qd_start, qdd_start: (D,) current arm joint velocities (rad/s) and accelerations
            (rad/s^2), within the arm's limits; None (absent): at rest.
        the rest: as in `planner.api.PlanRequest`.
    """

    q_start: tuple[float, ...]
    goal: dict[str, Any] | None = None
    mode: str = "auto"
    time_budget_s: float | None = 2.0
    sample_budget: int | None = None
    seed: int = _PlannerRequest.seed
    n_hypotheses: int = _PlannerRequest.n_hypotheses
    n_pushes: int = _PlannerRequest.n_pushes
    n_alternatives: int = _PlannerRequest.n_alternatives
    risk_aversion: float = _PlannerRequest.risk_aversion
    speed: float = _PlannerRequest.speed
    pushes_left: int | None = None
    warm_start: tuple[tuple[float, ...], ...] = ()
    qd_start: tuple[float, ...] | None = None
    qdd_start: tuple[float, ...] | None = None

    def to_wire(self) -> dict[str, Any]:
        out = {"schema_version": SCHEMA_VERSION}
        out.update({f.name: getattr(self, f.name) for f in fields(self)})
        out["warm_start"] = [list(map(float, row)) for row in self.warm_start]
        for name in ("qd_start", "qdd_start"):
            if out[name] is None:
                del out[name]  # absent: at rest (older services refuse unknown fields)
            else:
                out[name] = list(map(float, out[name]))
        return out

    @classmethod
    def from_wire(cls, obj: object, object_ids: Sequence[str], limits: Limits) -> PlanQuery:
        f = Fields(obj, "", [fl.name for fl in fields(cls)])
        q = f.array("q_start", (None,), max_abs=4 * math.pi, max_len=16)
        goal = None
        if f.has("goal"):
            g = Fields(
                f.raw("goal"), "goal", ("targets", "groups", "keep_out", "still", "still_tolerance")
            )
            targets = []
            for k, t in enumerate(g.list("targets", len(object_ids), default=[])):
                tf = Fields(t, f"goal.targets[{k}]", ("object", "position", "tolerance"))
                targets.append(
                    {
                        "object": _id(tf.str("object", 64), tf.name("object"), object_ids),
                        "position": tf.array(
                            "position", (2,), max_abs=limits.max_coordinate_m
                        ).tolist(),
                        "tolerance": tf.float("tolerance", 1e-4, 1.0, default=0.03),
                    }
                )
            groups = []
            for k, gr in enumerate(g.list("groups", 64, default=[])):
                gf = Fields(gr, f"goal.groups[{k}]", ("objects", "region"))
                groups.append(
                    {
                        "objects": _ids(
                            gf.list("objects", len(object_ids)), gf.name("objects"), object_ids
                        ),
                        "region": _region_from_wire(gf.raw("region"), gf.name("region"), limits),
                    }
                )
            keep = [
                _region_from_wire(r, f"goal.keep_out[{k}]", limits)
                for k, r in enumerate(g.list("keep_out", 64, default=[]))
            ]
            still = _ids(g.list("still", len(object_ids), default=[]), "goal.still", object_ids)
            goal = {
                "targets": targets,
                "groups": groups,
                "keep_out": keep,
                "still": still,
                "still_tolerance": g.float("still_tolerance", 1e-4, 1.0, default=0.01),
            }
        mode = f.str("mode", 16, default="auto")
        if mode not in ("task", "explore", "auto"):
            raise WireError(ErrorCode.INVALID_FIELD, "must be task, explore or auto", "mode")
        tb = (
            f.float("time_budget_s", 1e-3, limits.max_plan_time_s)
            if f.has("time_budget_s")
            else None
        )
        sb = f.int("sample_budget", 1, limits.max_plan_samples) if f.has("sample_budget") else None
        if tb is None and sb is None:
            if "time_budget_s" in f.obj:  # explicitly nil, no sample budget
                raise WireError(
                    ErrorCode.INVALID_FIELD,
                    "set time_budget_s, sample_budget or both",
                    "time_budget_s",
                )
            tb = min(2.0, limits.max_plan_time_s)
        return cls(
            tuple(float(x) for x in q),
            goal,
            mode,
            tb,
            sb,
            f.int("seed", 0, 2**63 - 1, default=_PlannerRequest.seed),
            f.int("n_hypotheses", 1, limits.max_hypotheses, default=_PlannerRequest.n_hypotheses),
            f.int("n_pushes", 1, 8, default=_PlannerRequest.n_pushes),
            f.int("n_alternatives", 0, 32, default=_PlannerRequest.n_alternatives),
            f.float("risk_aversion", 0.0, 100.0, default=_PlannerRequest.risk_aversion),
            f.float("speed", 0.01, 0.5, default=_PlannerRequest.speed),
            f.int("pushes_left", 1, 10_000) if f.has("pushes_left") else None,
            _warm_start(f),
            *(_start_rates(f, name, len(q)) for name in ("qd_start", "qdd_start")),
        )


def _start_rates(f: Fields, name: str, n: int) -> tuple[float, ...] | None:
    """``qd_start`` / ``qdd_start``: None when absent or nil, else as many finite numbers
    as ``q_start`` has (their limits are the planner's to check: it names the joint)."""
    if not f.has(name):
        return None
    v = f.array(name, (n,), max_abs=1e3)
    return tuple(float(x) for x in v)


def _warm_start(f: Fields) -> tuple[tuple[float, ...], ...]:
    """``warm_start``: at most 32 rows of at most 16 finite numbers, all rows one length."""
    if not f.has("warm_start"):
        return ()
    raw = f.raw("warm_start")
    if isinstance(raw, (list, tuple)) and len(raw) == 0:
        return ()
    rows = f.array("warm_start", (None, None), max_abs=100.0, max_len=32)
    if rows.shape[1] > 16:
        raise WireError(ErrorCode.TOO_LARGE, "at most 16 values per row", "warm_start")
    return tuple(tuple(float(x) for x in row) for row in rows)


@dataclass(frozen=True)
class PlanReply:
    """Reply of ``plan`` / ``explore``: `planner.api.PlanResult` field by field.

    ``status`` is the planner's outcome code ("success", "no_reachable_candidate", ...): a
    plan that found nothing is still a reply, not an error. Arrays as in PlanResult:
    trajectory t (S,), q/qd/qdd (S, D); pusher_xyz (S, 3); pred_t (T+1,) on the
    trajectory's clock from the contact phase's start, pred_hand (T+1, 2),
    pred_mean/pred_std (T+1, N, 2) (frame 0: the objects now); hypotheses (H, N, N).
    Every field of the body reads as an attribute too: ``reply.trajectory["q"]``,
    ``reply.push["path_xy"]``, ``reply.mode``.
    """

    body: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        """A body field (``reply.trajectory``); AttributeError naming an unknown one."""
        if name == "body" or name.startswith("__"):  # not set yet (copy, unpickling)
            raise AttributeError(name)
        try:
            return self.body[name]
        except KeyError:
            raise AttributeError(f"PlanReply has no field {name!r}") from None

    def to_wire(self) -> dict[str, Any]:
        return _reply(self.body)

    @classmethod
    def from_wire(cls, obj: Mapping[str, Any]) -> PlanReply:
        def dec(v: Any) -> Any:
            if _is_ndarray_map(v):
                return decode_array(v)
            if isinstance(v, dict):
                return {k: dec(x) for k, x in v.items()}
            if isinstance(v, list):
                return [dec(x) for x in v]
            return v

        return cls(dec(dict(obj)))

    @property
    def status(self) -> str:
        return str(self.body["status"])
