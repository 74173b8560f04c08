"""The planner's shell: BRDPN as injected dynamics, one search per push, the PlanResult.

`run_plan` (behind `planner.api.plan`) does, for each push of the sequence:

    hypotheses  H joint assignments sampled from the belief (planner.hypotheses)
    search      elite-mixture CEM over push vectors (planner.optimizer), each candidate
                -> contact path -> cheap feasibility -> 20 Hz pusher frames
                -> rollout under the first ``search_hypotheses`` hypotheses
                   (explore mode: the first ``explore_search_hypotheses``, by default all)
                -> objective of the mode (planner.scoring)
    rescore     the best few distinct candidates again under all H hypotheses (none
                when the search already used all)
    verify      best first, through IK + Ruckig (planner.trajectory) until one passes

Later pushes of a sequence start from the previous push's predicted outcome under each
hypothesis; only the first push gets its full trajectory returned. `PushPlanner` is the
thin stateful shell that keeps the last sequence to warm-start the next call with.

Dynamics contract (K candidates, H hypotheses, T frames, N objects):
    dynamics(pos0 (H, N, 2), vel0 (H, N, 2) m/s, hand (K, T+1, 2), hypotheses (H, N, N))
        -> (H, K, T+1, N, 2) positions, frame 0 = pos0
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from planner import candidates as cand
from planner.api import (
    Alternative,
    Goal,
    LimitsApplied,
    PlanMode,
    PlanRequest,
    PlanRequestError,
    PlanResult,
    PlanStatus,
    PushSpec,
    validate_request,
)
from planner.config import PlannerConfig, PushSpace
from planner.hypotheses import (
    one_hot,
    pair_entropy,
    relevant_classes,
    relevant_entropy,
    sample_hypotheses,
)
from planner.optimizer import Search, minimise
from planner.scoring import (
    GoalArrays,
    coverage_gain,
    goal_arrays,
    goal_met_now,
    info_gain,
    pair_info_gain,
    relevant_info_gain,
    risk,
    task_cost,
)
from planner.trajectory import FRAME_DT, RobotPlan, UnreachableError, build_trajectory
from planner.ur10 import BASE_XY, JOINT_NAMES, LIMITS

__all__ = ["Dynamics", "PushPlanner", "Scene", "model_dynamics", "run_plan", "scene_from_state"]

log = logging.getLogger(__name__)

DEFAULT_CONFIG = PlannerConfig()

Dynamics = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Scene:
    """What the planner needs from a belief state.

    Shapes: pos (N, 2) m, vel (N, 2) m/s, diameters (N,), belief (N, N, C).
    """

    pos: np.ndarray
    vel: np.ndarray
    diameters: np.ndarray
    hand_diameter: float
    belief: np.ndarray


def scene_from_state(model: object, state: object) -> Scene:
    """Read positions, velocities and the belief off a BRDPN belief state.

    Raises:
        PlanRequestError: when nothing has been observed yet (no positions to plan from).
    """
    if getattr(state, "last_pos", None) is None:
        raise PlanRequestError("state", "observe at least one frame before planning")
    return Scene(
        pos=np.asarray(state.last_pos, dtype=float),
        vel=np.asarray(state.last_disp, dtype=float) / model.frame_dt,
        diameters=np.asarray(state.diameters, dtype=float),
        hand_diameter=float(state.hand_diameter),
        belief=np.asarray(model.belief(state), dtype=float),
    )


def model_dynamics(
    model: object, diameters: np.ndarray, hand_diameter: float, chunk: int
) -> Dynamics:
    """BRDPN's batched rollout behind the planner's dynamics contract.

    Hypotheses that share a start state go into one batch of H*K rollouts (in chunks of at
    most ``chunk``); otherwise one call per hypothesis.
    """
    d = np.asarray(diameters, dtype=float)

    def dynamics(
        pos0: np.ndarray, vel0: np.ndarray, hand: np.ndarray, hypotheses: np.ndarray
    ) -> np.ndarray:
        """Shapes: pos0 (H, N, 2), vel0 (H, N, 2), hand (K, T+1, 2), hypotheses (H, N, N)
        -> (H, K, T+1, N, 2)."""
        H, N = pos0.shape[:2]
        K, T1 = hand.shape[:2]
        rel = one_hot(hypotheses, model.n_classes)  # (H, N, N, C)
        out = np.empty((H, K, T1, N, 2))
        out[:, :, 0] = pos0[:, None]
        shared = bool((pos0 == pos0[:1]).all() and (vel0 == vel0[:1]).all())
        if shared:
            hp = np.broadcast_to(hand[None], (H, K, T1, 2)).reshape(H * K, T1, 2)
            rr = np.repeat(rel, K, axis=0)  # (H*K, N, N, C), hypothesis-major
            flat = out.reshape(H * K, T1, N, 2)
            for s in range(0, H * K, chunk):
                flat[s : s + chunk, 1:] = model.rollout(
                    pos0[0], vel0[0], hp[s : s + chunk], d, rr[s : s + chunk], hand_diameter
                )
        else:
            for h in range(H):
                for s in range(0, K, chunk):
                    out[h, s : s + chunk, 1:] = model.rollout(
                        pos0[h], vel0[h], hand[s : s + chunk], d, rel[h : h + 1], hand_diameter
                    )
        return out

    return dynamics


# --------------------------------------------------------------------------- one push


@dataclass
class _Clock:
    """Wall-clock accounting of one call (internal, mutable)."""

    start: float
    deadline: float
    t: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(
            ("sample", "model", "score", "ik", "ruckig", "other"), 0.0
        )
    )
    scored: int = 0

    def add(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.t[name] += now - since
        return now


@dataclass(frozen=True)
class _Stage:
    """The inputs of one push's search (start state per hypothesis, the belief's hypotheses,
    the arm's start state: None velocities and accelerations for at rest).

    Shapes: pos0 (H, N, 2), vel0 (H, N, 2), hyps (H, N, N), weights (H,), q_start, qd_start,
    qdd_start (D,).
    """

    pos0: np.ndarray
    vel0: np.ndarray
    hyps: np.ndarray
    weights: np.ndarray
    q_start: np.ndarray
    qd_start: np.ndarray | None = None
    qdd_start: np.ndarray | None = None


@dataclass(frozen=True)
class _Choice:
    """The chosen push of one stage and its prediction under all hypotheses.

    Shapes: hand (T+1, 2), traj (H, T+1, N, 2).
    """

    params: np.ndarray
    path: np.ndarray
    hand: np.ndarray
    traj: np.ndarray
    values: dict[str, float]
    robot: RobotPlan
    alternatives: tuple[Alternative, ...]


_VALUE_KEYS = (
    "score", "cost", "cost_std", "info", "info_rel", "coverage", "pair_info", "goal_p", "broken",
)  # fmt: skip


class _Objective:
    """Turns predicted outcomes into the minimised score of the mode (resolved once).

    ``classes`` (H,) labels the stage's hypotheses by their goal-relevant pairs (None: each
    its own class); the search scores a prefix of the hypotheses, so a prefix is used.
    ``hypotheses`` (H, N, N), explore mode's per-pair information term (a prefix too).
    Mode AUTO is auto's exploring search: goal-relevant information first, the task score
    as a tie-breaker. In explore mode a goal's "still" objects tell nothing (their motion
    is left out of the information gain, their pairs out of coverage and the per-pair
    term), and a goal's keep-out and still violations weigh ``explore_constraint_weight``
    on top of the constraint cost, as in auto's exploring search.
    """

    def __init__(
        self,
        mode: PlanMode,
        goal: Goal | None,
        cfg: PlannerConfig,
        aversion: float,
        classes: np.ndarray | None = None,
        entropy: np.ndarray | None = None,
        hypotheses: np.ndarray | None = None,
    ):
        self.mode, self.cfg, self.aversion, self.classes = mode, cfg, aversion, classes
        self.hypotheses = hypotheses
        g = goal or Goal()
        if entropy is not None and g.still:  # moving a "still" object must not pay
            entropy = np.array(entropy, dtype=float)
            entropy[list(g.still), :] = 0.0
            entropy[:, list(g.still)] = 0.0
        # (N, N) pair entropies (nats) for explore mode's coverage term, the belief's at the
        # plan's start: every push of a multi-push explore sequence is scored with them
        self.entropy = entropy
        self.goal: GoalArrays = goal_arrays(goal)
        self.constraints = goal_arrays(Goal(keep_out=g.keep_out, still=g.still))
        self.constrained = bool(g.keep_out or g.still)
        self.still_objects = tuple(g.still)
        self.task_weight = cfg.score.explore_task_weight

    def __call__(
        self,
        traj: np.ndarray,
        hand: np.ndarray,
        length: np.ndarray,
        w: np.ndarray,
        frames: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Score each push on its own horizon (``frames``; `_hold` the padding first).

        Shapes: traj (H, K, T+1, N, 2), hand (K, T+1, 2), length (K,) m, w (H,), frames (K,)
        int -> (K,) each.
        """
        sc = self.cfg.score
        cost, met = task_cost(traj, hand, length, self.goal, sc)
        mean, std, risky = risk(cost, w, self.aversion)
        explore = self.mode is PlanMode.EXPLORE
        told = traj
        if explore and self.still_objects:  # a still object's motion must not pay
            told = traj[:, :, :, np.setdiff1d(np.arange(traj.shape[3]), self.still_objects)]
        info = info_gain(told, w, sc.info_sigma, sc.info_frames, frames)
        cover, pair_info = np.zeros_like(info), np.zeros_like(info)
        if explore and self.entropy is not None and sc.coverage_weight > 0:
            cover = coverage_gain(
                traj, w, self.entropy, sc.coverage_move, frames, sc.coverage_relative
            )
        if explore and self.hypotheses is not None and sc.pair_info_weight > 0:
            pair_info = pair_info_gain(
                traj,
                w,
                self.hypotheses,
                sc.info_sigma,
                sc.info_frames,
                frames,
                self.still_objects,
            )
        info_rel = info
        if self.classes is not None:
            cls = self.classes[: traj.shape[0]]
            info_rel = relevant_info_gain(traj, w, cls, sc.info_sigma, sc.info_frames, frames)
        c_cost, _ = task_cost(traj, hand, length, self.constraints, sc)
        c_mean, _, c_risky = risk(c_cost, w, self.aversion)
        broken = c_mean - sc.effort_weight * np.asarray(length, dtype=float)  # keep-out, still
        if self.mode is PlanMode.TASK:
            score = risky
        elif self.mode is PlanMode.EXPLORE:
            score = -(info + sc.coverage_weight * cover + sc.pair_info_weight * pair_info)
            score = score + c_risky
            if self.constrained:  # as in auto's exploring search: explore_constraint_weight
                # x the expected keep-out/still violation on top of the constraint cost
                score = score + sc.explore_constraint_weight * broken
        else:  # auto's exploring search: relevant information first, within the goal's
            # constraints (an exploring push must not break what the task needs kept)
            score = -info_rel + self.task_weight * risky + sc.explore_constraint_weight * broken
        return {
            "score": score,
            "cost": mean,
            "cost_std": std,
            "info": info,
            "info_rel": info_rel,
            "coverage": cover,
            "pair_info": pair_info,
            "goal_p": np.minimum((w[:, None] * met).sum(0), 1.0),  # w sums to 1 +- 1 ulp
            "broken": np.maximum(broken, 0.0),
        }


