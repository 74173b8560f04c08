"""The on-disk data-set format: one HDF5 shard per scene plus a JSON manifest.

Layout of a data set directory:

    <set>/manifest.json           format, versions, the generation config, status
    <set>/shards/scene_000042.h5  one scene and all its trajectories

The manifest's `status` is "in_progress" while a generator runs and "complete" once every
shard has been written and re-read; `load` refuses an incomplete set unless
`allow_partial=True` (then it reads the shards present). Shards are written to a
temporary file, fsync'd and renamed, so a shard either exists whole or not at all.

HDF5 was chosen over npz for named groups with attributes (one group per trajectory, the
scene and its ground truth once), per-dataset compression, partial reads (the arm's 240 Hz
joint trajectory is the bulk and can be skipped), and because any HDF5 tool can inspect it.

Shard contents (float64 unless noted; frames are FRAME_DT = 0.05 s apart):

    attrs: format="brdpn-sim-shard", format_version, generator_version, family, variant,
           grid, seed (the set's base seed; the scene's generator is derived from
           (seed, scene_id), see sim.generate), scene_id, n_objects, n_trajectories,
           physics (JSON), config (the sim.generate.GenConfig, JSON), complete (written
           last)
    scene/diameters (N,), scene/positions (N, 2)           initial state, table frame [m]
    scene/joint_type (N, N) int8 symmetric (brdpn.joints.JointType: 0 none, 1 fixed,
          2 prismatic, 3 revolute), scene/joint_pivot (N, N, 2), scene/joint_axis (N, N, 2),
          scene/joint_limits (N, N, 2)                      see sim.scenes.JointSpec
    traj_k/pos (T, N, 2)     observed object centres (the shifted family adds noise)
    traj_k/pos_true (T, N, 2) noise-free centres
    traj_k/vel (T, N, 2)     forward difference of pos [m/s], last frame repeated
    traj_k/yaw (T, N)        object headings [rad]
    traj_k/hand (T, 2)       the pusher's realised track (observed, noise as pos)
    traj_k/hand_cmd (T, 2)   the commanded tool point
    traj_k/path (M, 2)       the Cartesian push polyline given to the arm
    traj_k/arm_t (S,) float32, traj_k/arm_q (S, 6) float32   the Ruckig joint trajectory
    traj_k attrs: hand_diameter, approach [rad], ik_error_m, frames

Shapes: N objects, T frames, S control steps (240 Hz), M path points, B trajectories.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

log = logging.getLogger(__name__)

FORMAT = "brdpn-sim-dataset"
SHARD_FORMAT = "brdpn-sim-shard"
FORMAT_VERSION = 1
GENERATOR_VERSION = "1.0.0"
MANIFEST = "manifest.json"
FRAME_DT = 0.05
"""Seconds between frames (equal to sim.world.FRAME_DT; kept here so that reading a data
set needs no simulator)."""
SHARD_DIR = "shards"


class DatasetError(ValueError):
    """A malformed, truncated, incomplete or mismatched data set."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One recorded push of one scene.

    Shapes: diameters (N,), pos (T, N, 2), pos_true (T, N, 2), vel (T, N, 2) [m/s],
    yaw (T, N), hand (T, 2), hand_cmd (T, 2), path (M, 2), arm_t (S,), arm_q (S, 6),
    joint_type (N, N) int8, joint_pivot (N, N, 2), joint_axis (N, N, 2),
    joint_limits (N, N, 2).
    """

    diameters: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    hand: np.ndarray
    hand_diameter: float
    arm_t: np.ndarray
    arm_q: np.ndarray
    joint_type: np.ndarray
    joint_pivot: np.ndarray
    joint_axis: np.ndarray
    family: str
    joints: str
    seed: int
    scene_id: int
    generator_version: str
    traj_index: int = 0
    grid: str = ""
    pos_true: np.ndarray | None = None
    yaw: np.ndarray | None = None
    hand_cmd: np.ndarray | None = None
    path: np.ndarray | None = None
    joint_limits: np.ndarray | None = None
    approach: float = 0.0

    @property
    def n_objects(self) -> int:
        return len(self.diameters)

    @property
    def n_frames(self) -> int:
        return len(self.pos)


def velocities(pos: np.ndarray, dt: float = FRAME_DT) -> np.ndarray:
    """Forward-difference velocities, the last frame repeated.

    Shapes: pos (T, ..., 2) -> (T, ..., 2).
    """
    v = np.empty_like(pos)
    if len(pos) < 2:
        v[:] = 0.0
        return v
    v[:-1] = (pos[1:] - pos[:-1]) / dt
    v[-1] = v[-2]
    return v


class Dataset(Sequence[Trajectory]):
    """The trajectories of a data set, in (scene_id, trajectory) order."""

    def __init__(self, trajectories: list[Trajectory], manifest: dict[str, Any] | None,
                 complete: bool):  # fmt: skip
        self._trajs = trajectories
        self.manifest = manifest or {}
        self.complete = complete

    def __len__(self) -> int:
        return len(self._trajs)

    def __getitem__(self, k: int) -> Trajectory:  # type: ignore[override]
        return self._trajs[k]

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self._trajs)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Padded arrays of all trajectories (torch-ready: `torch.from_numpy(a[k])`).

        Padding repeats the last real frame (positions, hand) and zeros elsewhere;
        `object_mask` and `frame_mask` say what is real.

        Shapes: -> diameters (B, N) float32, pos (B, T, N, 2) float32, vel (B, T, N, 2)
        float32, hand (B, T, 2) float32, hand_diameter (B,) float32, object_mask (B, N)
        bool, frame_mask (B, T) bool, n_objects (B,) int64, n_frames (B,) int64,
        joint_type (B, N, N) int64, joint_pivot (B, N, N, 2) float32, joint_axis
        (B, N, N, 2) float32, scene_id (B,) int64, seed (B,) int64.
        """
        if not self._trajs:
            raise DatasetError("dataset: no trajectories to pack")
        B = len(self._trajs)
        N = max(t.n_objects for t in self._trajs)
        T = max(t.n_frames for t in self._trajs)
        f32 = np.float32
        out = {
            "diameters": np.zeros((B, N), f32), "pos": np.zeros((B, T, N, 2), f32),
            "vel": np.zeros((B, T, N, 2), f32), "hand": np.zeros((B, T, 2), f32),
            "hand_diameter": np.zeros(B, f32), "object_mask": np.zeros((B, N), bool),
            "frame_mask": np.zeros((B, T), bool), "n_objects": np.zeros(B, np.int64),
            "n_frames": np.zeros(B, np.int64), "joint_type": np.zeros((B, N, N), np.int64),
            "joint_pivot": np.zeros((B, N, N, 2), f32), "joint_axis": np.zeros((B, N, N, 2), f32),
            "scene_id": np.zeros(B, np.int64), "seed": np.zeros(B, np.int64),
        }  # fmt: skip
        for b, t in enumerate(self._trajs):
            n, L = t.n_objects, t.n_frames
            out["diameters"][b, :n] = t.diameters
            out["pos"][b, :L, :n] = t.pos
            out["pos"][b, L:, :n] = t.pos[-1]
            out["vel"][b, :L, :n] = t.vel
            out["hand"][b, :L] = t.hand
            out["hand"][b, L:] = t.hand[-1]
            out["hand_diameter"][b] = t.hand_diameter
            out["object_mask"][b, :n] = True
            out["frame_mask"][b, :L] = True
            out["n_objects"][b], out["n_frames"][b] = n, L
            out["joint_type"][b, :n, :n] = t.joint_type
            out["joint_pivot"][b, :n, :n] = t.joint_pivot
            out["joint_axis"][b, :n, :n] = t.joint_axis
            out["scene_id"][b], out["seed"][b] = t.scene_id, t.seed
        return out


