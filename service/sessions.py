"""Belief sessions: the in-memory state of one scene and the rules for changing it.

A `Session` holds an immutable snapshot (model belief state + observation grid state);
an update computes a new snapshot purely, makes it durable in the session's log, and
only then swaps it in. So a request that fails (bad input, model error, full disk)
changes nothing, and readers (belief, predict) always see one consistent snapshot.

Shapes: N objects, T frames, G grid frames, C joint classes.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

import numpy as np

from service import wire
from service.lanes import Lane, Pool
from service.model import Backend
from service.resample import GridState, grid_frames_completed, resample_frames
from service.store import SessionLog

log = logging.getLogger(__name__)


def _encode(v: Any) -> Any:
    """A value of a snapshot as plain msgpack: dataclasses as maps of their fields,
    arrays as ndarray maps (read-only kept), torch tensors and tuples tagged."""
    import torch

    if is_dataclass(v) and not isinstance(v, type):
        return {"fields": {f.name: _encode(getattr(v, f.name)) for f in fields(v)}}
    if isinstance(v, np.ndarray):
        return {"array": wire.encode_array(v), "readonly": not v.flags.writeable}
    if isinstance(v, torch.Tensor):
        return {"tensor": wire.encode_array(v.detach().cpu().numpy())}
    if isinstance(v, tuple):
        return {"tuple": [_encode(x) for x in v]}
    if isinstance(v, np.generic):
        return v.item()
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise TypeError(f"cannot checkpoint a {type(v).__name__}")


def _decode(obj: Any, cls: type | None = None) -> Any:
    """The inverse of `_encode`; ``cls``: the dataclass a ``fields`` map is (the only
    classes built are the ones the caller names, never one the data names)."""
    import torch

    if not isinstance(obj, dict):
        return obj
    if "fields" in obj:
        if cls is None:
            raise ValueError("a dataclass in a checkpoint where none is expected")
        names = {f.name for f in fields(cls)}
        if set(obj["fields"]) != names:
            raise ValueError(f"checkpoint fields {sorted(obj['fields'])} are not {cls.__name__}'s")
        return cls(**{k: _decode(v) for k, v in obj["fields"].items()})
    if "array" in obj:
        a = wire.decode_array(obj["array"]).copy()
        a.flags.writeable = not obj["readonly"]
        return a
    if "tensor" in obj:
        return torch.from_numpy(wire.decode_array(obj["tensor"]).copy())
    if "tuple" in obj:
        return tuple(_decode(x) for x in obj["tuple"])
    raise ValueError(f"unknown checkpoint value {sorted(obj)}")


@dataclass(frozen=True)
class Snapshot:
    """What a session knows at one instant (never mutated, replaced whole)."""

    model_state: Any
    grid: GridState
    n_frames: int  # grid frames fed to the model
    frames_received: int
    last_grid_pos: np.ndarray  # (N, 2) positions at the last grid frame (or the scene's)
    last_grid_hand: np.ndarray | None  # (2,) pusher at the last grid frame

    def to_checkpoint(self) -> dict[str, Any]:
        """This snapshot as plain msgpack (`from_checkpoint` rebuilds it exactly)."""
        return {
            "model_state": _encode(self.model_state), "grid": _encode(self.grid),
            "n_frames": self.n_frames, "frames_received": self.frames_received,
            "last_grid_pos": _encode(self.last_grid_pos),
            "last_grid_hand": _encode(self.last_grid_hand),
        }  # fmt: skip

    @classmethod
    def from_checkpoint(cls, obj: dict[str, Any], state_cls: type) -> Snapshot:
        """Rebuild a snapshot; ``state_cls``: the model state's class (the backend's).

        Raises:
            ValueError, KeyError, TypeError, WireError: not a checkpoint of such a snapshot.
        """
        return cls(
            _decode(obj["model_state"], state_cls), _decode(obj["grid"], GridState),
            int(obj["n_frames"]), int(obj["frames_received"]),
            _decode(obj["last_grid_pos"]), _decode(obj["last_grid_hand"]),
        )  # fmt: skip


class Session:
    """One belief session: scene, snapshot, log, ordered lane for its updates."""

    def __init__(
        self,
        session_id: str,
        scene: wire.Scene,
        backend: Backend,
        created_at: float,
        log_: SessionLog,
        pool: Pool,
        checkpoint_every: int = 0,
        mark_every_s: float = 60.0,
    ) -> None:
        self.id = session_id
        self.mark_every_s = mark_every_s  # how often a use without an append marks the log
        self.checkpoint_every = checkpoint_every
        self.n_records = 1  # records in the log (the create record first)
        self.last_crc = 0  # the CRC of the log's last record (what a checkpoint names)
        self.checkpointed = 0  # n_records when the last checkpoint was written
        self.scene = scene
        self.backend = backend
        self.created_at = created_at
        self.log = log_
        self.lane = Lane(pool)
        self.snapshot = Snapshot(
            model_state=backend.new_state(scene),
            grid=GridState(),
            n_frames=0,
            frames_received=0,
            last_grid_pos=np.asarray(scene.positions, dtype=np.float64),
            last_grid_hand=None,
        )
        self.closed = False
        self.last_used = time.monotonic()
        self._marked = self.last_used  # when the log's mtime was last set (monotonic)
        self.put_errors = 0
        self.last_put_error = ""
        self.declarations: list[Any] = []  # zenoh queryable/subscriber of this session
        self._lock = threading.Lock()

    @property
    def n_objects(self) -> int:
        return len(self.scene.object_ids)

    def touch(self) -> None:
        """The session was used now: reset its idle clock, and every ``mark_every_s`` set
        its log's mtime, which a restart reads back as its last use."""
        now = time.monotonic()
        self.last_used = now
        if now - self._marked >= self.mark_every_s:
            self._marked = now
            self.log.mark_used()

    def set_idle(self, idle_s: float) -> None:
        """Start the idle clock ``idle_s`` seconds ago (a restart carrying it over); the
        log keeps its time until `anchor`."""
        self.last_used = self._marked = time.monotonic() - max(0.0, idle_s)

    def anchor(self) -> None:
        """Set the log's mtime to the last use on this service's clock, so that the next
        restart counts from there and not over the time no service ran (done once the
        service is about to beat: a start stopped before that leaves the logs as found)."""
        self._marked = self.last_used
        self.log.mark_used(time.time() - (time.monotonic() - self.last_used))

    def advance(
        self, frames: wire.Frames, new_push: bool = False, max_grid_frames: int | None = None
    ) -> Snapshot:
        """The snapshot after ``frames`` (pure: nothing in the session changes).

        ``new_push``: the frames begin a new push (`wire.ObserveRequest`): the grid restarts
        at ``frames.t[0]`` and the model gets the flag with this call's grid frames.
        ``max_grid_frames``: most model-grid frames the call may complete (None: any; a
        replay rebuilds what was accepted).

        Raises:
            WireError: STALE_FRAMES when ``frames.t[0]`` is not after the last frame;
                TOO_LARGE on ``frames.t`` when the frames (with the gap since the last
                one) span more than ``max_grid_frames`` grid frames.
        """
        snap = self.snapshot
        last_t = snap.grid.last_t
        if last_t is not None and not frames.t[0] > last_t:
            raise wire.WireError(
                wire.ErrorCode.STALE_FRAMES,
                f"t = {float(frames.t[0])} is not after the last accepted frame's t = {last_t}",
                "frames.t[0]",
            )
        if max_grid_frames is not None:
            dt = self.backend.frame_dt
            n = grid_frames_completed(snap.grid, frames.t, dt, new_push)
            if n > max_grid_frames:
                raise wire.WireError(
                    wire.ErrorCode.TOO_LARGE,
                    f"these frames span {n} model frames of {dt} s since the last one "
                    f"(at most {max_grid_frames}); after a gap, start a new push "
                    f"(new_push: true)",
                    "frames.t",
                )
        grid, gt, gp, gh = resample_frames(
            snap.grid, frames.t, frames.positions, frames.pusher, self.backend.frame_dt, new_push
        )
        if len(gt) == 0:  # never on a new push: its first frame is a grid frame
            state, pos, hand = snap.model_state, snap.last_grid_pos, snap.last_grid_hand
        else:
            state = self.backend.observe(snap.model_state, gp, gh, new_push)
            pos, hand = gp[-1], gh[-1]
        return Snapshot(
            state, grid, snap.n_frames + len(gt), snap.frames_received + len(frames.t), pos, hand
        )

    def observe(
        self, frames: wire.Frames, new_push: bool = False, max_grid_frames: int | None = None
    ) -> Snapshot:
        """Advance, persist (fsync) and swap in; call only from this session's lane."""
        new = self.advance(frames, new_push, max_grid_frames)
        rec: dict[str, Any] = {"op": "observe", "frames": frames.to_wire()}
        if new_push:  # omitted otherwise: logs written before the flag replay unchanged
            rec["new_push"] = True
        self.last_crc = self.log.append(rec)
        self.n_records += 1
        self.snapshot = new
        self._marked = time.monotonic()  # the append set the log's mtime
        self.touch()
        if self.checkpoint_every and self.n_records - self.checkpointed >= self.checkpoint_every:
            self.write_checkpoint()
        return new

    def write_checkpoint(self) -> None:
        """Write the snapshot beside the log, with the log's record count and length it
        stands for (an optimisation: a failure is logged, the log stays the truth)."""
        try:
            body = {
                "op": "checkpoint", "records": self.n_records, "log_bytes": self.log.size(),
                "last_crc": self.last_crc, "state_id": self.backend.state_id,
                "snapshot": self.snapshot.to_checkpoint(),
            }  # fmt: skip
            self.log.write_checkpoint(body)
        except Exception as e:  # the record is durable already: never fail the call for it
            log.warning("session %s: checkpoint not written (%s)", self.id, e)
            return
        self.checkpointed = self.n_records

    def restore_checkpoint(
        self, ck: dict[str, Any] | None, ends: tuple[int, ...], crcs: tuple[int, ...]
    ) -> int:
        """Take the snapshot of checkpoint ``ck`` (`Store.read_checkpoint`) when it stands
        for a prefix of this log (``ends``, ``crcs``: the byte length after each record and
        its CRC; the checkpoint names the count, the length and its last record's CRC) and
        was made by this model; returns how many records it covers (0: it was not taken;
        the caller drops it), the first record index left to replay being max(1, that)."""
        if ck is None:
            return 1
        try:
            k = int(ck["records"])
            if not 1 <= k <= len(ends) or ends[k - 1] != int(ck["log_bytes"]):
                raise ValueError(f"it stands for {k} records, the log holds {len(ends)}")
            if crcs[k - 1] != int(ck["last_crc"]):
                raise ValueError(f"its record {k} is not the log's")
            if ck["state_id"] != self.backend.state_id:
                raise ValueError(f"made by {ck['state_id']}, not {self.backend.state_id}")
            snap = Snapshot.from_checkpoint(ck["snapshot"], type(self.snapshot.model_state))
        except (KeyError, TypeError, ValueError, wire.WireError) as e:
            log.warning("session %s: checkpoint not used (%s); replaying its log", self.id, e)
            return 0
        self.snapshot = snap
        self.checkpointed = k
        return k

    def belief_reply(self, snap: Snapshot | None = None) -> wire.BeliefReply:
        snap = snap or self.snapshot
        p = self.backend.belief(snap.model_state)
        return wire.BeliefReply.from_probabilities(
            self.id,
            self.backend.joint_classes,
            self.scene.object_ids,
            p,
            snap.n_frames,
            snap.frames_received,
            snap.grid.last_t,
        )

    def info(self, instance_id: str) -> wire.SessionInfo:
        snap = self.snapshot
        return wire.SessionInfo(
            session_id=self.id,
            instance_id=instance_id,
            object_ids=self.scene.object_ids,
            n_frames=snap.n_frames,
            frames_received=snap.frames_received,
            last_t=snap.grid.last_t,
            created_at=self.created_at,
            idle_s=round(time.monotonic() - self.last_used, 3),
            put_errors=self.put_errors,
            last_put_error=self.last_put_error,
        )

    def replay(self, records: tuple[dict[str, Any], ...], limits: wire.Limits) -> None:
        """Rebuild the snapshot from a recovered log (records after the create record)."""
        for k, rec in enumerate(records):
            if rec.get("op") != "observe":
                raise ValueError(f"record {k}: unknown op {rec.get('op')!r}")
            frames = wire.Frames.from_wire(rec["frames"], self.n_objects, limits)
            new_push = rec.get("new_push", False)
            if not isinstance(new_push, bool):
                raise ValueError(f"record {k}: new_push must be a bool, got {new_push!r}")
            self.snapshot = self.advance(frames, new_push)