Cache = dict[bytes, tuple[np.ndarray, np.ndarray]]
"""Push vector bytes -> (its hand frames (T+1, 2), its outcomes (H', T+1, N, 2)), both cut
to the push's own horizon: rollouts are causal, so the cut is exactly what a rollout of
that push alone gives, whatever batch it was rolled out in."""


def _hold(traj: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Hold each push's last own frame over the batch padding (in place), so that a push's
    score does not depend on the batch it was scored in.

    Shapes: traj (H, K, T+1, N, 2), frames (K,) int -> traj.
    """
    for k, n in enumerate(frames):
        traj[:, k, n:] = traj[:, k, n - 1 : n]
    return traj


def _score_fn(
    dynamics: Dynamics,
    stage: _Stage,
    n_hyp: int,
    layout: cand.Layout,
    objective: _Objective,
    cfg: PlannerConfig,
    speed: float,
    clock: _Clock,
    cache: Cache,
) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
    """The optimiser's ``score(U)``: cheap checks, then the model under the first n_hyp
    hypotheses; every feasible candidate's outcomes go into ``cache``."""
    w = stage.weights[:n_hyp] / stage.weights[:n_hyp].sum()
    space = cfg.push

    def score(U: np.ndarray) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        K = len(U)
        paths, length = cand.contact_paths(U, space)
        reason = cand.feasible(paths, layout, space)
        ok = np.flatnonzero(reason == cand.FEASIBLE)
        out = {k: np.full(K, np.inf if k == "score" else np.nan) for k in _VALUE_KEYS}
        out["reason"] = reason.astype(float)
        t0 = clock.add("sample", t0)
        if len(ok):
            hand, frames = cand.hand_frames(paths[ok], length[ok], speed, space, FRAME_DT)
            t0 = clock.add("sample", t0)
            traj = dynamics(stage.pos0[:n_hyp], stage.vel0[:n_hyp], hand, stage.hyps[:n_hyp])
            t0 = clock.add("model", t0)
            vals = objective(_hold(traj, frames), hand, length[ok], w, frames)
            for k, v in vals.items():
                out[k][ok] = v
            out["score"][ok] = np.where(np.isfinite(vals["score"]), vals["score"], np.inf)
            for j, i in enumerate(ok):
                cache[U[i].tobytes()] = (hand[j, : frames[j]], traj[:, j, : frames[j]])
            clock.add("score", t0)
        clock.scored += K
        return out

    return score


def _rescore(
    U: np.ndarray,
    dynamics: Dynamics,
    stage: _Stage,
    partial: Cache,
    full: Cache,
    objective: _Objective,
    cfg: PlannerConfig,
    clock: _Clock,
) -> dict[str, np.ndarray]:
    """Score candidates already rolled out under the first H' hypotheses (in ``partial``)
    under all H: only the other H - H' are rolled out. Results go into ``full``.

    Shapes: U (K, P) -> (K,) each value.
    """
    t0 = time.perf_counter()
    entries = [partial[u.tobytes()] for u in U]
    frames = np.array([len(h) for h, _ in entries])
    T1, n_done = int(frames.max()), entries[0][1].shape[0]
    hand = np.stack([np.concatenate([h, np.repeat(h[-1:], T1 - len(h), 0)]) for h, _ in entries])
    H, N = len(stage.weights), stage.pos0.shape[1]
    traj = np.empty((H, len(U), T1, N, 2))
    for k, (_, tr) in enumerate(entries):
        traj[:n_done, k, : frames[k]] = tr
    t0 = clock.add("score", t0)
    traj[n_done:] = dynamics(stage.pos0[n_done:], stage.vel0[n_done:], hand, stage.hyps[n_done:])
    t0 = clock.add("model", t0)
    _, length = cand.contact_paths(U, cfg.push)
    vals = objective(_hold(traj, frames), hand, length, stage.weights, frames)
    vals["score"] = np.where(np.isfinite(vals["score"]), vals["score"], np.inf)
    for k, u in enumerate(U):
        full[u.tobytes()] = (hand[k, : frames[k]], traj[:, k, : frames[k]])
    clock.add("score", t0)
    clock.scored += len(U)
    return vals


def _allowance(
    clock: _Clock,
    deadline: float,
    budget: int | None,
    per: list[float],
    first: int,
    reserve_candidates: float,
) -> Callable[[int], int]:
    """How many of the next n candidates fit the time and sample budgets.

    The first population is capped at ``first`` (its cost is unknown); later ones are
    sized by the last measured seconds per candidate, keeping the time of
    ``reserve_candidates`` more candidates (the final re-scoring) in hand.
    """
    used0 = clock.scored

    def allowance(n: int) -> int:
        if budget is not None:
            n = min(n, budget - (clock.scored - used0))
        if np.isfinite(deadline):
            if not per:
                return max(min(n, first), 0)
            left = deadline - time.perf_counter() - per[-1] * reserve_candidates
            fit = int(max(left, 0.0) / max(per[-1], 1e-6))
            n = min(n, fit) if fit >= max(4, n // 4) else 0
        return max(n, 0)

    return allowance


def _search_push(
    dynamics: Dynamics,
    stage: _Stage,
    layout: cand.Layout,
    objective: _Objective,
    cfg: PlannerConfig,
    req: PlanRequest,
    rng: np.random.Generator,
    clock: _Clock,
    deadline: float,
    sample_budget: int | None,
    warm: np.ndarray | None,
    cache: Cache,
) -> Search:
    """CEM under the first ``search_hypotheses`` hypotheses (``explore_search_hypotheses``
    in explore mode), then the best few re-scored.

    ``cache`` receives the outcomes of every candidate scored under all hypotheses."""
    space = cfg.push
    explore = objective.mode is PlanMode.EXPLORE
    n_wanted = cfg.opt.explore_search_hypotheses if explore else cfg.opt.search_hypotheses
    n_search = min(n_wanted, len(stage.weights))
    partial: Cache = cache if n_search == len(stage.weights) else {}
    base = _score_fn(dynamics, stage, n_search, layout, objective, cfg, req.speed, clock, partial)
    per: list[float] = []

    def timed(U: np.ndarray) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        vals = base(U)
        per.append((time.perf_counter() - t0) / max(len(U), 1))
        return vals

    search = minimise(
        score=timed,
        prior=lambda g, n: cand.prior_sample(g, n, layout, space),
        project=lambda U: cand.project(U, space),
        n_params=cand.n_params(space),
        cfg=cfg.opt,
        rng=rng,
        allowance=_allowance(
            clock,
            deadline,
            sample_budget,
            per,
            cfg.opt.first_population,
            cfg.opt.rescore * (len(stage.weights) - n_search) / n_search,
        ),
        warm=warm,
    )
    search.values["hypotheses"] = np.full(len(search.params), float(n_search))
    if n_search == len(stage.weights) or search.best < 0:
        return search
    H = len(stage.weights)
    n_top = cfg.opt.rescore
    if per and np.isfinite(deadline):  # as many as the rest of the budget allows, at least 1
        each = per[-1] * (H - n_search) / n_search
        n_top = int(np.clip((deadline - time.perf_counter()) // each, 1, n_top))
    top = _ranked(search, n_top, space)
    vals = _rescore(search.params[top], dynamics, stage, partial, cache, objective, cfg, clock)
    values = {k: v.copy() for k, v in search.values.items()}
    for k, v in vals.items():
        values[k][top] = v
    values["rescored"] = np.zeros(len(search.params))
    values["rescored"][top] = 1.0  # these rank first: scored under every hypothesis
    values["hypotheses"][top] = float(H)
    best = int(top[np.argmin(values["score"][top])]) if np.isfinite(vals["score"]).any() else -1
    return replace(search, values=values, best=best)


def _ranked(search: Search, n: int, space: object) -> np.ndarray:
    """Indices of up to n finite-scored candidates, best first (those re-scored under every
    hypothesis before the others), skipping near-duplicates (start within 2 cm, heading
    within 0.2 rad, length within 2 cm of a kept one)."""
    rescored = search.values.get("rescored", np.zeros(len(search.params)))
    order = np.lexsort((search.scores, -rescored))  # rescored first, then by score
    order = order[np.isfinite(search.scores[order])]
    kept: list[int] = []
    for i in order:
        u = search.params[i]
        dup = False
        for j in kept:
            v = search.params[j]
            dh = abs((u[cand.HEADING] - v[cand.HEADING] + np.pi) % (2 * np.pi) - np.pi)
            close = np.hypot(u[cand.X0] - v[cand.X0], u[cand.Y0] - v[cand.Y0]) < 0.02
            if close and dh < 0.2 and abs(u[cand.LENGTH] - v[cand.LENGTH]) < 0.02:
                dup = True
                break
        if not dup:
            kept.append(int(i))
        if len(kept) >= n:
            break
    return np.asarray(kept, dtype=int)


def _verify(
    search: Search,
    stage: _Stage,
    dynamics: Dynamics,
    objective: _Objective,
    cache: Cache,
    cfg: PlannerConfig,
    req: PlanRequest,
    clock: _Clock,
    soft_deadline: float,
    hard_deadline: float,
    layout: cand.Layout,
    n_alternatives: int,
) -> tuple[_Choice | None, PlanStatus, str]:
    """Best first through IK + Ruckig; the first that passes is the plan, the next
    ``n_alternatives`` that pass (before ``soft_deadline``) are its ranked alternatives.
    The executed pusher is checked against the layout's keep-out boxes
    (`build_trajectory`)."""
    space = cfg.push
    keep_out = (layout.keep_lo, layout.keep_hi)
    order = _ranked(search, cfg.max_verify, space)
    if len(order) == 0:
        reasons = search.values.get("reason", np.zeros(0)).astype(int)
        counts = {cand.REASONS[r]: int((reasons == r).sum()) for r in np.unique(reasons)}
        if counts.get("ok", 0):  # feasible pushes whose predictions could not be scored
            msg = f"the model's predictions were not finite for {counts['ok']} candidates"
            return None, PlanStatus.PLANNING_FAILED, msg
        return None, PlanStatus.NO_REACHABLE_CANDIDATE, f"no feasible candidate ({counts})"
    paths, _ = cand.contact_paths(search.params[order], space)
    chosen: list[tuple[int, RobotPlan]] = []
    failures: list[str] = []
    timed_out = False
    for r in range(len(order)):
        if chosen and len(chosen) > n_alternatives:
            break
        now = time.perf_counter()
        if chosen and now > soft_deadline:
            break  # alternatives only within the budget
        if now > hard_deadline and r > 0:
            timed_out = True
            break
        t0 = time.perf_counter()
        try:
            robot = build_trajectory(
                paths[r], stage.q_start, req.speed, space, cfg.traj_dt,
                keep_out=keep_out, pusher_radius=layout.hand_radius,
                qd_start=stage.qd_start, qdd_start=stage.qdd_start,
            )  # fmt: skip
        except UnreachableError as err:
            failures.append(str(err))
            clock.add("ik", t0)  # a rejection is (almost all) IK time
            continue
        for k, v in robot.timings.items():
            clock.t[k] += v
        chosen.append((r, robot))
    if not chosen:
        status = PlanStatus.TIMED_OUT if timed_out else PlanStatus.NO_REACHABLE_CANDIDATE
        top = Counter(failures).most_common(3)  # distinct reasons, most frequent first
        why = "; ".join(f"{n} x {f}" if n > 1 else f for f, n in top)
        return None, status, f"{len(failures)} candidates failed IK/timing ({why})"
    r0, robot = chosen[0]
    i0 = int(order[r0])
    key = search.params[i0].tobytes()
    refreshed = None
    if key not in cache:  # a candidate scored under the search's hypotheses only
        t0 = time.perf_counter()
        length = np.array([np.linalg.norm(np.diff(paths[r0], axis=0), axis=1).sum()])
        hand, _ = cand.hand_frames(paths[r0][None], length, req.speed, space, FRAME_DT)
        traj = dynamics(stage.pos0, stage.vel0, hand, stage.hyps)  # (H, 1, T+1, N, 2)
        cache[key] = (hand[0], traj[:, 0])
        refreshed = objective(traj, hand, length, stage.weights, np.array([hand.shape[1]]))
        clock.add("model", t0)
    hand, traj = cache[key]  # (T+1, 2), (H, T+1, N, 2)
    status = PlanStatus.SUCCESS
    values = {k: float(v[i0]) for k, v in search.values.items()}
    if refreshed is not None:
        values.update({k: float(v[0]) for k, v in refreshed.items()})
        values["hypotheses"] = float(len(stage.weights))

    def numbers(r: int) -> dict[str, float]:  # the plan's own (refreshed) for rank 0
        v = values if r == r0 else {k: float(x[order[r]]) for k, x in search.values.items()}
        return {
            "score": v["score"], "expected_cost": v["cost"], "cost_std": v["cost_std"],
            "info_gain": v["info"],
            "n_hypotheses": int(v.get("hypotheses", len(stage.weights))),
        }  # fmt: skip

    alts = tuple(
        Alternative(
            push=PushSpec(tuple(map(float, search.params[order[r]])), paths[r], req.speed),
            reachable=True,
            **numbers(r),
        )
        for r, _ in chosen
    )
    return _Choice(search.params[i0], paths[r0], hand, traj, values, robot, alts), status, ""


# --------------------------------------------------------------------------- the call


def _requested(req: PlanRequest, belief: np.ndarray) -> tuple[PlanMode, str]:
    """The mode asked for and the first words of its reason (auto stays auto unless the
    goal has no target, which leaves nothing but exploring)."""
    mode = PlanMode(req.mode)
    goal = req.goal
    objects = goal.relevant_objects() if goal is not None and goal.has_target else None
    ent = relevant_entropy(belief, objects)
    where = "goal-relevant" if objects is not None else "any"
    if mode is PlanMode.TASK:
        return mode, f"requested task ({where} pair entropy {ent:.2f} nats)"
    if mode is PlanMode.EXPLORE:
        return mode, f"requested exploration ({where} pair entropy {ent:.2f} nats)"
    if goal is None or not goal.has_target:
        return PlanMode.EXPLORE, "auto: the goal has no target, explore"
    return PlanMode.AUTO, "auto"


def _has_target(req: PlanRequest) -> bool:
    return req.goal is not None and req.goal.has_target


def _limits_applied(
    req: PlanRequest, cfg: PlannerConfig, robot: RobotPlan | None = None
) -> LimitsApplied:
    """The limits, and (with ``robot``) the pusher's realised contact speed/acceleration."""
    L = LIMITS
    speed = accel = float("nan")
    if robot is not None:
        c = next(ph for ph in robot.phases if ph.name == "contact")
        xyz = robot.pusher_xyz[c.i0 : c.i1 + 1]
        dt = robot.trajectory.dt
        if len(xyz) >= 3:
            v = np.diff(xyz, axis=0) / dt
            speed = float(np.linalg.norm(v, axis=1).max())
            accel = float(np.linalg.norm(np.diff(v, axis=0) / dt, axis=1).max())
    return LimitsApplied(
        L.q_min, L.q_max, L.qd_max, L.qdd_max, L.qddd_max, req.speed, cfg.push.accel,
        cfg.push.jerk, speed, accel,
    )  # fmt: skip


def _entropy_focus(layout: cand.Layout, belief: np.ndarray, share: float) -> cand.Layout:
    """The layout with ``share`` of each object's draw weight moved to its summed pair
    entropy (objects in no uncertain pair are pushed less often when exploring)."""
    ent = pair_entropy(belief).sum(1)  # (N,)
    if not ent.sum() > 0:
        return layout
    f = layout.focus / layout.focus.sum()
    return replace(layout, focus=(1 - share) * f + share * ent / ent.sum())


def _layout(scene: Scene, pos: np.ndarray, goal: Goal | None, mode: PlanMode) -> cand.Layout:
    N = len(scene.diameters)
    targets = np.full((N, 2), np.nan)
    focus = np.ones(N)
    if goal is not None:
        rel = list(goal.relevant_objects())
        for t in goal.targets:
            targets[t.index] = t.position
        for g in goal.groups:
            centre = 0.5 * (np.asarray(g.region.lo) + np.asarray(g.region.hi))
            for i in g.indices:
                targets[i] = centre
        moving = [i for i in rel if i not in goal.still]
        if moving:  # push the goal's objects mostly (exploring: their joints matter)
            focus = np.full(N, 0.15 if mode is PlanMode.TASK else 0.3)
            focus[moving] = 1.0
        for i in goal.still:
            focus[i] = 0.05
    if mode is not PlanMode.TASK:
        targets[:] = np.nan  # exploration (auto's exploring search too): any heading
    boxes = goal.keep_out if goal is not None else ()
    return cand.Layout(
        pos, scene.diameters / 2, scene.hand_diameter / 2, focus, targets, BASE_XY,
        keep_lo=np.array([r.lo for r in boxes], dtype=float).reshape(-1, 2),
        keep_hi=np.array([r.hi for r in boxes], dtype=float).reshape(-1, 2),
        still=np.array(goal.still if goal is not None else (), dtype=int),
    )  # fmt: skip


def _empty_result(
    status: PlanStatus,
    message: str,
    mode: PlanMode,
    reason: str,
    req: PlanRequest,
    cfg: PlannerConfig,
    scene: Scene,
    clock: _Clock,
    version: str,
) -> PlanResult:
    N = len(scene.diameters)
    return PlanResult(
        status=status,
        message=message,
        mode=mode,
        mode_reason=reason,
        joint_names=JOINT_NAMES,
        q_start=np.asarray(req.q_start, dtype=float),
        trajectory=None,
        phases=(),
        pusher_xyz=np.zeros((0, 3)),
        frame="table",
        push=None,
        sequence=(),
        limits=_limits_applied(req, cfg),
        pred_t=np.zeros(1),
        pred_hand=np.full((1, 2), np.nan),  # no push: no pusher to feed the model
        pred_mean=scene.pos[None].copy(),
        pred_std=np.zeros((1, N, 2)),
        expected_cost=float("nan"),
        cost_std=float("nan"),
        info_gain=0.0,
        goal_probability=float(goal_met_now(scene.pos, req.goal))
        if _has_target(req)
        else float("nan"),
        hypotheses=np.zeros((0, N, N), dtype=np.int64),
        hypothesis_weights=np.zeros(0),
        alternatives=(),
        planning_time_s=time.perf_counter() - clock.start,
        timings=dict(clock.t),
        n_scored=clock.scored,
        model_version=version,
        seed=req.seed,
    )


def _regret(key: bytes, cache: Cache, stage: _Stage, objective: _Objective,
            cfg: PlannerConfig) -> tuple[float, float, int]:  # fmt: skip
    """What knowing the hypothesis would save on this push's decision (EVPI), among the
    candidates rolled out under every hypothesis (``cache``):
    ``sum_h w_h (cost_h(chosen) - min_k cost_h(k))``, metres of task cost; also the weight
    of the hypotheses under which another candidate is better by more than 1 mm, and how
    many candidates were compared.
    """
    keys = [key] + [k for k in cache if k != key]
    U = np.stack([np.frombuffer(k, dtype=np.float64) for k in keys])
    _, lengths = cand.contact_paths(U, cfg.push)
    cost = np.empty((len(stage.weights), len(keys)))
    for j, k in enumerate(keys):
        hand, traj = cache[k]
        c, _ = task_cost(traj[:, None], hand[None], lengths[j : j + 1], objective.goal,
                         cfg.score)  # fmt: skip
        cost[:, j] = c[:, 0]
    cost = np.where(np.isfinite(cost), cost, np.inf)  # a non-finite prediction never wins
    loss = cost[:, 0] - cost.min(1)  # (H,) >= 0
    w = stage.weights
    return float((w * loss).sum()), float(w[loss > 1e-3].sum()), len(keys)


def _plan_sequence(
    dynamics: Dynamics,
    scene: Scene,
    req: PlanRequest,
    mode: PlanMode,
    objective: _Objective,
    cfg: PlannerConfig,
    clock: _Clock,
    rng: np.random.Generator,
    stage: _Stage,
    deadline: float,
    budget: float | None,
    sample_total: int | None,
    n_pushes: int,
    warm: np.ndarray | None,
) -> tuple[list[_Choice], PlanStatus, str]:
    """Search and verify ``n_pushes`` pushes in turn, each from the previous one's predicted
    outcomes, within ``deadline`` (``budget`` seconds for this part, None: no time limit) and
    ``sample_total`` candidates. A task search's first choice also carries its regret.

    Returns the choices, the status and message of a first push that failed, or, when a
    later push ended the sequence early, why (in the message, with status success)."""
    shares = np.array([0.6] + [0.4 / max(n_pushes - 1, 1)] * (n_pushes - 1))
    shares = shares / shares.sum()
    # seconds kept for IK + Ruckig of the winners: the first push's with its alternatives,
    # a later push's alone (its alternatives are not returned)
    reserve = 0.05 * (1 + req.n_alternatives)
    reserve_later = 0.05
    choices: list[_Choice] = []
    status, message = PlanStatus.SUCCESS, ""
    for p in range(n_pushes):
        now = time.perf_counter()
        if budget is None:
            stage_deadline = np.inf
        else:
            margin = cfg.budget_margin * budget  # for the estimates' error (shared CPUs)
            free = deadline - margin - now
            if p > 0 and free < reserve_later:
                # no time for another push: the sequence ends here (each later push is
                # re-planned after the robot's next observation anyway)
                message = "no time left for more"
                break
            # this push's winners' IK + Ruckig, and the later pushes' (never more than
            # half of what is left after this push's)
            own = reserve if p == 0 else reserve_later
            later = min(reserve_later * (n_pushes - p - 1), 0.5 * max(free - own, 0.0))
            left = free - own - later
            stage_deadline = now + max(left, 0.0) * shares[p] / shares[p:].sum()
        sample_budget = None
        if sample_total is not None:
            sample_budget = max(int(sample_total * shares[p]), 1)
        layout = _layout(scene, stage.pos0[0], req.goal, mode)
        if mode is not PlanMode.TASK and cfg.opt.explore_focus > 0:
            layout = _entropy_focus(layout, scene.belief, cfg.opt.explore_focus)
        stage_warm = None if warm is None or p >= len(warm) else warm[p:]
        cache: Cache = {}
        search = _search_push(
            dynamics, stage, layout, objective, cfg, req, rng, clock, stage_deadline,
            sample_budget, stage_warm, cache,
        )  # fmt: skip
        # the call's own hard limit (1.5 x its budget), also for a part of it (auto's task
        # search): a part's first candidates failing IK must not end the call empty-handed
        hard = np.inf
        if budget is not None:
            hard = max(deadline + 0.5 * budget, 1.5 * clock.deadline - 0.5 * clock.start)
        choice, st, msg = _verify(
            search, stage, dynamics, objective, cache, cfg, req, clock, deadline, hard, layout,
            req.n_alternatives if p == 0 else 0,
        )  # fmt: skip
        if choice is None:
            if p == 0:
                status, message = st, msg
            else:
                message = f"push {p + 1}: {st.value}, {msg}"
            break
        if p == 0 and mode is PlanMode.TASK:
            regret, disagree, n_cmp = _regret(choice.params.tobytes(), cache, stage, objective, cfg)
            choice.values.update(regret=regret, disagree=disagree, n_compared=float(n_cmp))
        choices.append(choice)
        stage = replace(
            stage,
            pos0=choice.traj[:, -1],  # (H, N, 2): the next push starts from this outcome
            vel0=(choice.traj[:, -1] - choice.traj[:, -2]) / FRAME_DT,
            q_start=choice.robot.trajectory.q[-1],  # a push ends at rest
            qd_start=None,
            qdd_start=None,
        )
    return choices, status, message


def _entropy(w: np.ndarray) -> float:
    w = np.asarray(w, dtype=float)
    w = w[w > 0]
    return float(-(w * np.log(w)).sum())


def _plan_auto(
    dynamics: Dynamics,
    scene: Scene,
    req: PlanRequest,
    cfg: PlannerConfig,
    clock: _Clock,
    rng: np.random.Generator,
    stage: _Stage,
    warm: np.ndarray | None,
    version: str,
) -> PlanResult:
    """Auto mode by the value of information: plan the task under the belief; explore
    instead only if the rule of `ScoreConfig` says the exploring push pays for itself."""
    sc = cfg.score
    goal = req.goal
    assert goal is not None  # _requested sends auto without a target to exploration
    budget = req.time_budget_s
    H = len(stage.weights)
    classes = relevant_classes(stage.hyps, goal.relevant_objects())
    z_w = np.bincount(classes, weights=stage.weights)  # weight of each goal-relevant class
    h_rel = _entropy(z_w)
    ruled_out = ""
    if H == 1:
        ruled_out = "certain belief (1 hypothesis)"
    elif len(z_w) == 1:
        ruled_out = f"the {H} hypotheses agree on every pair touching the goal's objects"
    elif req.pushes_left is not None and req.pushes_left < sc.explore_min_pushes_left:
        ruled_out = (f"{req.pushes_left} push(es) left < {sc.explore_min_pushes_left}: "
                     "no exploring on the last pushes")  # fmt: skip
    share = 1.0 if ruled_out else sc.auto_task_share
    task_budget = None if budget is None else share * budget
    task_deadline = clock.deadline if budget is None else clock.start + task_budget
    task_obj = _Objective(PlanMode.TASK, goal, cfg, req.risk_aversion, classes)
    task, status, message = _plan_sequence(
        dynamics, scene, req, PlanMode.TASK, task_obj, cfg, clock, rng, stage, task_deadline,
        task_budget, req.sample_budget, req.n_pushes, warm,
    )  # fmt: skip
    if not task:
        return _empty_result(status, message, PlanMode.TASK, "auto: task (no task push found)",
                             req, cfg, scene, clock, version)  # fmt: skip
    if ruled_out:
        return _result(task, PlanMode.TASK, f"auto: task, {ruled_out}", req, cfg, scene, clock,
                       version, stage, message)  # fmt: skip
    v = task[0].values
    scale = min((t.tolerance for t in goal.targets), default=sc.cost_scale)
    spread, regret = v["cost_std"] / scale, v["regret"] / scale
    stake = (f"task push meets the goal under {v['goal_p']:.0%} of the belief, cost spread "
             f"{spread:.2f} and regret {regret:.2f} tolerances ({v['cost_std'] * 100:.1f} / "
             f"{v['regret'] * 100:.1f} cm; over {v['n_compared']:.0f} candidates, "
             f"{v['disagree']:.0%} of the belief prefers another)")  # fmt: skip
    if v["goal_p"] >= sc.explore_goal_p or (
        spread < sc.explore_spread and regret < sc.explore_regret
    ):
        why = (f"auto: task, the joints' uncertainty does not change the task: {stake}; explore "
               f"needs goal share < {sc.explore_goal_p:.0%} and spread >= {sc.explore_spread} "
               f"or regret >= {sc.explore_regret}")  # fmt: skip
        left = clock.deadline - time.perf_counter() - cfg.budget_margin * (budget or 0.0)
        left -= 0.05 * (1 + req.n_alternatives)  # its winners' IK + Ruckig
        if budget is not None and req.sample_budget is None and left > 0.0:
            # the rest of the time: search on from the task plan (the time the exploring
            # search would have had)
            warm_task = np.array([c.params for c in task])
            more, _, more_msg = _plan_sequence(
                dynamics, scene, req, PlanMode.TASK, task_obj, cfg, clock, rng, stage,
                clock.deadline, budget - task_budget, None, req.n_pushes, warm_task,
            )  # fmt: skip
            if more and more[0].values["score"] <= v["score"]:
                task, message = more, more_msg
            why += "; task search continued for the rest of the time budget"
        return _result(task, PlanMode.TASK, why, req, cfg, scene, clock, version, stage, message)
    explore_budget = None if budget is None else budget - task_budget
    explore_samples = None
    if req.sample_budget is not None:
        explore_samples = max(int(np.ceil((1.0 - share) * req.sample_budget)), 1)
    exp_obj = _Objective(PlanMode.AUTO, goal, cfg, req.risk_aversion, classes)
    explored, _, why_not = _plan_sequence(
        dynamics, scene, req, PlanMode.AUTO, exp_obj, cfg, clock, rng, stage, clock.deadline,
        explore_budget, explore_samples, 1, None,
    )  # fmt: skip
    if not explored:
        why = f"auto: task, at stake ({stake}) but no exploring push was found ({why_not})"
        return _result(task, PlanMode.TASK, why, req, cfg, scene, clock, version, stage, message)
    e = explored[0].values
    extra = e["info_rel"] - v["info_rel"]
    info = (f"the exploring push tells {e['info_rel']:.2f} nats about the goal-relevant joints "
            f"(of {h_rel:.2f}), the task push {v['info_rel']:.2f}: {extra:+.2f}")  # fmt: skip
    need = max(sc.explore_info_margin, sc.explore_resolve * h_rel)
    if e["broken"] > v["broken"] + 1e-3:
        why = (f"auto: task, at stake ({stake}) but the best exploring push would break the "
               f"goal's keep-out/still constraints (expected cost {e['broken']:.3f} against the "
               f"task push's {v['broken']:.3f})")  # fmt: skip
        return _result(task, PlanMode.TASK, why, req, cfg, scene, clock, version, stage, message)
    if e["info_rel"] < sc.min_info_gain or extra < need:
        why = (f"auto: task, at stake ({stake}) but exploring does not pay: {info} < "
               f"{need:.2f} nats needed")  # fmt: skip
        return _result(task, PlanMode.TASK, why, req, cfg, scene, clock, version, stage, message)
    why = f"auto: explore, at stake ({stake}) and {info} >= {need:.2f} nats needed"
    return _result(explored, PlanMode.EXPLORE, why, req, cfg, scene, clock, version, stage,
                   "an exploring plan is one push")  # fmt: skip


REST_SPEED: float = 0.15
"""m/s: objects all slower than this count as at rest. On a table, friction stops a
sliding object at about mu g ~ 3 m/s^2, within v^2 / (2 mu g) ~ 4 mm from 0.15 m/s, and
observation noise of a few mm per frame (0.05 s) makes apparent speeds of several cm/s:
below this the goal check needs no prediction; faster objects may still leave the goal."""

SETTLE_FRAMES: int = 25
"""Frames (1.25 s) a moving scene is rolled out, pusher away, to see where it comes to rest."""


def _goal_met_at_rest(
    dynamics: Dynamics, scene: Scene, stage: _Stage, goal: Goal | None, clock: _Clock
) -> bool:
    """Whether the goal is met now and stays met: with every object at rest, now; with
    some still moving, also where the model predicts them after `SETTLE_FRAMES` frames
    with the pusher far away (at the belief's weighted mean)."""
    if not goal_met_now(scene.pos, goal):
        return False
    if float(np.linalg.norm(scene.vel, axis=-1).max(initial=0.0)) <= REST_SPEED:
        return True
    away = scene.pos.mean(0) + 10.0  # beyond any edge cutoff: the pusher plays no part
    hand = np.broadcast_to(away, (1, SETTLE_FRAMES + 1, 2)).copy()
    t0 = time.perf_counter()
    traj = dynamics(stage.pos0, stage.vel0, hand, stage.hyps)  # (H, 1, T+1, N, 2)
    clock.add("model", t0)
    rest = np.einsum("h,hnd->nd", stage.weights, traj[:, 0, -1])
    return goal_met_now(rest, goal)


def plan_scene(
    dynamics: Dynamics,
    scene: Scene,
    req: PlanRequest,
    cfg: PlannerConfig = DEFAULT_CONFIG,
    model_version: str = "",
) -> PlanResult:
    """Plan on a scene with injected dynamics (the pure entry point; `run_plan` wraps it).

    Raises:
        PlanRequestError: invalid request or goal (the field is named).
    """
    start = time.perf_counter()
    validate_request(req, len(scene.diameters), len(JOINT_NAMES))
    _check_reach(req.goal, scene, cfg.push)
    budget = req.time_budget_s
    clock = _Clock(start, start + (budget if budget is not None else np.inf))
    rng = np.random.default_rng(req.seed)
    mode, reason = _requested(req, scene.belief)
    t0 = time.perf_counter()
    hyps, weights = sample_hypotheses(scene.belief, req.n_hypotheses, rng)
    H = len(weights)
    stage = _Stage(
        pos0=np.broadcast_to(scene.pos, (H, *scene.pos.shape)).copy(),
        vel0=np.broadcast_to(scene.vel, (H, *scene.vel.shape)).copy(),
        hyps=hyps,
        weights=weights,
        q_start=np.asarray(req.q_start, dtype=float),
        qd_start=None if req.qd_start is None else np.asarray(req.qd_start, dtype=float),
        qdd_start=None if req.qdd_start is None else np.asarray(req.qdd_start, dtype=float),
    )
    clock.add("other", t0)
    if mode is not PlanMode.EXPLORE and _goal_met_at_rest(dynamics, scene, stage, req.goal, clock):
        if mode is PlanMode.AUTO:
            reason = "auto: task, the goal is already met"
        return _empty_result(
            PlanStatus.GOAL_ALREADY_MET, "the current state already meets the goal",
            PlanMode.TASK, reason, req, cfg, scene, clock, model_version,
        )  # fmt: skip
    warm = np.asarray(req.warm_start, dtype=float) if req.warm_start else None
    n_p = cand.n_params(cfg.push)
    if warm is not None and (warm.ndim != 2 or warm.shape[-1] != n_p):
        raise PlanRequestError("warm_start", f"rows must have {n_p} values, got {warm.shape}")
    if mode is PlanMode.AUTO:
        return _plan_auto(dynamics, scene, req, cfg, clock, rng, stage, warm, model_version)
    explore = mode is PlanMode.EXPLORE  # its coverage and per-pair terms read these two
    entropy = pair_entropy(scene.belief) if explore else None
    objective = _Objective(
        mode, req.goal, cfg, req.risk_aversion, None, entropy, hyps if explore else None
    )
    choices, status, message = _plan_sequence(
        dynamics, scene, req, mode, objective, cfg, clock, rng, stage, clock.deadline, budget,
        req.sample_budget, req.n_pushes, warm,
    )  # fmt: skip
    if not choices:
        return _empty_result(status, message, mode, reason, req, cfg, scene, clock, model_version)
    return _result(choices, mode, reason, req, cfg, scene, clock, model_version, stage, message)


def _check_reach(goal: Goal | None, scene: Scene, space: PushSpace) -> None:
    """Refuse targets and regions no push can bring an object to (`PlanRequestError`).

    The pusher stays within ``space.workspace_radius`` of the table centre, so an object
    it pushes gets its centre at most that plus the pusher's and its own radius away,
    plus the diameters of every other object it could be pushed through (a chain, by
    contact or joints): beyond that (and beyond where the object already is), a plan
    could only report a hopeless success. A target already met is never refused.
    """
    if goal is None:
        return
    d = np.asarray(scene.diameters, dtype=float)
    pos = np.asarray(scene.pos, dtype=float)
    chain = space.workspace_radius + scene.hand_diameter / 2 + float(d.sum())

    def limit_of(i: int) -> float:  # the farthest object i's centre can get
        return max(chain - float(d[i]) / 2, float(np.linalg.norm(pos[i])))

    def refuse(field: str, dist: float, limit: float, what: str = "") -> None:
        raise PlanRequestError(
            field,
            f"{dist:.2f} m from the table centre{what}: no push reaches it (the pusher stays "
            f"within {space.workspace_radius:.2f} m of the centre, so a pushed object's "
            f"centre gets at most about {limit:.2f} m from it)",
        )

    for k, t in enumerate(goal.targets):
        dist = float(np.linalg.norm(t.position)) - t.tolerance
        if dist > limit_of(t.index):
            refuse(f"goal.targets[{k}].position", dist, limit_of(t.index),
                   " at its nearest point within the tolerance")  # fmt: skip
    for k, g in enumerate(goal.groups):
        lo, hi = np.asarray(g.region.lo, dtype=float), np.asarray(g.region.hi, dtype=float)
        nearest = float(np.linalg.norm(np.clip(np.zeros(2), lo, hi)))  # of the box to the centre
        limit = max(limit_of(i) for i in g.indices)
        if nearest > limit:
            refuse(f"goal.groups[{k}].region", nearest, limit)


def _result(
    choices: list[_Choice],
    mode: PlanMode,
    reason: str,
    req: PlanRequest,
    cfg: PlannerConfig,
    scene: Scene,
    clock: _Clock,
    version: str,
    first_stage: _Stage,
    stopped: str = "",
) -> PlanResult:
    """The reply of a plan that found ``choices`` (``stopped``: why a sequence holds
    fewer pushes than asked)."""
    first = choices[0]
    t0 = time.perf_counter()
    hyps, weights = first_stage.hyps, first_stage.weights
    w = weights[:, None, None, None]
    mean = (w * first.traj).sum(0)
    std = np.sqrt(np.maximum((w * (first.traj - mean) ** 2).sum(0), 0.0))
    info = first.values["info"]
    robot = first.robot
    T1 = len(first.hand)
    clock.add("other", t0)
    msg = f"{len(choices)} push(es) planned; first push {robot.trajectory.duration:.2f} s"
    if len(choices) < req.n_pushes:
        msg = (f"{len(choices)} of the {req.n_pushes} pushes asked planned ("
               f"{stopped or 'the sequence ended early'}; each is re-planned after the next "
               f"push anyway); first push {robot.trajectory.duration:.2f} s")  # fmt: skip
    spent = time.perf_counter() - clock.start
    if req.time_budget_s is not None and spent > 1.25 * req.time_budget_s:
        msg += (
            f"; planning took {spent:.2f} s, over the {req.time_budget_s:g} s time budget"
            " (the budget is soft: at least one population is scored and one push verified)"
        )
    return PlanResult(
        status=PlanStatus.SUCCESS,
        message=msg,
        mode=mode,
        mode_reason=reason,
        joint_names=JOINT_NAMES,
        q_start=np.asarray(req.q_start, dtype=float),
        trajectory=robot.trajectory,
        phases=robot.phases,
        pusher_xyz=robot.pusher_xyz,
        frame="table",
        push=PushSpec(tuple(map(float, first.params)), first.path, req.speed),
        sequence=tuple(PushSpec(tuple(map(float, c.params)), c.path, req.speed) for c in choices),
        limits=_limits_applied(req, cfg, robot),
        pred_t=robot.contact_t0 + FRAME_DT * np.arange(T1),
        pred_hand=first.hand,
        pred_mean=mean,
        pred_std=std,
        expected_cost=first.values["cost"],
        cost_std=first.values["cost_std"],
        info_gain=info,
        goal_probability=first.values["goal_p"] if _has_target(req) else float("nan"),
        hypotheses=hyps,
        hypothesis_weights=weights,
        alternatives=first.alternatives,
        planning_time_s=time.perf_counter() - clock.start,
        timings=dict(clock.t),
        n_scored=clock.scored,
        model_version=version,
        seed=req.seed,
    )


def run_plan(
    model: object, state: object, req: PlanRequest, cfg: PlannerConfig = DEFAULT_CONFIG
) -> PlanResult:
    """`planner.api.plan`: BRDPN's rollout as the dynamics, the belief state as the scene."""
    if abs(float(model.frame_dt) - FRAME_DT) > 1e-9:
        raise ValueError(f"model.frame_dt: the planner times pushes at {FRAME_DT} s frames")
    scene = scene_from_state(model, state)
    dyn = model_dynamics(model, scene.diameters, scene.hand_diameter, cfg.rollout_chunk)
    return plan_scene(dyn, scene, req, cfg, str(getattr(model, "version", "")))


class PushPlanner:
    """The thin stateful shell: plans, and warm-starts each call with the rest of the last
    sequence (the caller executes the first push, observes, and calls again)."""

    def __init__(self, model: object, cfg: PlannerConfig = DEFAULT_CONFIG) -> None:
        self.model, self.cfg = model, cfg
        self._rest: tuple[tuple[float, ...], ...] = ()

    @property
    def warm_start(self) -> tuple[tuple[float, ...], ...]:
        """Push vectors the next call starts its search from (the last plan's later pushes)."""
        return self._rest

    def plan(self, state: object, req: PlanRequest) -> PlanResult:
        """Plan with ``req``; uses the previous sequence's remaining pushes as warm start."""
        if not req.warm_start and self._rest:
            req = replace(req, warm_start=self._rest)
        res = run_plan(self.model, state, req, self.cfg)
        self._rest = tuple(p.params for p in res.sequence[1:]) if res.ok else ()
        return res
