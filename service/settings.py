"""Service configuration: one frozen dataclass, built at the edge (CLI or a JSON file).

A JSON settings file (``--settings FILE``) may hold any `ServiceConfig` field, with
``limits`` as a map of `service.wire.Limits` fields; command-line flags override it.
The Zenoh side (mode, endpoints, authentication, TLS, access control) is a separate
Zenoh JSON5 file passed through unchanged (``zenoh_config``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from service.wire import INSTANCE_ID_RE, PROTOCOL, Limits


@dataclass(frozen=True)
class ServiceConfig:
    """Settings of one service instance.

    Attributes:
        prefix: key prefix of every key (default ``brdpn/v1``).
        state_dir: where sessions are persisted.
        model: model name or path served (``default-mixed``; ``untrained[:joints]``).
        allow_untrained_fallback: serve an untrained model (logged) if ``model`` is a
            shipped name (`service.model.SHIPPED_MODELS`) whose weights cannot be loaded.
        idle_timeout_s: a session untouched this long is closed and deleted.
        checkpoint_every: a session writes a checkpoint of its state (beside its log)
            every this many appended records, so a restart replays only the records
            after it; 0: never (every restart replays whole logs).
        workers: worker threads serving queries.
        torch_threads: torch intra-op threads (per process).
        rollout_workers: threads one predict/plan rollout batch is split over (the calling
            worker plus persistent helpers; `brdpn.api.BRDPN.rollout_workers`); 0 = the
            available cores divided by ``torch_threads`` (2 on this 2-core machine with 1
            torch thread); 1 = serial.
        compile_model: accepted for old settings files and ignored (logged): the eager
            inference rollout is faster than its torch.compile'd form on CPU.
        limits: request limits (reported by ``info``).
        zenoh_config: Zenoh JSON5 file; None for a loopback peer on ``listen``.
        mode, listen, connect: override the Zenoh file's values when set.
        instance_id: fixed instance id; None for a random one per start.
    """

    prefix: str = PROTOCOL
    state_dir: Path = Path("state")
    model: str = "default-mixed"
    allow_untrained_fallback: bool = True
    idle_timeout_s: float = 3600.0
    checkpoint_every: int = 500
    workers: int = 4
    torch_threads: int = 1
    rollout_workers: int = 0
    compile_model: bool = False
    limits: Limits = field(default_factory=Limits)
    zenoh_config: Path | None = None
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    instance_id: str | None = None

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/"):
            raise ValueError(
                f"prefix: must be a key without leading/trailing '/', got {self.prefix!r}"
            )
        if any(c in self.prefix for c in "*$#?"):
            raise ValueError(f"prefix: must not contain wildcards, got {self.prefix!r}")
        if not (math.isfinite(self.idle_timeout_s) and self.idle_timeout_s > 0):
            raise ValueError(f"idle_timeout_s: must be > 0, got {self.idle_timeout_s}")
        if self.workers < 1:
            raise ValueError(f"workers: must be >= 1, got {self.workers}")
        if self.torch_threads < 1:
            raise ValueError(f"torch_threads: must be >= 1, got {self.torch_threads}")
        rw = self.rollout_workers
        if isinstance(rw, bool) or not isinstance(rw, int) or rw < 0:
            raise ValueError(f"rollout_workers: must be an integer >= 0 (0 = auto), got {rw!r}")
        for f in fields(self.limits):
            if getattr(self.limits, f.name) <= 0:
                raise ValueError(f"limits.{f.name}: must be > 0")
        if isinstance(self.checkpoint_every, bool) or not (
            isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 0
        ):
            raise ValueError(
                f"checkpoint_every: must be an integer >= 0 (0: off), got {self.checkpoint_every!r}"
            )
        iid = self.instance_id
        if iid is not None and not (isinstance(iid, str) and INSTANCE_ID_RE.fullmatch(iid)):
            raise ValueError(
                f"instance_id: 1-64 letters, digits, '_' or '-' (it is a key chunk), got {iid!r}"
            )


def _check_type(name: str, v: Any, default: Any) -> None:
    """Raise ValueError naming ``name`` unless ``v`` has the JSON type of ``default``."""
    if isinstance(default, bool):
        ok, want = isinstance(v, bool), "true or false"
    elif isinstance(default, int):
        ok, want = isinstance(v, int) and not isinstance(v, bool), "an integer"
    elif isinstance(default, float):
        ok, want = isinstance(v, (int, float)) and not isinstance(v, bool), "a number"
    elif default is None:
        ok, want = isinstance(v, str) or v is None, "a string or null"
    else:
        ok, want = isinstance(v, str), "a string"
    if not ok:
        raise ValueError(f"{name}: must be {want}, got {v!r}")


def load_settings(path: str | Path) -> ServiceConfig:
    """Read a JSON settings file into a `ServiceConfig`.

    Raises:
        ValueError: naming the offending field.
    """
    try:
        raw: Any = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"settings: cannot read {path}: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError("settings: must be a JSON object")
    return settings_from_dict(raw)


def settings_from_dict(raw: dict[str, Any], base: ServiceConfig | None = None) -> ServiceConfig:
    """Apply a dict of settings (JSON types) onto ``base`` (default settings)."""
    base = base or ServiceConfig()
    known = {f.name for f in fields(ServiceConfig)}
    kw: dict[str, Any] = {}
    for k, v in raw.items():
        if k not in known:
            raise ValueError(f"{k}: unknown setting (known: {', '.join(sorted(known))})")
        if k == "limits":
            lk = {f.name for f in fields(Limits)}
            if not isinstance(v, dict) or set(v) - lk:
                raise ValueError(f"limits: must be a map of {sorted(lk)}")
            for name, x in v.items():
                _check_type(f"limits.{name}", x, getattr(base.limits, name))
            kw[k] = replace(base.limits, **v)
        elif k in ("state_dir", "zenoh_config"):
            _check_type(k, v, None if k == "zenoh_config" else "")
            kw[k] = None if v is None else Path(v)
        elif k in ("listen", "connect"):
            if v is not None and not (isinstance(v, list) and all(isinstance(e, str) for e in v)):
                raise ValueError(f"{k}: must be a list of endpoint strings or null, got {v!r}")
            kw[k] = None if v is None else tuple(v)
        else:
            _check_type(k, v, getattr(base, k))
            kw[k] = v
    return replace(base, **kw)
