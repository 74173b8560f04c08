"""Planner benchmarks: latency vs candidates and objects, candidates/s, time shares.

Runs `planner.api.plan` on BRDPN (untrained nets by default: the same architecture and
cost as a trained checkpoint) on grid scenes of N objects observed at rest, with a target
for the centre object. Three tables:

  candidates  latency at N = 9 for a fixed sample budget K (no time budget)
  objects     latency at K = 24 for N objects
  default     the default request (2 s time budget, 8 hypotheses, auto mode) at N = 9

Each row is the median over ``--repeats`` seeds; shares are of the planning time.
Writes JSON to ``bench/out/planner.json`` and prints markdown tables.

    python bench/bench_planner.py --threads 2
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN, BeliefState
from planner.api import Goal, ObjectTarget, PlanMode, PlanRequest, PlanResult, plan
from planner.ur10 import REST_Q

log = logging.getLogger("bench_planner")


def grid_scene(model: BRDPN, n: int, spacing: float = 0.15) -> tuple[BeliefState, int]:
    """N objects on a near-square grid about (0, 0.05), observed for 3 frames at rest.

    Returns the belief state and the index of the object nearest the centre.
    """
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    xs = (np.arange(cols) - (cols - 1) / 2) * spacing
    ys = (np.arange(rows) - (rows - 1) / 2) * spacing + 0.05
    pos = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)[:n]
    state = model.new_belief(np.full(n, 0.1), 0.1)
    state = model.observe(state, np.repeat(pos[None], 3, 0), np.tile([[0.0, -0.4]], (3, 1)))
    centre = int(np.argmin(np.linalg.norm(pos - [0.0, 0.05], axis=-1)))
    return state, centre


def run(model: BRDPN, state: BeliefState, centre: int, **kw: object) -> tuple[PlanResult, float]:
    goal = Goal(targets=(ObjectTarget(centre, (0.05, 0.12), 0.03),))
    req = PlanRequest(q_start=tuple(REST_Q), goal=goal, **kw)
    t0 = time.perf_counter()
    res = plan(model, state, req)
    return res, time.perf_counter() - t0


def summarise(results: list[tuple[PlanResult, float]]) -> dict[str, float]:
    """Median latency, candidates scored per second and the time shares."""
    lat = np.array([w for _, w in results])
    scored = np.array([r.n_scored for r, _ in results])
    shares = {
        k: float(np.median([r.timings[k] / max(r.planning_time_s, 1e-9) for r, _ in results]))
        for k in ("model", "ik", "ruckig", "sample", "score", "other")
    }
    return {
        "latency_s": float(np.median(lat)),
        "latency_max_s": float(lat.max()),
        "scored": float(np.median(scored)),
        "candidates_per_s": float(np.median(scored / lat)),
        "ok": float(np.mean([r.ok for r, _ in results])),
        **{f"share_{k}": v for k, v in shares.items()},
    }


def table(title: str, key: str, rows: list[dict[str, float]]) -> str:
    head = f"| {key} | latency s (median, max) | scored | cand/s | model | IK | Ruckig | other |"
    lines = [f"### {title}", "", head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        other = r["share_sample"] + r["share_score"] + r["share_other"]
        lines.append(
            f"| {r[key]:g} | {r['latency_s']:.2f}, {r['latency_max_s']:.2f} | {r['scored']:.0f} "
            f"| {r['candidates_per_s']:.1f} | {r['share_model']:.0%} | {r['share_ik']:.0%} "
            f"| {r['share_ruckig']:.0%} | {other:.0%} |"
        )
    return "\n".join(lines)


def main(threads: int, repeats: int, out: Path, model_name: str | None) -> None:
    torch.set_num_threads(threads)
    model = BRDPN.load(model_name) if model_name else BRDPN.untrained("mixed", seed=0)
    report: dict[str, object] = {"threads": threads, "model": model.version, "repeats": repeats}
    fixed = {"time_budget_s": None, "n_hypotheses": 8, "mode": PlanMode.TASK}

    state9, c9 = grid_scene(model, 9)
    run(model, state9, c9, sample_budget=4, **fixed)  # warm-up (allocations, first calls)
    rows = []
    for K in (12, 24, 48, 96):
        res = [run(model, state9, c9, sample_budget=K, seed=s, **fixed) for s in range(repeats)]
        rows.append({"K": K, **summarise(res)})
    report["candidates"] = rows
    print(table("Latency vs candidates (N = 9, 8 hypotheses, sample budget K)", "K", rows))

    rows = []
    for N in (3, 6, 9, 12):
        state, c = grid_scene(model, N)
        res = [run(model, state, c, sample_budget=24, seed=s, **fixed) for s in range(repeats)]
        rows.append({"N": N, **summarise(res)})
    report["objects"] = rows
    print()
    print(table("Latency vs objects (K = 24, 8 hypotheses)", "N", rows))

    res = [run(model, state9, c9, seed=s) for s in range(repeats)]
    default = {"budget_s": PlanRequest(q_start=tuple(REST_Q)).time_budget_s, **summarise(res)}
    report["default"] = [default]
    report["default_request"] = {
        k: (v.value if hasattr(v, "value") else v)
        for k, v in asdict(PlanRequest(q_start=tuple(REST_Q))).items()
        if k not in ("q_start", "goal", "warm_start")
    }
    print()
    print(table("Default request (N = 9, auto, 2 s budget, 8 hypotheses)", "budget_s", [default]))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    log.info("wrote %s", out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--repeats", type=int, default=3, help="seeds per row")
    ap.add_argument("--out", type=Path, default=Path("bench/out/planner.json"))
    ap.add_argument("--model", default=None, help="checkpoint name/path (default: untrained)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main(args.threads, args.repeats, args.out, args.model)
