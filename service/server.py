"""The BRDPN belief service over Zenoh: a thin shell (decode -> validate -> call -> encode).

Keys (``P`` = prefix, default ``brdpn/v1``; docs/PROTOCOL.md has every field):

    P/info, P/health, P/sessions/create, P/sessions/list      any instance
    P/instance/<iid>/{info,health,create,list}                one given instance
    P/session/<sid>/{observe,belief,predict,plan,explore,close}   the session's owner only
    P/session/<sid>/frames                                    put: stream frames
    P/session/*/*     (incomplete) every instance: not_found for sessions nobody owns
    P/instances/<iid>                                         liveliness token

Each session's keys are declared by the instance that owns it, so Zenoh routes them to
their owner (also across routers and machines). The Zenoh callbacks only route: health
and info are answered on the spot, everything else runs on the worker pool (updates of
one session through its ordered lane). Every failure is answered with ``reply_err``
carrying an `service.wire.ErrorReply`; nothing stored changes on a failed request.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import numpy as np
import zenoh

from service import planning, wire
from service.lanes import Pool
from service.model import Backend, compile_physics, load_backend
from service.resample import n_straight_frames, n_timed_frames, straight_path, timed_path
from service.sessions import Session
from service.settings import ServiceConfig, load_settings, settings_from_dict
from service.store import BrokenLog, Recovered, StateDirInUseError, StateLock, Store
from service.zconf import effective, zenoh_config

log = logging.getLogger("brdpn.service")

SERVICE_VERSION = "0.1.0"
SESSION_OPS = ("observe", "belief", "predict", "plan", "explore", "close")
GLOBAL_OPS = ("info", "health", "create", "list")
WILDCARD_OPS = ("info", "health", "list")
"""The operations a query with a wildcard key expression may reach (read-only and cheap);
any other operation reached by one is refused, so that one ``get`` on ``P/session/*/close``
cannot close every session (Zenoh hands a wildcard query to every matching queryable)."""


def _wildcard(query: zenoh.Query) -> bool:
    """Whether the query's key expression has a wildcard (``*``, ``**`` or ``$*``)."""
    return "*" in str(query.key_expr)


def _refuse_wildcard(query: zenoh.Query) -> None:
    msg = (
        f"wildcard key expression {str(query.key_expr)!r}: only {WILDCARD_OPS} answer one;"
        " name the session or instance and the operation"
    )
    _safe(lambda: _Reply(query).err(wire.ErrorCode.INVALID_FIELD, msg, "key"))


# Replayed logs were validated when written; do not refuse them if limits were lowered since.
_REPLAY_LIMITS = wire.Limits(max_frames_per_call=2**62, max_coordinate_m=math.inf)


class _Reply:
    """Answers one query exactly once (ok or err) and finalises it.

    A successful reply carries ``key`` (the concrete key of the operation that answered,
    which intersects the query's) when given, else the query's own key expression: so the
    replies to one wildcard query (``P/*``, ``P/instance/*/info``) say which operation and
    instance each came from.
    """

    def __init__(self, query: zenoh.Query, key: str | None = None) -> None:
        self.query = query
        self.key = key

    def ok(self, msg: Any) -> None:
        self.query.reply(
            self.key or self.query.key_expr,
            wire.packb(msg.to_wire()),
            encoding=zenoh.Encoding(wire.ENCODING),
        )

    def err(self, code: wire.ErrorCode, message: str, field: str = "") -> None:
        body = wire.ErrorReply(code.value, message, field).to_wire()
        self.query.reply_err(wire.packb(body), encoding=zenoh.Encoding(wire.ERROR_ENCODING))


class Service:
    """One service instance. Use as a context manager or call `start` / `close`."""

    def __init__(self, config: ServiceConfig, backend: Backend | None = None) -> None:
        self.config = config
        self.limits = config.limits
        self.keys = wire.Keys(config.prefix)
        self.instance_id = config.instance_id or secrets.token_hex(8)
        self.backend = backend or load_backend(
            config.model, allow_untrained=config.allow_untrained_fallback
        )
        self.store = Store(config.state_dir)
        self.unrecovered: list[str] = []  # stored sessions that failed to replay
        self.recovered_other_model = 0  # sessions replayed with a model other than theirs
        self.records_replayed = 0  # log records replayed at start (after any checkpoint)
        self.pool = Pool(config.workers, config.limits.max_queued)
        self.sessions: dict[str, Session] = {}
        self._lock = threading.Lock()  # guards self.sessions, _retiring and session creation
        self._retiring: set[str] = set()  # dropped sessions whose keys are still declared
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None
        self.zsession: zenoh.Session | None = None
        self._state_lock: StateLock | None = None
        self.started_at = time.monotonic()
        self._recovering = True  # replaying stored sessions (health says so)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Service:
        """Lock the state directory, open Zenoh, rebuild stored sessions, declare keys and
        the liveliness token.

        Raises:
            StateDirInUseError: another service holds the state directory.
        """
        self._state_lock = StateLock(self.config.state_dir)
        try:
            self._state_lock.write_instance(self.instance_id)
            return self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> Service:
        import torch

        torch.set_num_threads(self.config.torch_threads)
        self.backend.set_rollout_workers(self.config.rollout_workers)  # 0: resolved now
        self.backend.warm_up()
        if self.config.compile_model:
            compile_physics(self.backend)
        conf = zenoh_config(
            self.config.zenoh_config,
            mode=self.config.mode,
            listen=self.config.listen,
            connect=self.config.connect,
        )
        self.zsession = zenoh.open(conf)
        z, k = self.zsession, self.keys
        # info and health first: while the stored sessions replay, health says "recovering"
        for key, op in ((k.info(), "info"), (k.health(), "health")):
            self._declared.append(
                z.declare_queryable(key, self._global_handler(op, key), complete=True)
            )
        self._recover()
        for key, op in ((k.create(), "create"), (k.list(), "list")):
            self._declared.append(
                z.declare_queryable(key, self._global_handler(op, key), complete=True)
            )
        self._declared.append(
            z.declare_queryable(
                f"{k.prefix}/instance/{self.instance_id}/*", self._on_instance_query, complete=True
            )
        )
        # not complete: a session's own (complete) queryable is the best match wherever it is
        self._declared.append(
            z.declare_queryable(k.session("*", "*"), self._on_unknown_session, complete=False)
        )
        self._declared.append(z.liveliness().declare_token(k.liveliness(self.instance_id)))
        self._recovering = False  # everything declared: health says ok / degraded from now
        assert self._state_lock is not None
        with self._lock:
            recovered = list(self.sessions.values())
        for sess in recovered:  # logs re-anchored to this start's clock, then the beat:
            sess.anchor()  # a stop between the two under-counts idle time, never over
        self._state_lock.go_live()  # from here on the heartbeat counts as time served
        self._reaper = threading.Thread(target=self._reap_loop, name="brdpn-reaper", daemon=True)
        self._reaper.start()
        log.info(
            "brdpn-service ready: instance %s, prefix %s, model %s (trained=%s), %d sessions",
            self.instance_id,
            k.prefix,
            self.backend.name,
            self.backend.trained,
            len(self.sessions),
        )
        return self

    def close(self) -> None:
        """Stop answering, let running work finish, close Zenoh (sessions stay on disk)."""
        self._stop.set()
        for d in self._declared:
            _undeclare(d)
        with self._lock:
            for s in self.sessions.values():
                for d in s.declarations:
                    _undeclare(d)
        self.pool.shutdown()
        with self._lock:
            for s in self.sessions.values():
                s.log.close()
        if self.zsession is not None:
            self.zsession.close()
            self.zsession = None
        if self._state_lock is not None:
            self._state_lock.release()
            self._state_lock = None

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _recover(self) -> None:
        """Rebuild every stored session; the ones that cannot be are counted in ``info``'s
        load (``unrecovered_sessions``: moved aside as corrupt, or failing to replay) and
        those written by another model (``recovered_other_model``) are logged."""
        now = (self.backend.name, self.backend.info.version)
        for rec in self.store.recover():
            sess_log = None
            try:
                first = rec.records[0]
                scene = wire.Scene.from_wire(
                    first["scene"], _replay_limits(self.limits), self.backend.supported
                )
                sess_log = self.store.open_log(rec.session_id)
                sess = Session(
                    rec.session_id, scene, self.backend, float(first["created_at"]), sess_log,
                    self.pool, self.config.checkpoint_every, self._mark_every_s(),
                )  # fmt: skip
                ck = self.store.read_checkpoint(rec.session_id)
                k = sess.restore_checkpoint(ck, rec.ends, rec.crcs)
                if k == 0:  # refused: never to be taken later, when the log regrew
                    self.store.drop_checkpoint(rec.session_id)
                    k = 1
                sess.replay(rec.records[k:], _REPLAY_LIMITS)
                sess.n_records, sess.last_crc = len(rec.records), rec.crcs[-1]
                self.records_replayed += len(rec.records) - k
                sess.set_idle(self._idle_before(rec))
            except Exception:
                log.exception("session %s could not be rebuilt; left on disk", rec.session_id)
                self.unrecovered.append(rec.session_id)
                if sess_log is not None:
                    sess_log.close()
                continue
            made_by = (first.get("model"), first.get("model_version"))
            if made_by[0] != now[0] or made_by[1] not in (None, now[1]):
                log.warning(
                    "session %s was created with model %s (version %s) and is replayed with "
                    "%s (version %s): its belief may differ from the one its caller saw",
                    rec.session_id, made_by[0], made_by[1], now[0], now[1],
                )  # fmt: skip
                self.recovered_other_model += 1
            with self._lock:  # held before its keys exist, so a close can always drop it
                self.sessions[sess.id] = sess
            self._declare_session(sess)
            log.info("recovered session %s (%d frames)", sess.id, sess.snapshot.n_frames)

    def _mark_every_s(self) -> float:
        """How often a used session marks its log (its idle time across a restart is
        at most this much short)."""
        return min(60.0, self.config.idle_timeout_s / 20)

    def _idle_before(self, rec: Recovered) -> float:
        """How long a stored session had been idle while a service last ran: from its
        log's last use to that service's last heartbeat (time with no service running
        does not count; 0 when either is unknown or the clock went back)."""
        alive = self._state_lock.last_alive if self._state_lock is not None else None
        if alive is None or rec.used_at is None:
            return 0.0
        return max(0.0, alive - rec.used_at)

    def _declare_session(self, sess: Session) -> None:
        assert self.zsession is not None
        z, k = self.zsession, self.keys
        sess.declarations = [
            z.declare_queryable(
                k.session(sess.id, "*"), self._session_handler(sess), complete=True
            ),
            z.declare_subscriber(k.session(sess.id, "frames"), self._frames_handler(sess)),
        ]

    # ------------------------------------------------------------------ routing (zenoh threads)

    def _global_handler(self, op: str, key: str) -> Callable[[zenoh.Query], None]:
        return lambda q: self._route_global(op, q, key)

    def _on_instance_query(self, query: zenoh.Query) -> None:
        op = str(query.key_expr).rsplit("/", 1)[-1]
        if "*" in op:  # P/instance/<iid>/*, P/**: one query object for all four operations
            _safe(
                lambda: _Reply(query).err(
                    wire.ErrorCode.INVALID_FIELD,
                    f"wildcard operation in {str(query.key_expr)!r}: name one of {GLOBAL_OPS}"
                    f" (P/instance/*/info reaches every instance's info)",
                    "key",
                )
            )
            return
        if op not in GLOBAL_OPS:
            _safe(
                lambda: _Reply(query).err(
                    wire.ErrorCode.UNKNOWN_OPERATION,
                    f"unknown operation {op!r} (one of {GLOBAL_OPS})",
                    "key",
                )
            )
            return
        self._route_global(op, query, f"{self.keys.prefix}/instance/{self.instance_id}/{op}")

    def _on_unknown_session(self, query: zenoh.Query) -> None:
        """Answer ``not_found`` for a session key this instance does not hold.

        Zenoh routes a session's keys to the owner's complete queryable; this incomplete
        one on ``P/session/*/*`` is reached from other instances only when no instance owns
        the session (or by a query with target ALL). On the owner itself Zenoh hands a
        query to both queryables, so the owner stays silent here while the session's own
        keys are declared (also while a closed session's keys are being undeclared: they
        answer ``not_found`` themselves).
        """
        if _wildcard(query):  # every session's own queryable refuses it too
            _refuse_wildcard(query)
            query.drop()
            return
        sid = str(query.key_expr).split("/")[-2]
        with self._lock:
            held = sid in self.sessions or sid in self._retiring
        if not held:
            if (
                sid in self.store.set_aside
                or sid in self.store.unreadable
                or (sid in self.unrecovered)
            ):
                why = (
                    "its stored log is damaged or unreadable: it was not loaded at start "
                    "(info load.unrecovered_sessions; the service log says why)"
                )
            else:
                why = "closed, expired or never created"
            _safe(
                lambda: _Reply(query).err(
                    wire.ErrorCode.NOT_FOUND,
                    f"no session {sid!r} on instance {self.instance_id} ({why})",
                    "session",
                )
            )
        query.drop()  # finalise now: the caller need not wait for a timeout

    def _route_global(self, op: str, query: zenoh.Query, key: str) -> None:
        """Serve a global operation; ``key``: the concrete key its reply carries."""
        if op not in WILDCARD_OPS and _wildcard(query):
            _refuse_wildcard(query)
            return
        if op in ("info", "health"):  # cheap: answered here so a busy pool never delays them
            fn = self._op_info if op == "info" else self._op_health
            self._serve(query, fn, empty=True, key=key)
        elif op == "create":
            self._submit(query, lambda: self._serve(query, self._op_create, key=key))
        else:
            self._submit(query, lambda: self._serve(query, self._op_list, empty=True, key=key))

    def _session_handler(self, sess: Session) -> Callable[[zenoh.Query], None]:
        def handler(query: zenoh.Query) -> None:
            if _wildcard(query):
                _refuse_wildcard(query)
                return
            op = str(query.key_expr).rsplit("/", 1)[-1]
            if op == "observe":
                self._submit(
                    query,
                    lambda: self._serve(query, lambda o: self._op_observe(sess, o)),
                    lane=sess,
                )
            elif op == "close":
                self._submit(
                    query,
                    lambda: self._serve(query, lambda o: self._op_close(sess, o), empty=True),
                    lane=sess,
                )
            elif op == "belief":
                self._submit(
                    query,
                    lambda: self._serve(query, lambda o: self._op_belief(sess, o), empty=True),
                )
            elif op == "predict":
                self._submit(query, lambda: self._serve(query, lambda o: self._op_predict(sess, o)))
            elif op in ("plan", "explore"):
                ex = op == "explore"
                self._submit(
                    query, lambda: self._serve(query, lambda o: self._op_plan(sess, o, ex))
                )
            else:
                msg = (
                    f"{op!r} is put-only: publish frames there"
                    if op == "frames"
                    else f"unknown operation {op!r} (one of {SESSION_OPS})"
                )
                _safe(lambda: _Reply(query).err(wire.ErrorCode.UNKNOWN_OPERATION, msg, "key"))

        return handler

    def _frames_handler(self, sess: Session) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            if "*" in str(sample.key_expr):  # a put on P/session/*/frames reaches every session
                self._put_failed(
                    sess,
                    wire.WireError(
                        wire.ErrorCode.INVALID_FIELD,
                        f"frames put on the wildcard key {str(sample.key_expr)!r} ignored",
                        "key",
                    ),
                )
                return
            data = sample.payload.to_bytes()
            if self.pool.full():
                self._put_failed(sess, wire.WireError(wire.ErrorCode.OVERLOADED, "queue full"))
                return
            sess.lane.submit(lambda: self._put_frames(sess, data))

        return handler

    def _submit(
        self, query: zenoh.Query, task: Callable[[], None], lane: Session | None = None
    ) -> None:
        if self.pool.full():
            _safe(
                lambda: _Reply(query).err(
                    wire.ErrorCode.OVERLOADED,
                    f"{self.pool.queued + self.pool.waiting} queries queued; retry later",
                )
            )
            return
        (lane.lane.submit if lane is not None else self.pool.submit)(task)

    # ------------------------------------------------------------------ serving (workers)

    def _serve(
        self,
        query: zenoh.Query,
        fn: Callable[[dict[str, Any]], Any],
        empty: bool = False,
        key: str | None = None,
    ) -> None:
        """Decode, run ``fn``, reply (on ``key``, default the query's key expression);
        every failure becomes a structured ``reply_err``."""
        r = _Reply(query, key)
        try:
            with query:
                try:
                    data = query.payload.to_bytes() if query.payload is not None else b""
                    if not data and empty:
                        obj: Any = {"schema_version": wire.SCHEMA_VERSION}
                    else:
                        obj = wire.unpackb(data, self.limits.max_payload_bytes)
                    wire.check_schema_version(obj)
                    r.ok(fn(obj))
                except wire.WireError as e:
                    r.err(e.code, e.message, e.field)
                except Exception as e:  # a bug: answer, log, keep serving
                    log.exception("internal error serving %s", query.key_expr)
                    r.err(wire.ErrorCode.INTERNAL, f"{type(e).__name__}: {e}")
        except Exception:
            log.exception("could not answer a query on %s", query.key_expr)

    def _op_info(self, obj: dict[str, Any]) -> wire.InfoReply:
        wire.EmptyRequest.from_wire(obj)
        return wire.InfoReply(
            service_version=SERVICE_VERSION,
            protocol=wire.PROTOCOL,
            instance_id=self.instance_id,
            models=(self.backend.info,),
            limits=self.limits.to_wire(),
            load=self._load(),
            operations=GLOBAL_OPS + SESSION_OPS + ("frames",),
        )

    def _load(self) -> dict[str, Any]:
        return {
            "sessions": len(self.sessions),
            "in_flight": self.pool.running,
            "queued": self.pool.queued + self.pool.waiting,
            "unrecovered_sessions": (
                len(self.store.set_aside) + len(self.store.unreadable) + len(self.unrecovered)
            ),
            "torn_tails_cut": self.store.cut_tails,
            "records_replayed": self.records_replayed,
            "recovered_other_model": self.recovered_other_model,
            "served": self.pool.served,
            "uptime_s": round(time.monotonic() - self.started_at, 3),
            "idle_timeout_s": self.config.idle_timeout_s,
            "workers": self.config.workers,
            "rollout_workers": self.backend.rollout_workers,
        }

    def _op_health(self, obj: dict[str, Any]) -> wire.HealthReply:
        wire.EmptyRequest.from_wire(obj)
        if self._stop.is_set():
            status = "stopping"
        elif self._recovering:
            status = "recovering"
        else:
            status = "ok" if self.backend.trained else "degraded"
        return wire.HealthReply(
            status,
            self.instance_id,
            round(time.monotonic() - self.started_at, 3),
            len(self.sessions),
            self.pool.running,
            self.pool.queued + self.pool.waiting,
        )

    def _op_create(self, obj: dict[str, Any]) -> wire.CreateReply:
        req = wire.CreateRequest.from_wire(obj, self.limits, self.backend.supported)
        with self._lock:
            if len(self.sessions) >= self.limits.max_sessions:
                raise wire.WireError(
                    wire.ErrorCode.LIMIT_REACHED,
                    f"this instance holds its maximum of {self.limits.max_sessions} sessions",
                )
            sid = secrets.token_hex(16)
            created_at = time.time()
            first = {
                "op": "create",
                "scene": req.scene.to_wire(),
                "created_at": created_at,
                "model": self.backend.name,
                "model_version": self.backend.info.version,
            }
            sess_log = self.store.create(sid, first)
            try:
                sess = Session(
                    sid, req.scene, self.backend, created_at, sess_log, self.pool,
                    self.config.checkpoint_every, self._mark_every_s(),
                )  # fmt: skip
                self._declare_session(sess)
            except Exception:
                sess_log.close()
                self.store.delete(sid)
                raise
            self.sessions[sid] = sess
        log.info("created session %s (%d objects)", sid, sess.n_objects)
        keys = {op: self.keys.session(sid, op) for op in (*SESSION_OPS, "frames")}
        return wire.CreateReply(sess.info(self.instance_id), keys)

    def _op_list(self, obj: dict[str, Any]) -> wire.ListReply:
        wire.EmptyRequest.from_wire(obj)
        with self._lock:
            sessions = list(self.sessions.values())
        return wire.ListReply(self.instance_id, tuple(s.info(self.instance_id) for s in sessions))

    def _live(self, sess: Session) -> None:
        if sess.closed:
            raise wire.WireError(
                wire.ErrorCode.NOT_FOUND, f"session {sess.id} is closed", "session"
            )

    def _op_observe(self, sess: Session, obj: dict[str, Any]) -> wire.BeliefReply:
        self._live(sess)
        req = wire.ObserveRequest.from_wire(obj, sess.n_objects, self.limits)
        snap = sess.observe(req.frames, req.new_push, self.limits.max_frames_per_call)
        return sess.belief_reply(snap)

    def _put_frames(self, sess: Session, data: bytes) -> None:
        try:
            self._live(sess)
            obj = wire.unpackb(data, self.limits.max_payload_bytes)
            wire.check_schema_version(obj)
            req = wire.ObserveRequest.from_wire(obj, sess.n_objects, self.limits)
            sess.observe(req.frames, req.new_push, self.limits.max_frames_per_call)
        except wire.WireError as e:
            self._put_failed(sess, e)
        except Exception as e:
            log.exception("internal error on frames put for session %s", sess.id)
            self._put_failed(sess, wire.WireError(wire.ErrorCode.INTERNAL, str(e)))

    def _put_failed(self, sess: Session, e: wire.WireError) -> None:
        sess.put_errors += 1
        sess.last_put_error = str(e)
        log.warning("session %s: frames put refused: %s", sess.id, e)

    def _op_belief(self, sess: Session, obj: dict[str, Any]) -> wire.BeliefReply:
        self._live(sess)
        wire.EmptyRequest.from_wire(obj)
        sess.touch()
        return sess.belief_reply()

    def _op_predict(self, sess: Session, obj: dict[str, Any]) -> wire.PredictReply:
        self._live(sess)
        sess.touch()  # at the start: a long predict must not let the session expire under it
        req = wire.PredictRequest.from_wire(obj, self.limits)
        snap = sess.snapshot
        dt, limit = self.backend.frame_dt, self.limits.max_predict_frames
        paths = []
        for k, c in enumerate(req.candidates):
            if isinstance(c, wire.StraightPush):
                n = n_straight_frames(c.start, c.end, c.speed, dt)
            else:
                n = n_timed_frames(c.t, dt)
            if n > limit:
                raise wire.WireError(
                    wire.ErrorCode.TOO_LARGE,
                    f"{n} model frames exceed max_predict_frames {limit}",
                    f"candidates[{k}]",
                )
            paths.append(
                straight_path(c.start, c.end, c.speed, dt)
                if isinstance(c, wire.StraightPush)
                else timed_path(c.t, c.xy, dt)
            )
        T = max(len(p) for p in paths) - 1
        work = len(paths) * (req.n_hypotheses + 1) * T
        if work > self.limits.max_predict_work:
            raise wire.WireError(
                wire.ErrorCode.TOO_LARGE,
                f"{len(paths)} candidates x {req.n_hypotheses + 1} hypotheses x {T} frames = "
                f"{work} model steps exceed max_predict_work {self.limits.max_predict_work}",
                "candidates",
            )
        batch = np.stack(
            [np.concatenate([p, np.repeat(p[-1:], T + 1 - len(p), axis=0)]) for p in paths]
        )
        pred = self.backend.predict(
            snap.model_state, batch, req.n_hypotheses, req.seed, sess.scene.positions
        )
        sess.touch()
        # rollouts are causal: frames 1..T_k of a padded path equal those of the path alone
        cands = tuple(
            wire.CandidatePrediction(
                p,
                pred.mean[k, : len(p) - 1],
                pred.std[k, : len(p) - 1],
                pred.most_likely[k, : len(p) - 1],
            )
            for k, p in enumerate(paths)
        )
        t0 = snap.grid.last_grid_time(dt)
        return wire.PredictReply(
            sess.id,
            dt,
            t0,
            sess.scene.object_ids,
            self.backend.joint_classes,
            cands,
            pred.hypotheses,
            pred.weights,
            req.seed,
        )

    def _op_plan(self, sess: Session, obj: dict[str, Any], explore: bool) -> wire.PlanReply:
        self._live(sess)
        q = wire.PlanQuery.from_wire(obj, sess.scene.object_ids, self.limits)
        snap = sess.snapshot
        sess.touch()
        return planning.run(
            self.backend, snap.model_state, sess.scene.positions, q, sess.scene.object_ids, explore
        )

    def _op_close(self, sess: Session, obj: dict[str, Any]) -> wire.CloseReply:
        self._live(sess)
        wire.EmptyRequest.from_wire(obj)
        self._drop(sess, "closed")
        return wire.CloseReply(sess.id, True)

    def _drop(self, sess: Session, why: str) -> None:
        """Delete a session durably, then stop routing its keys (call from its lane).

        Raises:
            OSError: the delete failed; the session stays whole and served (its log
                reopened), so it neither half-closes nor comes back after a restart.
        """
        sess.log.close()
        try:
            self.store.delete(sess.id)
        except OSError:
            if self.store.exists(sess.id):  # still in place: it stays, whole and served
                try:
                    sess.log = self.store.open_log(sess.id)
                except OSError as e:  # (say, a read-only file system) it takes no frames
                    sess.log = BrokenLog(f"not reopened after a failed delete: {e}")
                raise
            log.exception("session %s: delete failed after its log moved", sess.id)
            # moved out of its place (.gone-<id>): gone at the next start, so closed now
        sess.closed = True
        with self._lock:
            self._retiring.add(sess.id)
            self.sessions.pop(sess.id, None)

        def retire() -> None:
            for d in sess.declarations:
                _undeclare(d)
            with self._lock:
                self._retiring.discard(sess.id)

        # undeclare off this thread: the reply of a close must still go out first
        threading.Thread(target=retire, daemon=True).start()
        log.info("session %s %s", sess.id, why)

    # ------------------------------------------------------------------ expiry

    def _reap_loop(self) -> None:
        period = min(5.0, self.config.idle_timeout_s / 4)
        while not self._stop.wait(period):
            if self._state_lock is not None:
                self._state_lock.beat()  # a restart counts idle time up to here
            now = time.monotonic()
            with self._lock:
                idle = [
                    s
                    for s in self.sessions.values()
                    if now - s.last_used > self.config.idle_timeout_s and not s.lane.pending()
                ]
            for s in idle:
                s.lane.submit(lambda s=s: self._expire(s))

    def _expire(self, sess: Session) -> None:
        if sess.closed or time.monotonic() - sess.last_used <= self.config.idle_timeout_s:
            return
        try:
            self._drop(sess, f"expired after {self.config.idle_timeout_s} s idle")
        except OSError as e:  # stays served; the reaper tries again
            log.error("session %s could not be expired (%s); it stays", sess.id, e)


