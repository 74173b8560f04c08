"""Multi-push belief: one continuous history against push segments, on the same pushes.

Runs the exploration suite's episodes (`planner.evaluate`: mixed-joint scenes, 10 pushes
chosen by the information-driven explorer or at random, the simulated UR10), recording
each push's observed frames, with the explorer choosing under the push-segment belief
(``BRDPN.observe(..., new_push=True)``). Then replays the recorded frames through the
belief (a) as one continuous history, (b) as push segments with each of ``--weights`` as
`BRDPN.evidence_weight`, and prints per family and explorer the mean pair accuracy after
each push, the push at which the mean curve first reaches 95 %, and the mean negative log
likelihood of the true class (over unordered object pairs and pushes 1-10).

Seed 1 is the held-out check used to choose the default weight (docs/MODEL.md); the
planner evaluation itself uses seed 0:

    python bench/belief_segments.py --seed 1 --out bench/out/segments-s1.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN
from brdpn.eval import pair_accuracy
from planner.evaluate import EXPLORERS, EvalConfig, explore_episode, explore_scene
from planner.loop import observe_at_rest
from planner.ur10 import PUSHER_DIAMETER


def record(model: BRDPN, family: str, number: int, explorer: str, cfg: EvalConfig) -> dict:
    """One exploration episode (`planner.evaluate.explore_episode`, push segments on);
    returns the scene, the truth and each push's observed frames (None: not executed)."""
    scene, seed = explore_scene(family, number, cfg)
    pushes: list[tuple[np.ndarray, np.ndarray] | None] = [None] * cfg.explore_pushes

    def keep(k: int, pos: np.ndarray, hand: np.ndarray) -> None:
        pushes[k] = (pos, hand)

    explore_episode(scene, seed, explorer, model, cfg, family, number, on_push=keep)
    truth = scene.relation_arrays()[0].astype(int)
    return {"diameters": scene.diameters, "pos0": scene.positions, "truth": truth,
            "pushes": pushes}  # fmt: skip


def _stats(b: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(accuracy, mean NLL of the true class) over unordered object pairs."""
    correct, n = pair_accuracy(b, truth)  # the evaluation's own accuracy
    iu = np.triu_indices(len(truth), 1)
    p, t = b[iu], truth[iu]
    nll = -np.log(np.clip(p[np.arange(len(t)), t], 1e-6, 1.0)).mean()
    return correct / n, float(nll)


def replay(model: BRDPN, ep: dict, weights: list[float]) -> dict[str, list[tuple[float, float]]]:
    """Accuracy and NLL after each push: continuous history, and segments per weight."""
    start = observe_at_rest(model, model.new_belief(ep["diameters"], PUSHER_DIAMETER), ep["pos0"])
    cont, seg = start, start
    out: dict[str, list[tuple[float, float]]] = {"continuous": []}
    out |= {f"segments w={w:g}": [] for w in weights}
    own = model.evidence_weight
    try:
        for push in ep["pushes"]:
            if push is not None:
                cont = model.observe(cont, *push)
                seg = model.observe(seg, *push, new_push=True)
            out["continuous"].append(_stats(model.belief(cont), ep["truth"]))
            for w in weights:
                model.evidence_weight = w
                out[f"segments w={w:g}"].append(_stats(model.belief(seg), ep["truth"]))
    finally:
        model.evidence_weight = own
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--families", default="sparse,dense")
    ap.add_argument("--weights", default="0.5,0.75,1")
    ap.add_argument("--model", default="default-mixed")
    ap.add_argument("--out", type=Path, default=None, help="write the summary as JSON")
    a = ap.parse_args()
    torch.set_num_threads(1)
    model = BRDPN.load(a.model)
    weights = [float(w) for w in a.weights.split(",")]
    cfg = EvalConfig(seed=a.seed, explore_scenes=a.scenes)
    summary: dict = {"seed": a.seed, "scenes": a.scenes, "model": model.version, "rows": {}}
    for family in a.families.split(","):
        for explorer in EXPLORERS:
            curves: dict[str, list] = {}
            for number in range(a.scenes):
                ep = record(model, family, number, explorer, cfg)
                for name, c in replay(model, ep, weights).items():
                    curves.setdefault(name, []).append(c)
            for name, c in curves.items():
                arr = np.array(c)  # (scenes, pushes, 2)
                acc = arr[..., 0].mean(0)
                hit = np.flatnonzero(acc >= 0.95 - 1e-9)
                row = {
                    "accuracy_after_push": [round(float(x), 3) for x in acc],
                    "first_push_at_95": int(hit[0]) + 1 if hit.size else None,
                    "mean_accuracy": round(float(arr[..., 0].mean()), 4),
                    "mean_nll": round(float(arr[..., 1].mean()), 4),
                }
                summary["rows"][f"{family}/{explorer}/{name}"] = row
                print(f"{family:6s} {explorer:7s} {name:18s} acc {row['mean_accuracy']:.4f} "
                      f"nll {row['mean_nll']:.4f} 95% after {row['first_push_at_95']}  "
                      + " ".join(f"{x:.3f}" for x in acc), flush=True)  # fmt: skip
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
