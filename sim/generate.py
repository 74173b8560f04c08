"""Data-set generation: seeded scenes, pushes executed by the arm, resumable, parallel.

Every scene is a pure function of (base seed, scene index): its generator is
`np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(scene_id,)))` and the
world is rebuilt before each trajectory, so the output does not depend on the number of
workers or on interruptions (with `GenConfig.chain` the world is reset once per scene and
its pushes follow each other). A run writes the manifest ("in_progress") first, then one
shard per scene atomically; re-running the same command skips the shards present that
belong to the set (`_shard_ok`; never duplicates them) and marks the manifest "complete"
after re-reading every shard.

Shapes: N objects, T frames.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim import dataset as ds
from sim import pushes, scenes
from sim.world import World, WorldConfig

log = logging.getLogger(__name__)

SEED_LIMIT: int = 2**63
"""Seeds are below this: a shard stores its seed as an HDF5 integer and
`Dataset.to_arrays` packs it as int64."""
DEFAULTS = {  # family -> (trajectories per scene, frames per trajectory)
    "sparse": (4, 240),
    "dense": (4, 50),
    "shifted": (1, 0),  # 0: the whole push (30-60 cm, about 35-75 frames)
}


@dataclass(frozen=True)
class GenConfig:
    """What to generate. `objects` is the object count (sparse; shifted: 0 = 2-5 at
    random), `grid` the dense layout ("2x3", "2x4", "3x3"); `joints_per_scene` -1 means
    N - 3 (shifted: 1-3). `trajectories` and `frames` 0 mean the family's default.

    `chain`: a scene's trajectories are one session of pushes without a reset. The first
    is the family's push from the generated layout; each later one is a straight
    object-aimed push (`pushes.straight_push`, `CHAIN_LENGTHS`) from where the previous
    push left the objects, after they came to rest (`World.settle`), so later trajectories
    start from broken-up layouts at rest, as a robot's second, third... pushes do. Push 0
    is drawn from a one-trajectory configuration, so it is not the unchained set's
    push 0 for the same seed (dense: the same bearing, another lateral offset)."""

    family: str = "sparse"
    joints: str = "mixed"
    objects: int = 9
    grid: str = ""
    scenes: int = 10
    seed: int = 0
    trajectories: int = 0
    frames: int = 0
    joints_per_scene: int = -1
    solver_iterations: int = 10
    speed: float = 0.2
    chain: bool = False

    def __post_init__(self) -> None:
        if self.family not in scenes.FAMILIES:
            raise ValueError(f"family: expected one of {scenes.FAMILIES}, got {self.family!r}")
        if self.joints not in scenes.JOINT_VARIANTS:
            raise ValueError(
                f"joints: expected one of {scenes.JOINT_VARIANTS}, got {self.joints!r}"
            )
        if self.family == "dense" and self.grid not in scenes.DENSE_GRIDS:
            raise ValueError(
                f"grid: dense needs one of {tuple(scenes.DENSE_GRIDS)}, got {self.grid!r}"
            )
        if self.family == "shifted" and self.joints != "fixed":
            raise ValueError("joints: the shifted family has fixed joints only")
        if self.family == "sparse" and self.objects < 1:
            raise ValueError(f"objects: must be >= 1, got {self.objects}")
        if self.scenes < 1:
            raise ValueError(f"scenes: must be >= 1, got {self.scenes}")
        if self.trajectories < 0 or self.frames < 0:
            raise ValueError("trajectories, frames: must be >= 0")
        if not 0 <= self.seed < SEED_LIMIT:
            raise ValueError(f"seed: must be in [0, 2**63), got {self.seed}")
        if self.solver_iterations < 1:
            raise ValueError(f"solver_iterations: must be >= 1, got {self.solver_iterations}")
        if not (math.isfinite(self.speed) and 0.0 < self.speed <= 2.0):
            raise ValueError(f"speed: must be in (0, 2] m/s, got {self.speed}")
        if self.joints_per_scene < -1:
            raise ValueError(
                f"joints_per_scene: must be >= 0, or -1 for N - 3, got {self.joints_per_scene}"
            )
        if self.family == "sparse" and self.joints_per_scene > self.objects - 1:
            raise ValueError(
                f"joints_per_scene: at most objects - 1 = {self.objects - 1} (a forest), "
                f"got {self.joints_per_scene}"
            )
        if self.family == "dense":
            n = math.prod(scenes.DENSE_GRIDS[self.grid])
            if self.joints_per_scene > n - 1:
                raise ValueError(
                    f"joints_per_scene: at most {n - 1} on a {self.grid} grid (a forest), "
                    f"got {self.joints_per_scene}"
                )

    @property
    def n_trajectories(self) -> int:
        return self.trajectories or DEFAULTS[self.family][0]

    @property
    def n_frames(self) -> int:
        return self.frames or DEFAULTS[self.family][1]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def scene_rng(seed: int, scene_id: int) -> np.random.Generator:
    """The generator of one scene, independent of every other scene."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(scene_id,)))


