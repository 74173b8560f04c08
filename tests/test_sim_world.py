"""The PyBullet world with the UR10 pusher: determinism, joints, contacts, tracking."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from brdpn.joints import JointType
from planner import timing, ur10
from sim import pushes, scenes
from sim.world import FRAME_DT, World, WorldConfig

JOINT_TOL = 0.004  # "holds to within a few millimetres"


@pytest.fixture(scope="module")
def world() -> World:
    w = World(WorldConfig())
    yield w
    w.close()


def _pair_scene(kind: JointType) -> scenes.Scene:
    d = np.array([0.12, 0.10])
    x = np.array([[0.0, 0.0], [0.125, 0.0]])  # 1.5 cm gap
    js = scenes.make_joint(np.random.default_rng(0), kind, 0, 1, x[0], x[1], 0.06, 0.05)
    return scenes.Scene(d, x, (js,))


def _rot(yaw: float) -> np.ndarray:
    return np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])


def _local(rec, scene, k: int, body: int, point: np.ndarray) -> np.ndarray:
    """`point` (table frame at t=0) expressed in object `body`'s frame, carried to frame k."""
    p0 = _rot(-rec.yaw[0, body]) @ (point - rec.pos[0, body])
    return rec.pos[k, body] + _rot(rec.yaw[k, body]) @ p0


def test_same_scene_and_push_replay_exactly(world: World) -> None:
    sc = scenes.sparse_scene(np.random.default_rng(5), 5, "mixed")
    path = pushes.straight_push(sc, np.random.default_rng(1), 0.25)
    runs = []
    for _ in range(2):
        world.reset(sc)
        runs.append(world.execute_push(path))
    np.testing.assert_array_equal(runs[0].pos, runs[1].pos)
    np.testing.assert_array_equal(runs[0].hand, runs[1].hand)
    assert np.abs(runs[0].pos[-1] - runs[0].pos[0]).max() > 0.01  # something was pushed


def test_fixed_joint_holds(world: World) -> None:
    sc = _pair_scene(JointType.FIXED)
    world.reset(sc)
    # off-centre push on object 1, perpendicular to the pair: the pair turns as one
    rec = world.execute_push(np.array([[0.14, -0.2], [0.14, 0.15]]))
    dist = np.linalg.norm(rec.pos[:, 1] - rec.pos[:, 0], axis=1)
    assert np.abs(dist - dist[0]).max() < JOINT_TOL
    rel_yaw = np.unwrap(rec.yaw[:, 1] - rec.yaw[:, 0])
    assert np.abs(rel_yaw - rel_yaw[0]).max() < 0.02
    assert np.abs(np.unwrap(rec.yaw[:, 0]) - rec.yaw[0, 0]).max() > 0.1  # it did turn


def test_revolute_joint_holds_and_turns(world: World) -> None:
    sc = _pair_scene(JointType.REVOLUTE)
    pivot = sc.joints[0].pivot
    world.reset(sc)
    rec = world.execute_push(np.array([[0.15, -0.2], [0.15, 0.12]]))
    gaps = [np.linalg.norm(_local(rec, sc, k, 0, pivot) - _local(rec, sc, k, 1, pivot))
            for k in range(len(rec.t))]  # fmt: skip
    assert max(gaps) < JOINT_TOL
    rel_yaw = np.unwrap(rec.yaw[:, 1] - rec.yaw[:, 0])
    assert np.abs(rel_yaw - rel_yaw[0]).max() > 0.1  # the hinge moved


def test_prismatic_joint_holds_its_line_and_limits(world: World) -> None:
    sc = _pair_scene(JointType.PRISMATIC)
    js = sc.joints[0]
    world.reset(sc)
    # hit object 0 obliquely, pushing it partly away from object 1: the pair slides apart
    d = np.array([np.cos(np.deg2rad(70)), np.sin(np.deg2rad(70))])
    start = sc.positions[0] + d * 0.13
    rec = world.execute_push(np.stack([start, start - 0.3 * d]))
    ext, off = [], []
    for k in range(len(rec.t)):
        axis = _rot(rec.yaw[k, 0] - rec.yaw[0, 0]) @ js.axis
        rel = rec.pos[k, 1] - rec.pos[k, 0]
        ext.append(rel @ axis - 0.125)
        off.append(abs(rel @ np.array([-axis[1], axis[0]])))
    ext = np.array(ext)
    assert max(off) < JOINT_TOL
    assert ext.min() > js.limits[0] - JOINT_TOL and ext.max() < js.limits[1] + JOINT_TOL
    assert np.ptp(ext) > 0.005  # it slid
    rel_yaw = np.unwrap(rec.yaw[:, 1] - rec.yaw[:, 0])
    assert np.abs(rel_yaw - rel_yaw[0]).max() < 0.02