def _replay_limits(limits: wire.Limits) -> wire.Limits:
    return replace(limits, max_objects=max(limits.max_objects, 10_000), max_coordinate_m=math.inf)


def _undeclare(d: Any) -> None:
    try:
        d.undeclare()
    except Exception:  # already undeclared or session closed
        log.debug("undeclare failed", exc_info=True)


def _safe(fn: Callable[[], None]) -> None:
    try:
        fn()
    except Exception:
        log.exception("could not send an error reply")


# ---------------------------------------------------------------------- command line


def build_config(args: argparse.Namespace) -> ServiceConfig:
    """Turn parsed flags (and an optional settings file, and env) into a `ServiceConfig`."""
    cfg = load_settings(args.settings) if args.settings else ServiceConfig()
    over: dict[str, Any] = {}
    env = os.environ
    for flag, key, envname in (
        ("state_dir", "state_dir", "BRDPN_STATE_DIR"),
        ("zenoh_config", "zenoh_config", "BRDPN_ZENOH_CONFIG"),
        ("model", "model", "BRDPN_MODEL"),
        ("prefix", "prefix", "BRDPN_PREFIX"),
    ):
        v = getattr(args, flag) or env.get(envname)
        if v:
            over[key] = v
    for flag in (
        "idle_timeout_s",
        "checkpoint_every",
        "workers",
        "torch_threads",
        "rollout_workers",
        "mode",
        "instance_id",
    ):
        if getattr(args, flag) is not None:
            over[flag] = getattr(args, flag)
    if args.listen is not None:
        over["listen"] = args.listen
    if args.connect is not None:
        over["connect"] = args.connect
    if args.no_untrained_fallback:
        over["allow_untrained_fallback"] = False
    if args.compile_model:
        over["compile_model"] = True
    limits = {
        k: v
        for k, v in (
            ("max_sessions", args.max_sessions),
            ("max_objects", args.max_objects),
            ("max_frames_per_call", args.max_frames_per_call),
            ("max_candidates", args.max_candidates),
            ("max_payload_bytes", args.max_payload_bytes),
        )
        if v is not None
    }
    if limits:
        over["limits"] = limits
    return settings_from_dict(over, cfg)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="brdpn-service", description=__doc__.splitlines()[0])
    p.add_argument("--settings", help="JSON file of ServiceConfig fields")
    p.add_argument(
        "--state-dir", dest="state_dir", help="session store (env BRDPN_STATE_DIR; default ./state)"
    )
    p.add_argument(
        "--zenoh-config",
        dest="zenoh_config",
        help="Zenoh JSON5 config passed through (env BRDPN_ZENOH_CONFIG)",
    )
    p.add_argument("--model", help="model name or path (env BRDPN_MODEL; default default-mixed)")
    p.add_argument(
        "--no-untrained-fallback",
        action="store_true",
        help="fail instead of serving an untrained model when --model is missing",
    )
    p.add_argument("--prefix", help="key prefix (default brdpn/v1; env BRDPN_PREFIX)")
    p.add_argument("--mode", choices=("peer", "client", "router"), help="override the Zenoh mode")
    p.add_argument("--listen", action="append", help="Zenoh listen endpoint (repeatable)")
    p.add_argument("--connect", action="append", help="Zenoh connect endpoint (repeatable)")
    p.add_argument("--idle-timeout-s", dest="idle_timeout_s", type=float)
    p.add_argument(
        "--checkpoint-every", dest="checkpoint_every", type=int,
        help="records between a session's state checkpoints (default 500; 0: none)",
    )  # fmt: skip
    p.add_argument(
        "--compile-model",
        dest="compile_model",
        action="store_true",
        help="ignored (logged): the eager inference rollout is faster than compiled on CPU",
    )
    p.add_argument("--workers", type=int)
    p.add_argument("--torch-threads", dest="torch_threads", type=int)
    p.add_argument(
        "--rollout-workers",
        dest="rollout_workers",
        type=int,
        help="threads one predict's rollouts are split over (0: cores / torch threads; 1: serial)",
    )
    p.add_argument("--instance-id", dest="instance_id")
    p.add_argument("--max-sessions", dest="max_sessions", type=int)
    p.add_argument("--max-objects", dest="max_objects", type=int)
    p.add_argument("--max-frames-per-call", dest="max_frames_per_call", type=int)
    p.add_argument("--max-candidates", dest="max_candidates", type=int)
    p.add_argument("--max-payload-bytes", dest="max_payload_bytes", type=int)
    p.add_argument(
        "--router-only",
        action="store_true",
        help="run a plain Zenoh router session from --zenoh-config (no model, no keys)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="validate the settings and the Zenoh config, print them as JSON, exit",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-service``."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        cfg = build_config(args)
        mode = (cfg.mode or "router") if args.router_only else cfg.mode
        conf = zenoh_config(cfg.zenoh_config, mode=mode, listen=cfg.listen, connect=cfg.connect)
    except ValueError as e:
        log.error("%s", e)
        return 2
    if args.check:
        d = asdict(cfg)
        d["zenoh_effective"] = effective(conf)  # what the session will listen on / connect to
        if not args.router_only:  # the model the service would serve, loaded as it would
            try:
                backend = load_backend(cfg.model, allow_untrained=cfg.allow_untrained_fallback)
            except ValueError as e:
                log.error("%s", e)
                return 2
            d["model_loaded"] = {"name": backend.name, "trained": backend.trained}
        print(json.dumps(d, default=str, indent=2))
        return 0
    stop = threading.Event()
    import signal

    # the handlers only while serving: put back on return, so that a caller of main (a
    # test) and its forked children keep their own (SIGTERM must still end a child)
    sigs = (signal.SIGTERM, signal.SIGINT)
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in sigs}
    try:
        return _serve(args, cfg, conf, stop)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _serve(
    args: argparse.Namespace, cfg: ServiceConfig, conf: zenoh.Config, stop: threading.Event
) -> int:
    """Run the router or the service until ``stop``; the exit code. ``conf`` is the Zenoh
    config `main` built from ``cfg`` (router mode with ``--router-only``): the router runs
    on it, and a service that cannot open its session names its endpoints."""
    if args.router_only:
        with zenoh.open(conf):
            log.info("zenoh router running")
            stop.wait()
        return 0
    try:
        svc = Service(cfg).start()
    except (StateDirInUseError, ValueError) as e:  # the state dir is taken; a bad model
        log.error("%s", e)
        return 2
    except OSError as e:  # the state directory cannot be made, locked or read
        log.error("state directory %s unusable: %s", cfg.state_dir, e)
        return 2
    except zenoh.ZError as e:  # e.g. the listen port is taken
        eff = effective(conf)
        log.error(
            "cannot open the Zenoh session (listen %s, connect %s): %s; choose another "
            "endpoint with --listen / --connect or fix --zenoh-config",
            eff["listen"], eff["connect"], e,
        )  # fmt: skip
        return 2
    try:
        stop.wait()
    finally:
        svc.close()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
