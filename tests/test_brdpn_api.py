"""The public model interface: shapes, purity and incrementality of the belief, predict."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from brdpn.api import BRDPN, DISTANCE_WARMUP, BeliefState, distance_span
from brdpn.joints import JointType

N = 4


def _scene(seed: int = 0, T: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A literal push: the hand drives along x into a row of objects that drift with it."""
    rng = np.random.default_rng(seed)
    d = np.array([0.08, 0.10, 0.12, 0.16])
    start = np.array([[0.0, 0.0], [0.11, 0.0], [0.25, 0.05], [0.6, -0.3]])
    t = np.arange(T)[:, None, None]
    pos = start[None] + np.where(np.arange(N)[None, :, None] < 2, 1, 0) * t * [0.01, 0.0]
    pos = pos + rng.normal(0, 1e-4, pos.shape)
    hand = np.stack([-0.1 + 0.01 * np.arange(T), np.zeros(T)], 1)
    return d, pos, hand


@pytest.fixture(scope="module", params=["mixed", "fixed"])
def model(request: pytest.FixtureRequest) -> BRDPN:
    torch.set_num_threads(1)
    return BRDPN.untrained(joints=request.param, seed=0)


def test_incremental_observe_equals_batch(model: BRDPN) -> None:
    d, pos, hand = _scene()
    s0 = model.new_belief(d)
    batch = model.observe(s0, pos, hand)
    inc = s0
    for t in range(0, len(pos), 3):  # uneven chunks: 3 frames at a time
        inc = model.observe(inc, pos[t : t + 3], hand[t : t + 3])
    assert inc.n_frames == batch.n_frames == len(pos)
    np.testing.assert_allclose(model.belief(inc), model.belief(batch), atol=1e-5)
    np.testing.assert_allclose(inc.last_disp, pos[-1] - pos[-2])


def test_observe_is_pure_and_belief_is_a_distribution(model: BRDPN) -> None:
    d, pos, hand = _scene()
    s0 = model.new_belief(d)
    prior = model.belief(s0).copy()
    s1 = model.observe(s0, pos, hand)
    assert isinstance(s1, BeliefState) and s1 is not s0
    assert s0.n_frames == 0 and s0.last_pos is None
    np.testing.assert_array_equal(model.belief(s0), prior)
    b = model.belief(s1)
    assert b.shape == (N, N, 4)
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(b, b.transpose(1, 0, 2), atol=1e-12)
    np.testing.assert_array_equal(b[np.arange(N), np.arange(N), JointType.NONE], 1.0)
    if model.joints == "fixed":
        assert np.all(b[..., JointType.PRISMATIC :] == 0)
    with pytest.raises(ValueError):
        s1.last_pos[0, 0] = 1.0  # read-only arrays


def test_allowed_mask_is_applied(model: BRDPN) -> None:
    d, pos, hand = _scene()
    allowed = np.ones((N, N, 4), dtype=bool)
    allowed[0, 1, JointType.NONE] = allowed[1, 0, JointType.NONE] = False
    s = model.observe(model.new_belief(d, allowed=allowed), pos, hand)
    b = model.belief(s)
    assert b[0, 1, JointType.NONE] == 0.0 and b[1, 0, JointType.NONE] == 0.0
    assert b[0, 1].sum() == pytest.approx(1.0)


