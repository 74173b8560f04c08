"""Model speed: rollout scene-frames/s, API latencies, training samples/s, matmul peak.

Usage (figures in docs/MODEL.md were made with exactly this, 1 torch thread):

    python bench/bench_model.py --model default-mixed --threads 1 --seed 0

``--compare-reference`` instead times the inference rollout against the reference loop
(`brdpn.system.rollout_reference`), interleaved in one process, for K = 1, 9, 64, 576
rollouts of 50 frames of one 9-object scene (576 = 64 candidates x 9 hypotheses), with
wall and thread-CPU medians, the load average, the multiply-adds the fast path performs
and the matmul rate they imply (docs/SERVICE.md):

    python bench/bench_model.py --compare-reference --threads 1

``--compare-paths`` times, interleaved call by call in one process, the inference
rollout's variants on the same scene and pushes for B = 1, 2, 9, 64, 128, 576 rollouts
(9 = one candidate x 9 distinct hypotheses, 576 = 64 x 9, 128 = 64 x 2): eager
(``brdpn.physics.SCRIPTED = False``), TorchScript, and TorchScript split over
``--workers`` threads (default: the available cores), with wall and process-CPU medians
(docs/SERVICE.md):

    python bench/bench_model.py --compare-paths --threads 1

``--floor`` computes the compute floor of bench_service.py's ``predict 64 x 50`` (8
hypotheses, its scene and pushes): the matmul FLOPs the inference rollout performs for
that call (active edges counted on the predicted rollouts) against the matmul rate of the
net's own layer shapes on 1 and on 2 threads (one GEMM stream per thread, as the parallel
rollout runs), i.e. the time the call cannot go below on this machine (docs/SERVICE.md):

    python bench/bench_model.py --floor

Training rates use ``--data`` (a simulator data set, partial allowed) or toy pushes.
Rollouts use 9-object scenes (random sparse layouts, seeded) and 50-frame straight pushes.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from brdpn.api import BRDPN
from brdpn.data import TrajectorySet, belief_batch, load_dataset, physics_batch
from brdpn.physics import FastPhysics
from brdpn.system import rollout_reference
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


def rollout_macs(fast: FastPhysics, n_edges: float, n_nodes: int) -> float:
    """Multiply-adds of one `fast_rollout` frame with ``n_edges`` active edges.

    Counts the matmuls only (each (M, a) @ (a, b) is M a b); everything else is memory traffic.
    """

    def mm(rows: float, w: torch.Tensor) -> float:
        return rows * w.shape[0] * w.shape[1]

    L = fast.steps
    e = mm(n_edges, fast.edge_in.wt) + sum(mm(n_edges, d.wt) for d in fast.edge_layers)
    e += mm(n_edges, fast.prop_c.wt) + L * sum(mm(n_edges, d.wt) for d in fast.prop_layers)
    v = mm(n_nodes, fast.obj_disp) + sum(mm(n_nodes, d.wt) for d in fast.obj_layers)
    v += mm(n_nodes, fast.op_c.wt) + (L - 1) * mm(n_nodes, fast.p_proj)
    v += L * (mm(n_nodes, fast.op_a) + sum(mm(n_nodes, d.wt) for d in fast.op_hidden))
    v += (L - 1) * mm(n_nodes, fast.op_out_state.wt) + mm(n_nodes, fast.op_out_disp.wt)
    return e + v


def _active_edges(traj: np.ndarray, pos0: np.ndarray, paths: np.ndarray, cutoff: float) -> float:
    """Mean active ordered pairs (hand included) per scene and frame of given rollouts."""
    K, T = traj.shape[:2]
    before = np.concatenate([np.broadcast_to(pos0, (K, 1, *pos0.shape)), traj[:, :-1]], 1)
    nodes = np.concatenate([paths[:, :T, None], before], 2)  # (K, T, N + 1, 2)
    d = np.linalg.norm(nodes[:, :, :, None] - nodes[:, :, None], axis=-1)
    n = nodes.shape[2]
    return float(((d < cutoff).sum((2, 3)) - n).mean())


def bench_reference_comparison(model: BRDPN, repeat: int) -> list[dict]:
    """Reference loop vs inference rollout, interleaved, on bench_service.py's scene.

    The 9-object ``sparse_scene`` of seed 0, straight 1 cm/frame pushes fanned over
    +-0.3 rad from (-0.35, -0.2), random relations (seeded).
    """
    import brdpn.api as api
    from sim.scenes import sparse_scene

    rng = np.random.default_rng(0)
    sc = sparse_scene(np.random.default_rng(0), 9, "mixed")  # bench_service.py's scene
    d, pos = sc.diameters, sc.positions
    fast_rollout_fn = api.rollout
    fast = model.physics.fast()
    out = []
    for K in (1, 9, 64, 576):
        T = 50
        start = np.array([-0.35, -0.2])  # bench_service.py's candidate pushes
        ang = np.linspace(-0.3, 0.3, K)
        steps = np.arange(T + 1)[None, :, None] * 0.01
        paths = start[None, None] + steps * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]
        rel = np.eye(4)[rng.integers(0, 4, (K, 9, 9))]
        rel = 0.5 * (rel + rel.transpose(0, 2, 1, 3))
        times: dict[str, list[tuple[float, float]]] = {"reference": [], "fast": []}
        results = {}
        n = repeat if K < 64 else max(1, repeat // 3 if K < 500 else 1)
        for i in range(n + 1):
            for name in times:
                api.rollout = (
                    fast_rollout_fn
                    if name == "fast"
                    else (lambda net, *a, **k: rollout_reference(net, *a))
                )
                w, c = time.perf_counter(), time.thread_time()
                results[name] = model.rollout(pos, np.zeros((9, 2)), paths, d, rel)
                if i:  # the first round warms up
                    times[name].append((time.perf_counter() - w, time.thread_time() - c))
        api.rollout = fast_rollout_fn
        edges = _active_edges(results["fast"], pos, paths, model.physics.config.cutoff)
        macs = K * T * rollout_macs(fast, edges, 10)
        row = {"K": K, "T": T, "loadavg": round(os.getloadavg()[0], 2), "active_edges": edges}
        for name, ts in times.items():
            row[f"{name}_wall_ms"] = round(1e3 * float(np.median([t[0] for t in ts])), 1)
            row[f"{name}_cpu_ms"] = round(1e3 * float(np.median([t[1] for t in ts])), 1)
        row["gmac"] = round(macs / 1e9, 3)
        row["fast_gflops_at_cpu_time"] = round(2 * macs / (row["fast_cpu_ms"] / 1e3) / 1e9, 1)
        row["max_diff_m"] = float(np.abs(results["fast"] - results["reference"]).max())
        out.append(row)
        print(json.dumps(row), flush=True)
    return out


def _gemm_rate(rows: int, width: int, threads: int, seconds: float = 3.0) -> float:
    """GFLOP/s of ``threads`` concurrent streams of (rows, width) @ (width, width) addmm
    (one torch thread each), the shape of the relation MLPs' hidden layers."""
    import threading

    a, w, b = torch.randn(rows, width), torch.randn(width, width), torch.randn(width)
    torch.addmm(b, a, w)
    counts = [0] * threads
    stop = time.perf_counter() + seconds

    def work(i: int) -> None:
        while time.perf_counter() < stop:
            for _ in range(20):
                torch.addmm(b, a, w)
            counts[i] += 20

    t0 = time.perf_counter()
    ths = [threading.Thread(target=work, args=(i,)) for i in range(threads)]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    return 2 * rows * width * width * sum(counts) / (time.perf_counter() - t0) / 1e9


