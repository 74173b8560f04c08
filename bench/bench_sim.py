"""Generation throughput: trajectories per second with the arm, and the projected time of
the paper-scale sparse training set (900 scenes x 4 trajectories x 240 frames).

    python bench/bench_sim.py --scenes 8 --workers 2 --seed 0

Writes a JSON line to stdout (and to --json if given): wall-clock throughput of
`sim.generate.generate` into a scratch directory, and the CPU seconds per trajectory
(what an otherwise idle machine would reach: the projection divides them by the workers).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from sim.generate import GenConfig, generate


def main(scenes: int, workers: int, seed: int, solver_iterations: int, objects: int,
         json_out: str | None) -> dict:  # fmt: skip
    cfg = GenConfig(family="sparse", joints="mixed", objects=objects, scenes=scenes,
                    seed=seed, solver_iterations=solver_iterations)  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        t0 = time.perf_counter()
        m = generate(cfg, tmp / "set", workers=workers)
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = m["n_trajectories"]
    rate = n / wall
    paper = 900 * 4
    res = {
        "scenes": scenes, "trajectories": n, "frames": cfg.n_frames, "workers": workers,
        "objects": objects, "solver_iterations": solver_iterations, "wall_s": round(wall, 2),
        "trajectories_per_s": round(rate, 3),
        "worker_s_per_trajectory": round(m["last_run"]["worker_s"] / n, 3),
        "cpu_s_per_trajectory": round(m["last_run"]["worker_cpu_s"] / n, 3),
        "paper_scale_minutes": round(paper / rate / 60, 1),
        # what two uncontended cores would take: CPU seconds per trajectory / 2 workers
        "paper_scale_minutes_idle_2_cores": round(
            paper * m["last_run"]["worker_cpu_s"] / n / workers / 60, 1),
        "loadavg_1min_after": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
    }  # fmt: skip
    line = json.dumps(res)
    print(line)
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        with open(json_out, "a") as f:
            f.write(line + "\n")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver-iterations", type=int, default=10)
    ap.add_argument("--objects", type=int, default=9)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    main(a.scenes, a.workers, a.seed, a.solver_iterations, a.objects, a.json)