def make_scene(cfg: GenConfig, rng: np.random.Generator) -> scenes.Scene:
    nj = None if cfg.joints_per_scene < 0 else cfg.joints_per_scene
    if cfg.family == "sparse":
        return scenes.sparse_scene(rng, cfg.objects, cfg.joints, nj)
    if cfg.family == "dense":
        return scenes.dense_scene(rng, cfg.grid, cfg.joints, nj)
    return scenes.shifted_scene(rng, cfg.objects if 2 <= cfg.objects <= 5 else None)


def make_paths(cfg: GenConfig, scene: scenes.Scene, rng: np.random.Generator) -> list[tuple]:
    """(approach bearing, path) per trajectory."""
    K = cfg.n_trajectories
    if cfg.family == "sparse":
        a0 = rng.uniform(0, 2 * np.pi)
        angles = [a0 + k * 2 * np.pi / K for k in range(K)]
        return [(a, pushes.sparse_trajectory(scene, rng, a)) for a in angles]
    if cfg.family == "dense":
        angles = rng.uniform(0, 2 * np.pi, size=K)
        return [(float(a), pushes.dense_push(scene, rng, float(a))) for a in angles]
    out = []
    for _ in range(K):
        path = pushes.straight_push(scene, rng, float(rng.uniform(0.30, 0.60)))
        d = path[0] - path[-1]
        out.append((float(np.arctan2(d[1], d[0])), path))
    return out


CHAIN_LENGTHS: tuple[float, float] = (0.10, 0.30)
"""Push lengths (m) of a chained scene's later pushes, drawn uniformly (a part of the
planner's 4-30 cm range; a push that would leave the workspace is shortened)."""
SETTLE_MAX_S: float = 2.0
"""At most this long (simulated s) to wait for objects to come to rest between pushes."""


def _first_push(cfg: GenConfig, scene: scenes.Scene, rng: np.random.Generator) -> tuple:
    """(bearing, path) of a chained scene's first push: the family's push, drawn as for a
    one-trajectory configuration."""
    return make_paths(dataclasses.replace(cfg, trajectories=1), scene, rng)[0]


def _chained_push(
    cfg: GenConfig, scene: scenes.Scene, world: World, rng: np.random.Generator
) -> tuple[float, np.ndarray]:
    """(bearing, path) of a chained scene's next push, aimed at the objects where they are.

    If no object can be pushed from inside the workspace any more, the world is reset to
    the generated layout and the family's push is drawn again (the chain starts over).

    Shapes: path (2, 2).
    """
    now = world.object_states()[0][:, :2]  # (N, 2); contacts may interpenetrate a little
    try:
        path = pushes.straight_push(scene, rng, float(rng.uniform(*CHAIN_LENGTHS)),
                                    positions=now)  # fmt: skip
    except ValueError:
        log.info("no pushable object left in the workspace: the chain starts over")
        world.reset(scene)
        return _first_push(cfg, scene, rng)
    d = path[0] - path[-1]
    return float(np.arctan2(d[1], d[0])), path


def generate_scene(
    cfg: GenConfig, scene_id: int, world: World
) -> tuple[dict[str, Any], dict[str, np.ndarray], list[dict[str, Any]]]:
    """Simulate one scene: shard attrs, scene arrays, trajectory dicts (see sim.dataset)."""
    rng = scene_rng(cfg.seed, scene_id)
    scene = make_scene(cfg, rng)
    paths = [_first_push(cfg, scene, rng)] if cfg.chain else make_paths(cfg, scene, rng)
    noise_rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(scene_id, 1)))
    sigma = scene.physics.position_noise
    trajs = []
    if cfg.chain:
        world.reset(scene)
    for k in range(cfg.n_trajectories):
        if not cfg.chain:
            world.reset(scene)
        elif k > 0 and world.settle(SETTLE_MAX_S) >= SETTLE_MAX_S:
            # the last push may have been cut at n_frames with objects moving
            log.warning("scene %d push %d: objects still moving after %.1f s", scene_id, k,
                        SETTLE_MAX_S)  # fmt: skip
        approach, path = paths[k] if k < len(paths) else _chained_push(cfg, scene, world, rng)
        rec = world.execute_push(path, cfg.speed, frames=cfg.n_frames or None)
        pos_obs, hand_obs = rec.pos, rec.hand
        if sigma > 0:
            pos_obs = rec.pos + noise_rng.normal(0, sigma, size=rec.pos.shape)
            hand_obs = rec.hand + noise_rng.normal(0, sigma, size=rec.hand.shape)
        trajs.append({
            "pos": pos_obs, "pos_true": rec.pos, "vel": ds.velocities(pos_obs),
            "yaw": rec.yaw, "hand": hand_obs, "hand_cmd": rec.hand_cmd, "path": path,
            "arm_t": rec.arm_t.astype(np.float32), "arm_q": rec.arm_q.astype(np.float32),
            "hand_diameter": rec.hand_diameter, "approach": float(approach),
            "ik_error_m": float(rec.ik_error_m), "frames": len(rec.t),
        })  # fmt: skip
    jt, piv, ax, lim = scene.relation_arrays()
    phys = dataclasses.asdict(scene.physics)
    phys = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in phys.items()}
    meta = {
        "generator_version": ds.GENERATOR_VERSION, "family": cfg.family,
        "variant": scene.variant, "grid": scene.grid, "seed": cfg.seed,
        "scene_id": scene_id, "n_objects": scene.n, "physics": json.dumps(phys),
        "config": json.dumps(cfg.to_json(), sort_keys=True),
    }  # fmt: skip
    arrays = {"diameters": scene.diameters, "positions": scene.positions, "joint_type": jt,
              "joint_pivot": piv, "joint_axis": ax, "joint_limits": lim}  # fmt: skip
    return meta, arrays, trajs


