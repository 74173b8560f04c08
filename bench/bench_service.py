"""Benchmark the belief service over Zenoh on loopback (service in its own process).

Measures round-trip latency (p50/p99) of observe and predict for a 9-object scene after
100 observed frames, throughput with 8 concurrent clients, and memory per session; also
times the model alone on the same calls (in this process) to split model time from
service overhead. Seeded; prints a markdown table and writes JSON.

    python bench/bench_service.py                      # full run (several minutes)
    python bench/bench_service.py --quick              # fewer repeats
    python bench/bench_service.py --quick --rollout-workers 1   # serial rollouts
    python bench/bench_service.py --ab-rollout-workers          # serial vs parallel, interleaved

Run it on an otherwise idle machine: the figures in docs/SERVICE.md say how loaded the
machine was.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from clients.client import BrdpnClient
from service import wire
from service.local import endpoint, free_port, spawn_service, stop, wait_health
from service.model import compile_physics, load_backend
from service.resample import straight_path


def _scene(seed: int = 0) -> tuple[wire.Scene, np.ndarray, np.ndarray]:
    """A 9-object sparse scene from the simulator, and 100 frames of a pusher sweeping it."""
    from sim.scenes import sparse_scene

    sc = sparse_scene(np.random.default_rng(seed), 9, "mixed")
    ids = tuple(f"o{i}" for i in range(9))
    T = 100
    pos = np.repeat(sc.positions[None], T, 0)
    hand = np.stack([np.linspace(-0.45, 0.45, T), np.full(T, -0.45)], 1)
    return wire.Scene(ids, sc.diameters, sc.positions, 0.10), pos, hand


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1000
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 2),
        "p99_ms": round(float(np.percentile(a, 99)), 2),
        "n": len(xs),
    }


def _timed(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def _fast_vs_reference(fn, n: int) -> dict[str, dict[str, float]]:
    """p50 wall and thread-CPU ms of ``fn`` with the inference rollout and the reference loop.

    The two alternate call by call (after one warm-up each) so that both see the same load.
    """
    import brdpn.api as api
    from brdpn.system import rollout_reference

    fast = api.rollout
    variants = {"fast": fast, "reference": lambda net, *a, **k: rollout_reference(net, *a)}
    times: dict[str, list[tuple[float, float]]] = {v: [] for v in variants}
    try:
        for i in range(n + 1):
            for name, impl in variants.items():
                api.rollout = impl
                w, c = time.perf_counter(), time.thread_time()
                fn()
                if i:
                    times[name].append((time.perf_counter() - w, time.thread_time() - c))
    finally:
        api.rollout = fast
    return {
        name: {
            "wall_p50_ms": round(1e3 * float(np.median([t[0] for t in ts])), 1),
            "cpu_p50_ms": round(1e3 * float(np.median([t[1] for t in ts])), 1),
            "n": len(ts),
        }
        for name, ts in times.items()
    }


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far (all threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def _state_bytes(state: object) -> int:
    """Bytes of the arrays and tensors a belief state holds (its share of a session)."""
    total = 0
    for v in vars(state).values():
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, np.ndarray):
                total += x.nbytes
            elif isinstance(x, torch.Tensor):
                total += x.element_size() * x.nelement()
    return total


def _cands(k: int, frames: int) -> list[wire.StraightPush]:
    # 1 cm per frame (0.2 m/s): `frames` frames of push, fanned out in direction
    length = 0.01 * frames
    out = []
    for i in range(k):
        a = -0.3 + 0.6 * i / max(1, k - 1)
        out.append(
            wire.StraightPush(
                (-0.35, -0.2), (-0.35 + length * np.cos(a), -0.2 + length * np.sin(a)), 0.2
            )
        )
    return out


def _throughput(port: int, scene: wire.Scene, pos, hand, H: int, dur: float) -> dict:
    """8 clients, each its own Zenoh session and belief session, alternating a 1-frame
    observe and a 1 x 50 predict for ``dur`` seconds."""
    counts, errors = [0] * 8, []

    def client_loop(i: int) -> None:
        try:
            with BrdpnClient(connect=[endpoint(port)], timeout=600) as ci:
                s = ci.create(scene).session.session_id
                ci.observe(s, wire.Frames(np.arange(100) * 0.05, pos, hand))
                tn, end = 5.0, time.monotonic() + dur
                cand = _cands(1, 50)
                while time.monotonic() < end:
                    ci.observe(s, wire.Frames(np.array([tn]), pos[-1:], hand[-1:]))
                    tn += 0.05
                    ci.predict(s, cand, H)
                    counts[i] += 2
        except Exception as e:
            errors.append(repr(e))

    ths = [threading.Thread(target=client_loop, args=(i,)) for i in range(8)]
    t0 = time.monotonic()
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    wall = time.monotonic() - t0
    return {
        "ops_per_s": round(sum(counts) / wall, 1),
        "ops": sum(counts),
        "wall_s": round(wall, 1),
        "mix": "observe 1 frame + predict 1x50, alternating",
        "errors": errors,
    }


def _observe_during_predict(c: BrdpnClient, scene: wire.Scene, pos, hand, H: int, obs1) -> dict:
    """1-frame observe latency while a 64 x 50 predict of another session is in flight
    (does a predict that fills both cores starve the observe lanes?)."""
    busy = c.create(scene).session.session_id
    c.observe(busy, wire.Frames(np.arange(100) * 0.05, pos, hand))
    in_flight = threading.Event()

    def predict_busy() -> None:
        try:
            c.predict(busy, _cands(64, 50), H)
        finally:
            in_flight.clear()

    in_flight.set()
    th = threading.Thread(target=predict_busy)
    th.start()
    during: list[float] = []
    while in_flight.is_set():
        during += _timed(obs1, 1)
    th.join()
    return _pct(during)


def ab_rollout_workers(args: argparse.Namespace) -> dict:
    """Two services side by side (``--rollout-workers 1`` and the default, auto), calls
    alternating between them so that both see the same machine load."""
    scene, pos, hand = _scene()
    variants = {"serial": ["--rollout-workers", "1"], "auto": []}
    res: dict = {"cpu_count": os.cpu_count(), "loadavg_start": os.getloadavg(), "ab": {}}
    with tempfile.TemporaryDirectory() as state:
        procs, clients, sids, t_next = {}, {}, {}, {}
        try:
            for name, extra in variants.items():
                port = free_port()
                proc = spawn_service(Path(state) / name, port, model=args.model, extra=extra)
                procs[name] = (proc, port)
            for name, (proc, port) in procs.items():
                wait_health(port, timeout=600, proc=proc)
                clients[name] = c = BrdpnClient(connect=[endpoint(port)], timeout=600)
                c.__enter__()
                res["ab"][name] = {"rollout_workers": c.info().load.get("rollout_workers")}
                sids[name] = c.create(scene).session.session_id
                c.observe(sids[name], wire.Frames(np.arange(100) * 0.05, pos, hand))
                t_next[name] = 5.0

            def obs1(name: str) -> None:
                f = wire.Frames(np.array([t_next[name]]), pos[-1:], hand[-1:])
                clients[name].observe(sids[name], f)
                t_next[name] += 0.05

            calls = [("observe_1_frame", obs1, 20)]
            for k, h, n in ((1, 8, 10), (1, 1, 10), (64, 1, 3), (64, 8, 2)):
                cands = _cands(k, 50)

                def pred(name: str, cands=cands, h=h) -> None:
                    clients[name].predict(sids[name], cands, h)

                calls.append((f"predict_{k}x50_H{h}", pred, n))
            for label, fn, n in calls:
                times: dict[str, list[float]] = {v: [] for v in variants}
                for i in range(n + 1):
                    for name in variants:
                        t = _timed(lambda name=name, fn=fn: fn(name), 1)
                        if i:  # the first round warms up
                            times[name] += t
                for name in variants:
                    res["ab"][name][label] = _pct(times[name])
                print(label, {v: res["ab"][v][label]["p50_ms"] for v in variants}, flush=True)
            for rnd in range(2):
                for name, (_, port) in procs.items():
                    r = _throughput(port, scene, pos, hand, 8, 10.0)
                    res["ab"][name][f"throughput_8_clients_round{rnd}"] = r
                    print("throughput", name, r["ops_per_s"], flush=True)
            for name in variants:
                res["ab"][name]["observe_1_frame_during_predict_64x50"] = _observe_during_predict(
                    clients[name], scene, pos, hand, 8, lambda name=name: obs1(name)
                )
        finally:
            for c in clients.values():
                c.__exit__(None, None, None)
            for proc, _ in procs.values():
                stop(proc)
    res["loadavg_end"] = os.getloadavg()
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default-mixed")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--hypotheses", type=int, default=8)
    ap.add_argument(
        "--compile-model", action="store_true", help="pass --compile-model to the service"
    )
    ap.add_argument(
        "--service-threads", type=int, default=None, help="pass --torch-threads N to the service"
    )
    ap.add_argument(
        "--rollout-workers",
        type=int,
        default=None,
        help="pass --rollout-workers N to the service (default: the service's, 0 = auto)",
    )
    ap.add_argument(
        "--ab-rollout-workers",
        action="store_true",
        help="only: services with --rollout-workers 1 and the default side by side, interleaved",
    )
    ap.add_argument("--out", default="bench/out/bench_service.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.ab_rollout_workers:
        res = ab_rollout_workers(args)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
        print(json.dumps(res, indent=1))
        return
    q = args.quick
    H = args.hypotheses
    scene, pos, hand = _scene()
    res: dict[str, object] = {
        "cpu_count": os.cpu_count(),
        "loadavg_start": os.getloadavg(),
        "hypotheses": H,
        "compile_model": args.compile_model,
        "service_threads": args.service_threads,
        "rollout_workers_requested": args.rollout_workers,
    }
    with tempfile.TemporaryDirectory() as state:
        port = free_port()
        extra = ["--compile-model"] if args.compile_model else []
        if args.service_threads is not None:
            extra += ["--torch-threads", str(args.service_threads)]
        if args.rollout_workers is not None:
            extra += ["--rollout-workers", str(args.rollout_workers)]
        proc = spawn_service(
            Path(state), port, model=args.model, extra=extra, log_path=Path(state) / "service.log"
        )
        try:
            wait_health(port, timeout=600, proc=proc)
            with BrdpnClient(connect=[endpoint(port)], timeout=600) as c:
                info = c.info()
                res["model"] = info.models[0].to_wire()
                res["rollout_workers"] = info.load.get("rollout_workers")
                sid = c.create(scene).session.session_id
                c.observe(sid, wire.Frames(np.arange(100) * 0.05, pos, hand))
                t_next = [100 * 0.05]

                def obs1() -> None:
                    c.observe(sid, wire.Frames(np.array(t_next), pos[-1:], hand[-1:]))
                    t_next[0] += 0.05

                res["observe_1_frame"] = _pct(_timed(obs1, 50 if q else 200))
                other = c.create(scene).session.session_id
                t100 = [0.0]

                def obs100() -> None:
                    c.observe(other, wire.Frames(t100[0] + np.arange(100) * 0.05, pos, hand))
                    t100[0] += 5.0

                res["observe_100_frames"] = _pct(_timed(obs100, 5 if q else 20))
                for k, f, n in (
                    (1, 50, 10 if q else 40),
                    (64, 50, 2 if q else 5),
                    (1, 100, 5 if q else 20),
                    (64, 100, 1 if q else 3),
                ):
                    cands = _cands(k, f)
                    c.predict(sid, cands, H)  # warm-up
                    cpu0 = _proc_cpu_s(proc.pid)
                    res[f"predict_{k}x{f}"] = _pct(
                        _timed(lambda cands=cands: c.predict(sid, cands, H), n)
                    )
                    # CPU the service process spent per call (all its threads)
                    res[f"predict_{k}x{f}"]["service_cpu_ms_per_call"] = round(
                        1e3 * (_proc_cpu_s(proc.pid) - cpu0) / n, 1
                    )
                res["belief"] = _pct(_timed(lambda: c.belief(sid), 50))
                res["observe_1_frame_during_predict_64x50"] = _observe_during_predict(
                    c, scene, pos, hand, H, obs1
                )
                # throughput: 8 clients, each its own Zenoh session and belief session
                res["throughput_8_clients"] = _throughput(
                    port, scene, pos, hand, H, 10.0 if q else 30.0
                )
                # memory per session: 100 sessions with 100 observed frames each
                rss0 = _rss_kib(proc.pid)
                made = [c.create(scene).session.session_id for _ in range(100)]
                for s in made:
                    c.observe(s, wire.Frames(np.arange(100) * 0.05, pos, hand))
                rss1 = _rss_kib(proc.pid)
                res["memory_per_session_kib"] = round((rss1 - rss0) / 100, 1)
                res["disk_per_session_bytes"] = sum(
                    f.stat().st_size for f in (Path(state) / "sessions" / made[0]).iterdir()
                )
        finally:
            stop(proc)
    # the model alone, in this process, on the same calls (service overhead = difference)
    be = load_backend(args.model)
    be.set_rollout_workers(res["rollout_workers"] or 1)  # as the service ran
    be.warm_up()
    if args.compile_model:
        compile_physics(be)
    st = be.observe(be.new_state(scene), pos, hand)
    res["state_bytes_per_session"] = _state_bytes(st)
    res["model_only_observe_1_frame"] = _pct(
        _timed(lambda: be.observe(st, pos[-1:], hand[-1:]), 50)
    )
    for k, f in ((1, 50), (64, 50)):
        paths = np.stack([straight_path(cd.start, cd.end, cd.speed, 0.05) for cd in _cands(k, f)])
        n = 10 if k == 1 else 2
        res[f"model_only_predict_{k}x{f}"] = _pct(
            _timed(lambda paths=paths: be.predict(st, paths, H, 0, scene.positions), n)
        )
        # the same call, fast and reference rollout interleaved, wall and thread-CPU time
        # (CPU time is what contention from other processes inflates least)
        for name, times in _fast_vs_reference(
            lambda paths=paths: be.predict(st, paths, H, 0, scene.positions), n
        ).items():
            res[f"model_only_predict_{k}x{f}_{name}"] = times
    res["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
