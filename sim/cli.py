"""`brdpn-sim`: generate data sets, inspect them, render scenes.

    brdpn-sim generate --family sparse --joints mixed --objects 9 --scenes 150 --seed 0 \\
        --out data/train/sparse-mixed-9 --workers 2
    brdpn-sim info data/train/sparse-mixed-9
    brdpn-sim show data/train/sparse-mixed-9 --scene 0 --out out/show/sparse-mixed-9
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("brdpn-sim")


def _generate(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.generate import GenConfig, generate

    cfg = GenConfig(
        family=a.family, joints=a.joints, objects=a.objects, grid=a.grid, scenes=a.scenes,
        seed=a.seed, trajectories=a.trajectories, frames=a.frames,
        joints_per_scene=a.joints_per_scene, solver_iterations=a.solver_iterations,
        speed=a.speed, chain=a.chain,
    )  # fmt: skip
    bars: list[tqdm] = []  # made at the first progress call: none for a refused run

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, unit="scene", desc=Path(a.out).name, disable=a.quiet))
        bars[0].n = done
        bars[0].refresh()

    try:
        m = generate(cfg, a.out, workers=a.workers, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    print(json.dumps({k: m.get(k) for k in ("status", "n_scenes", "n_trajectories",
                                            "last_run")}, indent=1))  # fmt: skip
    return 0 if m["status"] == "complete" else 1


def _info(a: argparse.Namespace) -> int:
    from sim import dataset as ds

    m = ds.read_manifest(Path(a.path))
    n = len(list((Path(a.path) / ds.SHARD_DIR).glob("scene_*.h5")))
    print(json.dumps({"status": m.get("status"), "scenes_written": n, **m}, indent=1))
    return 0 if m.get("status") == "complete" else 1


def _show(a: argparse.Namespace) -> int:
    from sim import dataset as ds
    from sim.show import render_gif, render_scene

    if a.stride < 1:
        raise ValueError(f"stride: must be >= 1, got {a.stride}")
    data = ds.load(a.path, allow_partial=True, load_arm=False)
    trajs = [t for t in data if t.scene_id == a.scene]
    if not trajs:
        raise ValueError(f"scene: no scene {a.scene} in {a.path}")
    if not 0 <= a.trajectory < len(trajs):
        raise ValueError(f"trajectory: scene {a.scene} has trajectories 0 to {len(trajs) - 1}, "
                         f"got {a.trajectory}")  # fmt: skip
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    png = render_scene(trajs, out / f"scene_{a.scene:06d}.png")
    gif = render_gif(trajs[a.trajectory], out / f"scene_{a.scene:06d}_traj{a.trajectory}.gif",
                     stride=a.stride)  # fmt: skip
    print(png)
    print(gif)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="brdpn-sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate or resume a data set")
    g.add_argument("--family", choices=("sparse", "dense", "shifted"), default="sparse")
    g.add_argument("--joints", choices=("fixed", "mixed"), default="mixed")
    g.add_argument("--objects", type=int, default=9, help="sparse: N; shifted: 0 = 2-5")
    g.add_argument("--grid", default="", help="dense: 2x3, 2x4 or 3x3")
    g.add_argument("--scenes", type=int, required=True)
    g.add_argument("--seed", type=int, required=True)
    g.add_argument("--out", required=True)
    g.add_argument("--workers", type=int, default=2, help=">= 1; 1 = in this process")
    g.add_argument("--trajectories", type=int, default=0, help="per scene; 0 = family default")
    g.add_argument("--frames", type=int, default=0, help="per trajectory; 0 = family default")
    g.add_argument("--joints-per-scene", type=int, default=-1, help=">= 0; -1 = N - 3")
    g.add_argument("--solver-iterations", type=int, default=10)
    g.add_argument("--speed", type=float, default=0.2, help="pusher speed [m/s]")
    g.add_argument("--chain", action="store_true",
                   help="no reset between a scene's pushes: later pushes start from where "
                        "the last left the objects")  # fmt: skip
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(func=_generate)
    i = sub.add_parser("info", help="print a data set's manifest")
    i.add_argument("path")
    i.set_defaults(func=_info)
    s = sub.add_parser("show", help="render a scene (PNG) and one trajectory (GIF)")
    s.add_argument("path")
    s.add_argument("--scene", type=int, default=0)
    s.add_argument("--trajectory", type=int, default=0)
    s.add_argument("--stride", type=int, default=2, help="frames per GIF frame")
    s.add_argument("--out", default="out/show")
    s.set_defaults(func=_show)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")  # fmt: skip
    try:
        return int(a.func(a))
    except (ValueError, OSError) as e:  # bad arguments, a data set or a path that is wrong
        print(f"brdpn-sim: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
