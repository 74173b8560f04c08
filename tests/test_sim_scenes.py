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


def test_non_finite_and_overlapping_scenes_are_refused() -> None:
    d = np.array([0.12, 0.10])
    with pytest.raises(ValueError, match="positions: must be finite"):
        scenes.Scene(d, [[np.nan, 0.0], [0.3, 0.0]])
    with pytest.raises(ValueError, match="diameters"):
        scenes.Scene([np.inf, 0.1], [[0.0, 0.0], [0.3, 0.0]])
    with pytest.raises(ValueError, match=r"positions: objects 0 and 1 overlap by 11\.0 cm"):
        scenes.Scene(d, [[0.0, 0.0], [0.0, 0.0]])
    # contacts as the simulator leaves them (a few mm deep) are accepted
    scenes.Scene(d, [[0.0, 0.0], [0.11 - scenes.OVERLAP_TOL + 1e-4, 0.0]])
    with pytest.raises(ValueError, match="overlap"):
        scenes.Scene(d, [[0.0, 0.0], [0.11 - scenes.OVERLAP_TOL - 1e-4, 0.0]])
    # joined objects are not checked: the joint fixes how they sit
    fixed = scenes.JointSpec(0, 1, JointType.FIXED, np.zeros(2), np.zeros(2))
    scenes.Scene(d, [[0.0, 0.0], [0.05, 0.0]], (fixed,))


def test_generated_scenes_keep_their_objects_apart() -> None:
    """Every family's scenes pass Scene's overlap check with room to spare (measured: no
    pair of objects closer than 5 mm surface to surface)."""
    for s in range(30):
        rng = np.random.default_rng(s)
        for sc in (scenes.sparse_scene(rng, 12, "mixed"), scenes.dense_scene(rng, "2x4"),
                   scenes.shifted_scene(rng)):  # fmt: skip
            assert _no_overlap(sc, 0.005 - 1e-9)


def test_bad_joint_specs_are_refused() -> None:
    P = JointType.PRISMATIC
    with pytest.raises(ValueError, match="axis: must be finite"):
        scenes.JointSpec(0, 1, P, [0.06, 0], [np.nan, 0], [-0.015, 0.06])
    with pytest.raises(ValueError, match="pivot: must be finite"):
        scenes.JointSpec(0, 1, JointType.REVOLUTE, [np.nan, 0], [0, 0], [-3, 3])
    with pytest.raises(ValueError, match="axis: a prismatic joint needs a unit axis"):
        scenes.JointSpec(0, 1, P, [0.06, 0], [0, 0], [-0.015, 0.06])
    with pytest.raises(ValueError, match="limits: lower above upper"):
        scenes.JointSpec(0, 1, P, [0.06, 0], [1, 0], [0.05, -0.05])
    with pytest.raises(ValueError, match="limits: must be finite"):
        scenes.JointSpec(0, 1, JointType.REVOLUTE, [0.06, 0], [0, 0], [-np.inf, 1])
    scenes.JointSpec(0, 1, P, [0.06, 0], [0.6, 0.8], [-0.015, 0.06])  # a valid one


def test_bad_family_arguments_are_refused() -> None:
    rng = np.random.default_rng(0)
    for n_joints in (-1, -4, 6):
        with pytest.raises(ValueError, match=r"n_joints: must be in \[0, 5\]"):
            scenes.dense_scene(rng, "2x3", "mixed", n_joints=n_joints)
    assert len(scenes.dense_scene(rng, "2x3", "mixed", n_joints=5).joints) == 5
    s5 = scenes.sparse_scene(np.random.default_rng(1), 5)
    for target in (7, 5, -1):
        with pytest.raises(ValueError, match=r"target: must be an object index in \[0, 4\]"):
            pushes.straight_push(s5, rng, 0.2, target=target)
    for length in (-0.3, 0.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="length: must be positive and finite"):
            pushes.straight_push(s5, rng, length)
        with pytest.raises(ValueError, match="length: must be positive and finite"):
            pushes.dense_push(s5, rng, 0.0, length=length)
    with pytest.raises(ValueError, match="approach: must be finite"):
        pushes.sparse_trajectory(s5, rng, np.nan)
    with pytest.raises(ValueError, match="approach: must be finite"):
        pushes.dense_push(s5, rng, np.inf)


def test_straight_push_from_a_simulated_state() -> None:
    """`positions` replaces the scene's layout (same draws, same path), and may hold
    contacts deeper than a Scene accepts, as a state read back from the simulator can."""
    sc = scenes.sparse_scene(np.random.default_rng(2), 5)
    a = pushes.straight_push(sc, np.random.default_rng(9), 0.2)
    b = pushes.straight_push(sc, np.random.default_rng(9), 0.2, positions=sc.positions.copy())
    np.testing.assert_array_equal(a, b)
    x = sc.positions.copy()
    x[1] = x[0] + [(sc.diameters[0] + sc.diameters[1]) / 2 - 0.015, 0.0]  # 1.5 cm deep
    path = pushes.straight_push(sc, np.random.default_rng(9), 0.2, positions=x)
    assert path.shape == (2, 2) and np.all(np.isfinite(path))
    assert np.all(np.linalg.norm(x - path[0], axis=1) - sc.diameters / 2 > pushes.PUSHER_R)
    with pytest.raises(ValueError, match="positions: expected finite values of shape"):
        pushes.straight_push(sc, np.random.default_rng(9), 0.2, positions=x[:3])