# ---------------------------------------------------------------------------- writing
def fsync_replace(tmp: Path, final: Path) -> None:
    """fsync `tmp`, rename it onto `final`, fsync the directory."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, final)
    dfd = os.open(final.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def write_json_atomic(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    fsync_replace(tmp, path)


def shard_path(root: Path, scene_id: int) -> Path:
    return Path(root) / SHARD_DIR / f"scene_{scene_id:06d}.h5"


def write_shard(path: Path, meta: dict[str, Any], scene: dict[str, np.ndarray],
                trajs: list[dict[str, Any]]) -> None:  # fmt: skip
    """Write one scene shard atomically (tmp file, fsync, rename).

    `meta` holds the attrs, `scene` the scene arrays, each of `trajs` a dict of the
    trajectory arrays and attrs ("hand_diameter", "approach", "ik_error_m").
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        _write_shard_file(tmp, meta, scene, trajs)
        fsync_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half-written shard left behind
        raise


def _write_shard_file(tmp: Path, meta: dict[str, Any], scene: dict[str, np.ndarray],
                      trajs: list[dict[str, Any]]) -> None:  # fmt: skip
    comp = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = SHARD_FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["n_trajectories"] = len(trajs)
        for k, v in meta.items():
            f.attrs[k] = v
        g = f.create_group("scene")
        for k, v in scene.items():
            g.create_dataset(k, data=v)
        for i, tr in enumerate(trajs):
            g = f.create_group(f"traj_{i}")
            for k, v in tr.items():
                if isinstance(v, np.ndarray):
                    big = v.size > 256
                    g.create_dataset(k, data=v, **(comp if big else {}))
                else:
                    g.attrs[k] = v
        f.attrs["complete"] = True  # written last


