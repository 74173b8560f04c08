"""Where the belief's last-frame errors are: per pair, and up to rigid clusters.

For each model and data set, feeds every trajectory causally through ``BRDPN.observe``
and reads the belief at the last frame (per-pair argmax, unordered object pairs). Prints:

- pair accuracy (what docs/RESULTS.md's "last frame" column counts) and the
  rigid-equivalent accuracy (``brdpn.eval.rigid_closure`` on both sides);
- false joints ("none" pairs called jointed) and how many of them lie inside a true rigid
  cluster (linked by a chain of fixed joints, so their motion is exactly a fixed pair's);
- missed joints (jointed pairs called "none") and confused joint types;
- under the rigid closure: truly rigid pairs predicted apart (a missed link splits a
  cluster) and pairs predicted rigid that are not (a false link merges two clusters);
- the largest smoothed centre-distance span of a truly fixed pair over its trajectory
  (``brdpn.api.distance_span``), what ``BRDPN.fixed_veto_m`` must stay above.

    python bench/belief_errors.py --models default-fixed --data data/val/sparse-fixed-9
    python bench/belief_errors.py --models default-mixed --data data/val/dense-mixed-3x3
    python bench/belief_errors.py --models default-fixed --fixed-veto inf,0.025 \
        --data data/val/sparse-fixed-9     # the belief with the fixed veto off and on
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN, distance_span
from brdpn.data import load_dataset
from brdpn.eval import belief_trace, rigid_closure
from brdpn.joints import JointType

log = logging.getLogger("bench.belief_errors")


def last_frame_errors(model: BRDPN, path: str, max_traj: int) -> dict[str, float | int | str]:
    """Counts of the last-frame belief's errors over the first ``max_traj`` trajectories."""
    data = load_dataset(path)
    c = dict.fromkeys(
        ("pairs", "right", "rigid_right", "ambiguous", "false_joint", "false_joint_in_cluster",
         "missed_joint", "confused_type", "rigid_split", "rigid_merged"),
        0,
    )  # fmt: skip
    F = int(JointType.FIXED)
    span_max = 0.0
    for m in range(min(max_traj, len(data))):
        n, L = int(data.counts[m]), int(data.lengths[m])
        pred = belief_trace(model, data, m, stride=L)[-1].argmax(-1)  # (n, n)
        truth = data.joint_type[m, :n, :n]
        iu, ju = np.triu_indices(n, 1)
        t, p = truth[iu, ju], pred[iu, ju]
        tc, pc = rigid_closure(truth)[iu, ju], rigid_closure(pred)[iu, ju]
        c["pairs"] += len(iu)
        c["right"] += int((t == p).sum())
        c["rigid_right"] += int((tc == pc).sum())
        c["ambiguous"] += int((tc != t).sum())
        fj = (t == 0) & (p != 0)
        c["false_joint"] += int(fj.sum())
        c["false_joint_in_cluster"] += int((fj & (tc == F)).sum())
        c["missed_joint"] += int(((t != 0) & (p == 0)).sum())
        c["confused_type"] += int(((t != 0) & (p != 0) & (t != p)).sum())
        c["rigid_split"] += int(((tc == F) & (pc != F)).sum())
        c["rigid_merged"] += int(((tc != F) & (pc == F)).sum())
        spans = distance_span(data.pos[m, :L, :n])[iu, ju][t == F]
        span_max = max(span_max, float(spans.max(initial=0.0)))
    out: dict[str, float | int | str] = {"data": path, "trajectories": min(max_traj, len(data))}
    out.update(c)
    out["accuracy"] = c["right"] / max(c["pairs"], 1)
    out["rigid_accuracy"] = c["rigid_right"] / max(c["pairs"], 1)
    out["fixed_span_max_m"] = span_max
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True, help="comma-separated model names or paths")
    ap.add_argument("--data", nargs="+", required=True, help="data set paths")
    ap.add_argument("--max-trajectories", type=int, default=10**9)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument(
        "--fixed-veto", default=None,
        help="comma-separated BRDPN.fixed_veto_m values in metres to run each model with "
        "('inf': off; default: the model's own)",
    )  # fmt: skip
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    rows = []
    vetoes = [None] if args.fixed_veto is None else [float(v) for v in args.fixed_veto.split(",")]
    for name in args.models.split(","):
        model = BRDPN.load(name)
        own = model.fixed_veto_m
        for veto, path in [(v, p) for v in vetoes for p in args.data]:
            model.fixed_veto_m = own if veto is None else veto
            r = {
                "model": name,
                "version": model.version,
                "fixed_veto_m": model.fixed_veto_m,
                **last_frame_errors(model, path, args.max_trajectories),
            }
            rows.append(r)
            print(
                f"{name} ({r['version']}, fixed veto {model.fixed_veto_m:g} m) on {path}, "
                f"{r['trajectories']} trajectories, "
                f"{r['pairs']} pairs: "
                f"accuracy {r['accuracy']:.4f}, rigid-equivalent {r['rigid_accuracy']:.4f} "
                f"({r['ambiguous']} 'none' pairs inside true rigid clusters); "
                f"false joints {r['false_joint']} ({r['false_joint_in_cluster']} inside a rigid "
                "cluster), "
                f"missed {r['missed_joint']}, wrong type {r['confused_type']}; "
                f"rigid closure: {r['rigid_split']} rigid pairs split, {r['rigid_merged']} merged; "
                f"largest distance span of a fixed pair {100 * r['fixed_span_max_m']:.2f} cm"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
