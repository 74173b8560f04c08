"""How many candidates a plan scores for a sample budget (the final re-scoring comes on
top): 3 objects at rest, a target 15 cm out, the shipped mixed model, seed 1.

    python bench/plan_samples_scored.py
"""

from __future__ import annotations

import numpy as np

from brdpn.api import BRDPN
from planner import api
from planner.ur10 import REST_Q


def main() -> None:
    """Print the candidates scored for sample budgets 1, 16 and 64."""
    model = BRDPN.load("default-mixed")
    pos = np.array([[0.0, 0.0], [0.2, 0.05], [-0.2, 0.1]])  # (3, 2) m
    state = model.new_belief(np.full(3, 0.1), 0.1)
    state = model.observe(state, np.repeat(pos[None], 3, 0), np.tile([[0.0, -0.6]], (3, 1)))
    goal = api.Goal(targets=(api.ObjectTarget(0, (0.0, 0.15), 0.02),))
    for k in (1, 16, 64):
        req = api.PlanRequest(q_start=tuple(REST_Q), goal=goal, mode=api.PlanMode.TASK,
                              time_budget_s=None, sample_budget=k, seed=1)  # fmt: skip
        print(f"sample_budget {k}: {api.plan(model, state, req).n_scored} scored")


if __name__ == "__main__":
    main()
