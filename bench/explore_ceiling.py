"""How good can one exploratory push be? The best first push in hindsight, per scene.

Issue 5 asks the explorer to reach 95 % pair accuracy with at most half the pushes random
pushes need. On the dense grids random pushes need 3 (docs/PLANNER.md), so the explorer
would have to be done after 1. This script measures whether any single first push
could do that with the shipped belief net: for each scene of the exploration suite
(``planner.evaluate.explore_scene``, the suite's seeds) it executes the explorer's first
push and ``--candidates`` random first pushes (the random explorer's distribution) in
the simulated world with the arm, each from the same start, and reads the belief's pair
accuracy after each. The best of them, chosen knowing the true joints, is a ceiling for
a 1-push explorer that draws from that candidate space; the mean is what a random first
push gives. ``--coverage-weights`` runs the explorer once per weight of its coverage term
(``ScoreConfig.coverage_weight``); ``--variant`` (repeatable) once per set of
`ScoreConfig` / `OptimiserConfig` fields; with ``--candidates 0`` only the explorer runs.

    python bench/explore_ceiling.py --family dense --scenes 30 --candidates 48 \\
        --json bench/out/explore-ceiling-dense.json
    python bench/explore_ceiling.py --family dense --seed 1 --candidates 0 \\
        --coverage-weights 0,0.1,0.3,1,3 --json bench/out/explore-coverage-dense-s1.json
    python bench/explore_ceiling.py --family dense --seed 1 --candidates 0 \\
        --variant explore_search_hypotheses=2,pair_info_weight=0 \\
        --variant pair_info_weight=0 --variant pair_info_weight=0.1 \\
        --json bench/out/explore-variants-dense-s1.json
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN
from planner.api import PlanMode, PlanRequest
from planner.config import OptimiserConfig, PlannerConfig, PushSpace, ScoreConfig
from planner.evaluate import EvalConfig, _belief_stats, _execute, _seed, explore_scene, random_push
from planner.loop import observe_at_rest
from planner.shell import DEFAULT_CONFIG, run_plan
from planner.ur10 import PUSHER_DIAMETER, REST_Q
from sim.world import World, WorldConfig

log = logging.getLogger("bench.explore_ceiling")

RULE: dict[str, bool | float] = {}
"""`ScoreConfig` overrides beside the coverage weight (``--relative``, ``--coverage-move``)."""


def variant(spec: str) -> PlannerConfig:
    """The planner's configuration with ``field=value,...`` set (`ScoreConfig`,
    `OptimiserConfig` or `PushSpace` fields, numbers or true/false), ``RULE`` under it.
    `PushSpace` fields change the explorer's pushes only, not the random ones."""
    sections: dict[str, dict] = {"score": dict(RULE), "opt": {}, "push": {}}
    fields = {f: "score" for f in ScoreConfig.__dataclass_fields__}
    fields |= {f: "opt" for f in OptimiserConfig.__dataclass_fields__}
    fields |= {f: "push" for f in PushSpace.__dataclass_fields__}
    for item in filter(None, spec.split(",")):
        name, eq, text = item.partition("=")
        if not eq:
            raise SystemExit(f"--variant: expected field=value, got {item!r}")
        if name not in fields:
            raise SystemExit(f"--variant: no such config field {name!r}")
        old = getattr(getattr(DEFAULT_CONFIG, fields[name]), name)
        if isinstance(old, bool):
            if text.lower() not in ("true", "false"):
                raise SystemExit(f"--variant: {name} takes true or false, got {text!r}")
            value: bool | int | float = text.lower() == "true"
        elif isinstance(old, (int, float)):
            try:
                number = float(text)
            except ValueError:
                raise SystemExit(f"--variant: {name} takes a number, got {text!r}") from None
            if isinstance(old, int) and not number.is_integer():
                raise SystemExit(f"--variant: {name} takes an integer, got {text!r}")
            value = type(old)(number)
        else:
            raise SystemExit(f"--variant: {name} is not a number or a flag")
        sections[fields[name]][name] = value
    return replace(DEFAULT_CONFIG, **{
        k: replace(getattr(DEFAULT_CONFIG, k), **v) for k, v in sections.items()
    })  # fmt: skip


