"""``--compile-model``: the compiled physics net predicts the same numbers (slow: compiles)."""

from __future__ import annotations

import numpy as np
import pytest

from service import wire
from service.model import compile_physics, load_backend


@pytest.mark.slow
def test_compiled_physics_predicts_what_the_eager_net_predicts() -> None:
    eager, compiled = load_backend("untrained"), load_backend("untrained")
    assert compile_physics(compiled)
    rng = np.random.default_rng(0)
    pos = np.array([[0.0, 0.0], [0.11, 0.0], [0.3, 0.2], [-0.2, 0.25]])
    scene = wire.Scene(("a", "b", "c", "d"), np.full(4, 0.1), pos)
    frames = pos[None] + rng.normal(0, 0.002, (6, 4, 2))
    hand = np.stack([np.linspace(-0.2, -0.15, 6), np.zeros(6)], 1)
    paths = np.stack(
        [np.stack([np.linspace(-0.15, 0.2, 31), np.full(31, y)], 1) for y in (0.0, 0.05, -0.05)]
    )
    out = []
    for be in (eager, compiled):
        st = be.observe(be.new_state(scene), frames, hand)
        out.append(be.predict(st, paths, 4, 1, pos))
    np.testing.assert_allclose(out[1].mean, out[0].mean, atol=1e-5)
    np.testing.assert_array_equal(out[1].hypotheses, out[0].hypotheses)
