"""Rescoring joint hypotheses by reconstruction of the observed history (brdpn.rescore)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from brdpn.api import BRDPN, HISTORY_FRAMES
from brdpn.data import TrajectorySet
from brdpn.joints import JointType
from brdpn.rescore import (
    RescoreConfig,
    calibrate,
    combine,
    hypothesis_weights,
    pair_posterior,
)
from brdpn.toy import toy_set

T = 20
SHARP = RescoreConfig(window=12, segment=12, noise_m=0.004)
"""A sharper likelihood than the default (which the validation data chose flat)."""


@pytest.fixture(scope="module")
def model() -> BRDPN:
    torch.set_num_threads(1)
    return BRDPN.load("default-fixed")


def _scene(b_moves: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hand pushes A along +x at 1 cm/frame; B sits 15 cm beside A (a 5 cm gap, never
    touched) and either moves exactly with A (rigid co-motion) or stays put."""
    d = np.array([0.10, 0.10])
    hand = np.stack([-0.1 + 0.01 * np.arange(T), np.zeros(T)], 1)
    pos = np.zeros((T, 2, 2))
    pos[:, 0, 0] = 0.01 * np.arange(T)
    pos[:, 1, 1] = 0.15
    if b_moves:
        pos[:, 1, 0] = 0.01 * np.arange(T)
    return d, pos, hand


def _none_and_fixed() -> np.ndarray:
    hyps = np.zeros((2, 2, 2), dtype=np.int64)
    hyps[1, 0, 1] = hyps[1, 1, 0] = int(JointType.FIXED)
    return hyps


def test_co_motion_favours_fixed_and_rest_favours_none(model: BRDPN) -> None:
    for moves in (True, False):
        d, pos, hand = _scene(moves)
        state = model.observe(model.new_belief(d), pos, hand)
        w = model.hypothesis_weights(state, _none_and_fixed())
        np.testing.assert_allclose(w.sum(), 1.0, atol=1e-12)
        b, q = model.belief(state), model.rescored_belief(state)
        sharp = model.rescored_belief(state, SHARP)
        if moves:
            assert w[1] > w[0] and w[1] > 0.9
            assert q[0, 1, JointType.FIXED] > 10 * b[0, 1, JointType.FIXED]
            assert sharp[0, 1].argmax() == JointType.FIXED
        else:
            assert w[0] > w[1]
            assert q[0, 1].argmax() == sharp[0, 1].argmax() == JointType.NONE
        np.testing.assert_allclose(q.sum(-1), 1.0, atol=1e-9)
        np.testing.assert_allclose(q, q.transpose(1, 0, 2), atol=1e-12)
        assert np.all(q[..., JointType.PRISMATIC :] == 0)  # a fixed-joint model


def test_weights_do_not_depend_on_hypothesis_order(model: BRDPN) -> None:
    d, pos, hand = _scene(True)
    state = model.observe(model.new_belief(d), pos, hand)
    hyps = _none_and_fixed()[[0, 1, 1, 0, 1]]
    w = model.hypothesis_weights(state, hyps)
    perm = np.array([3, 1, 4, 0, 2])
    np.testing.assert_allclose(model.hypothesis_weights(state, hyps[perm]), w[perm], rtol=1e-9)
    np.testing.assert_allclose(w[1], w[2], rtol=1e-12)  # identical hypotheses, equal weights
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-12)


def test_far_pairs_are_left_alone_and_prior_power_tempers(model: BRDPN) -> None:
    d, pos, hand = _scene(True)
    pos = pos.copy()
    pos[:, 1, 1] = 0.8  # B far beyond the edge cutoff: the physics net never sees the pair
    state = model.observe(model.new_belief(d), pos, hand)
    np.testing.assert_allclose(model.rescored_belief(state), model.belief(state), atol=0)
    b = np.zeros((2, 2, 4))
    b[..., 0] = 1.0
    b[0, 1] = b[1, 0] = [0.8, 0.2, 0.0, 0.0]
    gain = np.zeros_like(b)
    scored = np.array([[False, True], [True, False]])
    flat = combine(b, gain, scored, prior_power=0.0)
    np.testing.assert_allclose(flat[0, 1], [0.5, 0.5, 0.0, 0.0])  # disallowed classes stay 0
    np.testing.assert_allclose(combine(b, gain, scored, 1.0), b)


