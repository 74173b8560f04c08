"""How far a plan overruns a small time budget: 12 objects on a grid, many hypotheses.

One plan per (mode, n_pushes) on the shipped model, after a warm-up plan; prints the
wall time against the budget and what was planned. Seeded (the plans' seed and the
scene are fixed; the wall times are this machine's).

    python bench/plan_budget.py --budget 0.5 --hypotheses 64
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
import torch

from brdpn.api import BRDPN
from planner import api
from planner.ur10 import REST_Q


def main() -> None:
    """Entry point: prints one JSON line per plan."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="default-mixed")
    ap.add_argument("--budget", type=float, default=0.5, help="time budget, s")
    ap.add_argument("--hypotheses", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = BRDPN.load(a.model)
    xs, ys = np.linspace(-0.3, 0.3, 4), np.linspace(-0.2, 0.3, 3)
    pos = np.array(list(itertools.product(xs, ys)))  # (12, 2) m
    state = model.new_belief(np.full(len(pos), 0.08), 0.1)
    state = model.observe(state, np.repeat(pos[None], 3, 0), np.tile([[0.0, -0.6]], (3, 1)))
    target = (float(pos[5, 0] + 0.05), float(pos[5, 1] + 0.05))
    goal = api.Goal(targets=(api.ObjectTarget(5, target, 0.02),))

    def request(**kw: object) -> api.PlanRequest:
        base = dict(q_start=tuple(REST_Q), goal=goal, mode=api.PlanMode.TASK, seed=1,
                    time_budget_s=None, sample_budget=8)  # fmt: skip
        base.update(kw)
        return api.PlanRequest(**base)

    api.plan(model, state, request())  # warm-up (TorchScript)
    for mode in (api.PlanMode.TASK, api.PlanMode.AUTO, api.PlanMode.EXPLORE):
        for n_pushes in (1, 8):
            req = request(mode=mode, time_budget_s=a.budget, sample_budget=None,
                          n_hypotheses=a.hypotheses, n_pushes=n_pushes)  # fmt: skip
            t0 = time.perf_counter()
            res = api.plan(model, state, req)
            wall = time.perf_counter() - t0
            print(json.dumps({
                "mode": mode.value, "n_pushes": n_pushes, "budget_s": a.budget,
                "wall_s": round(wall, 3), "planned": len(res.sequence), "scored": res.n_scored,
                "status": res.status.value,
            }))  # fmt: skip


if __name__ == "__main__":
    main()
