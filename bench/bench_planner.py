"""Planner benchmarks: latency vs candidates and objects, candidates/s, time shares.

Runs `planner.api.plan` on BRDPN (untrained nets by default: the same architecture and
cost as a trained checkpoint) on the simulator's sparse scenes of N objects observed at
rest, with a target 10 cm out for the object nearest the centre. Tables (``--tables``
picks a subset of the first four):

  candidates  latency at N = 9 for a fixed sample budget K (no time budget)
  objects     latency at K = 24 for N objects
  default     the default request (2 s time budget, 8 hypotheses, auto mode) at N = 9
  toy         the planner's own cost: the same pipeline on planner.toy dynamics
  closed loop (with --release-dir) plan/push/observe on the simulated UR10, released weights:
              a task table and an exploration table (explore vs random object-centred pushes)
  auto-still  (with --auto-still SCENES) closed loop on the simulated UR10, task vs auto
              mode on goals whose outcome depends on a joint: move an object sideways
              while its touching neighbour stays still

Each row is the median over ``--repeats`` seeds. Latency is CPU time of the plan call
(``time.process_time``, all threads): on a machine shared with other jobs it is the
robust figure, and with one thread and an idle core it equals the wall time. Wall time
(``PlanResult.planning_time_s``) and the shares (of wall time) are reported too. Writes
JSON to ``bench/out/planner.json`` and prints markdown tables.

    python bench/bench_planner.py --threads 1 --release-dir /work/shared/reference/brdpn-original
    python bench/bench_planner.py --threads 1 --repeats 5 --model default-mixed --tables default

The closed-loop evaluation of the planner (success rates against baselines and an oracle)
is `python -m planner.evaluate` (planner/evaluate.py), not this script.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN, BeliefState
from planner.api import Goal, ObjectTarget, PlanMode, PlanRequest, PlanResult, plan
from planner.config import OptimiserConfig, PlannerConfig
from planner.loop import observe_at_rest
from planner.shell import Scene, plan_scene
from planner.toy import toy_dynamics
from planner.ur10 import REST_Q
from sim.scenes import sparse_scene

log = logging.getLogger("bench_planner")


def bench_scene(model: BRDPN, n: int, seed: int = 0) -> tuple[BeliefState, int, np.ndarray]:
    """A sparse scene of the simulator's (N objects in a 0.3 m disc, N - 3 joints),
    observed for 3 frames at rest with the pusher parked at the arm's base.

    Returns the belief state, the object nearest the table centre and its target
    (10 cm further out, away from the centre).
    """
    scene = sparse_scene(np.random.default_rng(seed), n, "mixed")
    pos = scene.positions
    state = observe_at_rest(model, model.new_belief(scene.diameters, 0.1), pos, frames=3)
    centre = int(np.argmin(np.linalg.norm(pos, axis=-1)))
    away = pos[centre] / max(np.linalg.norm(pos[centre]), 1e-6)
    away = away if np.linalg.norm(pos[centre]) > 1e-3 else np.array([1.0, 0.0])
    return state, centre, pos[centre] + 0.1 * away


def run(
    model: BRDPN, state: BeliefState, centre: int, target: np.ndarray, **kw: object
) -> tuple[PlanResult, float]:
    """One plan; returns it and the CPU seconds it took (all threads)."""
    goal = Goal(targets=(ObjectTarget(centre, tuple(map(float, target)), 0.03),))
    req = PlanRequest(q_start=tuple(REST_Q), goal=goal, **kw)
    c0 = time.process_time()
    res = plan(model, state, req)
    return res, time.process_time() - c0


def run_toy(N: int, K: int, seed: int) -> tuple[PlanResult, float]:
    """A plan on the toy quasi-static dynamics (the planner's own cost, no model), four
    populations of K / 4."""
    scene = sparse_scene(np.random.default_rng(0), N, "mixed")
    pos = scene.positions
    belief = np.full((N, N, 4), 0.25)
    belief[np.arange(N), np.arange(N)] = [1.0, 0.0, 0.0, 0.0]
    sc = Scene(pos, np.zeros((N, 2)), scene.diameters, 0.1, belief)
    centre = int(np.argmin(np.linalg.norm(pos, axis=-1)))
    goal = Goal(targets=(ObjectTarget(centre, (float(pos[centre, 0]) + 0.1, 0.0), 0.03),))
    req = PlanRequest(
        q_start=tuple(REST_Q), goal=goal, mode=PlanMode.TASK, time_budget_s=None,
        sample_budget=K, n_hypotheses=8, seed=seed,
    )  # fmt: skip
    c0 = time.process_time()
    opt = OptimiserConfig(n_candidates=K // 4, first_population=K // 4, patience=8)
    res = plan_scene(toy_dynamics(scene.diameters, 0.1), sc, req, PlannerConfig(opt=opt))
    return res, time.process_time() - c0


def closed_loop_table(release_dir: Path, scenes: int, budget_s: float) -> list[dict[str, float]]:
    """Closed loop on the simulated UR10 with the released (trained) mixed weights: 5
    unjointed objects, the one nearest the centre to go 12 cm out, up to 3 pushes."""
    from brdpn.keras_import import import_release
    from planner.loop import closed_loop
    from sim.world import World, WorldConfig

    m = import_release(
        release_dir / "PN_mixed.hdf5", release_dir / "TPN_mixed.hdf5", release_dir / "scalers.json"
    )
    rows = []
    for seed in range(scenes):
        sc = sparse_scene(np.random.default_rng(seed), 5, "mixed", n_joints=0)
        pos = sc.positions
        c = int(np.argmin(np.linalg.norm(pos, axis=-1)))
        tgt = pos[c] + 0.12 * pos[c] / max(np.linalg.norm(pos[c]), 1e-6)
        state = observe_at_rest(m, m.new_belief(sc.diameters, 0.1), pos)
        goal = Goal(targets=(ObjectTarget(c, tuple(map(float, tgt)), 0.03),))
        req = PlanRequest(q_start=tuple(REST_Q), goal=goal, mode=PlanMode.TASK,
                          time_budget_s=budget_s, seed=seed)  # fmt: skip
        with World(WorldConfig(arm=True)) as world:
            world.reset(sc)
            steps, _ = closed_loop(m, world, state, req, max_pushes=3, execute="path")
        done = [s for s in steps if s.result.ok]
        rows.append({
            "scene": seed,
            "start_m": float(np.linalg.norm(pos[c] - tgt)),
            "after_m": [float(np.linalg.norm(s.pos[-1, c] - tgt)) for s in done],
            "predicted_m": [float(np.linalg.norm(s.result.pred_mean[-1, c] - tgt)) for s in done],
            "prediction_error_m": [s.prediction_error_m for s in done],
            "goal_met": bool(done and done[-1].goal_met),
            "wall_s": [s.result.planning_time_s for s in done],
        })  # fmt: skip
    return rows


def explore_table(release_dir: Path, scenes: int) -> dict[str, dict[str, float]]:
    """Exploration in closed loop with the released mixed weights: 5 objects with 2 joints,
    2 pushes chosen by `explore` (2 s) or a random object-centred push (the planner's prior,
    one sample, no search); summed pair entropy of the belief and argmax accuracy after."""
    from brdpn.keras_import import import_release
    from planner.hypotheses import pair_entropy
    from planner.loop import closed_loop
    from sim.world import World, WorldConfig

    m = import_release(
        release_dir / "PN_mixed.hdf5", release_dir / "TPN_mixed.hdf5", release_dir / "scalers.json"
    )
    iu = np.triu_indices(5, 1)
    ways = {
        "explore": {"time_budget_s": 2.0},
        "random": {"time_budget_s": None, "sample_budget": 1},
    }
    out = {}
    for name, kw in ways.items():
        ent, acc, before = [], [], []
        for seed in range(scenes):
            sc = sparse_scene(np.random.default_rng(100 + seed), 5, "mixed", n_joints=2)
            truth = np.zeros((5, 5), dtype=int)
            for j in sc.joints:
                truth[j.i, j.j] = truth[j.j, j.i] = int(j.type)
            state = observe_at_rest(m, m.new_belief(sc.diameters, 0.1), sc.positions)
            before.append(pair_entropy(m.belief(state))[iu].sum())
            req = PlanRequest(q_start=tuple(REST_Q), mode=PlanMode.EXPLORE, seed=seed, **kw)
            with World(WorldConfig(arm=True)) as world:
                world.reset(sc)
                _, final = closed_loop(m, world, state, req, max_pushes=2, execute="path")
            b = m.belief(final)
            ent.append(pair_entropy(b)[iu].sum())
            acc.append((b.argmax(-1) == truth)[iu].mean())
        out[name] = {
            "entropy_before": float(np.mean(before)),
            "entropy_after": float(np.mean(ent)),
            "accuracy_after": float(np.mean(acc)),
            "scenes": scenes,
        }
    return out


def summarise(results: list[tuple[PlanResult, float]]) -> dict[str, float]:
    """Median CPU time and wall time, candidates scored per CPU second, time shares."""
    lat = np.array([c for _, c in results])
    wall = np.array([r.planning_time_s for r, _ in results])
    scored = np.array([r.n_scored for r, _ in results])
    shares = {
        k: float(np.median([r.timings[k] / max(r.planning_time_s, 1e-9) for r, _ in results]))
        for k in ("model", "ik", "ruckig", "sample", "score", "other")
    }
    return {
        "cpu_s": float(np.median(lat)),
        "cpu_max_s": float(lat.max()),
        "wall_s": float(np.median(wall)),
        "wall_max_s": float(wall.max()),
        "scored": float(np.median(scored)),
        "candidates_per_s": float(np.median(scored / lat)),
        "ok": float(np.mean([r.ok for r, _ in results])),
        **{f"share_{k}": v for k, v in shares.items()},
    }


def table(title: str, key: str, rows: list[dict[str, float]]) -> str:
    head = (
        f"| {key} | CPU s (median, max) | wall s (median, max) | scored | cand/CPU s | model "
        "| IK | Ruckig "
        "| other |"
    )
    lines = [f"### {title}", "", head, "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        other = r["share_sample"] + r["share_score"] + r["share_other"]
        lines.append(
            f"| {r[key]:g} | {r['cpu_s']:.2f}, {r['cpu_max_s']:.2f} "
            f"| {r['wall_s']:.2f}, {r['wall_max_s']:.2f} "
            f"| {r['scored']:.0f} "
            f"| {r['candidates_per_s']:.1f} | {r['share_model']:.0%} | {r['share_ik']:.0%} "
            f"| {r['share_ruckig']:.0%} | {other:.0%} |"
        )
    return "\n".join(lines)


TABLES: tuple[str, ...] = ("candidates", "objects", "default", "toy")


def main(
    threads: int,
    repeats: int,
    out: Path,
    model_name: str | None,
    release_dir: Path | None,
    tables: tuple[str, ...] = TABLES,
    auto_still: int = 0,
) -> None:
    torch.set_num_threads(threads)
    model = BRDPN.load(model_name) if model_name else BRDPN.untrained("mixed", seed=0)
    report: dict[str, object] = {
        "threads": threads, "model": model.version, "repeats": repeats,
        "load_before": os.getloadavg()[0],
    }  # fmt: skip
    fixed = {"time_budget_s": None, "n_hypotheses": 8, "mode": PlanMode.TASK}

    s9 = bench_scene(model, 9)
    run(model, *s9, sample_budget=4, **fixed)  # warm-up (allocations, first calls)
    rows = []
    for K in (12, 24, 48, 96) if "candidates" in tables else ():
        res = [run(model, *s9, sample_budget=K, seed=s, **fixed) for s in range(repeats)]
        rows.append({"K": K, **summarise(res)})
    if rows:
        report["candidates"] = rows
        print(table("Latency vs candidates (N = 9, 8 hypotheses, sample budget K)", "K", rows))

    rows = []
    for N in (3, 6, 9, 12) if "objects" in tables else ():
        sn = bench_scene(model, N)
        res = [run(model, *sn, sample_budget=24, seed=s, **fixed) for s in range(repeats)]
        rows.append({"N": N, **summarise(res)})
    if rows:
        report["objects"] = rows
        print()
        print(table("Latency vs objects (K = 24, 8 hypotheses)", "N", rows))
    if "default" in tables:
        default_table(model, s9, repeats, report)
    toy = []
    for K in (96, 384) if "toy" in tables else ():
        res = [run_toy(N=9, K=K, seed=s) for s in range(repeats)]
        toy.append({"K": K, **summarise(res)})
    if toy:
        report["toy"] = toy
        print()
        print(table("The planner without the model: toy dynamics (N = 9, 8 hypotheses)", "K", toy))
    closed_loop_tables(release_dir, report)
    if auto_still:
        still = auto_still_table(model, auto_still)
        report["auto_still"] = still
        print("\n### Task vs auto on still-neighbour goals (closed loop, simulated UR10)\n")
        print(
            "| mode, neighbour | tasks | success | target met | neighbour moved > 2 cm "
            "| pushes (mean) | exploring pushes |"
        )
        print("|---|---|---|---|---|---|---|")
        for key, rows in sorted(still.items()):
            n = len(rows)
            print(f"| {key} | {n} | {sum(r['success'] for r in rows)} "
                  f"| {sum(r['target_met'] for r in rows)} "
                  f"| {sum(r['still_moved_m'] > 0.02 for r in rows)} "
                  f"| {np.mean([r['pushes'] for r in rows]):.2f} "
                  f"| {sum(r['explore_pushes'] for r in rows)} |")  # fmt: skip
    report["load_after"] = os.getloadavg()[0]
    before, after = report["load_before"], report["load_after"]
    print(f"\nload average (1 min) before {before:.1f}, after {after:.1f}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    log.info("wrote %s", out)


def default_table(
    model: BRDPN, s9: tuple[BeliefState, int, np.ndarray], repeats: int, report: dict
) -> None:
    """The default request (2 s budget, auto, 8 hypotheses) at N = 9, ``repeats`` seeds, and
    the same request in task and in explore mode; which mode each auto plan chose, and
    why."""
    res = [run(model, *s9, seed=s) for s in range(repeats)]
    budget = PlanRequest(q_start=tuple(REST_Q)).time_budget_s
    default = {"budget_s": budget, **summarise(res)}
    report["default"] = [default]
    report["default_modes"] = [r.mode.value for r, _ in res]
    report["default_mode_reasons"] = [r.mode_reason for r, _ in res]
    task = [run(model, *s9, seed=s, mode=PlanMode.TASK) for s in range(repeats)]
    report["default_task_mode"] = [{"budget_s": budget, **summarise(task)}]
    report["default_request"] = {
        k: (v.value if hasattr(v, "value") else v)
        for k, v in asdict(PlanRequest(q_start=tuple(REST_Q))).items()
        if k not in ("q_start", "goal", "warm_start")
    }
    print()
    print(table("Default request (N = 9, auto, 2 s budget, 8 hypotheses)", "budget_s", [default]))
    modes = report["default_modes"]
    print(f"\nauto chose: {', '.join(f'{m} x{modes.count(m)}' for m in sorted(set(modes)))}")
    print()
    print(table("The same request in task mode", "budget_s", report["default_task_mode"]))
    explore = [run(model, *s9, seed=s, mode=PlanMode.EXPLORE) for s in range(repeats)]
    report["default_explore_mode"] = [{"budget_s": budget, **summarise(explore)}]
    print()
    print(table("The same request in explore mode", "budget_s", report["default_explore_mode"]))


def still_tasks(scenes: int, seed: int = 1000) -> list[tuple[object, int, int, np.ndarray, bool]]:
    """Goals where the joints decide the task: in sparse mixed scenes (6 objects), move
    object i 10 cm sideways (perpendicular to the line to j) while a touching neighbour j
    (surface gap <= 3 cm) must stay still. One task per scene and kind: the closest
    unjointed touching pair (if any: exploring can show the goal is feasible) and the
    closest jointed pair. Returns (scene, i, j, target, jointed) rows."""
    from planner.ur10 import BASE_XY

    rows = []
    for k in range(scenes):
        sc = sparse_scene(np.random.default_rng(seed + k), 6, "mixed")
        p, r = sc.positions, sc.diameters / 2
        jointed = {frozenset((j.i, j.j)) for j in sc.joints}
        pairs = sorted(
            (float(np.linalg.norm(p[a] - p[b]) - r[a] - r[b]), a, b)
            for a in range(sc.n) for b in range(sc.n) if a != b
        )  # fmt: skip
        for want in (False, True):
            for gap, i, j in pairs:
                if gap > 0.03 or (frozenset((i, j)) in jointed) != want:
                    continue
                u = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
                found = None
                for sign in (1.0, -1.0):
                    tgt = p[i] + 0.10 * sign * np.array([-u[1], u[0]])
                    others = [m for m in range(sc.n) if m not in (i, j)]
                    clear = np.linalg.norm(p[others] - tgt, axis=1) - r[others] - r[i]
                    reach = np.linalg.norm(tgt - np.asarray(BASE_XY))
                    if np.linalg.norm(tgt) <= 0.35 and 0.45 <= reach <= 1.05 and clear.min() > 0.01:
                        found = tgt
                        break
                if found is not None:
                    rows.append((sc, i, j, found, want))
                    break
    return rows


def auto_still_table(model: BRDPN, scenes: int, budget: int = 48) -> dict[str, object]:
    """Closed loop on the simulated UR10: the same still-neighbour goals (`still_tasks`) in
    task mode and in auto mode (value of information), up to 5 pushes, ``budget``
    candidates per plan. Success: the target met (3 cm) and the neighbour never more than
    2 cm from its start."""
    from planner.loop import closed_loop
    from sim.world import World, WorldConfig

    out: dict[str, list[dict[str, object]]] = {}
    for sc, i, j, tgt, jointed in still_tasks(scenes):
        goal = Goal(targets=(ObjectTarget(i, tuple(map(float, tgt)), 0.03),), still=(j,),
                    still_tolerance=0.02)  # fmt: skip
        for mode in (PlanMode.TASK, PlanMode.AUTO):
            state = observe_at_rest(model, model.new_belief(sc.diameters, 0.1), sc.positions)
            req = PlanRequest(q_start=tuple(REST_Q), goal=goal, mode=mode, time_budget_s=None,
                              sample_budget=budget, n_alternatives=0, seed=7)  # fmt: skip
            with World(WorldConfig(arm=True)) as world:
                world.reset(sc)
                steps, _ = closed_loop(model, world, state, req, max_pushes=5, execute="path")
            done = [st for st in steps if st.result.ok]
            moved = max((float(np.linalg.norm(st.pos[:, j] - sc.positions[j], axis=-1).max())
                         for st in done), default=0.0)  # fmt: skip
            final = done[-1].pos[-1, i] if done else sc.positions[i]
            hit = float(np.linalg.norm(final - tgt)) <= 0.03
            out.setdefault(f"{mode.value}-{'jointed' if jointed else 'free'}", []).append({
                "success": bool(hit and moved <= 0.02), "target_met": bool(hit),
                "still_moved_m": moved, "pushes": len(steps),
                "explore_pushes": sum(st.result.mode is PlanMode.EXPLORE for st in done),
                "reasons": [st.result.mode_reason for st in steps],
            })  # fmt: skip
    return out


def closed_loop_tables(release_dir: Path | None, report: dict) -> None:
    """The closed-loop sanity tables with the released weights (only with a release dir)."""
    if release_dir is not None:
        loop = closed_loop_table(release_dir, 3, 2.0)
        report["closed_loop_release"] = loop
        print("\n### Closed loop, released mixed weights, simulated UR10 (2 s budget per plan)\n")
        print("| scene | start m | after each push m (predicted) | mean pred. error m | met |")
        print("|---|---|---|---|---|")
        for r in loop:
            after = ", ".join(
                f"{a:.3f} ({p:.3f})" for a, p in zip(r["after_m"], r["predicted_m"], strict=True)
            )
            err = np.mean(r["prediction_error_m"]) if r["prediction_error_m"] else float("nan")
            print(f"| {r['scene']} | {r['start_m']:.3f} | {after} | {err:.3f} | {r['goal_met']} |")
        ex = explore_table(release_dir, 6)
        report["explore_release"] = ex
        print("\n### Exploration, released mixed weights, simulated UR10 (6 scenes, 2 pushes)\n")
        print("| pushes | summed pair entropy before -> after (nats) | argmax accuracy after |")
        print("|---|---|---|")
        for name, r in ex.items():
            print(
                f"| {name} | {r['entropy_before']:.2f} -> {r['entropy_after']:.2f} "
                f"| {r['accuracy_after']:.2f} |"
            )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--repeats", type=int, default=3, help="seeds per row")
    ap.add_argument("--out", type=Path, default=Path("bench/out/planner.json"))
    ap.add_argument("--model", default=None, help="checkpoint name/path (default: untrained)")
    ap.add_argument(
        "--release-dir", type=Path, default=None,
        help="folder of the released Keras weights: adds a closed-loop table on the simulator",
    )  # fmt: skip
    ap.add_argument(
        "--tables", default=",".join(TABLES),
        help=f"comma-separated subset of {','.join(TABLES)} (default: all)",
    )  # fmt: skip
    ap.add_argument(
        "--auto-still", type=int, default=0, metavar="SCENES",
        help="closed loop, task vs auto mode on still-neighbour goals in SCENES scenes",
    )  # fmt: skip
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    tables = tuple(t.strip() for t in args.tables.split(",") if t.strip())
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        ap.error(f"--tables: unknown table(s) {unknown}; expected some of {TABLES}")
    main(args.threads, args.repeats, args.out, args.model, args.release_dir, tables,
         args.auto_still)  # fmt: skip
