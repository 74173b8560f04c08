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
        later = jumps = off = 0
        worst = 0.0
        for t in ds.load(path, load_arm=False):
            if t.traj_index == 0:
                continue
            later += 1
            step = float(np.linalg.norm(t.pos[1] - t.pos[0], axis=1).max())
            worst = max(worst, step)
            jumps += step > 0.01
            off += bool((np.linalg.norm(t.pos, axis=-1) > 1.0).any())
        print(f"{path}: {later} later pushes, {jumps} with a first-frame jump > 1 cm "
              f"(largest {100 * worst:.1f} cm), {off} with an object > 1 m out")  # fmt: skip


if __name__ == "__main__":
    main()
