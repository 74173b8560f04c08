"""The plan and explore operations: wire messages <-> `planner.api`, field by field.

Object ids on the wire become the planner's object indices (the scene's order) and back.
A `planner.api.PlanRequestError` (a bad goal or request field) becomes an INVALID_FIELD
error naming the field; a plan that finds nothing is a normal reply with its status.

Shapes: D arm joints, S trajectory samples, M path points, T frames, N objects, H hypotheses.
"""

from __future__ import annotations

import re
from dataclasses import fields, is_dataclass, replace
from enum import Enum
from typing import Any

import numpy as np

from service import wire


def to_planner(q: wire.PlanQuery, object_ids: tuple[str, ...], explore: bool) -> Any:
    """Build a `planner.api.PlanRequest` from a validated `wire.PlanQuery`."""
    from planner import api

    idx = {o: i for i, o in enumerate(object_ids)}
    goal = None
    if q.goal is not None:
        g = q.goal

        def region(r: dict[str, list[float]]) -> api.Region:
            return api.Region(tuple(r["lo"]), tuple(r["hi"]))

        goal = api.Goal(
            targets=tuple(
                api.ObjectTarget(idx[t["object"]], tuple(t["position"]), t["tolerance"])
                for t in g["targets"]
            ),
            groups=tuple(
                api.GroupTarget(tuple(idx[o] for o in gr["objects"]), region(gr["region"]))
                for gr in g["groups"]
            ),
            keep_out=tuple(region(r) for r in g["keep_out"]),
            still=tuple(idx[o] for o in g["still"]),
            still_tolerance=g["still_tolerance"],
        )
    return api.PlanRequest(
        q_start=q.q_start, goal=goal,
        mode=api.PlanMode.EXPLORE if explore else api.PlanMode(q.mode),
        time_budget_s=q.time_budget_s, sample_budget=q.sample_budget, seed=q.seed,
        n_hypotheses=q.n_hypotheses, n_pushes=q.n_pushes, n_alternatives=q.n_alternatives,
        risk_aversion=q.risk_aversion, speed=q.speed, pushes_left=q.pushes_left,
        warm_start=q.warm_start, qd_start=q.qd_start, qdd_start=q.qdd_start,
    )  # fmt: skip


def _plain(v: Any) -> Any:
    """Dataclasses -> maps, enums -> values, tuples -> lists (arrays stay arrays)."""
    if is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def run(
    backend: Any,
    state: Any,
    pos0: np.ndarray,
    q: wire.PlanQuery,
    object_ids: tuple[str, ...],
    explore: bool,
) -> wire.PlanReply:
    """Plan under ``state`` (before any frame: from ``pos0`` at rest) and encode the result.

    Raises:
        WireError: INVALID_FIELD for a field the planner refuses.
    """
    from planner import api

    req = to_planner(q, object_ids, explore)
    if getattr(state, "last_pos", None) is None:
        state = replace(state, last_pos=np.asarray(pos0, dtype=np.float64))
    try:
        res = api.plan(backend.model, state, req)
    except api.PlanRequestError as e:
        msg = str(e).partition(": ")[2] or str(e)
        if e.field.startswith("goal"):  # the planner names objects by index
            msg = re.sub(r"\bobject (\d+)\b", lambda m: _object_name(m, object_ids), msg)
        raise wire.WireError(
            wire.ErrorCode.INVALID_FIELD, msg, _wire_field(e.field, object_ids)
        ) from None
    body = _plain(res)
    body["object_ids"] = list(object_ids)
    return wire.PlanReply(body)


def _wire_field(name: str, object_ids: tuple[str, ...]) -> str:
    # the planner names goal fields by index ("goal.targets[0].index",
    # "goal.groups[0].indices"); the wire names the objects
    return name.replace("].indices", "].objects").replace("].index", "].object")


def _object_name(m: re.Match[str], object_ids: tuple[str, ...]) -> str:
    i = int(m.group(1))
    return f"object {object_ids[i]!r}" if i < len(object_ids) else m.group(0)
