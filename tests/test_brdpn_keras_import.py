"""Import of the original release's Keras weights: the pushed-chain and jointed-pair probes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from brdpn.api import BRDPN
from brdpn.joints import JointType

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT.parent / "shared" / "reference" / "brdpn-original"

pytestmark = pytest.mark.skipif(
    not (RELEASE / "PN_fixed.hdf5").is_file(),
    reason=f"released Keras weights not found under {RELEASE}",
)


def _import(joints: str) -> BRDPN:
    from brdpn.keras_import import import_release

    torch.set_num_threads(1)
    return import_release(
        RELEASE / f"PN_{joints}.hdf5", RELEASE / f"TPN_{joints}.hdf5", RELEASE / "scalers.json"
    )


@pytest.fixture(scope="module")
def fixed() -> BRDPN:
    return _import("fixed")


def _none(N: int) -> np.ndarray:
    r = np.zeros((1, N, N, 4))
    r[..., JointType.NONE] = 1.0
    return r


def test_pn_fixed_pushes_a_touching_chain_and_not_a_far_object(fixed: BRDPN) -> None:
    # hand (d 0.10) at x=0 touching A (d 0.10) at x=0.10 touching B at x=0.20; C far away.
    # All of them already moving 1 cm/frame with the hand: one more frame of the push.
    pos0 = np.array([[0.10, 0.0], [0.20, 0.0], [0.0, 0.6]])
    vel0 = np.array([[0.2, 0.0], [0.2, 0.0], [0.0, 0.0]])  # 1 cm/frame in m/s
    hand = np.array([[[0.0, 0.0], [0.01, 0.0]]])
    step_cm = (fixed.rollout(pos0, vel0, hand, np.full(3, 0.10), _none(3))[0, 0] - pos0) * 100
    assert step_cm[0, 0] == pytest.approx(0.975, abs=0.02)  # notes: 0.975 cm/frame
    assert step_cm[1, 0] == pytest.approx(0.965, abs=0.02)  # notes: 0.965 cm/frame
    assert np.all(np.abs(step_cm[:2, 1]) < 0.05)
    assert np.linalg.norm(step_cm[2]) < 0.005  # notes: about 0.001 cm/frame


def test_pn_fixed_is_the_same_function_under_object_permutation(fixed: BRDPN) -> None:
    pos0 = np.array([[0.10, 0.0], [0.20, 0.0], [0.0, 0.6]])
    vel0 = np.array([[0.2, 0.0], [0.2, 0.0], [0.0, 0.0]])
    d = np.array([0.10, 0.12, 0.09])
    hand = np.stack([np.linspace([0.0, 0.0], [0.05, 0.0], 6)])
    perm = np.array([2, 0, 1])
    a = fixed.rollout(pos0, vel0, hand, d, _none(3))
    b = fixed.rollout(pos0[perm], vel0[perm], hand, d[perm], _none(3))
    np.testing.assert_allclose(a[:, :, perm], b, atol=1e-5)


def _pair_push(T: int = 60, jointed: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hand pushes A along x from frame 10; B touches A's side; C is far away."""
    hand = np.stack([-0.2 + 0.01 * np.arange(T), np.zeros(T)], 1)
    move = np.clip(hand[:, 0] + 0.1, 0.0, None)  # contact when the hand reaches x = -0.1
    a = np.stack([move, np.zeros(T)], 1)
    b = a + np.array([0.0, 0.11]) if jointed else np.tile([0.0, 0.11], (T, 1))
    c = np.tile([0.2, -0.6], (T, 1))
    return np.array([0.10, 0.12, 0.10]), np.stack([a, b, c], 1), hand


@pytest.mark.parametrize("joints", ["fixed", "mixed"])
def test_tpn_calls_a_moving_jointed_pair_jointed(joints: str) -> None:
    model = _import(joints)
    d, pos, hand = _pair_push(jointed=True)
    b = model.belief(model.observe(model.new_belief(d), pos, hand))
    assert b[0, 1, JointType.NONE] < 0.05  # A-B: jointed
    if joints == "fixed":
        assert b[0, 1, JointType.FIXED] > 0.95
    assert b[0, 2, JointType.NONE] > 0.95 and b[1, 2, JointType.NONE] > 0.95  # far: none
    d, pos, hand = _pair_push(jointed=False)
    b = model.belief(model.observe(model.new_belief(d), pos, hand))
    assert b[0, 1, JointType.NONE] > 0.9  # A slides away from B: not jointed


def test_import_round_trips_through_a_checkpoint(fixed: BRDPN, tmp_path: Path) -> None:
    stem = fixed.save(tmp_path / "release-fixed")
    again = BRDPN.load(stem)
    pos0 = np.array([[0.10, 0.0], [0.20, 0.0]])
    hand = np.stack([np.linspace([0.0, 0.0], [0.05, 0.0], 6)])
    a = fixed.rollout(pos0, np.zeros((2, 2)), hand, np.full(2, 0.1), _none(2))
    b = again.rollout(pos0, np.zeros((2, 2)), hand, np.full(2, 0.1), _none(2))
    np.testing.assert_array_equal(a, b)
    assert again.version == "release-fixed"