# ---------------------------------------------------------------------------- reading
_SCENE_FIELDS = ("diameters", "positions", "joint_type", "joint_pivot", "joint_axis",
                 "joint_limits")  # fmt: skip
_TRAJ_FIELDS = ("pos", "vel", "hand", "arm_t", "arm_q")


def _fail(path: Path, msg: str) -> DatasetError:
    return DatasetError(f"{path}: {msg}")


def read_shard(path: Path, load_arm: bool = True) -> list[Trajectory]:
    """Read and schema-check one shard.

    Raises:
        DatasetError: unreadable/truncated file, wrong format or version, a missing field,
        or shapes that do not agree (the message names the field).
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise _fail(path, f"not a readable HDF5 shard (truncated or corrupt?): {e}") from None
    with f:
        a = f.attrs
        if a.get("format") != SHARD_FORMAT:
            raise _fail(path, f"format: expected {SHARD_FORMAT!r}, got {a.get('format')!r}")
        if int(a.get("format_version", -1)) != FORMAT_VERSION:
            raise _fail(path, f"format_version: expected {FORMAT_VERSION}, "
                              f"got {a.get('format_version')}")  # fmt: skip
        if not bool(a.get("complete", False)):
            raise _fail(path, "complete: the shard was not finished")
        for k in ("family", "variant", "seed", "scene_id", "generator_version"):
            if k not in a:
                raise _fail(path, f"{k}: missing attribute")
        if "scene" not in f:
            raise _fail(path, "scene: missing group")
        sc = f["scene"]
        for k in _SCENE_FIELDS:
            if k not in sc:
                raise _fail(path, f"scene/{k}: missing")
        try:
            s = {k: sc[k][()] for k in _SCENE_FIELDS}
        except (OSError, KeyError) as e:
            raise _fail(path, f"scene: unreadable data ({e})") from None
        N = len(s["diameters"])
        expect = {"positions": (N, 2), "joint_type": (N, N), "joint_pivot": (N, N, 2),
                  "joint_axis": (N, N, 2), "joint_limits": (N, N, 2)}  # fmt: skip
        for k, shp in expect.items():
            if s[k].shape != shp:
                raise _fail(path, f"scene/{k}: expected shape {shp}, got {s[k].shape}")
        if not np.array_equal(s["joint_type"], s["joint_type"].T):
            raise _fail(path, "scene/joint_type: must be symmetric")
        if s["joint_type"].min(initial=0) < 0 or s["joint_type"].max(initial=0) > 3:
            raise _fail(path, "scene/joint_type: classes must be in 0..3")
        n_traj = int(a.get("n_trajectories", -1))
        out = []
        for i in range(n_traj):
            name = f"traj_{i}"
            if name not in f:
                raise _fail(path, f"{name}: missing group (n_trajectories={n_traj})")
            g = f[name]
            fields = _TRAJ_FIELDS if load_arm else _TRAJ_FIELDS[:3]
            for k in fields:
                if k not in g:
                    raise _fail(path, f"{name}/{k}: missing")
            try:
                t = {k: g[k][()] for k in fields}
                opt = {k: g[k][()] for k in ("pos_true", "yaw", "hand_cmd", "path") if k in g}
            except (OSError, KeyError) as e:
                raise _fail(path, f"{name}: unreadable data ({e})") from None
            T = len(t["pos"])
            shapes = {"pos": (T, N, 2), "vel": (T, N, 2), "hand": (T, 2)}
            if load_arm:
                S = len(t["arm_t"])
                shapes.update(arm_t=(S,), arm_q=(S, 6))
            for k, shp in shapes.items():
                if t[k].shape != shp:
                    raise _fail(path, f"{name}/{k}: expected shape {shp}, got {t[k].shape}")
            if T < 1 or not np.all(np.isfinite(t["pos"])) or not np.all(np.isfinite(t["hand"])):
                raise _fail(path, f"{name}/pos: empty or not finite")
            out.append(
                Trajectory(
                    diameters=s["diameters"], pos=t["pos"], vel=t["vel"], hand=t["hand"],
                    hand_diameter=float(g.attrs.get("hand_diameter", 0.10)),
                    arm_t=t.get("arm_t", np.zeros(0, np.float32)),
                    arm_q=t.get("arm_q", np.zeros((0, 6), np.float32)),
                    joint_type=s["joint_type"], joint_pivot=s["joint_pivot"],
                    joint_axis=s["joint_axis"], family=str(a["family"]),
                    joints=str(a["variant"]), seed=int(a["seed"]), scene_id=int(a["scene_id"]),
                    generator_version=str(a["generator_version"]), traj_index=i,
                    grid=str(a.get("grid", "")), pos_true=opt.get("pos_true"),
                    yaw=opt.get("yaw"), hand_cmd=opt.get("hand_cmd"), path=opt.get("path"),
                    joint_limits=s["joint_limits"],
                    approach=float(g.attrs.get("approach", 0.0)),
                )
            )  # fmt: skip
        return out


def read_shard_attrs(path: Path) -> dict[str, Any]:
    """The attributes of one shard (no schema check; see `read_shard`).

    Raises:
        DatasetError: not a readable HDF5 file.
    """
    try:
        with h5py.File(path, "r") as f:
            return dict(f.attrs)
    except (OSError, ValueError) as e:
        raise _fail(Path(path), f"not a readable HDF5 shard (truncated or corrupt?): {e}") from None


def read_manifest(root: Path) -> dict[str, Any]:
    """The manifest of a data set directory.

    Raises:
        DatasetError: missing, unparsable or of another format.
    """
    mpath = Path(root) / MANIFEST
    if not mpath.exists():
        raise DatasetError(f"{root}: not a data set ({MANIFEST} missing)")
    try:
        m = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{mpath}: unreadable manifest ({e})") from None
    if m.get("format") != FORMAT:
        raise DatasetError(f"{mpath}: format: expected {FORMAT!r}, got {m.get('format')!r}")
    if int(m.get("format_version", -1)) != FORMAT_VERSION:
        raise DatasetError(f"{mpath}: format_version: expected {FORMAT_VERSION}, "
                           f"got {m.get('format_version')}")  # fmt: skip
    return m


def is_complete(path: str | os.PathLike) -> bool:
    """Whether a data set directory is marked complete (False if absent or unreadable)."""
    try:
        return read_manifest(Path(path)).get("status") == "complete"
    except DatasetError:
        return False


def load(path: str | os.PathLike, allow_partial: bool = False, load_arm: bool = True) -> Dataset:
    """Load a data set directory (or a single shard file).

    A set whose manifest is not "complete" is refused unless `allow_partial`; then the
    shards present are read. `load_arm=False` skips the 240 Hz joint trajectories.

    Raises:
        DatasetError (a ValueError): what is wrong and where.
    """
    path = Path(path)
    if path.is_file():
        return Dataset(read_shard(path, load_arm), None, complete=True)
    m = read_manifest(path)
    complete = m.get("status") == "complete"
    if not complete and not allow_partial:
        n_done = len(list((path / SHARD_DIR).glob("scene_*.h5")))
        raise DatasetError(
            f"{path}: status: the set is {m.get('status')!r} ({n_done} of "
            f"{m.get('n_scenes')} scenes written); wait for the generator, resume it, or "
            "pass allow_partial=True"
        )
    if complete:
        files = [path / SHARD_DIR / name for name in m.get("shards", [])]
        missing = [f.name for f in files if not f.exists()]
        if missing or len(files) != int(m.get("n_scenes", -1)):
            raise DatasetError(f"{path}: shards: {len(missing)} listed shards missing "
                               f"(e.g. {missing[:3]}) or count != n_scenes")  # fmt: skip
    else:
        files = sorted((path / SHARD_DIR).glob("scene_*.h5"))
    trajs: list[Trajectory] = []
    for f in files:
        trajs.extend(read_shard(f, load_arm))
    log.info("loaded %d trajectories from %d shards of %s", len(trajs), len(files), path)
    return Dataset(trajs, m, complete)
