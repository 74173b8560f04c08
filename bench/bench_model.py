"""Model speed: rollout scene-frames/s, API latencies, training samples/s, matmul peak.

Usage (figures in docs/MODEL.md were made with exactly this, 1 torch thread):

    python bench/bench_model.py --model default-mixed --threads 1 --seed 0

Training rates use ``--data`` (a simulator data set, partial allowed) or toy pushes.
Rollouts use 9-object scenes (random sparse layouts, seeded) and 50-frame straight pushes.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
import torch

from brdpn.api import BRDPN
from brdpn.data import TrajectorySet, belief_batch, load_dataset, physics_batch
from brdpn.toy import toy_set
from brdpn.train import TrainConfig, belief_loss, build_net, net_config, physics_loss


def _best_of(fn: Callable[[], object], repeat: int) -> float:
    """Median wall time of ``repeat`` calls (after one warm-up), seconds."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def matmul_gflops(n: int = 512, repeat: int = 20) -> float:
    """Measured float32 matmul throughput (GFLOP/s) on this machine and thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = _best_of(lambda: a @ b, repeat)
    return 2 * n**3 / t / 1e9


def _scene(rng: np.random.Generator, N: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """A sparse random layout: N non-overlapping objects in a 1.2 m square."""
    d = rng.uniform(0.08, 0.16, N)
    pos: list[np.ndarray] = []
    while len(pos) < N:
        p = rng.uniform(-0.6, 0.6, 2)
        if all(np.linalg.norm(p - q) > 0.17 for q in pos):
            pos.append(p)
    return d, np.array(pos)


def bench_rollout(model: BRDPN, K: int, T: int, rng: np.random.Generator, repeat: int) -> dict:
    d, pos = _scene(rng)
    start = pos[0] - [0.2, 0.0]
    ang = rng.uniform(-0.3, 0.3, K)
    steps = np.arange(T + 1)[None, :, None] * 0.01
    paths = start[None, None] + steps * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]
    rel = np.zeros((1, 9, 9, 4))
    rel[..., 0] = 1.0
    t = _best_of(lambda: model.rollout(pos, np.zeros((9, 2)), paths, d, rel), repeat)
    return {"K": K, "T": T, "seconds": t, "scene_frames_per_s": K * T / t}


def bench_api(model: BRDPN, rng: np.random.Generator, repeat: int) -> dict:
    d, pos = _scene(rng)
    T = 40
    hand = np.stack([pos[0, 0] - 0.3 + 0.01 * np.arange(T), np.full(T, pos[0, 1])], 1)
    traj = np.repeat(pos[None], T, 0)
    state = model.observe(model.new_belief(d), traj, hand)
    observe = _best_of(lambda: model.observe(state, traj[-1:], hand[-1:]), repeat * 5)
    path = hand[-1] + np.arange(51)[:, None] * [0.01, 0.0]
    gen = np.random.default_rng(0)
    p1 = _best_of(lambda: model.predict(state, path[None], 8, gen), repeat)
    paths64 = np.repeat(path[None], 64, 0)
    p64 = _best_of(lambda: model.predict(state, paths64, 8, gen), max(1, repeat // 2))
    n_unique = len(np.unique(model.predict(state, path[None], 8, gen).hypotheses, axis=0))
    return {
        "observe_1_frame_ms": observe * 1e3,
        "predict_1x50_H8_ms": p1 * 1e3,
        "predict_64x50_H8_ms": p64 * 1e3,
        "unique_hypotheses_of_8": n_unique,
    }


def _train_rate(
    net_kind: str, joints: str, data: TrajectorySet, rng: np.random.Generator, repeat: int
) -> float:
    """Training samples (physics) or windows (belief) per second of one session-config net."""
    tc = TrainConfig(net=net_kind, joints=joints)
    net = build_net(net_config(tc, None)).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    C = net.config.n_classes

    def step() -> None:
        if net_kind == "physics":
            loss = physics_loss(
                net, physics_batch(data, rng, tc.batch_size, 1, C), tc, rng, (0.3, 0.003)
            )
        else:
            loss = belief_loss(net, belief_batch(data, rng, tc.batch_size, tc.window), tc, None)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return tc.batch_size / _best_of(step, repeat)


def bench_training(joints: str, data: TrajectorySet, rng: np.random.Generator, repeat: int) -> dict:
    return {
        "data_objects": int(data.counts.max()),
        "physics_samples_per_s": _train_rate("physics", joints, data, rng, repeat),
        "belief_windows_per_s": _train_rate("belief", joints, data, rng, repeat),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="default-mixed", help="model name/path or 'untrained'")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--data", default=None, help="data set for training rates (default: toy)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(a.seed)
    model = BRDPN.untrained("mixed", a.seed) if a.model == "untrained" else BRDPN.load(a.model)
    if a.data:
        data = load_dataset(a.data, allow_partial=True)
    else:
        data = TrajectorySet.from_trajectories(toy_set(8, T=60))
    result = {
        "model": model.version,
        "threads": a.threads,
        "matmul_gflops_512": matmul_gflops(),
        "rollout": [bench_rollout(model, K, 50, rng, a.repeat) for K in (1, 256)],
        "api": bench_api(model, rng, a.repeat),
        "training": bench_training(model.joints, data, rng, a.repeat),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