def first_push_accuracies(
    model: BRDPN,
    family: str,
    number: int,
    cfg: EvalConfig,
    candidates: int,
    configs: dict[str, PlannerConfig] | None = None,
) -> dict:
    """Pair accuracy after the explorer's first push (one per labelled planner
    configuration; default: the planner's, labelled "default") and after each random first
    push."""
    if configs is None:
        configs = {"default": variant("")}
    scene, seed = explore_scene(family, number, cfg)
    truth = scene.relation_arrays()[0].astype(int)
    speed = PlanRequest(q_start=tuple(REST_Q)).speed
    fresh = model.new_belief(scene.diameters, PUSHER_DIAMETER)
    start = observe_at_rest(model, fresh, scene.positions)
    req = PlanRequest(
        q_start=tuple(map(float, REST_Q)), mode=PlanMode.EXPLORE, time_budget_s=None,
        sample_budget=cfg.explore_budget, n_hypotheses=cfg.n_hypotheses, n_alternatives=0,
        speed=speed, seed=_seed(seed, 17, 0),
    )  # fmt: skip
    paths = []
    for pc in configs.values():
        res = run_plan(model, start, req, pc)
        paths.append(res.push.path_xy if res.ok else None)
    rng = np.random.default_rng(_seed(seed, 29))
    for _ in range(candidates):
        paths.append(random_push(rng, scene.positions, scene.diameters, REST_Q, speed).path)
    acc = []
    with World(WorldConfig(arm=cfg.arm)) as world:
        for path in paths:
            if path is None:
                acc.append(float("nan"))
                continue
            world.reset(scene)
            try:
                rec = _execute(world, path, speed, cfg.arm)
            except ValueError:
                acc.append(float("nan"))
                continue
            state = model.observe(start, rec.pos, rec.hand, new_push=cfg.push_segments)
            acc.append(_belief_stats(model.belief(state), truth)["accuracy"])
    E = len(configs)
    rand = np.array(acc[E:])
    some = candidates > 0 and bool(np.isfinite(rand).any())
    return {
        "scene": number, "seed": seed, "n_pairs": int(len(truth) * (len(truth) - 1) // 2),
        "prior": _belief_stats(model.belief(start), truth)["accuracy"],
        "explorer": dict(zip(configs, acc[:E], strict=True)),
        "random_mean": float(np.nanmean(rand)) if some else None,
        "random_best": float(np.nanmax(rand)) if some else None,
        "random": acc[E:],
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="dense", choices=("sparse", "dense"))
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--candidates", type=int, default=48, help="random first pushes per scene")
    ap.add_argument("--model", default="default-mixed")
    ap.add_argument("--seed", type=int, default=0, help="the exploration suite's seed")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--coverage-weights", default=None,
        help="comma-separated ScoreConfig.coverage_weight values for the explorer "
        "(default: the planner's)",
    )  # fmt: skip
    ap.add_argument(
        "--variant", action="append", default=None,
        help="field=value[,field=value...] of ScoreConfig/OptimiserConfig/PushSpace: one "
        "explorer run per --variant (repeat it); not with --coverage-weights",
    )  # fmt: skip
    ap.add_argument(
        "--explore-budget", type=int, default=EvalConfig.explore_budget,
        help="the explorer's sample budget per push (the suite's --explore-budget)",
    )  # fmt: skip
    ap.add_argument("--relative", action="store_true", help="ScoreConfig.coverage_relative")
    ap.add_argument("--coverage-move", type=float, default=None, help="ScoreConfig.coverage_move")
    a = ap.parse_args()
    if a.relative:
        RULE["coverage_relative"] = True
    if a.coverage_move is not None:
        RULE["coverage_move"] = a.coverage_move
    if a.variant and a.coverage_weights is not None:
        raise SystemExit("give --variant or --coverage-weights, not both")
    if a.variant:
        configs = {spec: variant(spec) for spec in a.variant}
    elif a.coverage_weights is not None:
        weights = tuple(float(x) for x in a.coverage_weights.split(","))
        configs = {str(w): variant(f"coverage_weight={w}") for w in weights}
    else:
        configs = {"default": variant("")}
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    model = BRDPN.load(a.model)
    cfg = EvalConfig(seed=a.seed, explore_budget=a.explore_budget)
    rows, t0 = [], time.perf_counter()
    for k in range(a.scenes):
        r = first_push_accuracies(model, a.family, k, cfg, a.candidates, configs)
        rows.append(r)
        ex = ", ".join(f"{w} {v:.3f}" for w, v in r["explorer"].items())
        rand = (f", random mean {r['random_mean']:.3f}, best of {a.candidates} "
                f"{r['random_best']:.3f}" if r["random_best"] is not None else "")  # fmt: skip
        print(f"scene {k}: prior {r['prior']:.3f}, explorer (variant: accuracy) "
              f"{ex}{rand}", flush=True)  # fmt: skip
    with_random = [r for r in rows if r["random_best"] is not None]
    summary = {
        "family": a.family, "scenes": a.scenes, "candidates": a.candidates,
        "model": model.version, "seed": a.seed, "explore_budget": a.explore_budget,
        "wall_s": time.perf_counter() - t0,
        "mean_prior": float(np.mean([r["prior"] for r in rows])),
        "mean_explorer": {
            c: float(np.nanmean([r["explorer"][c] for r in rows])) for c in configs
        },
        "scenes_explorer_at_least_95": {
            c: int(sum(r["explorer"][c] >= 0.95 for r in rows)) for c in configs
        },
        "mean_random": None,
        "mean_best_in_hindsight": None,  # with random candidates only (a ceiling)
        "scenes_best_at_least_95": None,
    }  # fmt: skip
    if with_random:  # the best of the explorer's and the random pushes, in hindsight
        best = np.array([np.nanmax([*r["explorer"].values(), r["random_best"]])
                         for r in with_random])  # fmt: skip
        summary["mean_random"] = float(np.mean([r["random_mean"] for r in with_random]))
        summary["mean_best_in_hindsight"] = float(np.mean(best))
        summary["scenes_best_at_least_95"] = int((best >= 0.95).sum())
    print(json.dumps(summary, indent=1))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"summary": summary, "scenes": rows}, indent=1))


if __name__ == "__main__":
    main()
