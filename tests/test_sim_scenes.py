"""Scene families and push paths: seeded, valid, within the arm's workspace."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from brdpn.joints import JointType
from sim import pushes, scenes
from sim.generate import GenConfig, make_paths, make_scene, scene_rng


def _no_overlap(sc: scenes.Scene, gap: float) -> bool:
    d = np.linalg.norm(sc.positions[:, None] - sc.positions[None], axis=-1)
    touch = sc.diameters[:, None] / 2 + sc.diameters[None] / 2 + gap
    return bool(np.all((d >= touch)[~np.eye(sc.n, dtype=bool)]))


@pytest.mark.parametrize("n", [6, 9, 12])
def test_sparse_scenes(n: int) -> None:
    for seed in range(5):
        sc = scenes.sparse_scene(np.random.default_rng(seed), n, "mixed")
        assert sc.n == n and len(sc.joints) == n - 3
        assert np.all((sc.diameters >= 0.08) & (sc.diameters <= 0.16))
        assert np.all(np.linalg.norm(sc.positions, axis=1) <= scenes.SPARSE_RADIUS + 1e-9)
        assert _no_overlap(sc, 0.004)
        for js in sc.joints:  # jointed objects sit next to each other
            gap = np.linalg.norm(sc.positions[js.i] - sc.positions[js.j]) - (
                sc.diameters[js.i] + sc.diameters[js.j]) / 2  # fmt: skip
            assert 0.004 < gap < 0.031
        jt, _, _ax, _ = sc.relation_arrays()
        assert np.array_equal(jt, jt.T) and jt.dtype == np.int8


def test_variants_and_seeding() -> None:
    a = scenes.sparse_scene(np.random.default_rng(3), 9, "mixed")
    b = scenes.sparse_scene(np.random.default_rng(3), 9, "mixed")
    np.testing.assert_array_equal(a.positions, b.positions)
    fixed = [scenes.sparse_scene(np.random.default_rng(s), 9, "fixed") for s in range(10)]
    assert {js.type for sc in fixed for js in sc.joints} == {JointType.FIXED}
    mixed = [scenes.sparse_scene(np.random.default_rng(s), 9, "mixed") for s in range(10)]
    assert {js.type for sc in mixed for js in sc.joints} == {
        JointType.FIXED, JointType.PRISMATIC, JointType.REVOLUTE}  # fmt: skip
    # per-scene generators are independent of each other and of the order of generation
    cfg = GenConfig(scenes=3, seed=4)
    s2 = make_scene(cfg, scene_rng(4, 2))
    make_scene(cfg, scene_rng(4, 0))
    np.testing.assert_array_equal(make_scene(cfg, scene_rng(4, 2)).positions, s2.positions)


@pytest.mark.parametrize("grid", ["2x3", "2x4", "3x3"])
def test_dense_scenes(grid: str) -> None:
    rows, cols = scenes.DENSE_GRIDS[grid]
    sc = scenes.dense_scene(np.random.default_rng(0), grid, "mixed")
    assert sc.n == rows * cols and len(sc.joints) == sc.n - 3
    assert _no_overlap(sc, 0.0)
    pitch = np.linalg.norm(sc.positions[0] - sc.positions[1])
    for js in sc.joints:  # only grid neighbours
        assert np.linalg.norm(sc.positions[js.i] - sc.positions[js.j]) < pitch * 1.1
    for a in np.linspace(0, 2 * np.pi, 8):
        path = pushes.dense_push(sc, np.random.default_rng(1), float(a))
        _check_path(sc, path)


def test_shifted_scenes() -> None:
    for s in range(10):
        sc = scenes.shifted_scene(np.random.default_rng(s))
        assert 2 <= sc.n <= 5 and 1 <= len(sc.joints) <= 3
        assert all(js.type == JointType.FIXED for js in sc.joints)
        assert 0.002 <= sc.physics.position_noise <= 0.004
        path = pushes.straight_push(sc, np.random.default_rng(s), 0.45)
        _check_path(sc, path)


def _check_path(sc: scenes.Scene, path: np.ndarray) -> None:
    assert np.all(np.linalg.norm(path, axis=1) <= scenes.WORKSPACE_RADIUS)
    gap = np.linalg.norm(sc.positions - path[0], axis=1) - sc.diameters / 2 - 0.05
    assert gap.min() > 0


def test_sparse_trajectory_chains_eight_30cm_motions_in_contact() -> None:
    cfg = GenConfig(scenes=1, seed=0)
    sc = make_scene(cfg, scene_rng(0, 0))
    paths = make_paths(cfg, sc, scene_rng(0, 0))
    assert len(paths) == 4
    angles = [a for a, _ in paths]
    np.testing.assert_allclose(np.diff(angles), np.pi / 2)
    for _, path in paths:
        assert path.shape == (9, 2)
        np.testing.assert_allclose(np.linalg.norm(np.diff(path, axis=0), axis=1), 0.30)
        _check_path(sc, path)
        reach = sc.diameters / 2 + 0.05
        hits = [pushes._swept(a, b, sc.positions, reach).any()
                for a, b in itertools.pairwise(path)]  # fmt: skip
        assert hits[0] or hits[1]  # it goes for the objects straight away


def test_bad_scene_values_are_refused() -> None:
    with pytest.raises(ValueError, match="positions"):
        scenes.Scene(np.ones(3) * 0.1, np.zeros((2, 2)))
    x = np.array([[0.0, 0], [0.2, 0], [0.4, 0]])
    loop = tuple(scenes.JointSpec(i, j, JointType.FIXED, np.zeros(2), np.zeros(2))
                 for i, j in ((0, 1), (1, 2), (2, 0)))  # fmt: skip
    with pytest.raises(ValueError, match="forest"):
        scenes.Scene(np.ones(3) * 0.1, x, loop)
    with pytest.raises(ValueError, match="n_joints"):
        scenes.sparse_scene(np.random.default_rng(0), 4, "mixed", n_joints=4)
    with pytest.raises(ValueError, match="variant"):
        scenes.sparse_scene(np.random.default_rng(0), 4, "hinges")
    with pytest.raises(ValueError, match="grid"):
        scenes.dense_scene(np.random.default_rng(0), "4x4")
    with pytest.raises(ValueError, match="family"):
        GenConfig(family="cluttered")


def test_straight_push_skips_objects_out_of_reach() -> None:
    d = np.array([0.1, 0.1])
    x = np.array([[0.9, 0.0], [0.0, 0.1]])  # object 0 far outside the workspace
    sc = scenes.Scene(d, x)
    for s in range(5):
        path = pushes.straight_push(sc, np.random.default_rng(s), 0.3)
        _check_path(sc, path)
        assert np.linalg.norm(path[0] - x[1]) < 0.16  # aimed at the reachable object
    with pytest.raises(ValueError, match="object 0"):
        pushes.straight_push(sc, np.random.default_rng(0), 0.3, target=0)