def test_bad_inputs_raise_value_errors_naming_the_field(model: BRDPN) -> None:
    d, pos, hand = _scene()
    s = model.new_belief(d)
    with pytest.raises(ValueError, match="pos"):
        model.observe(s, pos[:, :3], hand)
    with pytest.raises(ValueError, match="hand"):
        model.observe(s, pos, hand[:-1])
    with pytest.raises(ValueError, match="diameters"):
        model.new_belief([0.1, -0.1])
    with pytest.raises(ValueError, match="non-finite"):
        model.observe(s, np.full_like(pos, np.nan), hand)
    with pytest.raises(ValueError, match="observe"):
        model.predict(s, np.zeros((1, 5, 2)), 4, np.random.default_rng(0))
    huge = pos.copy()
    huge[0, 1] = (1e20, 0.0)  # finite, but its square overflows float32: NaN for good
    with pytest.raises(ValueError, match="pos has values beyond"):
        model.observe(s, huge, hand)
    seen = model.observe(s, pos, hand)
    with pytest.raises(ValueError, match="at least one path"):
        model.predict(seen, np.zeros((0, 5, 2)), 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng must be"):
        model.predict(seen, np.zeros((1, 5, 2)), 4, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hand_diameter"):
        model.new_belief(d, "0.1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hypotheses must have shape"):
        model.hypothesis_weights(s, np.zeros((2, N + 1, N + 1), dtype=int))


def test_likely_mistakes_get_value_errors_naming_the_argument(model: BRDPN) -> None:
    """What a new user gets wrong: no state, a dict for the rescoring config, sizes in
    centimetres, ragged lists, hypotheses that are not joint classes (also before the
    first frame, where no rescoring happens)."""
    from brdpn.rescore import RescoreConfig

    d, pos, hand = _scene()
    s = model.new_belief(d)
    seen = model.observe(s, pos, hand)
    paths, rng = np.zeros((1, 5, 2)) + hand[-1], np.random.default_rng(0)
    for call in (
        lambda: model.belief(None),
        lambda: model.observe({}, pos, hand),
        lambda: model.predict(None, paths, 2, rng),
        lambda: model.hypothesis_weights("state", np.zeros((1, N, N), dtype=int)),
    ):
        with pytest.raises(ValueError, match="state must be a BeliefState"):
            call()
    with pytest.raises(ValueError, match="rescore must be a RescoreConfig"):
        model.predict(seen, paths, 2, rng, rescore=True)
    with pytest.raises(ValueError, match="config must be a RescoreConfig"):
        model.rescored_belief(seen, {"window": 10})
    assert model.rescored_belief(seen, RescoreConfig()).shape == (N, N, 4)
    with pytest.raises(ValueError, match=r"diameters: 16 m .* are these metres"):
        model.new_belief(d * 100)
    with pytest.raises(ValueError, match="hand_diameter: 10 m"):
        model.new_belief(d, 10.0)
    rel = np.zeros((1, N, N, 4))
    rel[..., 0] = 1.0
    with pytest.raises(ValueError, match="diameters: 160 m"):
        model.rollout(pos[-1], np.zeros((N, 2)), paths, d * 1000, rel)
    with pytest.raises(ValueError, match="pos must be an array of numbers"):
        model.observe(s, [[[0.0, 0.0]], [[0.0]]], hand[:2])
    for state in (s, seen):
        for bad, what in (
            (np.full((2, N, N), 7), "joint classes"),
            (np.full((2, N, N), 0.5), "joint classes"),
            (np.triu(np.ones((N, N), dtype=int), 1)[None], "symmetric"),
        ):
            with pytest.raises(ValueError, match=what):
                model.hypothesis_weights(state, bad)


def test_a_belief_state_is_refused_by_another_belief_net() -> None:
    """A fixed model's state fed to the mixed model (whose LSTM has the same size) used to
    continue silently, giving prismatic/revolute mass to a fixed-only scene."""
    mixed, fixed = BRDPN.load("default-mixed"), BRDPN.load("default-fixed")
    d, pos, hand = _scene()
    s = fixed.observe(fixed.new_belief(d), pos, hand)
    for use in (lambda: mixed.belief(s), lambda: mixed.observe(s, pos + 0.01, hand)):
        with pytest.raises(ValueError, match="another belief net"):
            use()
    with pytest.raises(ValueError, match="another belief net"):
        fixed.predict(
            mixed.observe(mixed.new_belief(d), pos, hand), np.zeros((1, 3, 2)) + hand[-1], 2,
            np.random.default_rng(0),
        )  # fmt: skip
    same = BRDPN(fixed.physics, fixed.belief_net, {"version": "a copy"})
    assert same.belief(s).shape == (N, N, 4)  # the same net under other metadata: accepted


def test_rollout_shapes_and_shared_relations(model: BRDPN) -> None:
    d, pos, hand = _scene()
    K, T = 3, 6
    paths = np.stack(
        [np.linspace(hand[-1], hand[-1] + [0.05 * (k + 1), 0.0], T + 1) for k in range(K)]
    )
    none = np.zeros((1, N, N, 4))
    none[..., JointType.NONE] = 1.0
    out1 = model.rollout(pos[-1], np.zeros((N, 2)), paths, d, none)
    outk = model.rollout(pos[-1], np.zeros((N, 2)), paths, d, np.repeat(none, K, 0))
    assert out1.shape == (K, T, N, 2)
    np.testing.assert_allclose(out1, outk, atol=1e-6)
    with pytest.raises(ValueError, match="relations"):
        model.rollout(pos[-1], np.zeros((N, 2)), paths, d, np.repeat(none, 2, 0))


def test_rollout_refuses_bad_sizes_and_relations_that_are_not_distributions(
    model: BRDPN,
) -> None:
    """Each of these used to roll out into NaN or silently wrong positions."""
    d, pos, hand = _scene()
    paths = np.linspace(hand[-1], hand[-1] + [0.1, 0.0], 6)[None]
    none = np.zeros((1, N, N, 4))
    none[..., JointType.NONE] = 1.0
    v0 = np.zeros((N, 2))
    for hd in (float("nan"), -0.1, 0.0):
        with pytest.raises(ValueError, match="hand_diameter"):
            model.rollout(pos[-1], v0, paths, d, none, hand_diameter=hd)
    with pytest.raises(ValueError, match="diameters"):
        model.rollout(pos[-1], v0, paths, np.where(np.arange(N) == 0, -0.05, d), none)
    with pytest.raises(ValueError, match="hand_paths"):
        model.rollout(pos[-1], v0, np.zeros((0, 6, 2)), d, none)
    asym = none.copy()
    asym[0, 0, 1] = [0.0, 1.0, 0.0, 0.0]  # fixed one way, none the other
    for bad, match in (
        (np.zeros_like(none), "sum to 1"),
        (none * 50.0, "sum to 1"),
        (none - 0.5 * (none == 0), ">= 0"),
        (asym, "symmetric"),
    ):
        with pytest.raises(ValueError, match=match):
            model.rollout(pos[-1], v0, paths, d, bad)
    with pytest.raises(ValueError, match="n_hypotheses"):
        model.predict(
            model.observe(model.new_belief(d), pos, hand), paths, True, np.random.default_rng(0)
        )


def test_predict_shapes_weights_and_determinism(model: BRDPN) -> None:
    d, pos, hand = _scene()
    s = model.observe(model.new_belief(d), pos, hand)
    K, T, H = 2, 5, 6
    paths = np.stack([np.linspace(hand[-1], hand[-1] + [0.05, 0.01 * k], T + 1) for k in range(K)])
    p1 = model.predict(s, paths, H, np.random.default_rng(3))
    p2 = model.predict(s, paths, H, np.random.default_rng(3))
    assert p1.mean.shape == p1.std.shape == p1.most_likely.shape == (K, T, N, 2)
    assert p1.hypotheses.shape == (H, N, N) and p1.weights.shape == (H,)
    assert p1.samples.shape == (K, H, T, N, 2)
    assert p1.weights.sum() == pytest.approx(1.0)
    np.testing.assert_array_equal(p1.hypotheses, p1.hypotheses.transpose(0, 2, 1))
    np.testing.assert_array_equal(p1.hypotheses, p2.hypotheses)
    np.testing.assert_allclose(p1.mean, p2.mean)
    np.testing.assert_allclose(p1.mean, p1.samples.mean(1), atol=1e-9)
    assert np.all(p1.std >= 0)
    assert p1.hypotheses.max() < model.model_classes


@pytest.mark.parametrize("joints", ["fixed", "mixed"])
def test_shipped_default_models_load_by_name(joints: str) -> None:
    from brdpn.api import MODELS_DIR

    if not (MODELS_DIR / f"default-{joints}.json").is_file():
        pytest.skip(f"no shipped default-{joints} model in {MODELS_DIR}")
    m = BRDPN.load(f"default-{joints}")
    assert m.joints == joints
    assert "validation" in m.meta and m.meta["validation"]["n_trajectories"] > 0
    d, pos, hand = _scene()
    b = m.belief(m.observe(m.new_belief(d), pos, hand))
    assert b.shape == (N, N, 4)
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-9)


def test_a_bare_name_is_local_only_where_a_checkpoint_of_it_is(
    model: BRDPN, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A folder named ``default-mixed`` in the working directory made the service serve
    an untrained model; a checkpoint of that stem there is still taken over the shipped."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "default-mixed").mkdir()
    (tmp_path / "default-mixed.json").write_text("{}")  # e.g. brdpn-client info > it
    assert str(BRDPN.load("default-mixed").version).startswith("default-mixed-")
    model.save(tmp_path / "default-fixed")
    assert BRDPN.load("default-fixed").belief_net_id == model.belief_net_id


def _two_pushes(seed: int = 0) -> tuple[np.ndarray, tuple, tuple]:
    """Push A moves objects 0 and 1 (`_scene`); push B, from elsewhere, moves object 3."""
    d, pos_a, hand_a = _scene(seed)
    T = 10
    last = pos_a[-1]
    pos_b = np.repeat(last[None], T, 0)
    pos_b[:, 3] += np.arange(1, T + 1)[:, None] * [0.0, 0.008]
    hand_b = last[3] + np.stack([np.zeros(T), -0.14 + 0.008 * np.arange(1, T + 1)], 1)
    return d, (pos_a, hand_a), (pos_b, hand_b)


def test_new_push_on_the_first_frames_changes_nothing(model: BRDPN) -> None:
    d, pos, hand = _scene()
    s0 = model.new_belief(d)
    plain, flagged = model.observe(s0, pos, hand), model.observe(s0, pos, hand, new_push=True)
    np.testing.assert_array_equal(model.belief(flagged), model.belief(plain))
    assert flagged.n_segments == plain.n_segments == 1 and flagged.evidence is None


def test_new_push_keeps_each_segments_evidence(
    model: BRDPN, monkeypatch: pytest.MonkeyPatch
) -> None:
    """belief = current segment's net belief x (end of A / A's objects at rest), on the
    pairs an object of which moved in A; each factor recomputed here from fresh states
    (the fixed veto off: these pushes pull pairs apart)."""
    monkeypatch.setattr(model, "fixed_veto_m", float("inf"))
    d, (pos_a, hand_a), (pos_b, hand_b) = _two_pushes()
    s0 = model.new_belief(d)
    a = model.observe(s0, pos_a, hand_a)
    ab = model.observe(a, pos_b, hand_b, new_push=True)
    assert ab.n_segments == 2 and ab.n_frames == len(pos_a) + len(pos_b)
    np.testing.assert_array_equal(ab.segment_moved, [False, False, False, True])
    far_a = model._rest_hand(pos_a[0], d)
    ref_a = model.observe(s0, np.repeat(pos_a[:1], 2, 0), np.tile(far_a, (2, 1))).raw
    far_b = model._rest_hand(pos_b[0], d)  # B's segment rests where B's first frame is
    rest_b = model.observe(s0, np.repeat(pos_b[:1], 2, 0), np.tile(far_b, (2, 1)))
    raw_b = model.observe(rest_b, pos_b, hand_b).raw  # B seen alone, from rest
    np.testing.assert_allclose(ab.raw, raw_b, atol=1e-6)
    C = model.model_classes
    ratio = np.ones_like(raw_b)
    moved_a = np.array([True, True, False, False])
    inf = (moved_a[:, None] | moved_a[None]) & ~np.eye(N, dtype=bool)
    ratio[inf] = np.clip(a.raw[inf], 1e-6, 1) / np.clip(ref_a[inf], 1e-6, 1)
    off = ~np.eye(N, dtype=bool)
    want = raw_b[off][:, :C] * ratio[off][:, :C]
    want /= want.sum(-1, keepdims=True)
    np.testing.assert_allclose(model.belief(ab)[off][:, :C], want, atol=1e-5)
    # pair (2, 3): nothing of it moved in A, so only B speaks for it
    np.testing.assert_allclose(model.belief(ab)[2, 3, :C], raw_b[2, 3, :C], atol=1e-6)
    assert np.abs(ab.evidence[0, 1]).max() > 0 and np.all(ab.evidence[2, 3] == 0)


def test_new_push_segments_are_incremental_and_pure(model: BRDPN) -> None:
    d, (pos_a, hand_a), (pos_b, hand_b) = _two_pushes()
    s0 = model.new_belief(d)
    a = model.observe(s0, pos_a, hand_a)
    before = model.belief(a).copy()
    whole = model.observe(a, pos_b, hand_b, new_push=True)
    parts = model.observe(a, pos_b[:3], hand_b[:3], new_push=True)
    parts = model.observe(parts, pos_b[3:], hand_b[3:])
    np.testing.assert_allclose(model.belief(parts), model.belief(whole), atol=1e-5)
    np.testing.assert_array_equal(model.belief(a), before)
    # a third push that moves nothing closes B's evidence into the state
    still, far = pos_b[-1:].repeat(4, 0), np.tile(hand_b[-1] + [1.0, 0.0], (4, 1))
    abc = model.observe(whole, still, far, new_push=True)
    assert abc.n_segments == 3 and not abc.segment_moved.any()
    b = model.belief(abc)
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(b, b.transpose(1, 0, 2), atol=1e-9)


def test_evidence_weight_tempers_the_kept_evidence(
    model: BRDPN, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(model, "fixed_veto_m", float("inf"))  # these pushes pull pairs apart
    d, (pos_a, hand_a), (pos_b, hand_b) = _two_pushes()
    ab = model.observe(model.observe(model.new_belief(d), pos_a, hand_a), pos_b, hand_b, True)
    C, off = model.model_classes, ~np.eye(N, dtype=bool)
    try:
        model.evidence_weight = 0.0  # the current segment alone
        np.testing.assert_allclose(model.belief(ab)[off][:, :C], ab.raw[off][:, :C], atol=1e-9)
        model.evidence_weight = 0.5
        want = ab.raw[off][:, :C] * np.exp(0.5 * ab.evidence[off][:, :C])
        want /= want.sum(-1, keepdims=True)
        np.testing.assert_allclose(model.belief(ab)[off][:, :C], want, atol=1e-9)
    finally:
        model.evidence_weight = 1.0


def _weighted(model: BRDPN, weighting: bool = True, **meta: object) -> BRDPN:
    """``model``'s nets under the metadata of a belief net trained with (or without) the
    class-weighted loss, on a set of the given class frequencies."""
    prior = [0.8, 0.2] if model.model_classes == 2 else [0.82, 0.06, 0.06, 0.06]
    training = {"train_config": {"class_weighting": weighting}, "recipe": {"class_prior": prior}}
    return BRDPN(model.physics, model.belief_net, {"belief_training": training, **meta})


def test_prior_correction_takes_the_loss_weighting_out(model: BRDPN) -> None:
    m = _weighted(model)
    m.fixed_veto_m = float("inf")
    assert m.prior_correction == 0.0  # the default: the net as trained
    d, pos, hand = _scene()
    s0 = m.new_belief(d)
    s = m.observe(m.observe(s0, pos[:6], hand[:6]), pos[6:], hand[6:], new_push=True)
    C, off = m.model_classes, ~np.eye(N, dtype=bool)
    prior = np.array([0.8, 0.2] if C == 2 else [0.82, 0.06, 0.06, 0.06])
    as_trained, at_rest = m.belief(s), m.belief(s0)
    for alpha in (0.5, 1.0):
        m.prior_correction = alpha
        want = as_trained[off][:, :C] * prior ** (alpha / 2)  # w_c ** -alpha
        want /= want.sum(-1, keepdims=True)
        b = m.belief(s)
        np.testing.assert_allclose(b[off][:, :C], want, atol=1e-9)
        assert (b[off][:, 0] > as_trained[off][:, 0]).all()  # "none" is the common class
        np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-9)
        np.testing.assert_array_equal(m.belief(s0), at_rest)  # the prior itself: unchanged
    # a caller's prior that allows pair (0, 1) only "none" and "fixed": the same factor
    allowed = np.ones((N, N, 4), dtype=bool)
    allowed[0, 1, 2:] = allowed[1, 0, 2:] = False
    r0 = m.new_belief(d, allowed=allowed)
    r = m.observe(m.observe(r0, pos[:6], hand[:6]), pos[6:], hand[6:], new_push=True)
    m.prior_correction = 0.0
    plain = m.belief(r)[0, 1]
    m.prior_correction = 1.0
    want = plain * np.append(prior, np.ones(4 - C)) ** 0.5
    np.testing.assert_allclose(m.belief(r)[0, 1], want / want.sum(), atol=1e-9)
    assert m.belief(r)[0, 1, 2:].sum() == 0.0
    assert _weighted(model, prior_correction=None).prior_correction == 0.0  # null: default
    unweighted = _weighted(model, weighting=False, prior_correction=1.0)
    unweighted.fixed_veto_m = float("inf")
    assert unweighted.prior_correction == 1.0  # read from the metadata ...
    np.testing.assert_allclose(unweighted.belief(s), as_trained, atol=1e-12)  # ... no effect
    for bad in (float("nan"), -0.1, 1.5):
        with pytest.raises(ValueError, match="prior_correction"):
            m.prior_correction = bad
    assert m.prior_correction == 1.0


def test_save_writes_the_prior_correction_set_now(model: BRDPN, tmp_path: Path) -> None:
    m = _weighted(model, prior_correction=1.0)
    m.prior_correction = 0.25
    assert BRDPN.load(m.save(tmp_path / "quarter")).prior_correction == 0.25
    m.prior_correction = 0.0  # the default: not written, so the loaded model has 0 too
    back = BRDPN.load(m.save(tmp_path / "none"))
    assert back.prior_correction == 0.0
    assert "prior_correction" not in json.loads((tmp_path / "none.json").read_text())


def test_dotted_checkpoint_names_keep_their_whole_name(model: BRDPN, tmp_path: Path) -> None:
    """``m-alpha0.25`` and ``m-alpha0.5`` are two checkpoints, not one ``m-alpha0``."""
    m = _weighted(model, prior_correction=1.0)
    for value in (0.25, 0.5):
        m.prior_correction = value
        m.save(tmp_path / f"m-alpha{value}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "m-alpha0.25.json", "m-alpha0.25.safetensors", "m-alpha0.5.json", "m-alpha0.5.safetensors",
    ]  # fmt: skip
    assert BRDPN.load(tmp_path / "m-alpha0.25").prior_correction == 0.25
    assert BRDPN.load(tmp_path / "m-alpha0.5.json").prior_correction == 0.5
    assert BRDPN.load(tmp_path / "m-alpha0.5.safetensors").prior_correction == 0.5


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_saved_weights_follow_the_umask_as_the_json_does(
    model: BRDPN, tmp_path: Path, umask: int
) -> None:
    """A model saved by one user loads in a service running as another (umask 022)."""
    old = os.umask(umask)
    try:
        stem = model.save(tmp_path / "m")
    finally:
        os.umask(old)
    modes = {p.suffix: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == {".json": 0o666 & ~umask, ".safetensors": 0o666 & ~umask}
    assert BRDPN.load(stem).belief_net_id == model.belief_net_id


def test_a_checkpoint_pair_is_never_mixed_from_two_saves(model: BRDPN, tmp_path: Path) -> None:
    """A save that fails on its metadata replaces nothing; a save cut between its two
    renames is completed by the next load; weights from another save are refused."""
    stem = model.save(tmp_path / "m")
    version = BRDPN.load(stem).meta["version"]
    other = BRDPN.untrained(seed=3)
    with pytest.raises(TypeError):
        other.save(stem, note=np.float32(1))  # not JSON-able: fails before any rename
    back = BRDPN.load(stem)
    assert back.meta["version"] == version
    torch.testing.assert_close(back.physics.state_dict(), model.physics.state_dict())
    # a save cut after its weights were renamed: the new JSON is still pending
    newer = other.save(tmp_path / "n")
    (tmp_path / "m.json").replace(tmp_path / "keep.json")
    (tmp_path / "n.json").replace(tmp_path / "m.json.tmp")
    (tmp_path / "n.safetensors").replace(tmp_path / "m.safetensors")
    (tmp_path / "keep.json").replace(tmp_path / "m.json")
    done = BRDPN.load(stem)  # takes the cut save's pending JSON, changing nothing on disk
    torch.testing.assert_close(done.physics.state_dict(), other.physics.state_dict())
    assert (tmp_path / "m.json.tmp").exists() and newer.name == "n"
    # the next save commits that pending JSON before writing its own, so even when it
    # fails the cut save's pair stays loadable
    with pytest.raises(TypeError):
        model.save(stem, note=np.float32(1))
    again = BRDPN.load(stem)
    torch.testing.assert_close(again.physics.state_dict(), other.physics.state_dict())
    assert not (tmp_path / "m.json.tmp").exists()
    # the weights of some other save, no pending JSON: refused, not loaded as this one
    BRDPN.untrained(seed=5).save(tmp_path / "o")
    (tmp_path / "o.safetensors").replace(tmp_path / "m.safetensors")
    with pytest.raises(ValueError, match="two saves"):
        BRDPN.load(stem)


def test_a_load_between_a_saves_two_renames_takes_the_new_pair_and_the_save_completes(
    model: BRDPN, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A reader (the service loading a model a trainer is saving) that lands between the
    saver's renames gets the new pair and leaves the disk alone, so the save still ends."""
    from brdpn import checkpoint

    stem = model.save(tmp_path / "m")
    other = BRDPN.untrained(seed=4)
    seen = []
    rename = os.replace

    def replace_then_read(src: object, dst: object) -> None:
        rename(src, dst)
        if str(dst).endswith(".safetensors"):
            seen.append(BRDPN.load(stem))  # the weights are new, the JSON still pending

    monkeypatch.setattr(checkpoint.os, "replace", replace_then_read)
    other.save(stem)
    monkeypatch.undo()
    torch.testing.assert_close(seen[0].physics.state_dict(), other.physics.state_dict())
    after = BRDPN.load(stem)
    torch.testing.assert_close(after.physics.state_dict(), other.physics.state_dict())
    assert not (tmp_path / "m.json.tmp").exists()


def test_a_new_push_restarts_the_history_velocity_and_rescoring_window(model: BRDPN) -> None:
    d, (pos_a, hand_a), (pos_b, hand_b) = _two_pushes()
    a = model.observe(model.new_belief(d), pos_a, hand_a)
    gap = np.array([0.0, 0.2])  # the objects moved while the pusher was away
    one = model.observe(a, pos_b[:1] + gap, hand_b[:1], new_push=True)
    np.testing.assert_array_equal(one.last_disp, np.zeros((N, 2)))  # at rest, not the jump
    np.testing.assert_array_equal(one.recent_pos, pos_b[:1] + gap)
    np.testing.assert_array_equal(one.segment_start, pos_b[0] + gap)
    for arr in (one.segment_start, one.segment_moved, one.recent_pos):
        assert not arr.flags.writeable
    two = model.observe(one, pos_b[1:3] + gap, hand_b[1:3])
    assert len(two.recent_pos) == 3 and two.evidence is not None
    assert not two.evidence.flags.writeable
    with pytest.raises(ValueError, match="evidence_weight"):
        model.evidence_weight = float("nan")
    with pytest.raises(ValueError, match="evidence_weight"):
        model.evidence_weight = -0.5
    assert model.evidence_weight == 1.0


def _apart_and_together(T: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Objects 0 and 1 slide together (their distance constant); object 2 slides away
    from object 3 by 10 cm; the hand follows object 0."""
    d = np.array([0.1, 0.1, 0.1, 0.1])
    start = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.4], [0.1, 0.4]])
    step = np.zeros((T, N, 2))
    step[:, :2, 0] = np.linspace(0.0, 0.1, T)[:, None]
    step[:, 2, 0] = -np.linspace(0.0, 0.1, T)
    pos = start[None] + step
    hand = pos[:, 0] - [0.1, 0.0]
    return d, pos, hand


def test_fixed_veto_rules_out_fixed_for_pairs_pulled_apart(
    model: BRDPN, monkeypatch: pytest.MonkeyPatch
) -> None:
    d, pos, hand = _apart_and_together()
    s = model.observe(model.new_belief(d), pos, hand)
    span = s.distance_span
    assert span is not None and span.shape == (N, N)
    assert span[0, 1] < 1e-9 and span[2, 3] > 0.05  # smoothed: less than the 10 cm
    b = model.belief(s)
    assert b[2, 3, JointType.FIXED] == 0.0 and b[3, 2, JointType.FIXED] == 0.0
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-9)
    with monkeypatch.context() as mp:
        mp.setattr(model, "fixed_veto_m", float("inf"))  # off: the net's belief, fixed allowed
        off = model.belief(s)
    assert off[2, 3, JointType.FIXED] > 0.0
    apart = span > 0.025  # object 2 moved away from every other object
    np.testing.assert_array_equal(apart[2], [True, True, False, True])
    assert not apart[[0, 1, 3]][:, [0, 1, 3]].any()
    assert np.all(b[apart][:, JointType.FIXED] == 0.0)
    np.testing.assert_allclose(b[~apart], off[~apart], atol=1e-12)  # the others unchanged
    # a caller who knows the pair is fixed (a prior allowing nothing else) is not overruled
    allowed = np.ones((N, N, 4), dtype=bool)
    allowed[2, 3] = allowed[3, 2] = [False, True, False, False]
    known = model.observe(model.new_belief(d, allowed=allowed), pos, hand)
    assert model.belief(known)[2, 3, JointType.FIXED] == pytest.approx(1.0)
    # a vetoed pair whose net belief was all "fixed" falls back to the prior without it
    raw = np.array(s.raw)
    raw[2, 3] = raw[3, 2] = np.eye(4)[JointType.FIXED]
    sure = model.belief(dataclasses.replace(s, raw=raw))
    want = model.class_prior * (np.arange(4) != JointType.FIXED)
    np.testing.assert_allclose(sure[2, 3], want / want.sum(), atol=1e-12)


def test_fixed_veto_waits_for_the_distance_average_to_settle(model: BRDPN) -> None:
    d, pos, hand = _apart_and_together()
    w = DISTANCE_WARMUP
    early = model.observe(model.new_belief(d), pos[: w - 1], hand[: w - 1])
    assert early.distance is not None and early.distance_span is None  # no veto yet
    np.testing.assert_array_equal(distance_span(pos[: w - 1]), np.zeros((N, N)))
    settled = model.observe(early, pos[w - 1 :], hand[w - 1 :])
    assert settled.distance_span[2, 3] > 0.025
    # one bad first frame (object 1, which moves rigidly with 0, seen 5 cm off) is averaged
    # away before the span is tracked, so it does not rule out a fixed 0-1
    jolt = np.array(pos)
    jolt[0, 1] += [0.05, 0.0]
    st = model.observe(model.new_belief(d), jolt, hand)
    assert 0.0 < st.distance_span[0, 1] < 0.025
    assert model.belief(st)[0, 1, JointType.FIXED] > 0.0
    assert distance_span(jolt)[0, 1] == pytest.approx(st.distance_span[0, 1])


def test_distance_span_is_incremental_across_calls_and_pushes(model: BRDPN) -> None:
    d, pos, hand = _apart_and_together()
    batch = model.observe(model.new_belief(d), pos, hand)
    inc = model.new_belief(d)
    for t in range(0, len(pos), 7):
        inc = model.observe(inc, pos[t : t + 7], hand[t : t + 7], new_push=t == 14)
    np.testing.assert_allclose(inc.distance_span, batch.distance_span, atol=1e-12)
    np.testing.assert_allclose(distance_span(pos), batch.distance_span, atol=1e-12)
    assert not inc.distance.flags.writeable and not inc.distance_hi.flags.writeable


def test_fixed_veto_is_validated_and_saved(
    model: BRDPN, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="fixed_veto_m"):
            model.fixed_veto_m = bad
    monkeypatch.setattr(model, "fixed_veto_m", 0.05)
    back = BRDPN.load(model.save(tmp_path / "m").with_suffix(""))
    assert back.fixed_veto_m == 0.05
    back.fixed_veto_m = float("inf")  # off is written as null (JSON has no infinity)
    stem = back.save(tmp_path / "off").with_suffix("")
    assert json.loads(stem.with_suffix(".json").read_text())["fixed_veto_m"] is None
    off = BRDPN.load(stem)
    assert off.fixed_veto_m == float("inf")
    off.fixed_veto_m = 0.025  # back to the default: the key goes, not a stale copy of it
    off.evidence_weight = 1.0
    meta = json.loads(off.save(tmp_path / "d").with_suffix(".json").read_text())
    assert "fixed_veto_m" not in meta and "evidence_weight" not in meta
    assert BRDPN.load(tmp_path / "d").fixed_veto_m == 0.025


def _belief_rules_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the code and constants that build a `BeliefState`: the
    state's fields, ``observe`` and its helpers, the belief net's modules, with docstrings,
    comments and formatting normalised away (`ast.unparse`)."""
    import ast
    import hashlib
    import inspect
    import textwrap

    from brdpn import api, belief_net, features, graph, nets, system

    def code(obj: object) -> str:
        tree = ast.parse(textwrap.dedent(inspect.getsource(obj)))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                    and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):  # fmt: skip
                node.body = body[1:] or [ast.Pass()]
        return ast.unparse(tree)

    parts = [code(m) for m in (belief_net, features, graph, nets)]
    parts += [code(getattr(system, f)) for f in ("belief_features", "belief_logits",
                                                  "pair_matrix", "_counts", "_node_statics",
                                                  "_scatter_nodes")]  # fmt: skip
    parts += [code(api.BeliefState), code(api._distance_track), code(api._readonly)]
    parts += [code(getattr(api.BRDPN, f)) for f in ("observe", "_run_belief", "_rest_hand",
                                                    "_closed_evidence")]  # fmt: skip
    consts = ("HISTORY_FRAMES", "SEGMENT_MOVE_M", "EVIDENCE_FLOOR", "REST_FRAMES",
              "DISTANCE_SMOOTHING", "DISTANCE_WARMUP")  # fmt: skip
    parts += [f"{c}={getattr(api, c)!r}" for c in consts]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


BELIEF_RULES = {1: "a79810a9dda9e3b2"}
"""`brdpn.api.BELIEF_STATE_VERSION` -> `_belief_rules_fingerprint` of its rules, as
Python `BELIEF_RULES_PYTHON` writes the code back (`ast.unparse` may differ by version)."""

BELIEF_RULES_PYTHON = (3, 11)


def test_the_belief_state_rules_change_only_with_their_version() -> None:
    """A service refuses to continue a checkpointed session built by other rules only if
    the version was bumped with them (`service.model.state_id`): this fails on any change
    to that code. A change that can alter a state: bump `BELIEF_STATE_VERSION` and add its
    fingerprint here. One that cannot (a rename, a refactor with the same numbers): replace
    the current version's fingerprint."""
    import sys

    from brdpn.api import BELIEF_STATE_VERSION

    if sys.version_info[:2] != BELIEF_RULES_PYTHON:
        pytest.skip(f"fingerprints are recorded on Python {BELIEF_RULES_PYTHON}")

    now = _belief_rules_fingerprint()
    assert BELIEF_RULES.get(BELIEF_STATE_VERSION) == now, (
        f"the rules that build a BeliefState changed (fingerprint {now}, version "
        f"{BELIEF_STATE_VERSION} has {BELIEF_RULES.get(BELIEF_STATE_VERSION)}): see this "
        "test's docstring"
    )
