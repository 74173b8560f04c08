"""Crash-safe, append-only persistence of belief sessions.

Layout under the state directory::

    sessions/<session_id>/log.bin     one log per session
    LOCK                              held (flock) by the one service using the directory;
                                      its mtime is the service's heartbeat
    INSTANCE                          the instance id of the service that last started here

A log is a sequence of records ``[u32 length][u32 crc32][msgpack body]`` (little-endian).
Record 0 is ``{"op": "create", ...}`` (the scene and creation time), every later one
``{"op": "observe", "frames": ...}`` (with ``"new_push": true`` when the call began a
new push; absent otherwise): exactly the validated request, so replaying the log through
the same code rebuilds the same belief. Each append is flushed and fsync'd
before the caller is answered. A session directory is first written under a temporary
name and renamed into place (then the parent is fsync'd), so a session exists whole or
not at all. On open, a torn tail (a kill -9 in the middle of an append, whose caller
never got a reply: the file ends inside the last record) or a zero-filled one (a power
cut after the size but before the data reached the disk) is cut off and counted
(`Store.cut_tails`); everything before it is kept. Any other bad record is damage to
data a caller may have been told is stored: a complete last record that fails its
check, or a bad record followed by valid ones to the end of the file (appends are
sequential and a failed one is undone, below). Such a log is moved aside whole, as
``.corrupt-<session_id>[-<n>]``, and not loaded, so that no wrong belief is served and
nothing acknowledged is cut. A session directory that cannot be read at all (an I/O
error) is left where it is and not loaded; both count as unrecovered. An append that
fails (a write, flush or fsync error, a full disk) is truncated back
off the file before the error reaches the caller, who is told nothing changed; if even
that fails the log refuses every later append (`LogBrokenError`), so the file never
holds a record its caller saw fail followed by one it saw succeed.

A log's mtime is when its session was last used (an append, or `SessionLog.mark_used`
for the calls that read it), and the LOCK file's mtime when the service holding the
directory was last alive (`StateLock.beat`), so that a restart can carry each session's
idle time over: idle time counts only while a service runs (`Recovered.used_at`,
`StateLock.last_alive`). Both are metadata only, never fsync'd: a power cut can make
them older; an older heartbeat reads as less idle time, an older last use as more (by at
most one marking interval, `Session.mark_every_s`).

Beside the log, ``checkpoint.bin`` (optional) holds one record: a session's whole state
after a number of records, and the log's length then (`SessionLog.write_checkpoint`,
replaced atomically). It is only ever an optimisation: a restart uses it when it stands
for a prefix of the log as read back, and replays the log whole otherwise.

Bodies are plain msgpack (numpy arrays as ndarray maps, see `service.wire`); nothing is
ever unpickled.
"""

from __future__ import annotations

import fcntl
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
_CHECKPOINT = "checkpoint.bin"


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
    ends: tuple[int, ...] = ()  # the log's byte length after each record
    crcs: tuple[int, ...] = ()  # each record's CRC (a checkpoint names its last one's)
    used_at: float | None = None  # the log's mtime as found (wall clock, s): last use


class LogBrokenError(OSError):
    """A session log that could not undo a failed append; it takes no more records."""


