"""The planner's evaluation (issue 5): closed-loop push-to-goal tasks and exploration.

One seeded command runs both suites on the simulator, writes every episode as it ends
(JSON lines, so a cut-off run resumes where it stopped), and the report
(`planner.eval_report`): a block of docs/RESULTS.md and planner-*.png figures.

    python -m planner.evaluate --seed 0            # the default, small, configuration

Task suite. Scenes from `sim.scenes` (sparse and dense families, fixed and mixed joints,
the joints unknown to the BRDPN planner); one object per scene gets a target position
``target_distance`` away (tolerance ``tolerance``); the UR10 of `sim.world.World` executes
each chosen push ("lift" approach), the planner re-plans from what was observed, up to
``max_pushes`` pushes or until the goal is met. Planners, on the same scenes and seeds:

    random      a uniformly random object-centred push (the planner's prior: any object,
                any heading), checked for reach, IK and timing like a plan
    brdpn       the planner on BRDPN under its belief (joints inferred from what it saw)
    propnet_n   the same planner and physics net, every pair assumed unjointed
    propnet_f   ... every pair whose surfaces are within 2.5 cm fixed (brdpn.eval's rule)
    propnet_gt  ... the true joints
    oracle      the same planner with PyBullet itself (a copy of the world, true joints,
                kinematic pusher) as the dynamics

All model planners run `planner.shell.plan_scene` with the same request (task mode, a
sample budget, so every plan is reproducible and gets the same search), so only the
predictor and the joints it is told differ.

Exploration suite. Mixed-joint scenes; after each push the BRDPN belief's per-pair argmax
is compared with the true joints (accuracy over unordered pairs, and the summed pair
entropy), for pushes chosen by `planner.api.explore` and for random pushes.

Shapes: N objects, T frames, K candidates.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from brdpn.api import (
    BRDPN,
    DISTANCE_SMOOTHING,
    DISTANCE_WARMUP,
    EVIDENCE_WEIGHT,
    PRIOR_CORRECTION,
)
from brdpn.eval import contact_fixed_relations, no_joint_relations, pair_accuracy, true_relations
from planner import candidates as cand
from planner.api import Goal, ObjectTarget, PlanMode, PlanRequest, explore
from planner.config import PlannerConfig
from planner.hypotheses import pair_entropy
from planner.loop import observe_at_rest
from planner.oracle import PyBulletDynamics
from planner.scoring import goal_met_now
from planner.shell import DEFAULT_CONFIG, Scene, model_dynamics, plan_scene
from planner.trajectory import UnreachableError, build_trajectory
from planner.ur10 import BASE_XY, PUSHER_DIAMETER, REST_Q
from sim.scenes import Scene as SimScene
from sim.scenes import dense_scene, sparse_scene
from sim.world import FRAME_DT, World, WorldConfig

__all__ = [
    "MODEL_FREE_PLANNERS",
    "PLANNERS",
    "EvalConfig",
    "Outcome",
    "Task",
    "explore_episode",
    "make_task",
    "run",
    "task_episode",
]

log = logging.getLogger(__name__)

PLANNERS: tuple[str, ...] = ("random", "brdpn", "propnet_n", "propnet_f", "propnet_gt", "oracle")
MODEL_FREE_PLANNERS: tuple[str, ...] = ("random", "oracle")
"""Task planners whose episodes never read a model's weights (random pushes; the oracle
plans with PyBullet and the true joints): their episodes are reused when a default model
is replaced, and keep the model name and hash of the run that made them."""
OPTIONAL_PLANNERS: tuple[str, ...] = ("brdpn_auto",)
"""Not in the default run: ``brdpn_auto`` is ``brdpn`` in mode "auto" (told the pushes left;
explores instead of the task push when the value-of-information rule says it pays)."""
EXPLORERS: tuple[str, ...] = ("explore", "random")


@dataclass(frozen=True)
class EvalConfig:
    """Sizes of the evaluation (the defaults fit ~35 min on one shared core: small).

    Attributes:
        seed: seeds every scene, goal and plan.
        scenes: task scenes per family and joint variant.
        families, variants: scene families ("sparse", "dense") and joint variants.
        n_objects: objects of a sparse scene (N - 3 joints); dense scenes use ``grid``.
        max_pushes: push budget per task episode.
        target_distance, tolerance: how far the goal object's target is, and its radius [m].
        sample_budget: candidates scored per plan (no time budget: reproducible plans).
        n_hypotheses: joint hypotheses of the BRDPN planner.
        planners: which planners of `PLANNERS` to run.
        explore_scenes, explore_pushes, explore_families: the exploration suite (mixed
            joints), and explorer sample budget ``explore_budget``.
        arm: execute with the simulated UR10 (False: kinematic pusher, a fallback only).
        push_segments: observe each executed push as a new belief segment
            (``BRDPN.observe(..., new_push=True)``); False: one continuous history, as
            before 2026-12-14.
        evidence_weight: `BRDPN.evidence_weight` for the loaded models (how much the
            closed push segments' evidence counts); None: each model's own.
        prior_correction: `BRDPN.prior_correction` for the loaded models (how much of the
            belief loss's class weighting is taken out); None: each model's own.
        models: BRDPN model per joint variant (name or path stem).
    """

    seed: int = 0
    scenes: int = 10
    families: tuple[str, ...] = ("sparse", "dense")
    variants: tuple[str, ...] = ("fixed", "mixed")
    n_objects: int = 6
    grid: str = "2x3"
    max_pushes: int = 5
    target_distance: float = 0.12
    tolerance: float = 0.03
    sample_budget: int = 48
    n_hypotheses: int = 8
    planners: tuple[str, ...] = PLANNERS
    explore_scenes: int = 10
    explore_pushes: int = 10
    explore_families: tuple[str, ...] = ("sparse", "dense")
    explore_budget: int = 48
    arm: bool = True
    push_segments: bool = True
    evidence_weight: float | None = None
    prior_correction: float | None = None
    models: tuple[tuple[str, str], ...] = (("fixed", "default-fixed"), ("mixed", "default-mixed"))

    def __post_init__(self) -> None:
        for name in ("scenes", "max_pushes", "sample_budget", "n_hypotheses", "n_objects"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        w = self.evidence_weight
        if w is not None and not (np.isfinite(w) and w >= 0):
            raise ValueError(f"evidence_weight: must be finite and >= 0, got {w}")
        a = self.prior_correction
        if a is not None and not (0.0 <= a <= 1.0):
            raise ValueError(f"prior_correction: must be in [0, 1], got {a}")
        for name in ("explore_scenes", "explore_pushes", "explore_budget"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not (self.target_distance > 0 and self.tolerance > 0):
            raise ValueError("target_distance, tolerance: must be > 0")
        for p in self.planners:
            if p not in PLANNERS + OPTIONAL_PLANNERS:
                known = PLANNERS + OPTIONAL_PLANNERS
                raise ValueError(f"planners: unknown planner {p!r}; expected some of {known}")
        for f in (*self.families, *self.explore_families):
            if f not in ("sparse", "dense"):
                raise ValueError(f"families: expected 'sparse' or 'dense', got {f!r}")
        for v in self.variants:
            if v not in ("fixed", "mixed"):
                raise ValueError(f"variants: expected 'fixed' or 'mixed', got {v!r}")

    def model_name(self, variant: str) -> str:
        return dict(self.models)[variant]

    def fingerprint(self) -> str:
        """Short hash of what an episode depends on: this configuration less what only
        selects episodes (how many scenes, which planners and families), and the planner's
        configuration. Episodes of another fingerprint are not reused; a run with more
        scenes or planners reuses those it shares with a smaller one."""
        own = asdict(self)
        for name in _SELECTORS:
            own.pop(name)
        if own["evidence_weight"] is None:  # absent before 2026-12-14, like push_segments:
            own.pop("evidence_weight")  # so configurations of that behaviour keep their hash
        if own["prior_correction"] is None:  # absent before session 11: likewise
            own.pop("prior_correction")
        if not own["push_segments"]:
            own.pop("push_segments")
        planner = asdict(DEFAULT_CONFIG)
        for section, name in EXPLORE_RULE_FIELDS:  # explore mode alone reads them: see
            planner[section].pop(name)  # explore_rule
        both = {"eval": own, "planner": planner}
        return hashlib.sha1(json.dumps(both, sort_keys=True).encode()).hexdigest()[:10]

    def selects(self, rec: dict) -> bool:
        """Whether an episode record belongs to this configuration's suites."""
        if rec["suite"] == "task":
            return (rec["family"] in self.families and rec["variant"] in self.variants
                    and rec["scene"] < self.scenes and rec["planner"] in self.planners)  # fmt: skip
        return rec["family"] in self.explore_families and rec["scene"] < self.explore_scenes


_SELECTORS = ("scenes", "families", "variants", "planners", "explore_scenes", "explore_families")

EXPLORE_RULE_FIELDS: tuple[tuple[str, str], ...] = (
    ("score", "coverage_weight"), ("score", "coverage_move"), ("score", "coverage_relative"),
    ("score", "pair_info_weight"), ("opt", "explore_search_hypotheses"),
)  # fmt: skip
"""`PlannerConfig` fields (section, name) only explore mode reads (the coverage term of
session 9, the search's hypotheses of session 10). They are left out of the fingerprint,
so that task episodes stay reusable, and stamped on every episode of the
information-driven explorer instead (`explore_rule`, keyed by name); one of another rule
runs again."""

_RULE_BEFORE_COVERAGE: dict[str, float | bool] = {
    "coverage_weight": 0.0, "coverage_move": 0.01, "coverage_relative": False,
    "pair_info_weight": 0.0, "explore_search_hypotheses": 2,
}  # fmt: skip
"""The rule of exploration episodes recorded before the stamp existed (no coverage term,
the search under 2 hypotheses). A stamp without a field (one written before the field
existed) has that field's value from here."""


def explore_rule() -> dict[str, float | bool]:
    """The planner's `EXPLORE_RULE_FIELDS` as they are now, keyed by field name."""
    return {
        name: getattr(getattr(DEFAULT_CONFIG, section), name)
        for section, name in EXPLORE_RULE_FIELDS
    }


def is_current(
    rec: dict, versions: dict[str, str], hashes: dict[str, str], rule: dict[str, float | bool]
) -> bool:
    """Whether a stored episode can be reused: the model-free planners' task episodes
    always; the others only under the loaded model (version and `weights_hash`), and the
    information-driven explorer's only under the current `explore_rule` (fields a record's
    stamp lacks count as `_RULE_BEFORE_COVERAGE`'s)."""
    if rec["suite"] == "task" and rec["planner"] in MODEL_FREE_PLANNERS:
        return True  # never read the weights: kept when a model is replaced
    if rec["planner"] == "explore":
        stamped = {**_RULE_BEFORE_COVERAGE, **rec.get("explore_rule", {})}
        if {k: stamped.get(k) for k in rule} != rule:
            return False  # the information-driven explorer under another rule
    variant = rec["variant"]  # "mixed" for exploration episodes (`_jobs`)
    return rec["model"] == versions.get(variant) and rec.get("model_hash") == hashes.get(variant)


# --------------------------------------------------------------------------- tasks


@dataclass(frozen=True, eq=False)
class Task:
    """One push-to-goal task: a scene, the goal object, its target (x, y) and tolerance."""

    scene: SimScene
    index: int
    target: tuple[float, float]
    tolerance: float
    family: str
    variant: str
    number: int
    seed: int

    @property
    def goal(self) -> Goal:
        return Goal(targets=(ObjectTarget(self.index, self.target, self.tolerance),))


def _seed(*parts: int) -> int:
    """A 32-bit seed derived from integers (stable across runs and processes)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def _family_scene(rng: np.random.Generator, family: str, variant: str, cfg: EvalConfig) -> SimScene:
    if family == "dense":
        return dense_scene(rng, cfg.grid, variant)
    return sparse_scene(rng, cfg.n_objects, variant)


def _connected(scene: SimScene, i: int) -> set[int]:
    """Objects in i's jointed group (i included)."""
    group, frontier = {i}, [i]
    while frontier:
        a = frontier.pop()
        for j in scene.joints:
            for u, v in ((j.i, j.j), (j.j, j.i)):
                if u == a and v not in group:
                    group.add(v)
                    frontier.append(v)
    return group


def make_task(
    family: str, variant: str, number: int, cfg: EvalConfig, scene: SimScene | None = None
) -> Task:
    """The seeded task ``number`` of a family and variant: a random object and a target
    ``cfg.target_distance`` away in a random direction, inside the table's inner disc
    (0.35 m), within the arm's reach and clear of every object outside its group."""
    fam = ("sparse", "dense").index(family)
    var = ("fixed", "mixed").index(variant)
    seed = _seed(cfg.seed, 1, fam, var, number)
    rng = np.random.default_rng(seed)
    sc = scene if scene is not None else _family_scene(rng, family, variant, cfg)
    pos, r = sc.positions, sc.diameters / 2
    best = None
    for _ in range(200):
        i = int(rng.integers(sc.n))
        ang = rng.uniform(-np.pi, np.pi)
        tgt = pos[i] + cfg.target_distance * np.array([np.cos(ang), np.sin(ang)])
        others = [k for k in range(sc.n) if k not in _connected(sc, i)]
        gap = np.linalg.norm(pos[others] - tgt, axis=1) - r[others] - r[i]
        reach = np.linalg.norm(tgt - np.asarray(BASE_XY))
        if np.linalg.norm(tgt) <= 0.35 and 0.45 <= reach <= 1.05:
            best = (i, tgt)
            if gap.size == 0 or gap.min() >= 0.01:
                break
    if best is None:
        raise ValueError(f"scene {number}: no target inside the table's inner disc")
    i, tgt = best
    return Task(sc, i, (float(tgt[0]), float(tgt[1])), cfg.tolerance, family, variant, number,
                seed)  # fmt: skip


def tasks(cfg: EvalConfig) -> Iterator[Task]:
    """Every task of the suite, family-major."""
    for family in cfg.families:
        for variant in cfg.variants:
            for k in range(cfg.scenes):
                yield make_task(family, variant, k, cfg)


# --------------------------------------------------------------------------- policies


@dataclass(frozen=True)
class Outcome:
    """A policy's choice: the contact path to execute (None: nothing reachable), its speed,
    the planning time, a status word, candidates scored, the predicted goal distance, and
    the plan's mode and why (planners only)."""

    path: np.ndarray | None
    speed: float
    planning_s: float
    status: str
    n_scored: int = 0
    predicted_m: float = float("nan")
    mode: str = ""
    mode_reason: str = ""


def random_push(
    rng: np.random.Generator,
    pos: np.ndarray,
    diameters: np.ndarray,
    q_start: np.ndarray,
    speed: float,
    cfg: PlannerConfig = DEFAULT_CONFIG,
    tries: int = 32,
) -> Outcome:
    """A uniformly random object-centred push (the planner's prior with any object and any
    heading), redrawn until it passes the cheap checks and IK + Ruckig.

    Shapes: pos (N, 2), diameters (N,), q_start (D,).
    """
    t0 = time.perf_counter()
    N = len(diameters)
    targets = np.full((N, 2), np.nan)
    layout = cand.Layout(pos, diameters / 2, PUSHER_DIAMETER / 2, np.ones(N), targets, BASE_XY)
    for _ in range(tries):
        U = cand.prior_sample(rng, 1, layout, cfg.push)
        paths, _ = cand.contact_paths(U, cfg.push)
        if cand.feasible(paths, layout, cfg.push)[0] != cand.FEASIBLE:
            continue
        try:
            build_trajectory(paths[0], q_start, speed, cfg.push, cfg.traj_dt)
        except UnreachableError:
            continue
        return Outcome(paths[0], speed, time.perf_counter() - t0, "success", 1)
    return Outcome(None, speed, time.perf_counter() - t0, "no_reachable_candidate", tries)


class Policy:
    """Chooses pushes for one task episode; ``observe`` sees each executed push."""

    name = ""

    def choose(
        self, world: World, pos: np.ndarray, vel: np.ndarray, q: np.ndarray, round_: int
    ) -> Outcome:
        """The push of round ``round_`` from observed positions and velocities, arm at q.

        Shapes: pos (N, 2), vel (N, 2) m/s, q (D,).
        """
        raise NotImplementedError

    def observe(self, rec_pos: np.ndarray, rec_hand: np.ndarray) -> None:
        """Shapes: rec_pos (T, N, 2), rec_hand (T, 2)."""

    def close(self) -> None:
        """Release what the policy holds (the oracle's PyBullet client)."""


class RandomPolicy(Policy):
    name = "random"

    def __init__(self, task: Task, speed: float) -> None:
        self.task, self.speed = task, speed
        self.rng = np.random.default_rng(_seed(task.seed, 7))

    def choose(
        self, world: World, pos: np.ndarray, vel: np.ndarray, q: np.ndarray, round_: int
    ) -> Outcome:
        return random_push(self.rng, pos, self.task.scene.diameters, q, self.speed)


class PlannerPolicy(Policy):
    """`plan_scene` in task mode with a fixed sample budget; the predictor and the joints it
    is told depend on ``name`` (see the module docstring)."""

    def __init__(self, name: str, task: Task, model: BRDPN, cfg: EvalConfig, speed: float):
        self.name, self.task, self.model, self.cfg, self.speed = name, task, model, cfg, speed
        sc = task.scene
        self.hand_diameter = PUSHER_DIAMETER
        self.oracle = PyBulletDynamics(sc, speed) if name == "oracle" else None
        self.believes = name.startswith("brdpn")  # plans under its own, observed belief
        if self.believes:
            self.state = observe_at_rest(
                model, model.new_belief(sc.diameters, PUSHER_DIAMETER), sc.positions
            )

    def close(self) -> None:
        if self.oracle is not None:
            self.oracle.close()

    def _relations(self, pos: np.ndarray) -> np.ndarray:
        sc = self.task.scene
        if self.believes:
            return self.model.belief(self.state)
        if self.name == "propnet_n":
            return no_joint_relations(sc.n)
        if self.name == "propnet_f":
            return contact_fixed_relations(pos, sc.diameters)
        return true_relations(sc.relation_arrays()[0])  # propnet_gt, oracle

    def choose(
        self, world: World, pos: np.ndarray, vel: np.ndarray, q: np.ndarray, round_: int
    ) -> Outcome:
        sc = self.task.scene
        if self.believes:  # the planner's own view: what the belief state holds
            pos = np.asarray(self.state.last_pos, dtype=float)
            vel = np.asarray(self.state.last_disp, dtype=float) / self.model.frame_dt
        scene = Scene(pos, vel, sc.diameters, self.hand_diameter, self._relations(pos))
        if self.oracle is not None:
            self.oracle.sync(world)
            dyn = self.oracle
        else:
            dyn = model_dynamics(self.model, sc.diameters, self.hand_diameter, 1024)
        req = PlanRequest(
            q_start=tuple(map(float, q)), goal=self.task.goal,
            mode=PlanMode.AUTO if self.name == "brdpn_auto" else PlanMode.TASK,
            time_budget_s=None, sample_budget=self.cfg.sample_budget,
            n_hypotheses=self.cfg.n_hypotheses, n_alternatives=0, speed=self.speed,
            seed=_seed(self.task.seed, 11, round_), pushes_left=self.cfg.max_pushes - round_,
        )  # fmt: skip
        res = plan_scene(dyn, scene, req, DEFAULT_CONFIG, self.model.version)
        pred = float("nan")
        if res.ok:
            tgt = np.asarray(self.task.target)
            pred = float(np.linalg.norm(res.pred_mean[-1, self.task.index] - tgt))
        path = res.push.path_xy if res.ok else None
        return Outcome(path, self.speed, res.planning_time_s, res.status.value, res.n_scored,
                       pred, res.mode.value, res.mode_reason)  # fmt: skip

    def observe(self, rec_pos: np.ndarray, rec_hand: np.ndarray) -> None:
        if self.believes:
            self.state = self.model.observe(
                self.state, rec_pos, rec_hand, new_push=self.cfg.push_segments
            )


def make_policy(name: str, task: Task, model: BRDPN, cfg: EvalConfig, speed: float) -> Policy:
    if name == "random":
        return RandomPolicy(task, speed)
    return PlannerPolicy(name, task, model, cfg, speed)


# --------------------------------------------------------------------------- episodes


def _execute(world: World, path: np.ndarray, speed: float, arm: bool) -> object:
    return world.execute_push(path, speed, approach="lift" if arm else "teleport")


def task_episode(task: Task, planner: str, model: BRDPN, cfg: EvalConfig) -> dict:
    """Run one task closed loop; returns its JSON-ready record.

    A round whose plan fails or whose push the world refuses still counts as a push used;
    the next round plans again (with the next seed). Success: the observed final state
    meets the goal.
    """
    speed = PlanRequest(q_start=tuple(REST_Q)).speed
    tgt = np.asarray(task.target)
    t_start = time.perf_counter()
    rec_rounds: list[dict] = []
    with World(WorldConfig(arm=cfg.arm)) as world:
        world.reset(task.scene)
        policy = make_policy(planner, task, model, cfg, speed)
        try:
            pos = np.array(task.scene.positions)
            vel = np.zeros_like(pos)
            met = goal_met_now(pos, task.goal)
            for k in range(cfg.max_pushes):
                if met:
                    break
                q = world.arm.joint_positions() if world.arm is not None else np.array(REST_Q)
                out = policy.choose(world, pos, vel, q, k)
                row = {"status": out.status, "planning_s": out.planning_s,
                       "n_scored": out.n_scored, "predicted_m": out.predicted_m,
                       "mode": out.mode, "mode_reason": out.mode_reason}  # fmt: skip
                if out.path is not None:
                    try:
                        rec = _execute(world, out.path, out.speed, cfg.arm)
                    except ValueError as err:
                        row["status"] = f"not_executed: {err}"
                    else:
                        policy.observe(rec.pos, rec.hand)
                        pos = rec.pos[-1]
                        vel = (rec.pos[-1] - rec.pos[-2]) / FRAME_DT if len(rec.pos) > 1 else vel
                        met = goal_met_now(pos, task.goal)
                row["distance_m"] = float(np.linalg.norm(pos[task.index] - tgt))
                rec_rounds.append(row)
        finally:
            policy.close()
    start_m = float(np.linalg.norm(task.scene.positions[task.index] - tgt))
    return {
        "suite": "task", "family": task.family, "variant": task.variant,
        "scene": task.number, "planner": planner, "seed": task.seed,
        "n_objects": task.scene.n, "n_joints": len(task.scene.joints),
        "object": task.index, "goal_group": len(_connected(task.scene, task.index)),
        "target": list(task.target), "tolerance": task.tolerance,
        "start_m": start_m, "final_m": rec_rounds[-1]["distance_m"] if rec_rounds else start_m,
        "success": bool(met), "pushes": len(rec_rounds), "rounds": rec_rounds,
        "model": model.version, "wall_s": time.perf_counter() - t_start,
    }  # fmt: skip


def explore_scene(family: str, number: int, cfg: EvalConfig) -> tuple[SimScene, int]:
    """The seeded mixed-joint scene ``number`` of the exploration suite and its seed."""
    seed = _seed(cfg.seed, 2, ("sparse", "dense").index(family), number)
    return _family_scene(np.random.default_rng(seed), family, "mixed", cfg), seed


def _belief_stats(belief: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Pair accuracy (all pairs, jointed pairs) and summed pair entropy of a belief.

    Shapes: belief (N, N, C), truth (N, N) int.
    """
    correct, n = pair_accuracy(belief, truth)
    iu = np.triu_indices(len(truth), 1)
    jointed = truth[iu] > 0
    pred = belief[iu].argmax(-1)
    acc_j = float((pred[jointed] == truth[iu][jointed]).mean()) if jointed.any() else float("nan")
    return {"accuracy": correct / n, "jointed_accuracy": acc_j,
            "entropy": float(pair_entropy(belief)[iu].sum())}  # fmt: skip


def explore_episode(
    scene: SimScene, seed: int, explorer: str, model: BRDPN, cfg: EvalConfig, family: str = "",
    number: int = 0, on_push: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> dict:  # fmt: skip
    """Push ``cfg.explore_pushes`` times (chosen by `planner.api.explore` or at random) and
    track the belief after each push against the true joints; returns the record.

    ``on_push(k, pos (T, N, 2), hand (T, 2))`` is called with the observed frames of every
    executed push k (e.g. to replay them through other beliefs: bench/belief_segments.py).
    """
    if explorer not in EXPLORERS:
        raise ValueError(f"explorer: expected one of {EXPLORERS}, got {explorer!r}")
    speed = PlanRequest(q_start=tuple(REST_Q)).speed
    truth = scene.relation_arrays()[0].astype(int)
    rng = np.random.default_rng(_seed(seed, 13))
    t_start = time.perf_counter()
    state = observe_at_rest(
        model, model.new_belief(scene.diameters, PUSHER_DIAMETER), scene.positions
    )
    curve = [_belief_stats(model.belief(state), truth)]
    rounds: list[dict] = []
    with World(WorldConfig(arm=cfg.arm)) as world:
        world.reset(scene)
        for k in range(cfg.explore_pushes):
            q = world.arm.joint_positions() if world.arm is not None else np.array(REST_Q)
            if explorer == "explore":
                req = PlanRequest(
                    q_start=tuple(map(float, q)), mode=PlanMode.EXPLORE, time_budget_s=None,
                    sample_budget=cfg.explore_budget, n_hypotheses=cfg.n_hypotheses,
                    n_alternatives=0, speed=speed, seed=_seed(seed, 17, k),
                )  # fmt: skip
                res = explore(model, state, req)
                out = Outcome(res.push.path_xy if res.ok else None, speed, res.planning_time_s,
                              res.status.value, res.n_scored)  # fmt: skip
                gain = float(res.info_gain)
            else:
                out = random_push(rng, np.asarray(state.last_pos), scene.diameters, q, speed)
                gain = float("nan")
            row = {"status": out.status, "planning_s": out.planning_s, "info_gain": gain}
            if out.path is not None:
                try:
                    rec = _execute(world, out.path, speed, cfg.arm)
                except ValueError as err:
                    row["status"] = f"not_executed: {err}"
                else:
                    state = model.observe(state, rec.pos, rec.hand, new_push=cfg.push_segments)
                    if on_push is not None:
                        on_push(k, np.asarray(rec.pos), np.asarray(rec.hand))
            rounds.append(row)
            curve.append(_belief_stats(model.belief(state), truth))
    return {
        "suite": "explore", "family": family, "variant": "mixed", "scene": number,
        "planner": explorer, "seed": seed, "n_objects": scene.n, "n_joints": len(scene.joints),
        "curve": curve, "rounds": rounds, "model": model.version,
        "wall_s": time.perf_counter() - t_start,
    }  # fmt: skip


# --------------------------------------------------------------------------- the run


@dataclass
class EpisodeLog:
    """Episode records of one configuration, appended to a JSON-lines file as they end."""

    path: Path
    records: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    try:
                        self.records.append(json.loads(line))
                    except json.JSONDecodeError:  # a line cut off by a killed run
                        log.warning("%s: skipping a damaged line", self.path)

    @staticmethod
    def key(rec: dict) -> tuple:
        return rec["suite"], rec["family"], rec["variant"], rec["scene"], rec["planner"]

    def add(self, rec: dict) -> None:
        self.records.append(rec)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")


def weights_hash(model: BRDPN) -> str:
    """Short hash of a model's weights and of the belief rules beside them (the fixed
    veto and its distance average; a non-default ``evidence_weight`` or
    ``prior_correction``): a model re-shipped under the same version string, or with
    another rule, gets another hash. (The class frequencies ``prior_correction`` divides
    out come from the model's metadata and are not hashed: a model re-packaged with other
    ones must get a new version string.)"""
    h = hashlib.sha1()
    for net in (model.physics, model.belief_net):
        for name, t in sorted(net.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    rule = f"fixed_veto_m={model.fixed_veto_m!r},{DISTANCE_SMOOTHING!r},{DISTANCE_WARMUP}"
    if model.evidence_weight != EVIDENCE_WEIGHT:
        rule += f",evidence_weight={model.evidence_weight!r}"
    if model.prior_correction != PRIOR_CORRECTION:
        rule += f",prior_correction={model.prior_correction!r}"
    h.update(rule.encode())
    return h.hexdigest()[:10]


def dirty_paths() -> list[str]:
    """Which of planner/, brdpn/, sim/ have uncommitted changes (empty outside git)."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "planner", "brdpn", "sim"],
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return []
    return sorted({line[3:].split("/")[0] + "/" for line in out.splitlines() if line.strip()})


def git_commit() -> str:
    """HEAD's short hash, "+dirty" when the files the results depend on (planner/, brdpn/,
    sim/) differ from it ("unknown" outside a git checkout)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()  # fmt: skip
        paths = ["planner", "brdpn", "sim"]
        dirty = subprocess.run(["git", "status", "--porcelain", *paths], capture_output=True,
                               text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def _jobs(cfg: EvalConfig) -> list[tuple]:
    """Every episode of ``cfg`` as ``(suite, family, variant, number, planner)``, in the
    serial run's order (tasks family-major, then exploration)."""
    out: list[tuple] = []
    for task in tasks(cfg):
        out += [("task", task.family, task.variant, task.number, p) for p in cfg.planners]
    for family in cfg.explore_families:
        for k in range(cfg.explore_scenes):
            out += [("explore", family, "mixed", k, e) for e in EXPLORERS]
    return out


def _load_models(cfg: EvalConfig) -> dict[str, BRDPN]:
    """The models of ``cfg`` per joint variant (mixed always: the exploration suite's)."""
    models = {v: BRDPN.load(cfg.model_name(v)) for v in sorted({*cfg.variants, "mixed"})}
    for m in models.values():
        if cfg.evidence_weight is not None:
            m.evidence_weight = cfg.evidence_weight
        if cfg.prior_correction is not None:
            m.prior_correction = cfg.prior_correction
    return models


def _episode(job: tuple, cfg: EvalConfig, models: dict[str, BRDPN]) -> dict:
    """Run one job of `_jobs`; returns its record."""
    suite, family, variant, number, who = job
    if suite == "task":
        return task_episode(make_task(family, variant, number, cfg), who, models[variant], cfg)
    scene, seed = explore_scene(family, number, cfg)
    return explore_episode(scene, seed, who, models[variant], cfg, family, number)


_WORKER: dict = {}


def _worker_init(cfg: EvalConfig, threads: int, hashes: dict[str, str]) -> None:
    torch.set_num_threads(threads)
    models = _load_models(cfg)
    if {v: weights_hash(m) for v, m in models.items()} != hashes:  # records carry hashes
        raise RuntimeError("a model file changed after the evaluation started")
    _WORKER["cfg"], _WORKER["models"] = cfg, models


def _worker_episode(job: tuple) -> dict:
    return _episode(job, _WORKER["cfg"], _WORKER["models"])


def _run_parallel(
    jobs: list[tuple], cfg: EvalConfig, workers: int, threads: int,
    hashes: dict[str, str], finished: Callable[[tuple, dict], None],
) -> None:  # fmt: skip
    """`_episode` of every job in ``workers`` spawned processes; ``finished(job, record)``
    runs here, in this process, as each one ends. Each process checks that the models it
    loads have ``hashes`` (the weights this process stamps on the records)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # no fork of a process holding torch threads and PyBullet
    errors: list[Exception] = []
    with ProcessPoolExecutor(workers, ctx, _worker_init, (cfg, threads, hashes)) as pool:
        futures = {pool.submit(_worker_episode, job): job for job in jobs}
        try:
            for fut in as_completed(futures):
                try:
                    rec = fut.result()
                except Exception as e:  # keep the others' episodes, as a serial run would
                    errors.append(e)
                    continue
                finished(futures[fut], rec)
        except BaseException:  # interrupted: drop what has not started
            for fut in futures:
                fut.cancel()
            raise
    if errors:
        raise errors[0]


def run(
    cfg: EvalConfig, out_dir: Path, fresh: bool = False, workers: int = 1
) -> tuple[list[dict], dict]:
    """Run (or resume) both suites; returns the records of this configuration and the run's
    metadata. Episodes go to ``out_dir/episodes-<fingerprint>.jsonl`` as they end (see
    `EvalConfig.fingerprint`: a larger run reuses the episodes of a smaller one). Only
    episodes of the models loaded now count: when a default model is replaced, the episodes
    it plays a part in run again (the old ones stay in the file); those of
    `MODEL_FREE_PLANNERS` are kept (the newest of each, if several), so after a change to
    the planner or the simulator only ``fresh`` (or another fingerprint) reruns them.

    ``workers`` > 1 runs the missing episodes in that many processes (spawned, each with
    the models loaded and torch's thread count of this one); this process alone writes
    the episode file, in the order episodes end. Every episode is seeded by its task, so
    the records are the same as a serial run's (planning and wall times aside: the
    processes share the machine's cores), and they are returned in the serial order. An
    episode that raises does not lose the others: they are written, then its error is
    raised. ``meta["workers"]`` is how many processes ran (1 when nothing or one episode
    was left).
    """
    t0 = time.perf_counter()
    path = out_dir / f"episodes-{cfg.fingerprint()}.jsonl"
    if fresh and path.exists():
        path.unlink()
    models = _load_models(cfg)
    versions = {v: m.version for v, m in models.items()}
    hashes = {v: weights_hash(m) for v, m in models.items()}

    rule = explore_rule()

    def current(rec: dict) -> bool:
        return is_current(rec, versions, hashes, rule)

    elog = EpisodeLog(path)
    done = {elog.key(r) for r in elog.records if current(r)}
    if done:
        log.info("resuming: %d episodes of models %s already in %s", len(done), versions, path)
    commit = git_commit()
    every = _jobs(cfg)  # the serial order
    jobs = [job for job in every if job not in done]

    def finished(job: tuple, rec: dict) -> None:
        variant = job[2]
        stamp = {"explore_rule": rule} if job[0] == "explore" and job[4] == "explore" else {}
        elog.add({**rec, "commit": commit, "model_hash": hashes[variant], **stamp})
        if job[0] == "task":
            log.info("task %s-%s #%d %-10s success %s in %d pushes, %.3f m (%.1f s)",
                     job[1], job[2], job[3], job[4], rec["success"], rec["pushes"],
                     rec["final_m"], rec["wall_s"])  # fmt: skip
        else:
            acc = [c["accuracy"] for c in rec["curve"]]
            log.info("explore %s #%d %-8s accuracy %.2f -> %.2f (%.1f s)", job[1], job[3],
                     job[4], acc[0], acc[-1], rec["wall_s"])  # fmt: skip

    ran = min(workers, len(jobs)) if workers > 1 and len(jobs) > 1 else 1
    if ran == 1:
        for job in jobs:
            finished(job, _episode(job, cfg, models))
    else:
        _run_parallel(jobs, cfg, ran, torch.get_num_threads(), hashes, finished)
    order = {job: i for i, job in enumerate(every)}  # returned in it, whatever ran
    latest = {elog.key(r): r for r in elog.records if cfg.selects(r) and current(r)}
    records = sorted(latest.values(), key=lambda r: order.get(elog.key(r), len(order)))
    for rec in records:  # episodes written before records had it
        if rec["suite"] == "task" and "goal_group" not in rec:
            t = make_task(rec["family"], rec["variant"], rec["scene"], cfg)
            rec["goal_group"] = len(_connected(t.scene, t.index))
    meta = {
        "config": asdict(cfg), "fingerprint": cfg.fingerprint(), "episodes": str(path),
        "models": versions, "model_hashes": hashes, "commit": commit,
        "dirty": dirty_paths(),
        "episode_commits": sorted({r.get("commit", "?") for r in records}),
        "episode_models": sorted({r["model"] for r in records}),
        "wall_s_this_call": time.perf_counter() - t0,
        "workers": ran, "threads": torch.get_num_threads(),
        "wall_s_episodes": float(sum(r["wall_s"] for r in records)),
    }  # fmt: skip
    return records, meta


def _tuple(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def main(argv: list[str] | None = None) -> None:
    """``python -m planner.evaluate``: run the suites, write the report."""
    from planner.eval_report import write_report

    d = EvalConfig()
    ap = argparse.ArgumentParser(
        prog="brdpn-planner-eval",
        description=__doc__.split("\n")[0] + " (also python -m planner.evaluate; paths are "
        "relative to the working directory)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--scenes", type=int, default=d.scenes, help="task scenes per family/variant")
    ap.add_argument("--families", default=",".join(d.families))
    ap.add_argument("--variants", default=",".join(d.variants))
    ap.add_argument("--objects", type=int, default=d.n_objects, help="objects per sparse scene")
    ap.add_argument("--grid", default=d.grid, help="dense grid (2x3, 2x4, 3x3)")
    ap.add_argument("--pushes", type=int, default=d.max_pushes, help="push budget per task")
    ap.add_argument("--target-distance", type=float, default=d.target_distance)
    ap.add_argument("--tolerance", type=float, default=d.tolerance)
    ap.add_argument("--sample-budget", type=int, default=d.sample_budget)
    ap.add_argument("--hypotheses", type=int, default=d.n_hypotheses)
    ap.add_argument("--planners", default=",".join(d.planners))
    ap.add_argument("--explore-scenes", type=int, default=d.explore_scenes)
    ap.add_argument("--explore-pushes", type=int, default=d.explore_pushes)
    ap.add_argument("--explore-families", default=",".join(d.explore_families))
    ap.add_argument("--explore-budget", type=int, default=d.explore_budget)
    ap.add_argument("--no-arm", action="store_true", help="kinematic pusher (fallback only)")
    ap.add_argument("--no-push-segments", action="store_true", help="one continuous belief history")
    ap.add_argument("--evidence-weight", type=float, default=None, help="default: the model's")
    ap.add_argument("--prior-correction", type=float, default=None,
                    help="BRDPN.prior_correction, 0-1 (default: the model's)")  # fmt: skip
    ap.add_argument("--fixed-model", default=d.model_name("fixed"))
    ap.add_argument("--mixed-model", default=d.model_name("mixed"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads (per worker)")
    ap.add_argument("--workers", type=int, default=1,
                    help="episodes run in this many processes (same records as 1)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("out/planner-eval"),
                    help="episodes (JSON lines) and results.json go here")  # fmt: skip
    ap.add_argument("--results", type=Path, default=Path("docs/RESULTS.md"),
                    help="file whose planner-eval block is written ('' for none)")  # fmt: skip
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"))
    ap.add_argument("--fresh", action="store_true", help="discard this configuration's episodes")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    cfg = EvalConfig(
        seed=args.seed, scenes=args.scenes, families=_tuple(args.families),
        variants=_tuple(args.variants), n_objects=args.objects, grid=args.grid,
        max_pushes=args.pushes, target_distance=args.target_distance, tolerance=args.tolerance,
        sample_budget=args.sample_budget, n_hypotheses=args.hypotheses,
        planners=_tuple(args.planners), explore_scenes=args.explore_scenes,
        explore_pushes=args.explore_pushes, explore_families=_tuple(args.explore_families),
        explore_budget=args.explore_budget, arm=not args.no_arm,
        push_segments=not args.no_push_segments, evidence_weight=args.evidence_weight,
        prior_correction=args.prior_correction,
        models=(("fixed", args.fixed_model), ("mixed", args.mixed_model)),
    )  # fmt: skip
    records, meta = run(cfg, args.out, fresh=args.fresh, workers=args.workers)
    meta["command"] = "python -m planner.evaluate " + " ".join(map(shlex.quote, sys.argv[1:]))
    results = args.results if str(args.results) not in ("", ".") else None
    write_report(records, meta, args.out / "results.json", results, args.figures)


if __name__ == "__main__":
    main()
