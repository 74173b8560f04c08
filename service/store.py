"""Crash-safe, append-only persistence of belief sessions.

Layout under the state directory::

    sessions/<session_id>/log.bin     one log per session

A log is a sequence of records ``[u32 length][u32 crc32][msgpack body]`` (little-endian).
Record 0 is ``{"op": "create", ...}`` (the scene and creation time), every later one
``{"op": "observe", "frames": ...}`` (with ``"new_push": true`` when the call began a
new push; absent otherwise): exactly the validated request, so replaying the log through
the same code rebuilds the same belief. Each append is flushed and fsync'd
before the caller is answered. A session directory is first written under a temporary
name and renamed into place (then the parent is fsync'd), so a session exists whole or
not at all. On open, a torn or corrupt tail record (a kill -9 in the middle of an append,
whose caller never got a reply) is cut off; everything before it is kept.

Bodies are plain msgpack (numpy arrays as ndarray maps, see `service.wire`); nothing is
ever unpickled.
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service import wire

log = logging.getLogger(__name__)

_HEADER = struct.Struct("<II")
_LOG = "log.bin"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _frame(body: dict[str, Any]) -> bytes:
    data = wire.packb(body)
    return _HEADER.pack(len(data), zlib.crc32(data)) + data


@dataclass(frozen=True)
class Recovered:
    """A session read back from disk: its records in order and whether a tail was cut."""

    session_id: str
    records: tuple[dict[str, Any], ...]
    truncated_bytes: int


class SessionLog:
    """The open append-only log of one session."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._f = open(directory / _LOG, "ab")  # noqa: SIM115 - held open for appends

    def append(self, body: dict[str, Any]) -> None:
        """Append one record and make it durable (flush + fsync) before returning."""
        self._f.write(_frame(body))
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


class Store:
    """All session logs of one state directory."""

    def __init__(self, state_dir: Path) -> None:
        self.root = Path(state_dir) / "sessions"
        self.root.mkdir(parents=True, exist_ok=True)

    def create(self, session_id: str, first: dict[str, Any]) -> SessionLog:
        """Write a new session whose record 0 is ``first``; atomic (tmp dir + rename)."""
        tmp = self.root / f".tmp-{session_id}"
        final = self.root / session_id
        if final.exists():
            raise FileExistsError(final)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        with open(tmp / _LOG, "wb") as f:
            f.write(_frame(first))
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(tmp)
        os.rename(tmp, final)
        _fsync_dir(self.root)
        return SessionLog(final)

    def delete(self, session_id: str) -> None:
        """Remove a session durably (rename out of the way, fsync, then delete)."""
        d = self.root / session_id
        if not d.exists():
            return
        gone = self.root / f".gone-{session_id}"
        os.rename(d, gone)
        _fsync_dir(self.root)
        shutil.rmtree(gone, ignore_errors=True)

    def recover(self) -> Iterator[Recovered]:
        """Read every stored session (cutting torn tails); skips and keeps aside broken ones."""
        for leftover in self.root.glob(".tmp-*"):
            shutil.rmtree(leftover, ignore_errors=True)  # a create that never completed
        for leftover in self.root.glob(".gone-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        for d in sorted(self.root.iterdir()):
            if not d.is_dir() or not wire.SESSION_ID_RE.match(d.name):
                continue
            records, good_end, size = _read_log(d / _LOG)
            if not records or records[0].get("op") != "create":
                log.error("session %s has no readable create record; moved aside", d.name)
                os.rename(d, self.root / f".corrupt-{d.name}")
                continue
            if good_end < size:
                log.warning("session %s: cutting a torn tail of %d bytes", d.name, size - good_end)
                with open(d / _LOG, "r+b") as f:
                    f.truncate(good_end)
                    os.fsync(f.fileno())
            yield Recovered(d.name, tuple(records), size - good_end)

    def open_log(self, session_id: str) -> SessionLog:
        return SessionLog(self.root / session_id)


def _read_log(path: Path) -> tuple[list[dict[str, Any]], int, int]:
    """Records up to the first torn or corrupt one, the byte offset where they end, file size."""
    data = path.read_bytes() if path.exists() else b""
    records: list[dict[str, Any]] = []
    off = 0
    while off + _HEADER.size <= len(data):
        n, crc = _HEADER.unpack_from(data, off)
        body = data[off + _HEADER.size : off + _HEADER.size + n]
        if len(body) < n or zlib.crc32(body) != crc:
            break
        try:
            rec = wire.unpackb(body)
        except wire.WireError:
            break
        if not isinstance(rec, dict):
            break
        records.append(rec)
        off += _HEADER.size + n
    return records, off, len(data)
