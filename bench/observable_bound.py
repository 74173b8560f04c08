"""How much of the full system's gap to PropNet_gt the observations up to t could close.

PropNet_gt knows every joint from frame 0. At a query frame t, pairs none of whose objects
has moved yet have shown nothing of their joint. The reference ``propnet_obs``
(``brdpn.eval.observed_relations``) is BRDPN (the thresholded belief) with the true
joints substituted for every pair of which an object has moved more than 1 cm by t. It is
a reference, not a bound (it is optimistic about pairs that moved only a little). For
each model and data set this runs the relation comparison of docs/RESULTS.md (Figs. 6-7:
the true state at t, the true pusher path, the rest of the trajectory predicted) for BRDPN
(thresholded, most-likely, probabilities), PropNet_gt and PropNet_obs, and prints the
mean error and each one's ratio to PropNet_gt per query frame, with the share of pairs
that were seen (an object moved) at t.

    python bench/observable_bound.py --models default-fixed --data data/test/sparse-fixed-{6,9,12}
    python bench/observable_bound.py --models default-mixed --data data/test/sparse-mixed-{6,9,12}
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch

from brdpn import eval as ev
from brdpn.api import BRDPN
from brdpn.data import TrajectorySet, load_dataset

log = logging.getLogger("bench.observable_bound")

VARIANTS: tuple[str, ...] = ("brdpn", "brdpn_ml", "brdpn_prob", "propnet_gt", "propnet_obs")


def seen_share(data: TrajectorySet, t: int, move: float = ev.OBSERVED_MOVE) -> float:
    """Share of unordered object pairs with an object moved more than ``move`` by frame t,
    over the trajectories long enough to be queried at t."""
    seen = total = 0
    for m in range(len(data)):
        n, L = int(data.counts[m]), int(data.lengths[m])
        if t > L - 2:
            continue
        iu = np.triu_indices(n, 1)
        seen += int(ev.seen_pairs(data.pos[m, : t + 1, :n], move)[iu].sum())
        total += len(iu[0])
    return seen / total if total else float("nan")


def run(model: BRDPN, path: str, family: str) -> dict:
    """Mean error (cm) per (query frame, variant), ratios to PropNet_gt, seen share."""
    data = load_dataset(path)
    proto = ev.PROTOCOLS[family]
    res = ev.evaluate_set(model, data, proto, variants=VARIANTS, example_trajectories=0)
    out: dict = {"set": Path(path).name, "model": model.version, "trajectories": len(data)}
    for q in proto.query_frames:
        gt = res.queries.get((q, "propnet_gt"))
        if gt is None:
            continue
        row = {v: res.queries[(q, v)].mean_cm for v in VARIANTS if (q, v) in res.queries}
        row["ratios"] = {v: row[v] / gt.mean_cm for v in VARIANTS if v in row}
        row["seen_pairs"] = seen_share(data, q)
        out[f"t={q}"] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="default-fixed", help="comma-separated model names/paths")
    ap.add_argument("--data", nargs="+", required=True, help="sparse or dense test sets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    results = []
    for name in a.models.split(","):
        model = BRDPN.load(name)
        for path in a.data:
            family = "dense" if Path(path).name.startswith("dense") else "sparse"
            r = run(model, path, family)
            results.append(r)
            print(f"\n{r['set']}, {r['model']} ({r['trajectories']} trajectories)")
            print("| t | seen pairs | " + " | ".join(VARIANTS) + " | obs / gt | BRDPN / gt |")
            print("|---|---|" + "---|" * (len(VARIANTS) + 2))
            for k, row in r.items():
                if not k.startswith("t="):
                    continue
                cells = " | ".join(f"{row[v]:.2f}" for v in VARIANTS)
                ra = row["ratios"]
                best = min(ra[v] for v in ("brdpn", "brdpn_ml", "brdpn_prob"))
                print(
                    f"| {k[2:]} | {row['seen_pairs']:.2f} | {cells} | x{ra['propnet_obs']:.2f} "
                    f"| x{ra['brdpn']:.2f} (best variant x{best:.2f}) |"
                )
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