class SessionLog:
    """The open append-only log of one session (unbuffered: a failed append can be undone)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._fd = os.open(directory / _LOG, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
        self.broken: str | None = None  # why appends are refused, once an undo failed

    def append(self, body: dict[str, Any]) -> int:
        """Append one record and make it durable (fsync) before returning its CRC.

        Raises:
            OSError: the record could not be written; the file is as it was before the
                call (the partial record truncated off and fsync'd), or, if that failed
                too, `LogBrokenError` now and on every later call.
        """
        if self.broken is not None:
            raise LogBrokenError(f"session log refuses appends: {self.broken}")
        frame = _frame(body)
        data = memoryview(frame)
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            while data:
                data = data[os.write(self._fd, data) :]
            os.fsync(self._fd)
        except BaseException as err:
            try:
                os.ftruncate(self._fd, start)
                os.fsync(self._fd)
            except OSError as undo:
                self.broken = f"a failed append ({err}) could not be undone ({undo})"
                log.error("%s: %s", self.directory.name, self.broken)
                raise LogBrokenError(self.broken) from err
            raise
        return _HEADER.unpack_from(frame)[1]

    def size(self) -> int:
        """The log's length in bytes (where the next record will start)."""
        return os.lseek(self._fd, 0, os.SEEK_END)

    def mark_used(self, at: float | None = None) -> None:
        """Set the log's mtime to ``at`` (wall clock, s; None: now): the session was last
        used then without an append (a belief or predict), which a restart reads back as
        the end of its use. Best effort: a failure is logged, never raised."""
        times = None if at is None else (at, at)
        try:
            os.utime(self.directory / _LOG, times)  # by path: the descriptor may be closing
        except FileNotFoundError:  # closed and deleted meanwhile
            pass
        except OSError as e:
            log.warning("%s: could not mark the log used (%s)", self.directory.name, e)

    def write_checkpoint(self, body: dict[str, Any]) -> None:
        """Replace the session's checkpoint (one CRC'd record) atomically: temp file,
        fsync, rename, fsync of the directory. A crash leaves the old one or the new one.

        Raises:
            OSError: it could not be written (the old one stays).
        """
        tmp = self.directory / f".{_CHECKPOINT}.tmp"
        with open(tmp, "wb") as f:
            f.write(_frame(body))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.directory / _CHECKPOINT)
        _fsync_dir(self.directory)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class BrokenLog:
    """Stands in for a `SessionLog` that cannot be opened: refuses every append."""

    def __init__(self, why: str) -> None:
        self.broken = why

    def append(self, body: dict[str, Any]) -> int:
        raise LogBrokenError(f"session log refuses appends: {self.broken}")

    def size(self) -> int:
        return -1

    def mark_used(self, at: float | None = None) -> None:
        pass

    def write_checkpoint(self, body: dict[str, Any]) -> None:
        raise LogBrokenError(f"session log refuses checkpoints: {self.broken}")

    def close(self) -> None:
        pass


class StateDirInUseError(RuntimeError):
    """Another process (or service in this one) holds the state directory's lock."""


_HEARTBEAT = "heartbeat"
"""The LOCK file's second line: its mtime is a live service's heartbeat."""


class StateLock:
    """An exclusive, non-blocking ``flock`` on ``<state_dir>/LOCK`` for one service's life.

    Two instances on one directory would load the same sessions, both append to their
    logs, and diverge; the second to start is refused instead. The lock goes with the
    process (also on kill -9), so a crashed service never leaves a stale one. The file
    holds the holder's pid, for the message, and its mtime is the holder's heartbeat
    (`beat`), which moves only once the holder is `live` (its sessions recovered and
    served): locking the file keeps its mtime, so a start that fails or is killed before
    then does not count the time since the last live holder as time a service ran.

    Attributes:
        last_alive: the file's mtime as found (wall clock, s), i.e. when the last live
            holder last beat; None when unknown: no previous holder, or only holders of
            a version that wrote no heartbeat (before session 15: their mtime was their
            start and their reads never marked their logs).
        live: whether `beat` moves the mtime (`go_live`, once the service serves).
    """

    def __init__(self, state_dir: Path) -> None:
        path = Path(state_dir) / "LOCK"
        path.parent.mkdir(parents=True, exist_ok=True)
        self._path = path
        self.last_alive: float | None = None
        self.live = False
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            head = os.pread(self._fd, 64, 0).decode(errors="replace").strip()
            holder = head.splitlines()[0] if head else "?"
            os.close(self._fd)
            self._fd = -1
            raise StateDirInUseError(
                f"state directory {Path(state_dir)} is in use by another service (pid"
                f" {holder}); give each instance its own --state-dir"
            ) from None
        st = os.fstat(self._fd)
        # the second line says the mtime is a heartbeat (versions before it wrote the pid
        # alone: their mtime was their start, and their reads never marked the logs)
        beating = _HEARTBEAT in os.pread(self._fd, 64, 0).decode(errors="replace").split()
        if beating:  # the last live holder's last beat
            self.last_alive = st.st_mtime
        self._pid_line = f"{os.getpid()}\n"
        self._write(self._pid_line + (f"{_HEARTBEAT}\n" if beating else ""))
        if st.st_size > 0:  # keep the last live holder's heartbeat until this one is live
            os.utime(self._fd, ns=(st.st_atime_ns, st.st_mtime_ns))

    def _write(self, text: str) -> None:
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, text.encode(), 0)

    def go_live(self) -> None:
        """This service serves: from now on `beat` moves the heartbeat (beats once now)."""
        if self._fd >= 0:
            self._write(self._pid_line + f"{_HEARTBEAT}\n")
        self.live = True
        self.beat()

    def write_instance(self, instance_id: str) -> None:
        """Write ``<state_dir>/INSTANCE``: the id of the instance serving this directory
        (atomically; a container's health check reads it to ask this instance itself)."""
        path = self._path.with_name("INSTANCE")
        tmp = path.with_name(".INSTANCE.tmp")
        tmp.write_text(f"{instance_id}\n")
        os.replace(tmp, path)

    def beat(self) -> None:
        """Set the file's mtime to now (this service is alive) once `live`. Best effort."""
        if self._fd < 0 or not self.live:
            return
        try:
            os.utime(self._path)  # by path: another thread may be releasing the descriptor
        except OSError as e:
            log.warning("could not update the state directory's heartbeat (%s)", e)

    def release(self) -> None:
        if self._fd >= 0:
            self.beat()
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = -1


