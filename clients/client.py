"""A typed Python client of the BRDPN belief service (over Zenoh, see docs/PROTOCOL.md).

    with BrdpnClient(connect=["tcp/127.0.0.1:7447"]) as c:
        sid = c.create(scene).session.session_id
        belief = c.observe(sid, frames)
        pred = c.predict(sid, [StraightPush((0, 0), (0.3, 0), 0.15)])

Every method returns a `service.wire` reply message or raises `ServiceError` carrying
the service's error code. Retries: a query that reached no instance (zero replies: not
delivered) is retried for every operation; a query that timed out is retried only for
the cheap read-only ones (info, health, belief, list). An observe or create that timed
out may have been applied, and a predict, plan or explore that timed out is most likely
still running on the service (which does not cancel it), so a retry would only run it
again beside it: those raise ``timeout`` at once. A plan or explore waits at least its
time budget plus 5 s, whatever ``timeout`` is (with a sample budget alone, 0.1 s per
sample plus 5 s). A session key that no instance answers
after the retries raises ``not_found`` when some instance is alive (a liveliness token),
and ``unavailable`` when none is (nothing running: the session may come back with it).

Shapes: N objects, T frames, K candidates.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from service import wire
from service.zconf import client_config

log = logging.getLogger(__name__)

_RETRY_AFTER_TIMEOUT = frozenset({"info", "health", "belief", "list"})
"""Operations retried after a timeout: read-only and cheap (see the module docstring)."""

_PLAN_MARGIN_S = 5.0  # a plan's reply may come this long after its time budget
_PLAN_S_PER_SAMPLE = 0.1  # explore plans score about 28 candidates/s on 2 cores, tasks 100


class ServiceError(Exception):
    """An error answered by the service (or ``unavailable`` / ``timeout`` / ``not_found``)."""

    def __init__(self, code: str, message: str, field: str = "") -> None:
        super().__init__(f"{code}: {field + ': ' if field else ''}{message}")
        self.code = code
        self.message = message
        self.field = field


def _checked(data: bytes, key: str) -> dict[str, Any]:
    """A reply body decoded, refused (``bad_request`` / ``unsupported_schema``) unless it
    is msgpack of a map of our schema."""
    try:
        obj = wire.unpackb(data)
        wire.check_schema_version(obj)
    except wire.WireError as e:
        raise ServiceError(e.code.value, f"reply on {key}: {e.message}", e.field) from None
    return obj


PUT_MATCH_WAIT_S: float = 1.0
"""Longest `BrdpnClient.put_frames` waits for a new publisher to find the session's
subscriber (immediate on loopback; through routers the interest takes a round trip)."""

MAX_PUBLISHERS: int = 64
"""Frames publishers a client keeps declared (one per session it streams to)."""


def _matched(pub: zenoh.Publisher, wait_s: float) -> bool:
    """Whether a subscriber matches ``pub``, polling up to ``wait_s`` seconds."""
    deadline = time.monotonic() + wait_s
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


@dataclass
class _Publisher:
    """A session's cached frames publisher: its users now, whether it has left the cache
    (then undeclared by its last user), when it was declared."""

    pub: zenoh.Publisher
    users: int = 0
    retired: bool = False
    born: float = field(default_factory=time.monotonic)  # when it was declared


def _undeclare(pub: zenoh.Publisher) -> None:
    try:
        pub.undeclare()
    except Exception as e:  # the session may be closing
        log.debug("publisher undeclare failed: %s", e)


class BrdpnClient:
    """A connection to the service instances reachable through one Zenoh session.

    Args:
        zconf: a ready Zenoh config; else one is built from ``zenoh_config`` (a JSON5
            file) and ``connect`` (default ``tcp/127.0.0.1:7447``).
        prefix: the service's key prefix.
        timeout: seconds per query attempt.
        retries: extra attempts where safe (see module docstring).
        session: an open Zenoh session to use (not closed by `close`).
    """

    def __init__(
        self,
        zconf: zenoh.Config | None = None,
        *,
        connect: Sequence[str] | None = None,
        zenoh_config: str | None = None,
        prefix: str = wire.PROTOCOL,
        timeout: float = 10.0,
        retries: int = 2,
        session: zenoh.Session | None = None,
    ) -> None:
        self.keys = wire.Keys(prefix)
        self.timeout = timeout
        self.retries = retries
        self._own = session is None
        if session is None:
            session = zenoh.open(zconf or client_config(zenoh_config, connect=connect))
        self.z = session
        self._publishers: OrderedDict[str, _Publisher] = OrderedDict()  # by session id
        self._pub_lock = threading.Lock()
        self._closed = False

    def close(self) -> None:
        with self._pub_lock:
            self._closed = True
            entries, self._publishers = list(self._publishers.values()), OrderedDict()
            done = [e for entry in entries for e in self._retire(entry)]
        for entry in done:  # one still in a put is undeclared by it when it is done
            _undeclare(entry.pub)
        if self._own:
            self.z.close()

    def __enter__(self) -> BrdpnClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ transport

    def _query(
        self,
        key: str,
        op: str,
        body: dict[str, Any],
        *,
        target: zenoh.QueryTarget | None = None,
        collect: bool = False,
        timeout: float | None = None,
    ) -> list[dict[str, Any]]:
        payload = wire.packb(body)
        timeout = self.timeout if timeout is None else timeout
        attempts = 1 + max(0, self.retries)
        last: ServiceError | None = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(min(0.05 * 2**attempt, 1.0))
            kw: dict[str, Any] = {}
            if target is not None:
                kw["target"] = target
            if collect:
                kw["consolidation"] = zenoh.ConsolidationMode.NONE
            replies = list(
                self.z.get(
                    key,
                    payload=payload,
                    encoding=zenoh.Encoding(wire.ENCODING),
                    timeout=timeout,
                    **kw,
                )
            )
            if not replies:
                last = ServiceError(
                    wire.ErrorCode.NOT_FOUND.value if "/session/" in key else "unavailable",
                    f"no service instance answered on {key}",
                    "session" if "/session/" in key else "",
                )
                continue
            out: list[dict[str, Any]] = []
            first_err: ServiceError | None = None
            for r in replies:
                if r.ok is not None:
                    try:
                        out.append(_checked(r.ok.payload.to_bytes(), key))
                    except ServiceError as bad:
                        if not collect:
                            raise
                        log.warning("%s; that instance's reply is left out", bad)
                    continue
                err = r.err
                if str(err.encoding) == wire.ERROR_ENCODING:
                    try:
                        e = wire.ErrorReply.from_wire(_checked(err.payload.to_bytes(), key))
                        got = ServiceError(e.code, e.message, e.field)
                    except (ServiceError, wire.WireError) as bad:
                        got = ServiceError(
                            wire.ErrorCode.BAD_REQUEST.value, f"bad error reply: {bad}"
                        )
                    first_err = first_err or got
                    if not collect:
                        raise first_err
                    continue
                last = ServiceError(
                    wire.ErrorCode.TIMEOUT.value,
                    f"zenoh: {err.payload.to_string()} on {key} after {timeout} s",
                )
            if out:
                return out
            if first_err is not None:
                raise first_err
            timed_out = last is not None and last.code == wire.ErrorCode.TIMEOUT.value
            if timed_out and op not in _RETRY_AFTER_TIMEOUT:
                raise last
        assert last is not None
        if last.code == wire.ErrorCode.NOT_FOUND.value and not self.instances(timeout=1.0):
            # zero replies and no liveliness token: nothing is running, not a lost session
            raise ServiceError(
                wire.ErrorCode.UNAVAILABLE.value,
                f"no service instance is running (no liveliness token under "
                f"{self.keys.liveliness('*')}); {key} was not asked",
            )
        raise last

    def _one(self, key: str, op: str, msg: Any, timeout: float | None = None) -> dict[str, Any]:
        return self._query(key, op, msg.to_wire(), timeout=timeout)[0]

    def _plan_timeout(self, query: wire.PlanQuery) -> float:
        """Seconds to wait for a plan: its time budget, or for a sample budget alone
        (which the clock does not stop) ``_PLAN_S_PER_SAMPLE`` per sample, + 5 s."""
        if query.time_budget_s is not None:
            budget = query.time_budget_s
        else:
            budget = _PLAN_S_PER_SAMPLE * (query.sample_budget or 0)
        return max(self.timeout, budget + _PLAN_MARGIN_S)

    def _global(self, op: str, instance: str | None) -> str:
        if instance is not None:
            return self.keys.instance(instance, op)
        return {
            "info": self.keys.info(),
            "health": self.keys.health(),
            "create": self.keys.create(),
            "list": self.keys.list(),
        }[op]

    # ------------------------------------------------------------------ operations

    def info(self, instance: str | None = None) -> wire.InfoReply:
        """Versions, models, limits and load of one instance (any, or the given one)."""
        return wire.InfoReply.from_wire(
            self._one(self._global("info", instance), "info", wire.EmptyRequest())
        )

    def health(self, instance: str | None = None) -> wire.HealthReply:
        return wire.HealthReply.from_wire(
            self._one(self._global("health", instance), "health", wire.EmptyRequest())
        )

    def create(self, scene: wire.Scene, instance: str | None = None) -> wire.CreateReply:
        """Start a belief session; its id is ``reply.session.session_id``."""
        return wire.CreateReply.from_wire(
            self._one(self._global("create", instance), "create", wire.CreateRequest(scene))
        )

    def observe(
        self, session_id: str, frames: wire.Frames, new_push: bool = False
    ) -> wire.BeliefReply:
        """Append frames (timestamps, object and pusher positions); returns the new belief.

        ``new_push``: these frames begin a new push (the pusher was out of contact since
        the previous frame; see docs/PROTOCOL.md).
        """
        req = wire.ObserveRequest(frames, new_push)
        return wire.BeliefReply.from_wire(
            self._one(self.keys.session(session_id, "observe"), "observe", req)
        )

    def put_frames(self, session_id: str, frames: wire.Frames, new_push: bool = False) -> None:
        """Stream frames without waiting for the belief; ``new_push`` as in `observe`.

        The service answers nothing to a put: frames it refuses are counted in the
        session's info (``put_errors``, ``last_put_error``). A put that no service would
        receive (the session is closed, expired, never created, or its instance is down)
        is refused here instead of vanishing: the session's publisher must have a
        matching subscriber (Zenoh's matching status: every put within
        `PUT_MATCH_WAIT_S` of the session's publisher being declared waits up to then for
        it, later puts check it at once). Safe from several threads.

        Raises:
            ServiceError: ``not_found`` (field ``session``) when nothing subscribes to
                the session's frames key, ``unavailable`` when no instance is running
                at all; nothing was sent.
        """
        entry = self._acquire_publisher(session_id)
        try:
            # a new publisher may take a moment to see the subscriber (through routers):
            # every put in its first PUT_MATCH_WAIT_S waits for it, later ones check at once
            wait = max(0.0, entry.born + PUT_MATCH_WAIT_S - time.monotonic())
            if not _matched(entry.pub, wait):
                if not self.instances(timeout=1.0):
                    raise ServiceError(
                        wire.ErrorCode.UNAVAILABLE.value,
                        f"no service instance is running; session {session_id}'s frames "
                        "were not sent",
                    )
                raise ServiceError(
                    wire.ErrorCode.NOT_FOUND.value,
                    f"no service takes session {session_id}'s frames (closed, expired or "
                    "never created, or its instance is down); nothing was sent",
                    "session",
                )
            entry.pub.put(wire.packb(wire.ObserveRequest(frames, new_push).to_wire()))
        finally:
            self._release_publisher(entry)

    def _acquire_publisher(self, session_id: str) -> _Publisher:
        """The session's frames publisher (declared on first use; the last
        `MAX_PUBLISHERS` kept), counted as in use until `_release_publisher`: one evicted
        or forgotten meanwhile is undeclared only when its last user is done."""
        done: list[_Publisher] = []
        with self._pub_lock:
            if self._closed:
                raise RuntimeError("this BrdpnClient is closed")
            entry = self._publishers.get(session_id)
            if entry is None:
                key = self.keys.session(session_id, "frames")
                entry = _Publisher(
                    self.z.declare_publisher(key, encoding=zenoh.Encoding(wire.ENCODING))
                )
                self._publishers[session_id] = entry
                while len(self._publishers) > MAX_PUBLISHERS:
                    done += self._retire(self._publishers.popitem(last=False)[1])
            else:
                self._publishers.move_to_end(session_id)
            entry.users += 1
        for old in done:
            _undeclare(old.pub)
        return entry

    def _release_publisher(self, entry: _Publisher) -> None:
        with self._pub_lock:
            entry.users -= 1
            done = entry.retired and entry.users == 0
        if done:
            _undeclare(entry.pub)

    @staticmethod
    def _retire(entry: _Publisher) -> list[_Publisher]:
        """Mark ``entry`` out of the cache (call under the lock); it is returned when it
        can be undeclared now (no user)."""
        entry.retired = True
        return [entry] if entry.users == 0 else []

    def _forget_publisher(self, session_id: str) -> None:
        """Drop the session's publisher from the cache; it is undeclared when its last user
        is done."""
        with self._pub_lock:
            entry = self._publishers.pop(session_id, None)
            done = self._retire(entry) if entry is not None else []
        for old in done:
            _undeclare(old.pub)

    def belief(self, session_id: str) -> wire.BeliefReply:
        return wire.BeliefReply.from_wire(
            self._one(self.keys.session(session_id, "belief"), "belief", wire.EmptyRequest())
        )

    def predict(
        self,
        session_id: str,
        candidates: Sequence[wire.Candidate],
        n_hypotheses: int = 8,
        seed: int = 0,
    ) -> wire.PredictReply:
        """Predicted object trajectories for each candidate pusher path (batched)."""
        req = wire.PredictRequest(tuple(candidates), n_hypotheses, seed)
        return wire.PredictReply.from_wire(
            self._one(self.keys.session(session_id, "predict"), "predict", req)
        )

    def plan(self, session_id: str, query: wire.PlanQuery) -> wire.PlanReply:
        """Plan the next push (``query.mode``: task, explore or auto) under the belief."""
        return wire.PlanReply.from_wire(
            self._one(
                self.keys.session(session_id, "plan"), "plan", query, self._plan_timeout(query)
            )
        )

    def explore(self, session_id: str, query: wire.PlanQuery) -> wire.PlanReply:
        """Plan the most informative push about the joints (mode forced to explore)."""
        return wire.PlanReply.from_wire(
            self._one(
                self.keys.session(session_id, "explore"),
                "explore",
                query,
                self._plan_timeout(query),
            )
        )

    def list_sessions(self, instance: str | None = None) -> list[wire.SessionInfo]:
        """Sessions of every reachable instance (``instance``: of that one only)."""
        replies = self._query(
            self.keys.list() if instance is None else self.keys.instance(instance, "list"),
            "list",
            wire.EmptyRequest().to_wire(),
            target=zenoh.QueryTarget.ALL,
            collect=True,
        )
        return [s for r in replies for s in wire.ListReply.from_wire(r).sessions]

    def close_session(self, session_id: str) -> wire.CloseReply:
        """Close a session; its frames publisher goes too (also one that a put from another
        thread declared while the close was on its way). A put after this declares a new
        one, refused as ``not_found``, kept in the bounded cache so that later puts are
        refused at once."""
        self._forget_publisher(session_id)
        try:
            return wire.CloseReply.from_wire(
                self._one(self.keys.session(session_id, "close"), "close", wire.EmptyRequest())
            )
        finally:
            self._forget_publisher(session_id)

    # ------------------------------------------------------------------ discovery

    def instances(self, timeout: float = 2.0) -> list[str]:
        """Ids of the live instances (their liveliness tokens)."""
        out = []
        for r in self.z.liveliness().get(self.keys.liveliness("*"), timeout=timeout):
            if r.ok is not None:
                out.append(str(r.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(set(out))

    def least_loaded_instance(self) -> str:
        """The live instance holding the fewest sessions (ask its ``health``); for ``create``.

        Raises:
            ServiceError: ``unavailable`` when no instance answers.
        """
        loads = []
        for iid in self.instances():
            try:
                h = self.health(iid)
            except ServiceError:
                continue  # died since the liveliness look-up
            loads.append((h.sessions + h.queued + h.in_flight, iid))
        if not loads:
            raise ServiceError(wire.ErrorCode.UNAVAILABLE.value, "no service instance answered")
        return min(loads)[1]

    def watch_instances(self, callback: Callable[[str, bool], None]) -> Any:
        """Call ``callback(instance_id, alive)`` on every appearance and death.

        Instances already alive are reported at once (history). Keep the returned
        subscriber; undeclare it to stop watching.
        """

        def on_sample(s: zenoh.Sample) -> None:
            iid = str(s.key_expr).rsplit("/", 1)[-1]
            callback(iid, s.kind == zenoh.SampleKind.PUT)

        return self.z.liveliness().declare_subscriber(
            self.keys.liveliness("*"), on_sample, history=True
        )

    def wait_ready(self, timeout: float = 30.0) -> wire.HealthReply:
        """Poll ``health`` until an instance answers and has replayed its stored sessions
        (status other than ``recovering``; service start-up).

        Raises:
            ServiceError: ``unavailable`` when none answered in time, ``timeout`` when
                one was still recovering.
        """
        deadline = time.monotonic() + timeout
        saved, self.retries = self.retries, 0
        try:
            while True:
                try:
                    h = self.health()
                except ServiceError:
                    if time.monotonic() > deadline:
                        raise
                else:
                    if h.status != "recovering":
                        return h
                    if time.monotonic() > deadline:
                        raise ServiceError(
                            wire.ErrorCode.TIMEOUT.value,
                            f"instance {h.instance_id} still recovering after {timeout} s",
                        )
                time.sleep(0.1)
        finally:
            self.retries = saved