def test_a_prismatic_joint_slides_the_same_whichever_object_is_named_first(
    world: World,
) -> None:
    """JointSpec(1, 0) with the axis from 1 to 0 is the joint JointSpec(0, 1) describes
    (the world used the axis unchanged under the other parent: it stopped at the gap)."""
    d, x = np.array([0.12, 0.10]), np.array([[0.0, 0.0], [0.125, 0.0]])
    gap, u = 0.015, np.array([1.0, 0.0])
    push = np.array([np.cos(np.deg2rad(110)), np.sin(np.deg2rad(110))])
    start = x[0] + push * 0.13
    spans = []
    for js in (
        scenes.JointSpec(0, 1, JointType.PRISMATIC, x.mean(0), u, np.array([-gap, 0.06])),
        scenes.JointSpec(1, 0, JointType.PRISMATIC, x.mean(0), -u, np.array([-gap, 0.06])),
    ):
        world.reset(scenes.Scene(d, x, (js,)))
        rec = world.execute_push(np.stack([start, start - 0.3 * push]))
        dist = np.linalg.norm(rec.pos[:, 1] - rec.pos[:, 0], axis=1) - 0.125
        spans.append((dist.min(), dist.max()))
    assert spans[0][1] > 0.05  # slid out to near its upper limit
    np.testing.assert_allclose(spans[1], spans[0], atol=2e-3)


def test_objects_stay_on_the_table_without_interpenetrating(world: World) -> None:
    sc = scenes.sparse_scene(np.random.default_rng(2), 9, "mixed")
    path = pushes.sparse_trajectory(sc, np.random.default_rng(2), 1.0, n_motions=4)
    world.reset(sc)
    rec = world.execute_push(path, frames=100)
    assert np.abs(rec.z - scenes.OBJECT_HEIGHT / 2).max() < 0.003
    assert rec.tilt.max() < 0.05
    d = np.linalg.norm(rec.pos[:, :, None] - rec.pos[:, None], axis=-1)
    touch = sc.diameters[:, None] / 2 + sc.diameters[None] / 2
    pen = (touch - d)[:, ~np.eye(sc.n, dtype=bool)]
    assert pen.max() < 0.003
    hand_gap = np.linalg.norm(rec.hand[:, None] - rec.pos, axis=-1) - sc.diameters / 2 - 0.05
    assert hand_gap.min() > -0.003
    assert (np.linalg.norm(rec.pos[-1] - rec.pos[0], axis=1) > 0.01).sum() >= 2


def test_arm_tracks_the_push_path_within_5mm(world: World) -> None:
    sc = scenes.sparse_scene(np.random.default_rng(3), 6, "fixed")
    path = pushes.sparse_trajectory(sc, np.random.default_rng(3), 2.0, n_motions=3)
    world.reset(sc)
    rec = world.execute_push(path)
    assert rec.t[1] - rec.t[0] == pytest.approx(FRAME_DT)
    fine = timing.fillet_polyline(path, timing.CORNER_RADIUS, step=0.001)
    dense = np.concatenate([np.linspace(a, b, 200) for a, b in itertools.pairwise(fine)])
    dist = np.min(np.linalg.norm(rec.hand[:, None] - dense[None], axis=2), axis=1)
    assert dist.max() < 0.005
    np.testing.assert_allclose(rec.hand, rec.hand_cmd, atol=0.005)
    np.testing.assert_allclose(rec.hand[0], path[0], atol=0.002)
    # the commanded joint trajectory stays within the UR10 limits
    qd = np.diff(rec.arm_q, axis=0) / np.diff(rec.arm_t)[:, None]
    assert np.all(np.abs(qd) <= ur10.LIMITS.qd_max * 1.001)
    speed = np.linalg.norm(np.diff(rec.hand, axis=0), axis=1) / FRAME_DT
    assert 0.17 < speed.max() < 0.23


def test_bad_pushes_are_refused(world: World) -> None:
    sc = _pair_scene(JointType.FIXED)
    world.reset(sc)
    with pytest.raises(ValueError, match="overlaps object 0"):
        world.execute_push(np.array([[0.0, 0.0], [0.2, 0.0]]))
    with pytest.raises(ValueError, match="unreachable"):
        world.execute_push(np.array([[0.0, 0.3], [0.0, 1.5]]))
    with pytest.raises(ValueError, match="path_xy"):
        world.execute_push(np.zeros((1, 2)))