def test_belief_state_keeps_a_bounded_history(model: BRDPN) -> None:
    d, pos, hand = _scene(True)
    long_pos = np.concatenate([pos, pos[-1:] + 0.01 * np.arange(1, 31)[:, None, None]])
    long_hand = np.concatenate([hand, hand[-1:] + 0.01 * np.arange(1, 31)[:, None]])
    s0 = model.new_belief(d)
    batch = model.observe(s0, long_pos, long_hand)
    inc = s0
    for t in range(0, len(long_pos), 7):
        inc = model.observe(inc, long_pos[t : t + 7], long_hand[t : t + 7])
    assert batch.recent_pos.shape == (HISTORY_FRAMES, 2, 2)
    np.testing.assert_array_equal(inc.recent_pos, batch.recent_pos)
    np.testing.assert_array_equal(batch.recent_pos, long_pos[-HISTORY_FRAMES:])
    np.testing.assert_array_equal(inc.recent_hand, long_hand[-HISTORY_FRAMES:])
    assert not batch.recent_pos.flags.writeable
    # before three frames nothing can be reconstructed: belief and uniform weights
    s2 = model.observe(s0, pos[:2], hand[:2])
    np.testing.assert_array_equal(model.rescored_belief(s2), model.belief(s2))
    np.testing.assert_allclose(model.hypothesis_weights(s2, _none_and_fixed()), [0.5, 0.5])


def test_predict_with_rescoring_samples_the_rescored_belief(model: BRDPN) -> None:
    d, pos, hand = _scene(True)
    state = model.observe(model.new_belief(d), pos, hand)
    path = hand[-1] + np.stack([0.01 * np.arange(6), np.zeros(6)], 1)[None]
    plain = model.predict(state, path, 8, np.random.default_rng(0))
    rs = model.predict(state, path, 8, np.random.default_rng(0), rescore=SHARP)
    assert plain.most_likely_joints[0, 1] == JointType.NONE  # the belief net misses it
    assert rs.most_likely_joints[0, 1] == JointType.FIXED
    assert rs.mean.shape == plain.mean.shape == (1, 5, 2, 2)
    # under the fixed joint B moves on with A
    assert rs.most_likely[0, -1, 1, 0] - pos[-1, 1, 0] > 0.02


def test_bad_input_is_refused(model: BRDPN) -> None:
    d, pos, hand = _scene(True)
    state = model.observe(model.new_belief(d), pos, hand)
    phys, b = model.physics, model.belief(state)
    cfg = RescoreConfig()
    with pytest.raises(ValueError, match="hypotheses"):
        model.hypothesis_weights(state, np.zeros((2, 3, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="hypotheses"):
        bad = _none_and_fixed()
        bad[1, 0, 1] = int(JointType.REVOLUTE)  # beyond a fixed-joint model
        model.hypothesis_weights(state, bad)
    with pytest.raises(ValueError, match="symmetric"):
        asym = np.zeros((1, 2, 2), dtype=np.int64)
        asym[0, 0, 1] = 1
        model.hypothesis_weights(state, asym)
    with pytest.raises(ValueError, match="hand"):
        pair_posterior(phys, b, pos, hand[:-1], d, 0.1, cfg)
    with pytest.raises(ValueError, match="pos"):
        pair_posterior(phys, b, pos.copy() * np.nan, hand, d, 0.1, cfg)
    with pytest.raises(ValueError, match="belief"):
        pair_posterior(phys, b * 2.0, pos, hand, d, 0.1, cfg)
    with pytest.raises(ValueError, match="belief"):
        hypothesis_weights(phys, _none_and_fixed(), b[:1], pos, hand, d, 0.1, cfg)
    bad_fields = (("window", 0), ("segment", 40), ("noise_m", 0.0), ("prior_power", -1),
                  ("min_motion_m", -1.0))  # fmt: skip
    for field, value in bad_fields:
        with pytest.raises(ValueError, match=field):
            RescoreConfig(**{field: value})


def test_calibration_grid_scores_every_setting(model: BRDPN) -> None:
    data = TrajectorySet.from_trajectories(toy_set(2, T=30, seed=0))
    res = calibrate(model, data, [0, 1], windows=((4, 4),), noises_m=(0.01, 0.02),
                    prior_powers=(1.0,), offsets=(5,))  # fmt: skip
    assert set(res) == {"belief", "W4R4s10a1", "W4R4s20a1"}
    assert len({r["pairs"] for r in res.values()}) == 1 and res["belief"]["pairs"] > 0
    assert all(0.0 <= r["acc"] <= 1.0 and r["logscore"] <= 0.0 for r in res.values())