# ---------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}


def _init_worker(cfg: GenConfig, out: str) -> None:
    _WORKER["cfg"] = cfg
    _WORKER["out"] = Path(out)
    _WORKER["world"] = World(WorldConfig(solver_iterations=cfg.solver_iterations))


def _work(scene_id: int) -> tuple[int, int, float, float]:
    """Generate and write one scene: (scene_id, trajectories, wall s, CPU s)."""
    t0, c0 = time.perf_counter(), time.process_time()
    meta, arrays, trajs = generate_scene(_WORKER["cfg"], scene_id, _WORKER["world"])
    ds.write_shard(ds.shard_path(_WORKER["out"], scene_id), meta, arrays, trajs)
    return scene_id, len(trajs), time.perf_counter() - t0, time.process_time() - c0


def _shard_ok(path: Path, cfg: GenConfig, scene_id: int) -> bool:
    """Whether `path` is a whole, schema-valid shard of scene `scene_id` of `cfg`'s set.

    The shard's config (read as the manifest's is: a key it lacks was added later and
    has its default), seed, scene id and trajectory count must be `cfg`'s; its scene count
    may differ, so a smaller set's shards of the same recipe are kept. Anything else is
    logged and the scene regenerated (a hard-linked foreign shard is replaced, not
    written through).
    """
    if not path.exists():
        return False
    try:
        n_traj = len(ds.read_shard(path, load_arm=False))
        attrs = ds.read_shard_attrs(path)
    except ds.DatasetError as e:
        log.warning("regenerating %s: %s", path.name, e)
        return False
    why = _shard_mismatch(attrs, n_traj, cfg, scene_id)
    if why:
        log.warning("regenerating %s: not a shard of this set: %s", path.name, why)
        return False
    return True


def _shard_mismatch(attrs: dict[str, Any], n_traj: int, cfg: GenConfig, scene_id: int) -> str:
    """Why a shard with these attrs and `n_traj` trajectories is not scene `scene_id` of
    `cfg`'s set ("" when it is)."""
    try:
        made = json.loads(attrs["config"])
    except (KeyError, TypeError, ValueError):
        return "config: missing or unreadable attribute"
    if not isinstance(made, dict):
        return "config: not a JSON object"
    fields = {f.name: f.default for f in dataclasses.fields(GenConfig)}
    for k, v in cfg.to_json().items():
        was = made.get(k, fields[k])
        if k != "scenes" and was != v:
            return f"{k}: made with {k}={was!r}, this run asks for {v!r}"
    if int(attrs["seed"]) != cfg.seed:
        return f"seed: the shard's is {int(attrs['seed'])}, this run's {cfg.seed}"
    if int(attrs["scene_id"]) != scene_id:
        return f"scene_id: the shard holds scene {int(attrs['scene_id'])}, not {scene_id}"
    if n_traj != cfg.n_trajectories:
        return f"n_trajectories: the shard has {n_traj}, this run makes {cfg.n_trajectories}"
    return ""


def _check_manifest(out: Path, cfg: GenConfig) -> dict[str, Any] | None:
    if not (out / ds.MANIFEST).exists():
        return None
    m = ds.read_manifest(out)
    old = m.get("config", {})
    fields = {f.name: f.default for f in dataclasses.fields(GenConfig)}
    # a key the set's manifest lacks was added later: the set was made with its default
    diff = [k for k, v in cfg.to_json().items() if old.get(k, fields[k]) != v]
    if diff and not any((out / ds.SHARD_DIR).glob("*.h5")):
        # nothing generated under the old config (it failed at its first scene): start over
        log.info("%s: replacing the manifest of a run that wrote no scene", out)
        return None
    if diff:
        k = diff[0]
        was = old.get(k, fields[k])
        raise ds.DatasetError(
            f"{out}: {k}: the existing set was made with {k}={was!r}, this run asks for "
            f"{getattr(cfg, k)!r}; use another --out (nothing was changed)"
        )
    return m


