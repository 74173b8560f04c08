"""Data-set format: generation end to end, round trip, schema errors, resumption,
determinism across worker counts."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from sim import dataset as ds
from sim.generate import GenConfig, generate

TINY = GenConfig(family="sparse", joints="mixed", objects=4, scenes=2, seed=7,
                 trajectories=2, frames=12)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sets") / "tiny"
    m = generate(TINY, out, workers=1)
    assert m["status"] == "complete"
    return out


def test_round_trip_fields_and_ground_truth(tiny_set: Path) -> None:
    data = ds.load(tiny_set)
    assert data.complete and len(data) == 4
    t = data[0]
    assert t.pos.shape == (12, 4, 2) and t.hand.shape == (12, 2) and t.vel.shape == (12, 4, 2)
    np.testing.assert_allclose(t.vel[:-1], np.diff(t.pos, axis=0) / ds.FRAME_DT)
    np.testing.assert_array_equal(t.vel[-1], t.vel[-2])
    assert t.arm_q.shape[1] == 6 and len(t.arm_t) == len(t.arm_q) > 100
    assert np.array_equal(t.joint_type, t.joint_type.T)
    assert (np.triu(t.joint_type) > 0).sum() == 1  # N - 3 joints
    assert (t.family, t.joints, t.seed, t.scene_id) == ("sparse", "mixed", 7, 0)
    assert t.generator_version == ds.GENERATOR_VERSION
    assert t.hand_diameter == pytest.approx(0.10)
    i, j = np.argwhere(np.triu(t.joint_type) > 0)[0]
    if t.joint_type[i, j] == 2:  # prismatic: unit axis, antisymmetric
        assert np.linalg.norm(t.joint_axis[i, j]) == pytest.approx(1.0)
        np.testing.assert_allclose(t.joint_axis[j, i], -t.joint_axis[i, j])
    assert data[2].scene_id == 1


def test_to_arrays_pads_and_masks(tiny_set: Path, tmp_path: Path) -> None:
    a = ds.load(tiny_set).to_arrays()
    assert a["pos"].shape == (4, 12, 4, 2) and a["pos"].dtype == np.float32
    assert a["object_mask"].all() and a["frame_mask"].all()
    # mixed sizes: a 3-object set of other length pads with the masks set
    small = GenConfig(family="sparse", joints="fixed", objects=3, scenes=1, seed=1,
                      trajectories=1, frames=8)  # fmt: skip
    generate(small, tmp_path / "small", workers=1)
    both = ds.Dataset(list(ds.load(tiny_set)) + list(ds.load(tmp_path / "small")), None, True)
    b = both.to_arrays()
    assert b["pos"].shape == (5, 12, 4, 2)
    assert b["object_mask"][4].tolist() == [True, True, True, False]
    assert b["frame_mask"][4].sum() == 8 and b["n_frames"][4] == 8
    np.testing.assert_array_equal(b["pos"][4, 8:, :3], np.repeat(b["pos"][4, 7:8, :3], 4, 0))
    assert (b["joint_type"][4, 3] == 0).all() and (b["diameters"][4, 3] == 0)


def test_partial_sets_are_refused_unless_asked(tmp_path: Path) -> None:
    out = tmp_path / "part"
    m = generate(TINY, out, workers=1, max_scenes=1)
    assert m["status"] == "in_progress"
    assert not ds.is_complete(out)
    with pytest.raises(ds.DatasetError, match=r"in_progress.*1 of 2.*allow_partial"):
        ds.load(out)
    assert len(ds.load(out, allow_partial=True)) == 2
    first = ds.shard_path(out, 0).read_bytes()
    m = generate(TINY, out, workers=1)  # resume
    assert m["status"] == "complete" and m["last_run"]["new_scenes"] == 1
    assert ds.shard_path(out, 0).read_bytes() == first  # not rewritten
    assert len(ds.load(out)) == 4
    m = generate(TINY, out, workers=1)  # nothing left to do
    assert m["status"] == "complete"


def test_resume_with_another_config_is_refused(tiny_set: Path) -> None:
    other = GenConfig(**{**TINY.to_json(), "seed": 8})
    with pytest.raises(ds.DatasetError, match="seed"):
        generate(other, tiny_set, workers=1)
    assert ds.is_complete(tiny_set)


def test_interrupted_shard_write_is_redone(tmp_path: Path) -> None:
    out = tmp_path / "crash"
    generate(TINY, out, workers=1, max_scenes=1)
    (out / ds.SHARD_DIR / "scene_000001.h5.tmp").write_bytes(b"half a shard")
    # a truncated final shard (e.g. copied badly) is detected and regenerated
    good = ds.shard_path(out, 0).read_bytes()
    ds.shard_path(out, 0).write_bytes(good[: len(good) // 2])
    m = generate(TINY, out, workers=1)
    assert m["status"] == "complete" and m["last_run"]["new_scenes"] == 2
    assert not list((out / ds.SHARD_DIR).glob("*.tmp"))
    assert len(ds.load(out)) == 4


def test_schema_errors_name_the_problem(tiny_set: Path, tmp_path: Path) -> None:
    src = ds.shard_path(tiny_set, 0)
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(src.read_bytes()[:2000])
    with pytest.raises(ds.DatasetError, match="truncated or corrupt"):
        ds.load(trunc)

    def mutate(name: str, fn) -> Path:
        dst = tmp_path / name
        dst.write_bytes(src.read_bytes())
        with h5py.File(dst, "a") as f:
            fn(f)
        return dst

    with pytest.raises(ds.DatasetError, match="traj_1/hand: missing"):
        ds.load(mutate("nohand.h5", lambda f: f["traj_1"].__delitem__("hand")))

    def bad_shape(f: h5py.File) -> None:
        del f["traj_0/pos"]
        f["traj_0"].create_dataset("pos", data=np.zeros((12, 3, 2)))

    with pytest.raises(ds.DatasetError, match=r"traj_0/pos: expected shape \(12, 4, 2\)"):
        ds.load(mutate("shape.h5", bad_shape))

    def asym(f: h5py.File) -> None:
        jt = f["scene/joint_type"][()]
        jt[0, 1], jt[1, 0] = 1, 0
        f["scene/joint_type"][...] = jt

    with pytest.raises(ds.DatasetError, match="joint_type: must be symmetric"):
        ds.load(mutate("asym.h5", asym))
    with pytest.raises(ds.DatasetError, match="format_version"):
        ds.load(mutate("ver.h5", lambda f: f.attrs.__setitem__("format_version", 99)))
    with pytest.raises(ds.DatasetError, match="not a data set"):
        ds.load(tmp_path)
    bad_manifest = tmp_path / "badman"
    bad_manifest.mkdir()
    (bad_manifest / ds.MANIFEST).write_text("{not json")
    with pytest.raises(ds.DatasetError, match="unreadable manifest"):
        ds.load(bad_manifest)


def test_output_does_not_depend_on_worker_count(tmp_path: Path, tiny_set: Path) -> None:
    generate(TINY, tmp_path / "w2", workers=2)
    a, b = ds.load(tiny_set), ds.load(tmp_path / "w2")
    assert len(a) == len(b)
    for ta, tb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ta.pos, tb.pos)
        np.testing.assert_array_equal(ta.hand, tb.hand)
        np.testing.assert_array_equal(ta.arm_q, tb.arm_q)
        np.testing.assert_array_equal(ta.joint_type, tb.joint_type)
    man = json.loads((tmp_path / "w2" / ds.MANIFEST).read_text())
    assert man["config"] == TINY.to_json() and len(man["shards"]) == 2


def test_chained_pushes_continue_from_the_last_layout(tmp_path: Path) -> None:
    cfg = GenConfig(family="dense", grid="2x3", joints="mixed", scenes=1, seed=3,
                    trajectories=3, frames=40, chain=True)  # fmt: skip
    generate(cfg, tmp_path / "chain", workers=1)
    trajs = sorted(ds.load(tmp_path / "chain"), key=lambda t: t.traj_index)
    assert [t.traj_index for t in trajs] == [0, 1, 2]
    moved = [float(np.abs(t.pos[-1] - t.pos[0]).max()) for t in trajs]
    assert max(moved) > 0.02  # the pushes move objects
    for prev, nxt in itertools.pairwise(trajs):
        # no reset: a push starts where the objects came to rest after the last one
        # (settling may move them a little beyond the last recorded frame)
        assert np.abs(nxt.pos[0] - prev.pos[-1]).max() < 0.01
        assert np.abs(nxt.pos[1] - nxt.pos[0]).max() < 1e-3  # at rest at the start
    # without chain every trajectory starts from the generated layout
    flat = GenConfig(**{**cfg.to_json(), "chain": False})
    generate(flat, tmp_path / "flat", workers=1)
    starts = [t.pos[0] for t in ds.load(tmp_path / "flat")]
    assert all(np.allclose(s, starts[0], atol=1e-4) for s in starts)
    assert not np.allclose(trajs[1].pos[0], trajs[0].pos[0], atol=1e-3)


def test_chained_sets_do_not_depend_on_worker_count(tmp_path: Path) -> None:
    cfg = GenConfig(family="dense", grid="2x3", joints="fixed", scenes=2, seed=4,
                    trajectories=2, frames=20, chain=True)  # fmt: skip
    for w in (1, 2):
        generate(cfg, tmp_path / f"w{w}", workers=w)
    a, b = ds.load(tmp_path / "w1"), ds.load(tmp_path / "w2")
    assert len(a) == len(b) == 4
    for ta, tb in zip(sorted(a, key=_key), sorted(b, key=_key), strict=True):
        np.testing.assert_array_equal(ta.pos, tb.pos)


def _key(t: ds.Trajectory) -> tuple[int, int]:
    return t.scene_id, t.traj_index


def test_sets_made_before_a_config_key_existed_still_resume(tmp_path: Path) -> None:
    out = tmp_path / "old"
    generate(TINY, out, workers=1, max_scenes=1)
    m = json.loads((out / ds.MANIFEST).read_text())
    m["config"].pop("chain")  # as written by a generator without the chain option
    ds.write_json_atomic(out / ds.MANIFEST, m)
    with pytest.raises(ds.DatasetError, match="made with chain=False"):
        generate(GenConfig(**{**TINY.to_json(), "chain": True}), out, workers=1)
    m = generate(TINY, out, workers=1)  # the missing key is read as its default
    assert m["status"] == "complete" and m["last_run"]["new_scenes"] == 1


def test_two_runs_never_write_one_folder(tmp_path: Path) -> None:
    """While one run holds the folder (its flock), another is refused and changes nothing."""
    import fcntl
    import os

    out = tmp_path / "set"
    out.mkdir()
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running generate holds it
        with pytest.raises(ds.DatasetError, match="another brdpn-sim generate"):
            generate(TINY, out, workers=1)
        assert not (out / ds.MANIFEST).exists()
    finally:
        os.close(fd)
    assert generate(TINY, out, workers=1)["status"] == "complete"


def test_a_shard_of_another_set_is_not_kept(tiny_set: Path, tmp_path: Path) -> None:
    """A shard copied in from another set (seed 7 into a seed-8 folder without manifest)
    is regenerated, not kept; a smaller set's shard of the same recipe is kept."""
    out = tmp_path / "other"
    (out / ds.SHARD_DIR).mkdir(parents=True)
    src = ds.shard_path(tiny_set, 0)
    (out / ds.SHARD_DIR / src.name).write_bytes(src.read_bytes())
    m = generate(GenConfig(**{**TINY.to_json(), "seed": 8}), out, workers=1)
    assert m["status"] == "complete" and m["last_run"]["new_scenes"] == 2
    assert {t.seed for t in ds.load(out)} == {8}
    # scene 1 in the place of scene 0, and another trajectory count, are not kept either
    out1 = tmp_path / "swapped"
    (out1 / ds.SHARD_DIR).mkdir(parents=True)
    ds.shard_path(out1, 0).write_bytes(ds.shard_path(tiny_set, 1).read_bytes())
    ds.shard_path(out1, 1).write_bytes(ds.shard_path(tiny_set, 1).read_bytes())
    m = generate(TINY, out1, workers=1)
    assert m["last_run"]["new_scenes"] == 1
    assert [t.scene_id for t in ds.load(out1)] == [0, 0, 1, 1]
    three = GenConfig(**{**TINY.to_json(), "trajectories": 3, "scenes": 1})
    out3 = tmp_path / "three"
    (out3 / ds.SHARD_DIR).mkdir(parents=True)
    ds.shard_path(out3, 0).write_bytes(src.read_bytes())
    assert generate(three, out3, workers=1, max_scenes=0)["status"] == "in_progress"
    # the same recipe with more scenes (the hard-link recipe of DATA.md) keeps the shards
    big = GenConfig(**{**TINY.to_json(), "scenes": 3})
    out4 = tmp_path / "bigger"
    (out4 / ds.SHARD_DIR).mkdir(parents=True)
    for k in (0, 1):
        ds.shard_path(out4, k).write_bytes(ds.shard_path(tiny_set, k).read_bytes())
    m = generate(big, out4, workers=1)
    assert m["status"] == "complete" and m["last_run"]["new_scenes"] == 1
    assert ds.shard_path(out4, 0).read_bytes() == src.read_bytes()


