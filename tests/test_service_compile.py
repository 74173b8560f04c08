"""``--compile-model`` is accepted and changes nothing: predictions stay on the eager path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service import wire
from service.model import compile_physics, load_backend
from service.settings import settings_from_dict


@pytest.fixture
def one_thread():
    """One intra-op thread (shared cores; the numbers do not depend on it)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_compile_model_is_accepted_and_predicts_what_the_eager_path_predicts(one_thread) -> None:
    assert settings_from_dict({"compile_model": True}).compile_model
    eager, flagged = load_backend("untrained"), load_backend("untrained")
    forward = flagged.model.physics.forward
    assert compile_physics(flagged) is False
    assert flagged.model.physics.forward == forward  # nothing was swapped in
    rng = np.random.default_rng(0)
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [0.3, 0.2], [-0.2, 0.25]])
    scene = wire.Scene(("a", "b", "c", "d"), np.full(4, 0.1), pos)
    frames = pos[None] + rng.normal(0, 0.002, (6, 4, 2))
    hand = np.stack([np.linspace(-0.2, -0.15, 6), np.zeros(6)], 1)
    paths = np.stack(
        [np.stack([np.linspace(-0.15, 0.2, 31), np.full(31, y)], 1) for y in (0.0, 0.05, -0.05)]
    )
    out = []
    for be in (eager, flagged):
        st = be.observe(be.new_state(scene), frames, hand)
        out.append(be.predict(st, paths, 4, 1, pos))
    np.testing.assert_array_equal(out[1].mean, out[0].mean)
    np.testing.assert_array_equal(out[1].hypotheses, out[0].hypotheses)
    assert float(np.abs(out[0].mean[:, -1] - pos).max()) > 0  # the rollout did something