def generate(
    cfg: GenConfig,
    out: str | Path,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    max_scenes: int | None = None,
) -> dict[str, Any]:
    """Generate (or resume) a data set; returns the manifest.

    `max_scenes` stops after that many new scenes (for tests of resumption); the set then
    stays "in_progress". `progress(done, total)` is called after each scene.

    Raises:
        DatasetError: the directory holds a set made with another config, `out` is not
        a directory, or another run is writing it.
        ValueError: `workers` below 1.
        OSError: `out` cannot be created.
    """
    if workers < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ds.DatasetError(f"{out}: out: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out):
        return _generate(cfg, out, workers, progress, max_scenes)


@contextlib.contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    """An exclusive flock on ``out/.lock`` while a run writes the set, so two runs never
    write one folder at once.

    The lock is released when the run exits, and on kill -9 when the last process holding
    the lock's file descriptor ends: pool workers inherit it, so after kill -9 of a run
    with workers >= 2 the orphaned workers hold it until each has finished (and written)
    the scene it was on, and a resume started at once is refused until then.

    Raises:
        DatasetError: another run holds it.
    """
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ds.DatasetError(
                f"{out}: another brdpn-sim generate is writing this folder (nothing was "
                "changed); wait for it or use another --out"
            ) from None
        yield
    finally:
        os.close(fd)


def _generate(
    cfg: GenConfig,
    out: Path,
    workers: int,
    progress: Callable[[int, int], None] | None,
    max_scenes: int | None,
) -> dict[str, Any]:
    m = _check_manifest(out, cfg)
    if m is not None and m.get("status") == "complete":
        log.info("%s is already complete (%d trajectories)", out, m.get("n_trajectories", 0))
        return m
    (out / ds.SHARD_DIR).mkdir(parents=True, exist_ok=True)
    for tmp in (out / ds.SHARD_DIR).glob("*.tmp"):
        tmp.unlink()  # a shard interrupted mid-write
    t_start = time.time()
    manifest = {
        "format": ds.FORMAT, "format_version": ds.FORMAT_VERSION,
        "generator_version": ds.GENERATOR_VERSION, "status": "in_progress",
        "config": cfg.to_json(), "n_scenes": cfg.scenes,
        "trajectories_per_scene": cfg.n_trajectories, "frames": cfg.n_frames,
        "created": (m or {}).get("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())),
    }  # fmt: skip
    ds.write_json_atomic(out / ds.MANIFEST, manifest)
    missing = [i for i in range(cfg.scenes) if not _shard_ok(ds.shard_path(out, i), cfg, i)]
    todo = missing if max_scenes is None else missing[:max_scenes]
    total = cfg.scenes
    done = total - len(missing)
    if progress:
        progress(done, total)
    log.info("%s: %d scenes to generate, %d present, %d workers", out, len(todo),
             total - len(todo), workers)  # fmt: skip
    n_traj_new = 0
    t_sim = t_cpu = 0.0

    def consume(results: Iterable[tuple[int, int, float, float]]) -> None:
        # one tally for the serial and the pooled path: trajectories, worker wall/CPU s
        nonlocal n_traj_new, t_sim, t_cpu, done
        for _, k, dt, dc in results:
            n_traj_new, t_sim, t_cpu, done = n_traj_new + k, t_sim + dt, t_cpu + dc, done + 1
            if progress:
                progress(done, total)

    if todo:
        if workers <= 1:
            _init_worker(cfg, str(out))
            try:
                consume(map(_work, todo))
            finally:
                _WORKER["world"].close()
        else:
            ctx = mp.get_context("fork")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(cfg, str(out))) as pool:
                consume(pool.imap_unordered(_work, todo, chunksize=1))
    manifest["last_run"] = {"new_scenes": len(todo), "new_trajectories": n_traj_new,
                            "wall_s": round(time.time() - t_start, 2),
                            "worker_s": round(t_sim, 2), "worker_cpu_s": round(t_cpu, 2),
                            "workers": workers}  # fmt: skip
    present = [i for i in range(cfg.scenes) if ds.shard_path(out, i).exists()]
    if len(present) == cfg.scenes and all(_shard_ok(ds.shard_path(out, i), cfg, i)
                                          for i in present):  # fmt: skip
        manifest["status"] = "complete"
        manifest["shards"] = [ds.shard_path(out, i).name for i in present]
        manifest["n_trajectories"] = cfg.scenes * cfg.n_trajectories
        manifest["completed"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    ds.write_json_atomic(out / ds.MANIFEST, manifest)
    return manifest
