"""How cleanly the later pushes of chained sets start (``brdpn-sim generate --chain``).

Counts, over every push after the first of each scene: pushes whose first frame shows an
object jumping more than 1 cm (something knocked it before the push began), and pushes
with an object more than 1 m from the arm's base (it fell off the table).

    python bench/chain_starts.py data/train/chain-* data/val/chain-*
"""

from __future__ import annotations

import argparse

import numpy as np

from sim import dataset as ds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", help="chained data sets")
    args = ap.parse_args()
    for path in args.paths:
        later = 0
        jumps: list[tuple[float, float]] = []  # (jump, its object's distance to the pusher)
        off_scenes: set[int] = set()
        off = 0
        for t in ds.load(path, load_arm=False):
            if t.traj_index == 0:
                continue
            later += 1
            step = np.linalg.norm(t.pos[1] - t.pos[0], axis=1)
            k = int(step.argmax())
            if step[k] > 0.01:
                jumps.append((float(step[k]), float(np.linalg.norm(t.hand[0] - t.pos[0, k]))))
            if (np.linalg.norm(t.pos, axis=-1) > 1.0).any():
                off += 1
                off_scenes.add(t.scene_id)
        j = np.array(jumps).reshape(-1, 2)
        size = f"{100 * j[:, 0].min():.1f}-{100 * j[:, 0].max():.1f} cm" if len(j) else "-"
        near = f", at least {100 * j[:, 1].min():.1f} cm from the pusher" if len(j) else ""
        print(f"{path}: {later} later pushes, {len(j)} with a first-frame jump > 1 cm "
              f"({size}{near}), {off} pushes of {len(off_scenes)} scenes with an object "
              "> 1 m out")  # fmt: skip


if __name__ == "__main__":
    main()