def test_seeds_beyond_int64_are_refused_up_front() -> None:
    GenConfig(seed=2**63 - 1)
    for seed in (2**63, 2**64):
        with pytest.raises(ValueError, match=r"seed: must be in \[0, 2\*\*63\)"):
            GenConfig(seed=seed)


def test_a_failed_shard_write_leaves_no_tmp_file(tmp_path: Path) -> None:
    path = tmp_path / "shards" / "scene_000000.h5"
    with pytest.raises(TypeError):  # h5py cannot store an int above 2**64 - 1
        ds.write_shard(path, {"seed": 2**64}, {"diameters": np.ones(2)}, [])
    assert not path.exists() and not list(path.parent.iterdir())


def test_bad_generate_calls_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    for w in (0, -3):
        with pytest.raises(ValueError, match="workers: must be >= 1"):
            generate(TINY, tmp_path / "w", workers=w)
    assert not (tmp_path / "w").exists()
    (tmp_path / "afile").write_text("")
    with pytest.raises(ds.DatasetError, match="not a directory"):
        generate(TINY, tmp_path / "afile", workers=1)
    with pytest.raises(ValueError, match="joints_per_scene: must be >= 0, or -1"):
        GenConfig(**{**TINY.to_json(), "joints_per_scene": -7})
    with pytest.raises(ValueError, match="joints_per_scene: at most 5 on a 2x3 grid"):
        GenConfig(family="dense", grid="2x3", joints_per_scene=6)
    GenConfig(family="dense", grid="2x3", joints_per_scene=5)