def bench_floor(model_name: str) -> dict:
    """The compute floor of bench_service.py's predict 64 x 50 with 8 hypotheses."""
    torch.set_num_threads(1)  # one GEMM stream per thread, as the parallel rollout runs
    from bench_service import _cands, _scene

    from service.model import load_backend
    from service.resample import straight_path

    be = load_backend(model_name)
    scene, pos, hand = _scene()
    st = be.observe(be.new_state(scene), pos, hand)
    m = be.model
    paths = np.stack([straight_path(c.start, c.end, c.speed, 0.05) for c in _cands(64, 50)])
    p = m.predict(st, paths, 8, np.random.default_rng(0))  # the service's seed-0 draw
    distinct = len(np.unique(np.concatenate([p.most_likely_joints[None], p.hypotheses]), axis=0))
    K, H, T, N, _ = p.samples.shape
    cut = m.physics.config.cutoff
    per_h = [_active_edges(p.samples[:, h], st.last_pos, paths, cut) for h in range(H)]
    edges = float(np.mean(per_h))
    flop = 2 * rollout_macs(m.physics.fast(), edges, N + 1) * distinct * K * T
    width = m.physics.config.relation_encoder[-1]
    rates = {t: _gemm_rate(64 * int(edges), width, t) for t in (1, 2)}
    return {
        "model": m.version, "distinct_hypotheses": distinct, "candidates": K, "frames": T,
        "active_ordered_pairs_per_scene_frame": round(edges, 1),
        "gflop_per_call": round(flop / 1e9, 1),
        "gemm_gflops": {f"{t}_threads": round(r, 1) for t, r in rates.items()},
        "floor_s": {f"{t}_threads": round(flop / 1e9 / r, 2) for t, r in rates.items()},
        "loadavg": os.getloadavg(),
    }  # fmt: skip


