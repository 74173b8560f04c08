"""Closed-loop planning against a world: plan, execute the first push, observe, plan again.

The world is anything with ``execute_trajectory(t, q, qd, contact) -> Recording`` (the
plan's joint trajectory, as a robot controller would run it) or ``execute_push(path_xy,
speed, approach=...) -> Recording`` (the push path with the world's own approach),
whose recording has ``pos`` (T, N, 2) and ``hand`` (T, 2) (e.g. ``sim.world.World``
after ``reset(scene)``), and optionally an ``arm`` with ``joint_positions()`` for the next
plan's start state.

Shapes: N objects, T frames, C joint classes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from planner.api import PlanRequest, PlanResult
from planner.config import PlannerConfig
from planner.scoring import goal_met_now
from planner.shell import DEFAULT_CONFIG, PushPlanner
from planner.ur10 import BASE_XY

__all__ = ["Step", "closed_loop", "observe_at_rest"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Step:
    """One plan-execute-observe round.

    Attributes:
        result: the plan.
        pos, hand: (T, N, 2), (T, 2) what the world recorded while executing its push.
        prediction_error_m: mean over objects of |predicted - observed| final position.
        goal_met: whether the observed final state meets the goal.
        belief: (N, N, C) the belief after observing the push.
    """

    result: PlanResult
    pos: np.ndarray
    hand: np.ndarray
    prediction_error_m: float
    goal_met: bool
    belief: np.ndarray


def observe_at_rest(model: object, state: object, pos: np.ndarray, frames: int = 2) -> object:
    """Fold ``frames`` frames of objects at rest into a belief state, the pusher parked at
    the arm's base (out of every object's interaction range). Shapes: pos (N, 2)."""
    pos = np.asarray(pos, dtype=float)
    hand = np.tile(np.asarray(BASE_XY, dtype=float), (frames, 1))
    return model.observe(state, np.repeat(pos[None], frames, 0), hand)


def closed_loop(
    model: object,
    world: object,
    state: object,
    req: PlanRequest,
    max_pushes: int,
    cfg: PlannerConfig = DEFAULT_CONFIG,
    approach: str = "lift",
    push_segments: bool = True,
    execute: str = "trajectory",
) -> tuple[tuple[Step, ...], object]:
    """Plan and execute up to ``max_pushes`` pushes, re-planning after each one.

    ``execute``: "trajectory" runs each plan's returned joint trajectory with the world's
    arm (``world.execute_trajectory``, recording its contact phase); "path" (and a world
    without an arm) pushes along the plan's path with the world's own IK, timing and
    ``approach`` (``world.execute_push``).

    ``push_segments``: observe each executed push as a new belief segment
    (``BRDPN.observe(..., new_push=True)``; False: one continuous history).

    Stops early when a plan fails (its result is the last step's, with empty recordings)
    or the observed state meets the goal. Each round's seed is ``req.seed + round``, its
    ``pushes_left`` is ``max_pushes - round``.

    Returns the steps and the final belief state.
    """
    if execute not in ("trajectory", "path"):
        raise ValueError(f"execute: 'trajectory' or 'path', got {execute!r}")
    planner = PushPlanner(model, cfg)
    steps: list[Step] = []
    for k in range(max_pushes):
        arm = getattr(world, "arm", None)
        q = tuple(map(float, arm.joint_positions())) if arm is not None else req.q_start
        left = max_pushes - k  # auto never explores on the last pushes
        moving = {} if k == 0 and arm is None else {"qd_start": None, "qdd_start": None}
        # (the simulated arm, and the arm after every push, is at rest)
        res = planner.plan(
            state, replace(req, q_start=q, seed=req.seed + k, pushes_left=left, **moving)
        )
        if not res.ok:
            log.info("round %d: %s (%s)", k, res.status.value, res.message)
            empty = np.zeros((0, len(res.pred_mean[0]), 2))
            steps.append(Step(res, empty, np.zeros((0, 2)), np.nan, False, model.belief(state)))
            break
        if execute == "trajectory" and arm is not None and res.trajectory is not None:
            c = next(ph for ph in res.phases if ph.name == "contact")
            tr = res.trajectory
            rec = world.execute_trajectory(tr.t, tr.q, tr.qd, (c.t0, c.t1), len(res.pred_t))
        else:
            rec = world.execute_push(res.push.path_xy, res.push.speed, approach=approach)
        state = model.observe(state, rec.pos, rec.hand, new_push=push_segments)
        n = min(len(rec.pos), len(res.pred_mean)) - 1
        err = float(np.linalg.norm(res.pred_mean[n] - rec.pos[n], axis=-1).mean())
        met = goal_met_now(rec.pos[-1], req.goal)
        steps.append(Step(res, rec.pos, rec.hand, err, met, model.belief(state)))
        log.info("round %d: %s push, error %.3f m, goal met %s", k, res.mode.value, err, met)
        if met:
            break
    return tuple(steps), state
