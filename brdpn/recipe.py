"""The default CPU recipe: both nets, fixed and mixed, from scratch within a CPU budget.

Four training runs (``physics-fixed``, ``physics-mixed``, ``belief-fixed``,
``belief-mixed``), each a ``brdpn-train physics|belief`` subprocess with one torch thread,
``parallel`` of them at a time; each gets ``cpu_min / 4`` minutes of wall clock, so the
recipe uses about ``cpu_min`` process-minutes of CPU and ``cpu_min / 4 * ceil(4 /
parallel)`` minutes of wall clock (``cpu_min / 2`` with the default 2). Then the two
models are packaged (``brdpn-train package``, validation figures embedded) as
``OUT/model-fixed`` and ``OUT/model-mixed``.

Resumable: the time each run has used is written to ``OUT/recipe.json`` every few seconds
(and when it ends); running the same command again resumes every unfinished run from its
last checkpoint (``--resume``) with the rest of its budget, and skips finished ones.

Example (the documented recipe, docs/MODEL.md)::

    brdpn-train recipe --data data --out runs/recipe --cpu-min 88 --seed 0
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

POLL_S: float = 5.0
"""How often the driver records the time its runs have used."""

MIN_LEFT_MIN: float = 0.05
"""A run with less budget left than this (minutes) counts as finished."""


@dataclass(frozen=True)
class Job:
    """One training run of the recipe: ``name`` is also its directory under OUT."""

    name: str
    net: str
    joints: str
    settings: tuple[str, ...]


PHYSICS_SETTINGS = ("batch_size=64", "eval_every=500", "val_max_traj=48", "val_horizon=100")
BELIEF_SETTINGS = ("batch_size=16", "eval_every=150", "val_max_traj=24")

JOBS: tuple[Job, ...] = (
    Job("physics-fixed", "physics", "fixed", PHYSICS_SETTINGS),
    Job("physics-mixed", "physics", "mixed", PHYSICS_SETTINGS),
    Job("belief-fixed", "belief", "fixed", BELIEF_SETTINGS),
    Job("belief-mixed", "belief", "mixed", BELIEF_SETTINGS),
)
"""The four runs, in start order (physics first: they are the slower to converge)."""


def _train_cmd(job: Job, data: Path, out: Path, minutes: float, seed: int, toy: int) -> list[str]:
    cmd = [sys.executable, "-m", "brdpn.train_cli", job.net, "--joints", job.joints,
           "--out", str(out / job.name), "--budget-min", f"{minutes:.3f}", "--seed", str(seed),
           "--threads", "1", "--resume"]  # fmt: skip
    if toy:
        cmd += ["--toy", str(toy)]
    else:
        cmd += ["--data", str(data / "train" / f"sparse-{job.joints}-9")]
        cmd += ["--val", str(data / "val" / f"sparse-{job.joints}-9")]
    return [*cmd, "--set", *job.settings]


def _write_state(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    os.replace(tmp, path)


def run_recipe(
    data: Path,
    out: Path,
    cpu_min: float = 88.0,
    parallel: int = 2,
    seed: int = 0,
    toy: int = 0,
    package: bool = True,
    poll_s: float = POLL_S,
) -> dict:
    """Run (or resume) the recipe; returns its state (per run: minutes used, done).

    Args:
        data: data root with ``train/sparse-{fixed,mixed}-9`` and ``val/sparse-...-9``.
        out: recipe directory (runs, ``recipe.json``, packaged models).
        cpu_min: process-minutes for the four runs together (each gets a quarter).
        parallel: runs at a time (one torch thread each).
        seed: training seed of every run.
        toy: train on this many toy trajectories instead of ``data`` (tests).
        package: package ``OUT/model-{fixed,mixed}`` at the end.
        poll_s: how often the time used is booked (seconds).

    Raises:
        ValueError: on a non-positive budget or parallelism.
        RuntimeError: when a run or the packaging fails (its output is in OUT/NAME.log).
    """
    per_run = cpu_min / len(JOBS)
    if per_run < MIN_LEFT_MIN or parallel < 1:
        raise ValueError(
            f"cpu_min must be >= {4 * MIN_LEFT_MIN:g} and parallel >= 1, got {cpu_min}, {parallel}"
        )
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "recipe.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    same = {"cpu_min": cpu_min, "seed": seed, "toy": toy, "data": str(data)}
    if any(state.get(k, v) != v for k, v in same.items()):
        raise ValueError(f"{state_path}: made with another budget, seed or data; use another --out")
    state.update({**same, "parallel": parallel})
    runs = state.setdefault("runs", {})
    for job in JOBS:
        runs.setdefault(job.name, {"minutes": 0.0, "done": False})
    pending = [j for j in JOBS if not runs[j.name]["done"]]
    running: dict[str, tuple[subprocess.Popen, float, float]] = {}
    t_wall = time.monotonic()
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                left = per_run - runs[job.name]["minutes"]
                if left < MIN_LEFT_MIN:
                    runs[job.name]["done"] = True
                    continue
                cmd = _train_cmd(job, data, out, left, seed, toy)
                log.info("recipe: %s for %.1f min: %s", job.name, left, " ".join(cmd))
                with open(out / f"{job.name}.log", "a") as logf:
                    proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT)
                running[job.name] = (proc, time.monotonic(), runs[job.name]["minutes"])
            time.sleep(poll_s)
            for name, (proc, t0, before) in list(running.items()):
                runs[name]["minutes"] = round(before + (time.monotonic() - t0) / 60.0, 3)
                rc = proc.poll()
                if rc is None:
                    continue
                del running[name]
                if rc != 0:
                    _write_state(state_path, state)
                    raise RuntimeError(f"recipe: {name} failed (exit {rc}); see {out}/{name}.log")
                runs[name]["done"] = True
                log.info("recipe: %s done after %.1f min", name, runs[name]["minutes"])
            _write_state(state_path, state)
    finally:
        for proc, _, _ in running.values():  # on an error or an interrupt: stop the rest
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    if package:
        for name in (j.name for j in JOBS):
            if not (out / name / "best.json").is_file():
                raise RuntimeError(f"recipe: {name} has no checkpoint; see {out}/{name}.log")
        for joints in ("fixed", "mixed"):
            cmd = [sys.executable, "-m", "brdpn.train_cli", "package",
                   "--physics", str(out / f"physics-{joints}" / "best"),
                   "--belief", str(out / f"belief-{joints}" / "best"),
                   "--out", str(out / f"model-{joints}"), "--version", f"recipe-{joints}-s{seed}",
                   "--note", f"brdpn-train recipe --cpu-min {cpu_min:g} --seed {seed}"]  # fmt: skip
            if not toy:
                cmd += ["--val", str(data / "val" / f"sparse-{joints}-9"), "--horizon", "100"]
            with open(out / f"package-{joints}.log", "w") as logf:
                rc = subprocess.call(cmd, stdout=logf, stderr=subprocess.STDOUT)
            if rc != 0:
                raise RuntimeError(f"recipe: packaging {joints} failed; see {logf.name}")
    state["wall_min_this_call"] = round((time.monotonic() - t_wall) / 60.0, 2)
    _write_state(state_path, state)
    return state