class Store:
    """All session logs of one state directory."""

    def __init__(self, state_dir: Path) -> None:
        self.root = Path(state_dir) / "sessions"
        self.root.mkdir(parents=True, exist_ok=True)
        self.set_aside: list[str] = []  # sessions `recover` moved aside as .corrupt-<id>
        self.unreadable: list[str] = []  # sessions `recover` could not read (left in place)
        self.cut_tails = 0  # torn or zero-filled tails `recover` cut off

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

    def exists(self, session_id: str) -> bool:
        """Whether the session's directory is in its place (not deleted or moved aside)."""
        return (self.root / session_id).is_dir()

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
            if not wire.SESSION_ID_RE.fullmatch(d.name):
                continue
            try:
                got = self._recover_one(d)
            except OSError as e:  # unreadable (I/O error, not a directory, no permission)
                log.error("session %s cannot be read (%s); left in place, not loaded", d.name, e)
                self.unreadable.append(d.name)
                continue
            if got is not None:
                yield got

    def _recover_one(self, d: Path) -> Recovered | None:
        """One session directory: its records (a torn tail cut), or None when it was
        moved aside as corrupt."""
        path = d / _LOG
        (d / f".{_CHECKPOINT}.tmp").unlink(missing_ok=True)  # a checkpoint write cut short
        used_at = path.stat().st_mtime  # before a cut below changes it
        records, good_end, size, damage, ends = _read_log(path)
        if not damage and (not records or records[0].get("op") != "create"):
            damage = "no readable create record"
        if damage:
            aside = self._aside_name(d.name)
            log.error("session %s has %s; moved aside whole as %s (not loaded)",
                      d.name, damage, aside.name)  # fmt: skip
            os.rename(d, aside)
            _fsync_dir(self.root)
            self.set_aside.append(d.name)
            return None
        if good_end < size:
            log.warning("session %s: cutting a torn tail of %d bytes", d.name, size - good_end)
            with open(path, "r+b") as f:
                f.truncate(good_end)
                os.fsync(f.fileno())
            self.cut_tails += 1
        crcs = tuple(c for _, c in ends)
        return Recovered(
            d.name, tuple(records), size - good_end, tuple(e for e, _ in ends), crcs, used_at
        )

    def _aside_name(self, session_id: str) -> Path:
        """``.corrupt-<id>``, or ``.corrupt-<id>-<n>`` when an earlier one is still there."""
        path, n = self.root / f".corrupt-{session_id}", 1
        while path.exists():
            path, n = self.root / f".corrupt-{session_id}-{n}", n + 1
        return path

    def drop_checkpoint(self, session_id: str) -> None:
        """Remove a session's checkpoint durably (one that no longer stands for its log
        must not be taken later, when the log has grown back to its length)."""
        path = self.root / session_id / _CHECKPOINT
        if path.exists():
            path.unlink()
            _fsync_dir(path.parent)

    def read_checkpoint(self, session_id: str) -> dict[str, Any] | None:
        """The session's checkpoint body (`SessionLog.write_checkpoint`), or None when
        there is none or it does not pass its checks (then the log is replayed whole)."""
        path = self.root / session_id / _CHECKPOINT
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as e:
            log.warning("session %s: checkpoint unreadable (%s); replaying its log", session_id, e)
            return None
        rec, end = _record_at(data, 0) if len(data) >= _HEADER.size else (None, 0)
        if rec is None or end != len(data):
            log.warning("session %s: checkpoint damaged; replaying its whole log", session_id)
            return None
        return rec

    def open_log(self, session_id: str) -> SessionLog:
        return SessionLog(self.root / session_id)


