"""UR10 kinematics: DH forward kinematics, seeded IK along push paths, limits."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from planner import ur10


def test_fk_matches_hand_computed_zero_pose() -> None:
    # q = 0: the arm lies along -x of the base, tool frame flipped by the wrist alphas.
    T = ur10.fk(np.zeros(6))
    bx, by = ur10.BASE_XY
    expected_x = bx + ur10.DH["a"][1] + ur10.DH["a"][2]  # -1.1843 from the base
    expected_y = by - ur10.DH["d"][3] - ur10.DH["d"][5] - ur10.TOOL_LENGTH
    expected_z = ur10.BASE_Z + ur10.DH["d"][0] - ur10.DH["d"][4]
    np.testing.assert_allclose(T[:3, 3], [expected_x, expected_y, expected_z], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_fk_batch_equals_single() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, size=(5, 6))
    Tb = ur10.fk(q)
    assert Tb.shape == (5, 4, 4)
    for k in range(5):
        np.testing.assert_allclose(Tb[k], ur10.fk(q[k]), atol=1e-12)
    with pytest.raises(ValueError, match="q"):
        ur10.fk(np.zeros(5))


def _committed_asset() -> str:
    from sim.arm import ASSET_DIR, URDF_NAME

    return (ASSET_DIR / URDF_NAME).read_text()


_ASSET_AT_COLLECTION = _committed_asset()  # read before any test can rewrite it


def test_the_committed_urdf_asset_is_the_one_the_dh_table_makes() -> None:
    """So that no process writes it at run time (parallel generation workers raced on it)."""
    from sim.arm import urdf_text

    assert urdf_text() == _ASSET_AT_COLLECTION


def test_a_stale_urdf_is_replaced_whole_with_no_temporary_file_left(tmp_path) -> None:
    from sim.arm import urdf_text, write_ur10_urdf

    path = tmp_path / "ur10.urdf"
    path.write_text("<robot/>")
    assert write_ur10_urdf(path) == path
    assert path.read_text() == urdf_text() and sorted(tmp_path.iterdir()) == [path]
    assert path.stat().st_mode & 0o777 == 0o644


def test_fk_matches_pybullet_urdf_built_from_the_dh_table() -> None:
    from sim.arm import write_ur10_urdf

    cid = p.connect(p.DIRECT)
    try:
        path = write_ur10_urdf()
        arm = p.loadURDF(str(path), [*ur10.BASE_XY, ur10.BASE_Z], useFixedBase=True,
                         physicsClientId=cid)  # fmt: skip
        tool = p.getNumJoints(arm, physicsClientId=cid) - 1
        rng = np.random.default_rng(1)
        for q in rng.uniform(-3, 3, size=(4, 6)):
            for j in range(6):
                p.resetJointState(arm, j, q[j], physicsClientId=cid)
            pos = p.getLinkState(arm, tool, computeForwardKinematics=True,
                                 physicsClientId=cid)[4]  # fmt: skip
            np.testing.assert_allclose(pos, ur10.fk(q)[:3, 3], atol=1e-6)
    finally:
        p.disconnect(cid)


def test_ik_path_tracks_a_line_with_the_tool_down() -> None:
    xy = np.stack([np.linspace(-0.3, 0.3, 61), np.full(61, 0.1)], axis=1)
    res = ur10.ik_path(xy, 0.005, ur10.REST_Q)
    assert res.ok, res.reason
    assert res.max_error_m < 1e-4
    T = ur10.fk(res.q)
    np.testing.assert_allclose(T[:, :2, 3], xy, atol=1e-4)
    np.testing.assert_allclose(T[:, 2, 3], 0.005, atol=1e-4)
    np.testing.assert_allclose(T[:, :3, 2], np.tile([0.0, 0.0, -1.0], (61, 1)), atol=1e-4)
    assert np.abs(np.diff(res.q, axis=0)).max() < 0.05  # continuous, one branch
    # elbow up: the elbow stays above the shoulder-wrist line, every link above the table
    for q in res.q[::10]:
        assert ur10.frame_positions(q)[2:, 2].min() > 0.0


def test_ik_path_rejects_an_unreachable_point() -> None:
    xy = np.array([[0.0, 0.0], [0.0, 0.3], [0.0, 1.2]])  # 1.95 m from the base
    res = ur10.ik_path(xy, 0.005, ur10.REST_Q)
    assert not res.ok
    assert "point 2" in (res.reason or "")
    assert res.q.shape == (3, 6)


def test_ik_path_never_returns_the_tool_pointing_up_or_the_arm_under_the_table() -> None:
    """The solver constrains the tool axis up to its sign: a seed far from the branch can
    converge with the tool pointing up (from q = 0 it does). Such a solution, or one with a
    joint below the clearance, is a failure with a reason, never an ok result."""
    res = ur10.ik_path(np.array([[0.0, 0.0]]), 0.2, np.zeros(6))
    assert not res.ok and "straight down" in (res.reason or "")
    rng = np.random.default_rng(0)
    n_ok = 0
    for _ in range(120):
        res = ur10.ik_path(np.array([[0.1, -0.1]]), 0.2, ur10.REST_Q + rng.normal(0, 0.8, 6))
        if not res.ok:
            continue
        n_ok += 1
        _, down, lowest = ur10.pose_margins(res.q)
        assert down.min() >= ur10.TOOL_DOWN_COS
        assert lowest.min() >= ur10.LINK_CLEARANCE_M
    assert n_ok > 50  # most seeds still solve


def test_ik_path_rejects_joint_limits() -> None:
    narrow = ur10.ArmLimits(
        ur10.REST_Q - 0.05, ur10.REST_Q + 0.05, ur10.LIMITS.qd_max, ur10.LIMITS.qdd_max,
        ur10.LIMITS.qddd_max,
    )  # fmt: skip
    res = ur10.ik_path(np.array([[0.0, 0.0], [0.0, 0.3]]), 0.005, ur10.REST_Q, limits=narrow)
    assert not res.ok and "joint limits" in (res.reason or "")
    assert ur10.ik_path(np.array([[0.0, 0.0]]), 0.2, ur10.REST_Q, limits=narrow).ok


def test_ik_path_validates_shapes() -> None:
    with pytest.raises(ValueError, match="xy"):
        ur10.ik_path(np.zeros((3, 3)), 0.0, ur10.REST_Q)
    with pytest.raises(ValueError, match="q_seed"):
        ur10.ik_path(np.zeros((3, 2)), 0.0, np.zeros(5))


def test_limits_are_published_values_and_validated() -> None:
    np.testing.assert_allclose(np.rad2deg(ur10.LIMITS.qd_max), [120, 120, 180, 180, 180, 180])
    assert ur10.LIMITS.q_max[2] == pytest.approx(np.pi)
    with pytest.raises(ValueError, match="qd_max"):
        ur10.ArmLimits(ur10.LIMITS.q_min, ur10.LIMITS.q_max, -ur10.LIMITS.qd_max,
                       ur10.LIMITS.qdd_max, ur10.LIMITS.qddd_max)  # fmt: skip
    half = ur10.LIMITS.scaled(0.5)
    np.testing.assert_allclose(half.qd_max, ur10.LIMITS.qd_max / 2)


def test_workspace_disc_is_reachable() -> None:
    """Every point of the table disc used by the scenes (radius 0.45 m) is solvable."""
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = 0.45 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert ur10.reach_ok(ring).all()
    q = ur10.REST_Q
    for pt in ring:
        path = np.linspace([0.0, 0.0], pt, 10)
        res = ur10.ik_path(path, 0.005, q)
        assert res.ok, res.reason
