"""Zenoh session configuration, shared by the service and the clients.

Without a config file the session is a peer on loopback with multicast and gossip
scouting off (``service/config/peer-loopback.json5`` holds the same settings). A Zenoh
JSON5 config file (authentication, TLS, access control, client mode against a router)
is passed through unchanged; the ``mode``, ``listen`` and ``connect`` arguments, when
given, override its values. In client mode nothing is listened on unless ``listen`` is
given (not the peer default, nor a file's listeners when ``mode`` makes it a client).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

CONFIG_DIR = Path(__file__).resolve().parent / "config"
"""Shipped example configs (package data)."""

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


def zenoh_config(
    path: str | Path | None = None,
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config: ``path``'s file (or loopback peer defaults) plus overrides.

    Raises:
        ValueError: (field ``zenoh_config``) if the file does not parse, or a bad mode.
    """
    if path is not None:
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises ZError
            raise ValueError(f"zenoh_config: cannot load {path}: {e}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        # a client listens nowhere (it reaches the network through its router)
        default_listen = [] if mode == "client" else list(DEFAULT_LISTEN)
        conf.insert_json5("listen/endpoints", json.dumps(default_listen))
        conf.insert_json5("connect/endpoints", "[]")
    if mode is not None:
        if mode not in ("peer", "client", "router"):
            raise ValueError(f"mode: must be peer, client or router, got {mode!r}")
        conf.insert_json5("mode", json.dumps(mode))
        if mode == "client" and listen is None:  # a file's listener would answer nothing
            conf.insert_json5("listen/endpoints", "[]")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def client_config(
    path: str | Path | None = None,
    *,
    connect: Sequence[str] | None = None,
    mode: str | None = None,
) -> zenoh.Config:
    """A caller's config: like `zenoh_config` but listening nowhere unless the file says so.

    Default: a peer that connects to ``connect`` (default the service's default endpoint).
    """
    if path is not None:
        return zenoh_config(path, mode=mode, connect=connect)
    return zenoh_config(
        None, mode=mode or "peer", listen=[], connect=list(connect or DEFAULT_LISTEN)
    )


def effective(conf: zenoh.Config) -> dict[str, object]:
    """What a config will do, as JSON values: ``mode`` (None: Zenoh's default, peer),
    ``listen`` and ``connect`` endpoints (a list, or a map per mode as Zenoh allows)."""
    return {
        "mode": json.loads(conf.get_json("mode")),
        "listen": json.loads(conf.get_json("listen/endpoints")),
        "connect": json.loads(conf.get_json("connect/endpoints")),
    }