def _read_log(path: Path) -> tuple[list[dict[str, Any]], int, int, str, list[tuple[int, int]]]:
    """Records up to the first torn or bad one, the byte offset where they end, the file
    size, what is wrong beyond them ("" when nothing is, or the rest is a tail that may
    be cut: the file ends inside that record, or the rest is zeros), and each record's
    end offset and CRC.

    Raises:
        OSError: the log cannot be read.
    """
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    ends: list[tuple[int, int]] = []
    off = 0
    while off + _HEADER.size <= len(data):
        rec, end = _record_at(data, off)
        if rec is None:
            if _valid_records_after(data, off + 1):
                return records, off, len(data), "a corrupt record before valid ones", ends
            if _torn(data, off, end):
                return records, off, len(data), "", ends  # what a crash leaves: cut
            return records, off, len(data), "a complete last record that fails its check", ends
        records.append(rec)
        ends.append((end, _HEADER.unpack_from(data, off)[1]))
        off = end
    return records, off, len(data), "", ends


def _record_at(data: bytes, off: int) -> tuple[dict[str, Any] | None, int]:
    """The record whose header starts at ``off`` (None if it runs past the end of the
    file, fails its CRC or is not a msgpack map) and the offset where it ends."""
    n, crc = _HEADER.unpack_from(data, off)
    end = off + _HEADER.size + n
    if end > len(data):
        return None, end
    body = memoryview(data)[off + _HEADER.size : end]
    if zlib.crc32(body) != crc:
        return None, end
    try:  # what was appended was within the limits then; do not refuse it now
        rec = wire.unpackb(bytes(body), max_bytes=len(body))
    except wire.WireError:
        return None, end
    return (rec if isinstance(rec, dict) else None), end


_BLOCK = 512
"""A power cut can leave whole blocks of an unfinished append as zeros (sector size)."""


def _torn(data: bytes, off: int, end: int) -> bool:
    """Whether the bad last record at ``off`` (declared end ``end``) is what a crash
    leaves: the file ends inside it (and it is not a complete record whose length field
    alone is damaged), or from ``off`` on, or from a block boundary inside it to the end
    of the file, there are only zeros."""
    n = len(data)
    if end > n:
        _, crc = _HEADER.unpack_from(data, off)
        whole = memoryview(data)[off + _HEADER.size :]
        return not (len(whole) and zlib.crc32(whole) == crc)  # a bad length, not a tear
    start = off + len(data[off:].rstrip(b"\0"))  # where the trailing zeros begin
    boundary = -(-start // _BLOCK) * _BLOCK  # the first block boundary at or after it
    return start == off or boundary < n


def _is_map_start(byte: int) -> bool:
    return 0x80 <= byte <= 0x8F or byte in (0xDE, 0xDF)


def _valid_records_after(data: bytes, start: int) -> bool:
    """Whether, from some offset at or after ``start``, well-formed records (maps with an
    ``op``) follow one another exactly to the end of the file: what tells damage in the
    middle of a log (acknowledged records after it) from a torn tail (whose bytes may
    happen to hold a record-shaped run, but not one that ends the file). Headers are
    walked first (cheap) and bodies checked only on a chain that ends the file; both
    are remembered per offset, so the scan stays linear in the records after the damage.
    """
    n_data = len(data)
    ends_file: dict[int, bool] = {n_data: True}  # a header chain from here ends the file
    good: dict[int, bool] = {n_data: True}  # ... and every record on it is well-formed

    def chain_ends(off: int) -> bool:
        path, pos = [], off
        while pos not in ends_file:
            if pos + _HEADER.size >= n_data:
                ends_file[pos] = False
                break
            n, _ = _HEADER.unpack_from(data, pos)
            nxt = pos + _HEADER.size + n
            if n == 0 or nxt > n_data or not _is_map_start(data[pos + _HEADER.size]):
                ends_file[pos] = False
                break
            path.append((pos, nxt))
            pos = nxt
        for p, nxt in reversed(path):
            ends_file[p] = ends_file[nxt]
        return ends_file[off]

    def well_formed(off: int) -> bool:
        path, pos = [], off
        while pos not in good:
            path.append(pos)
            n, _ = _HEADER.unpack_from(data, pos)
            pos = pos + _HEADER.size + n
        ok = good[pos]
        for p in reversed(path):
            ok = ok and (rec := _record_at(data, p)[0]) is not None and "op" in rec
            good[p] = ok
        return good[off]

    for off in range(start, n_data - _HEADER.size):
        if not _is_map_start(data[off + _HEADER.size]):
            continue
        if chain_ends(off) and well_formed(off):
            return True
    return False
