"""Ruckig timing: Cartesian profiles, chained joint segments, whole pushes, UR10 limits."""

from __future__ import annotations

import numpy as np
import pytest

from planner import timing, ur10

TOL = 1e-6


def _within_limits(jt: timing.JointTrajectory, limits: ur10.ArmLimits) -> None:
    assert np.all(np.abs(jt.qd) <= limits.qd_max + TOL)
    assert np.all(np.abs(jt.qdd) <= limits.qdd_max + TOL)
    # jerk from the sampled accelerations (piecewise constant jerk -> exact between samples)
    jerk = np.diff(jt.qdd, axis=0) / np.diff(jt.t)[:, None]
    assert np.all(np.abs(jerk) <= limits.qddd_max * (1 + 1e-3) + TOL)
    assert np.all(jt.q >= limits.q_min - TOL) and np.all(jt.q <= limits.q_max + TOL)


def test_cartesian_profile_follows_the_polyline_and_its_limits() -> None:
    xy = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.2]])
    t, pts = timing.time_cartesian_path(xy, speed=0.2, accel=0.5, jerk=2.0, dt=0.01)
    assert t[0] == 0 and np.allclose(np.diff(t)[:-1], 0.01)
    np.testing.assert_allclose(pts[0], xy[0])
    np.testing.assert_allclose(pts[-1], xy[-1], atol=1e-9)
    v = np.linalg.norm(np.diff(pts, axis=0), axis=1) / np.diff(t)
    assert v.max() <= 0.2 + 1e-6
    assert v.max() > 0.19  # it does reach cruise speed on 0.5 m
    on_leg = (np.abs(pts[:, 1]) < 1e-9) | (np.abs(pts[:, 0] - 0.3) < 1e-9)
    assert on_leg.all()


def test_fillet_rounds_corners_tangentially() -> None:
    xy = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.3]])
    f = timing.fillet_polyline(xy, 0.1, step=0.005)
    np.testing.assert_allclose(f[0], xy[0])
    np.testing.assert_allclose(f[-1], xy[-1])
    # arc of radius 0.1 centred at (0.2, 0.1): every interior point at that distance
    arc = f[1:-1]
    np.testing.assert_allclose(np.linalg.norm(arc - [0.2, 0.1], axis=1), 0.1, atol=1e-9)
    assert np.linalg.norm(f - xy[1], axis=1).min() > 0.04  # the corner itself is cut


def test_chain_segments_passes_waypoints_and_respects_limits() -> None:
    W = np.array(
        [
            ur10.REST_Q,
            ur10.REST_Q + np.array([0.4, -0.2, 0.3, 0, 0, 0.5]),
            ur10.REST_Q + np.array([0.8, 0, 0, 0.2, 0, 0]),
        ]
    )
    jt = timing.chain_segments(W, ur10.LIMITS, dt=1 / 240)
    assert jt.q.shape == (len(jt.t), 6) and jt.qd.shape == jt.q.shape
    np.testing.assert_allclose(jt.q[0], W[0], atol=1e-9)
    np.testing.assert_allclose(jt.q[-1], W[-1], atol=1e-9)
    np.testing.assert_allclose(jt.qd[-1], 0, atol=1e-9)
    assert np.min(np.abs(jt.q - W[1]).max(axis=1)) < 0.02  # passes the via point
    _within_limits(jt, ur10.LIMITS)
    # joint 0 moves 0.4 then 0.4 more in the same direction: it keeps moving at the via
    k = np.argmin(np.abs(jt.q - W[1]).max(axis=1))
    assert abs(jt.qd[k, 0]) > 0.1


def test_chain_segments_respects_tighter_limits() -> None:
    W = np.array([ur10.REST_Q, ur10.REST_Q + 1.0])
    slow = ur10.LIMITS.scaled(0.25)
    jt_fast = timing.chain_segments(W, ur10.LIMITS)
    jt_slow = timing.chain_segments(W, slow)
    _within_limits(jt_slow, slow)
    assert jt_slow.duration > 2 * jt_fast.duration


def test_chain_segments_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="waypoints_q"):
        timing.chain_segments(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="waypoints_q"):
        timing.chain_segments(np.full((2, 6), 7.0))
    with pytest.raises(ValueError, match="durations"):
        timing.chain_segments(np.zeros((3, 6)), durations=np.ones(5))


def test_time_push_tracks_the_cartesian_path_within_limits() -> None:
    xy = np.array([[-0.2, -0.1], [0.1, -0.1], [0.1, 0.2], [-0.1, 0.3]])
    tp = timing.time_push(xy, 0.005, ur10.REST_Q, speed=0.2)
    jt = tp.joints
    _within_limits(jt, ur10.LIMITS)
    tool = ur10.fk(jt.q)[:, :3, 3]
    # distance of the realised tool point to the filleted path (densely resampled)
    dense = timing.fillet_polyline(xy, timing.CORNER_RADIUS, step=0.001)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    legs = zip(dense[:-1], dense[1:], seg, strict=True)
    fine = np.concatenate([np.linspace(a, b, max(2, int(n / 0.001))) for a, b, n in legs])
    dist = np.min(np.linalg.norm(tool[:, None, :2] - fine[None], axis=2), axis=1)
    assert dist.max() < 0.005
    np.testing.assert_allclose(tool[:, 2], 0.005, atol=0.002)
    speed = np.linalg.norm(np.diff(tool[:, :2], axis=0), axis=1) / jt.dt
    assert 0.18 < speed.max() < 0.23
    # the joint timing stays close to the Cartesian timing (segments are not stretched)
    assert jt.duration < tp.path_t[-1] + 0.3