def test_lift_approach_moves_the_arm_over_the_objects(world: World) -> None:
    sc = _pair_scene(JointType.FIXED)
    world.reset(sc)
    rec = world.execute_push(np.array([[-0.25, 0.0], [-0.15, 0.0]]), approach="lift")
    np.testing.assert_allclose(rec.hand[0], [-0.25, 0.0], atol=0.005)
    np.testing.assert_allclose(rec.pos[0], sc.positions, atol=0.002)  # untouched on the way
    # a second push from where the first ended, as a robot cell would chain them
    rec2 = world.execute_push(np.array([[0.0, 0.2], [0.0, 0.1]]), approach="lift")
    np.testing.assert_allclose(rec2.hand[0], [0.0, 0.2], atol=0.005)
    np.testing.assert_allclose(rec2.pos[0], rec.pos[-1], atol=0.002)


@pytest.mark.parametrize("heading_deg", [-17.0, 0.0, 30.0])
def test_lift_approach_comes_down_onto_the_start_without_sweeping_past_it(
    world: World, heading_deg: float
) -> None:
    """An object 2 cm beyond the next push's start, on the side the arm comes from the
    far end of the table, stays put: the descent starts from rest above the start (the
    traverse's velocity carried into it used to sweep the pusher 5 cm past, moving the
    object 1.4 / 8.4 / 3.2 cm)."""
    a, b = np.array([-0.412, -0.061]), np.array([0.269, 0.168])
    u = np.array([np.cos(np.deg2rad(heading_deg)), np.sin(np.deg2rad(heading_deg))])
    world.reset(scenes.Scene(np.array([0.10]), (b + u * 0.12)[None]))
    world.execute_push(np.stack([a + np.array([0.1, 0.0]), a]))  # the tool ends at a, far away
    before = world.object_states()[0][0, :2].copy()
    rec = world.execute_push(np.array([b, b - 0.10 * u]), approach="lift")
    np.testing.assert_allclose(rec.hand[0], b, atol=0.005)
    assert np.linalg.norm(rec.pos[0, 0] - before) < 1e-4


@pytest.mark.parametrize("arm", [True, False])
def test_a_teleport_after_a_push_leaves_the_last_contact_behind(arm: bool) -> None:
    """Push 1 ends pressing on the object; push 2 starts 2 cm clear on its far side and
    moves away. Bullet kept push 1's contact point across the teleport and threw the
    object after the pusher (2.0 cm with the kinematic pusher)."""
    with World(WorldConfig(arm=arm)) as w:
        w.reset(scenes.Scene(np.array([0.12]), np.array([[0.0, 0.0]])))
        w.execute_push(np.array([[0.25, 0.0], [0.03, 0.0]]))
        before = w.object_states()[0][0, :2].copy()
        start = before - [0.06 + 0.05 + 0.02, 0.0]
        rec = w.execute_push(np.array([start, start - [0.10, 0.0]]), frames=10)
    assert np.linalg.norm(rec.pos - before, axis=-1).max() < 1e-3


def test_bad_world_settings_and_push_arguments_are_refused(world: World) -> None:
    with pytest.raises(ValueError, match=r"pusher_diameter: the arm's pusher is 0\.1 m"):
        WorldConfig(pusher_diameter=0.04)
    assert WorldConfig(arm=False, pusher_diameter=0.04).pusher_diameter == 0.04
    for bad in ({"corner_radius": float("nan")}, {"speed": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            WorldConfig(**bad)
    world.reset(_pair_scene(JointType.FIXED))
    path = np.array([[-0.25, 0.0], [-0.15, 0.0]])
    with pytest.raises(ValueError, match="would take"):
        world.execute_push(path, speed=1e-9)  # used to simulate for ever
    for frames in (2.5, float("inf"), 0):
        with pytest.raises(ValueError, match="frames: must be an integer"):
            world.execute_push(path, frames=frames)


def test_kinematic_pusher_pushes() -> None:
    sc = _pair_scene(JointType.FIXED)
    with World(WorldConfig(arm=False)) as w:
        w.reset(sc)
        rec = w.execute_push(np.array([[-0.2, 0.0], [0.0, 0.0]]))
    assert rec.arm_q.shape == (0, 6)
    assert rec.pos[-1, 0, 0] - rec.pos[0, 0, 0] > 0.05


def test_settle_waits_until_the_objects_rest(world: World) -> None:
    sc = scenes.sparse_scene(np.random.default_rng(5), 5, "mixed")
    world.reset(sc)
    assert world.settle(1.0) <= 2 * FRAME_DT  # a fresh layout is already at rest
    path = pushes.straight_push(sc, np.random.default_rng(1), 0.25)
    world.execute_push(path, frames=20)  # cut mid-push: pushed objects still move
    moving = world.object_states()[0]
    waited = world.settle(2.0)
    assert FRAME_DT < waited < 2.0
    rest = world.object_states()[0]
    assert np.abs(rest - moving).max() > 1e-3  # they moved on while settling
    world.settle(0.5)  # and are at rest now: nothing moves in another half second
    assert np.abs(world.object_states()[0] - rest).max() < 2e-3
