"""Belief accuracy push by push on chained data sets (``brdpn-sim generate --chain``).

A chained scene is one session of pushes without a reset: push 0 starts from the
generated layout, later pushes from wherever the earlier ones left the objects. For each
model and scene the pushes are fed to the belief the way a robot does it (and as the
planner's exploration suite does): a belief at rest (`planner.loop.observe_at_rest`),
then every push as a new segment (``BRDPN.observe(..., new_push=True)``). After each push
it reports, over unordered object pairs (per-pair argmax against the true class):

- *fused*: the belief the robot holds after pushes 0..k (all pairs, and the truly jointed
  pairs only);
- *push alone*: a fresh belief at rest that then saw push k only, as a new segment (so
  for push 0 it is the fused belief), over the pairs with an object that moved more than
  `brdpn.api.SEGMENT_MOVE_M` in it: the pairs that push could tell about. A closed
  segment adds evidence to exactly these; the current segment's belief counts for every
  pair.

    python bench/belief_chain.py --models default-mixed --data data/val/chain-mixed-2x3 \
        data/val/chain-mixed-2x4 data/val/chain-mixed-3x3
"""

from __future__ import annotations

import argparse
import json
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN, SEGMENT_MOVE_M
from planner.loop import observe_at_rest
from sim import dataset as ds

log = logging.getLogger("bench.belief_chain")


def _acc(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> tuple[int, int, int, int]:
    """(right, pairs, right jointed, jointed pairs) over ``mask``. Shapes: all (U,)."""
    right = pred == truth
    j = mask & (truth > 0)
    return int(right[mask].sum()), int(mask.sum()), int(right[j].sum()), int(j.sum())


def chain_curve(model: BRDPN, paths: list[str]) -> list[dict[str, float | int]]:
    """One row per push index k: fused and push-alone accuracies pooled over scenes."""
    tot: dict[int, np.ndarray] = defaultdict(lambda: np.zeros(8, dtype=np.int64))
    for path in paths:
        scenes: dict[int, list[ds.Trajectory]] = defaultdict(list)
        for t in ds.load(path, load_arm=False):
            scenes[t.scene_id].append(t)
        for trajs in scenes.values():
            trajs.sort(key=lambda t: t.traj_index)
            truth = trajs[0].joint_type.astype(int)
            iu = np.triu_indices(len(truth), 1)
            everyone = np.ones(len(iu[0]), dtype=bool)
            fresh = lambda t: observe_at_rest(  # noqa: E731
                model, model.new_belief(t.diameters, t.hand_diameter), t.pos[0]
            )
            fused = fresh(trajs[0])
            for t in trajs:
                fused = model.observe(fused, t.pos, t.hand, new_push=True)
                alone = model.observe(fresh(t), t.pos, t.hand, new_push=True)
                moved = np.linalg.norm(t.pos - t.pos[:1], axis=-1).max(0) > SEGMENT_MOVE_M
                touched = moved[iu[0]] | moved[iu[1]]
                f = _acc(model.belief(fused)[iu].argmax(-1), truth[iu], everyone)
                a = _acc(model.belief(alone)[iu].argmax(-1), truth[iu], touched)
                tot[t.traj_index] += np.array([*f, *a])
    rows = []
    for k in sorted(tot):
        c = tot[k]
        rows.append({
            "push": k, "fused": c[0] / c[1], "fused_jointed": c[2] / max(c[3], 1),
            "alone_moved": c[4] / max(c[5], 1), "alone_moved_jointed": c[6] / max(c[7], 1),
            "pairs": int(c[1]), "moved_pairs": int(c[5]),
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True, help="comma-separated model names or paths")
    ap.add_argument("--data", nargs="+", required=True, help="chained data set paths, pooled")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    out = {}
    for name in args.models.split(","):
        model = BRDPN.load(name)
        rows = chain_curve(model, args.data)
        out[name] = {"version": model.version, "rows": rows}
        print(f"\n{name} ({model.version}) on {', '.join(args.data)}")
        print("| push | fused | fused, jointed | push alone, moved pairs | same, jointed |")
        print("|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['push']} | {r['fused']:.3f} | {r['fused_jointed']:.3f} | "
                  f"{r['alone_moved']:.3f} | {r['alone_moved_jointed']:.3f} |")  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