def _bench_paths(K: int, T: int = 50) -> np.ndarray:
    """bench_service.py's candidate pushes: 1 cm/frame from (-0.35, -0.2), fanned over
    +-0.3 rad. Shapes: -> (K, T + 1, 2)"""
    start = np.array([-0.35, -0.2])
    ang = np.linspace(-0.3, 0.3, K)
    steps = np.arange(T + 1)[None, :, None] * 0.01
    return start[None, None] + steps * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]


def bench_path_variants(model: BRDPN, repeat: int, workers: int) -> list[dict]:
    """Eager vs TorchScript vs TorchScript on ``workers`` threads, interleaved call by call.

    bench_service.py's 9-object scene (``sparse_scene``, seed 0) and pushes, random
    relations (seeded); B rollouts of 50 frames. Wall and process CPU (all threads) medians.
    """
    from brdpn import physics
    from sim.scenes import sparse_scene

    rng = np.random.default_rng(0)
    sc = sparse_scene(np.random.default_rng(0), 9, "mixed")
    d, pos = sc.diameters, sc.positions
    variants = {"eager": (False, 1), "script": (True, 1), f"script_w{workers}": (True, workers)}
    out = []
    try:
        for B in (1, 2, 9, 64, 128, 576):
            paths = _bench_paths(B)
            rel = np.eye(4)[rng.integers(0, 4, (B, 9, 9))]
            rel = 0.5 * (rel + rel.transpose(0, 2, 1, 3))
            times: dict[str, list[tuple[float, float]]] = {v: [] for v in variants}
            results = {}
            n = repeat * 2 if B < 64 else max(1, repeat // 2 if B < 500 else 1)
            for i in range(n + 1):
                for name, (scripted, w) in variants.items():
                    physics.SCRIPTED, model.rollout_workers = scripted, w
                    t, c = time.perf_counter(), time.process_time()
                    results[name] = model.rollout(pos, np.zeros((9, 2)), paths, d, rel)
                    if i:  # the first round warms up (and compiles)
                        times[name].append((time.perf_counter() - t, time.process_time() - c))
            row: dict = {"B": B, "T": 50, "loadavg": round(os.getloadavg()[0], 2)}
            for name, ts in times.items():
                row[f"{name}_wall_ms"] = round(1e3 * float(np.median([t[0] for t in ts])), 1)
                row[f"{name}_cpu_ms"] = round(1e3 * float(np.median([t[1] for t in ts])), 1)
            row["max_diff_m"] = max(
                float(np.abs(results[v] - results["eager"]).max()) for v in variants
            )
            out.append(row)
            print(json.dumps(row), flush=True)
    finally:
        physics.SCRIPTED, model.rollout_workers = True, 1
    return out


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
    ap.add_argument(
        "--compare-reference",
        action="store_true",
        help="only: inference rollout vs the reference loop (K = 1, 9, 64, 576)",
    )
    ap.add_argument(
        "--compare-paths",
        action="store_true",
        help="only: eager vs TorchScript vs TorchScript on --workers threads (B = 1 .. 576)",
    )
    ap.add_argument("--workers", type=int, default=0, help="rollout threads (0: the cores)")
    ap.add_argument("--floor", action="store_true", help="compute floor of predict 64 x 50")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.floor:
        print(json.dumps(bench_floor(a.model), indent=1))
        return
    rng = np.random.default_rng(a.seed)
    model = BRDPN.untrained("mixed", a.seed) if a.model == "untrained" else BRDPN.load(a.model)
    if a.compare_reference:
        res = {
            "model": model.version,
            "threads": a.threads,
            "matmul_gflops_512": matmul_gflops(),
            "rollouts": bench_reference_comparison(model, a.repeat),
        }
        print(json.dumps(res, indent=1))
        return
    if a.compare_paths:
        from brdpn.system import auto_workers

        workers = a.workers or auto_workers()
        res = {
            "model": model.version,
            "threads": a.threads,
            "workers": workers,
            "matmul_gflops_512": matmul_gflops(),
            "rollouts": bench_path_variants(model, a.repeat, workers),
        }
        print(json.dumps(res, indent=1))
        return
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
