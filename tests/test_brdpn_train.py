"""Training on literal toy pushes: the loss falls, checkpoints round-trip, resume is exact."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from brdpn import checkpoint
from brdpn.api import BRDPN
from brdpn.data import PhysicsBatch, Record, TrajectorySet, physics_batch
from brdpn.joints import JointType
from brdpn.toy import toy_push, toy_set
from brdpn.train import TrainConfig, load_trained_net, train
from brdpn.train_cli import main as train_main


@pytest.fixture(scope="module")
def toy() -> tuple[TrajectorySet, TrajectorySet]:
    torch.set_num_threads(1)
    return (
        TrajectorySet.from_trajectories(toy_set(8, T=30, seed=0)),
        TrajectorySet.from_trajectories(toy_set(4, T=30, seed=1)),
    )


def test_packing_pads_variable_object_counts_and_checks_fields() -> None:
    a = toy_push(T=10)
    b = Record(a.diameters[:2], a.pos[:, :2], a.hand, a.joint_type[:2, :2])
    s = TrajectorySet.from_trajectories([a, b])
    assert s.pos.shape == (2, 10, 3, 2) and s.counts.tolist() == [3, 2]
    assert s.joint_type[0, 0, 1] == JointType.FIXED
    freq = s.class_frequencies(4)
    assert freq[JointType.FIXED] == pytest.approx(4 / 8)  # 2 of 6 + 2 of 2 ordered pairs
    bad = Record(a.diameters, a.pos[:, :2], a.hand, a.joint_type)
    with pytest.raises(ValueError, match="trajectory 0"):
        TrajectorySet.from_trajectories([bad])
    batch = physics_batch(s, np.random.default_rng(0), 5, 2, 2)
    assert batch.target.shape == (5, 2, 3, 2) and batch.relations.shape == (5, 3, 3, 2)


def _history(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def test_physics_training_overfits_toy_pushes(toy: tuple, tmp_path: Path) -> None:
    tr, _ = toy
    tc = TrainConfig(
        net="physics", joints="fixed", max_steps=200, eval_every=50, batch_size=16,
        noise_prob=0.0, val_horizon=20, budget_min=5, augment="none",
    )  # fmt: skip
    result = train(tc, tr, tr, tmp_path, progress=False)
    h = _history(tmp_path)
    assert h[-1]["train_loss"] < 0.3 * h[0]["train_loss"]
    assert result["best"]["rollout_cm"] < h[0]["rollout_cm"] or h[0]["rollout_cm"] < 1.0
    _, meta = load_trained_net(tmp_path / "best")
    assert (
        meta["kind"] == "physics" and meta["metrics"]["rollout_cm"] == result["best"]["rollout_cm"]
    )


def test_belief_training_learns_jointed_vs_unjointed(toy: tuple, tmp_path: Path) -> None:
    tr, va = toy
    tc = TrainConfig(
        net="belief", joints="fixed", max_steps=100, eval_every=50, batch_size=8, window=25,
        loss_from=5, budget_min=5, augment="none",  # overfitting: the same samples every pass
    )  # fmt: skip
    result = train(tc, tr, va, tmp_path, progress=False)
    h = _history(tmp_path)
    assert h[-1]["train_loss"] < 0.5 * h[0]["train_loss"]
    assert result["best"]["acc_final"] > 0.9


def test_resume_continues_exactly(toy: tuple, tmp_path: Path) -> None:
    tr, va = toy
    kw = dict(net="physics", joints="fixed", eval_every=10, batch_size=8, val_horizon=10)
    train(TrainConfig(**kw, max_steps=20), tr, va, tmp_path / "a", progress=False)
    train(TrainConfig(**kw, max_steps=10), tr, va, tmp_path / "b", progress=False)
    train(TrainConfig(**kw, max_steps=20), tr, va, tmp_path / "b", resume=True, progress=False)
    ta, ma = checkpoint.load(tmp_path / "a" / "last")
    tb, mb = checkpoint.load(tmp_path / "b" / "last")
    assert ma["step"] == mb["step"] == 20
    for k in ta:
        if k.startswith("net."):
            assert torch.equal(ta[k], tb[k]), k
    assert ma["history"][-1]["rollout_cm"] == mb["history"][-1]["rollout_cm"]
    with pytest.raises(ValueError, match="resume"):
        train(
            TrainConfig(**{**kw, "net": "belief"}, max_steps=30),
            tr,
            va,
            tmp_path / "b",
            resume=True,
        )
    with pytest.raises(ValueError, match="trained with batch_size=8, this run asks for 16"):
        train(TrainConfig(**{**kw, "batch_size": 16}, max_steps=30), tr, va, tmp_path / "b",
              resume=True)  # fmt: skip
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        TrainConfig(**kw, max_steps=0)
    for minutes in (float("nan"), float("inf"), 0.0):
        with pytest.raises(ValueError, match="budget_min must be > 0 and finite"):
            TrainConfig(**{**kw, "budget_min": minutes})
    assert TrainConfig(**{**kw, "budget_min": float("inf")}, max_steps=5).max_steps == 5
    # a run saved before the check stored 0 for "no limit": it still loads (average, resume)
    assert TrainConfig.from_dict({**kw, "max_steps": 0}).max_steps is None


def test_resume_after_a_stop_between_evaluations_continues_exactly(
    toy: tuple, tmp_path: Path
) -> None:
    """A budget stop ends between the eval_every grid points; its final evaluation must
    not step the LR scheduler or enter the history the resumed run continues from."""
    tr, va = toy
    kw = dict(
        net="physics", joints="fixed", eval_every=10, batch_size=8, val_horizon=10,
        lr_patience=1,
    )  # fmt: skip
    train(TrainConfig(**kw, max_steps=40), tr, va, tmp_path / "a", progress=False)
    train(TrainConfig(**kw, max_steps=15), tr, va, tmp_path / "b", progress=False)
    train(TrainConfig(**kw, max_steps=40), tr, va, tmp_path / "b", resume=True, progress=False)
    ta, ma = checkpoint.load(tmp_path / "a" / "last")
    tb, mb = checkpoint.load(tmp_path / "b" / "last")
    assert [e["step"] for e in mb["history"]] == [e["step"] for e in ma["history"]]
    assert [e["lr"] for e in mb["history"]] == [e["lr"] for e in ma["history"]]
    _, best_b = checkpoint.load(tmp_path / "b" / "best")
    assert best_b["metrics"]["step"] == mb["best_metrics"]["step"]  # best and last agree
    for k in ta:
        if k.startswith("net."):
            assert torch.equal(ta[k], tb[k]), k


def test_cli_trains_and_packages_a_loadable_model(tmp_path: Path) -> None:
    common = ["--joints", "fixed", "--toy", "6", "--max-steps", "20", "--budget-min", "2"]
    small = ["--set", "eval_every=10", "val_horizon=10", "window=15", "loss_from=2", "batch_size=4"]
    assert train_main(["physics", *common, "--out", str(tmp_path / "p"), *small]) == 0
    assert train_main(["belief", *common, "--out", str(tmp_path / "b"), *small]) == 0
    stem = tmp_path / "model"
    pkg = ["package", "--physics", str(tmp_path / "p" / "best")]
    pkg += ["--belief", str(tmp_path / "b" / "best"), "--out", str(stem)]
    assert train_main(pkg) == 0
    m = BRDPN.load(stem)
    assert m.joints == "fixed" and m.prior_correction == 0.0  # none written
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert "rollout_cm" in meta["physics_training"]["metrics"]
    assert "acc_mean" in meta["belief_training"]["metrics"]
    assert train_main([*pkg[:-1], str(tmp_path / "half"), "--prior-correction", "0.5"]) == 0
    half = BRDPN.load(tmp_path / "half")
    assert half.prior_correction == 0.5 and half._correction is not None  # class-weighted net
    with pytest.raises(SystemExit):  # refused before anything is written
        train_main([*pkg[:-1], str(tmp_path / "bad"), "--prior-correction", "1.5"])
    assert not (tmp_path / "bad.json").exists()
    assert train_main(["physics", "--joints", "fixed", "--toy", "4", "--out", str(tmp_path / "x"),
                       "--set", "batch_size=0"]) == 2  # fmt: skip


def test_prior_correction_flags_parse_and_refuse() -> None:
    import argparse

    from brdpn.train_cli import _alpha, _alphas

    assert _alphas("0, 0.5,,1") == [0.0, 0.5, 1.0] and _alpha("0.25") == 0.25
    for bad in ("", "nan", "-0.1", "1.5", "a", "0,2"):
        with pytest.raises(argparse.ArgumentTypeError):
            _alphas(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        _alpha("0,1")


def test_evaluate_belief_reads_the_probabilities_under_a_class_scale(toy: tuple) -> None:
    from brdpn.belief_net import BeliefConfig
    from brdpn.train import build_net, evaluate_belief

    _, val = toy
    net = build_net(BeliefConfig(n_classes=2))
    plain = evaluate_belief(net, val, 4)
    assert evaluate_belief(net, val, 4, class_scale=np.ones(2)) == pytest.approx(plain, abs=1e-6)
    assert 0 < plain["nll_mean"] < 20
    # all weight on "none": every pair called unjointed (all frames, every jointed pair wrong)
    none = evaluate_belief(net, val, 4, class_scale=np.array([1.0, 1e-12]))
    assert none["acc_jointed_mean"] == 0.0 and none["acc_unjointed_mean"] == 1.0
    fixed = evaluate_belief(net, val, 4, class_scale=np.array([1e-12, 1.0]))
    assert fixed["acc_jointed_mean"] == 1.0 and fixed["acc_unjointed_mean"] == 0.0


def test_checkpoint_refuses_missing_files_and_unknown_config_fields(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        BRDPN.load(tmp_path / "nothing")
    m = BRDPN.untrained("fixed")
    stem = m.save(tmp_path / "m")
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["physics_config"]["bogus"] = 1
    stem.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="bogus"):
        BRDPN.load(stem)


def test_multi_step_loss_is_the_error_of_the_nets_own_rollout(toy: tuple) -> None:
    """With noise-corrected targets, the R-step loss is the mean squared (standardised)
    position error of the net's own R-step rollout; its first step is the 1-step loss."""
    from dataclasses import replace

    from brdpn.system import rollout
    from brdpn.train import physics_loss

    tr, _ = toy
    net = BRDPN.untrained("fixed", seed=0).physics.train(False)
    b = physics_batch(tr, np.random.default_rng(3), 6, 3, 2)
    rng = np.random.default_rng(0)
    tc = TrainConfig(net="physics", joints="fixed", rollout_steps=3, noise="none")
    t = lambda x, dt=torch.float32: torch.tensor(x, dtype=dt)  # noqa: E731
    with torch.no_grad():
        pred = rollout(
            net, t(b.pos0), t(b.disp0), t(b.hand), t(b.diameters), t(b.hand_diameter),
            t(b.relations), t(b.counts, torch.long),
        )  # fmt: skip
    scale = net.config.scaler.velocity / net.target_norm.std.double().numpy()  # (2,)
    valid = (np.arange(b.pos0.shape[1])[None] < b.counts[:, None])[:, None, :, None]
    sq = ((pred.double().numpy() - b.target) * scale) ** 2 * valid  # (S, R, N, 2)
    per_step = sq.sum((0, 2, 3)) / (valid.sum() * 2)  # (R,)
    loss3 = physics_loss(net, b, tc, rng, (1.0, 1.0))
    assert float(loss3.detach()) == pytest.approx(per_step.mean(), rel=1e-4)
    b1 = replace(b, hand=b.hand[:, :2], target=b.target[:, :1])
    loss1 = physics_loss(net, b1, replace(tc, rollout_steps=1), rng, (1.0, 1.0))
    assert float(loss1.detach()) == pytest.approx(per_step[0], rel=1e-4)
    # the gradient flows back through the rollout: later steps change it
    g3 = torch.autograd.grad(loss3, list(net.parameters()), allow_unused=True)
    g1 = torch.autograd.grad(loss1, list(net.parameters()), allow_unused=True)
    diff = sum(float((a - c).abs().sum()) for a, c in zip(g3, g1, strict=True) if a is not None)
    assert diff > 0


def test_average_checkpoints_is_the_parameter_mean(toy: tuple, tmp_path: Path) -> None:
    from brdpn.train import average_checkpoints

    tr, va = toy
    tc = TrainConfig(net="physics", joints="fixed", max_steps=6, eval_every=3, batch_size=4,
                     val_horizon=10, val_max_traj=2, lr=0.01)  # fmt: skip
    train(tc, tr, va, tmp_path / "a", progress=False)
    train(TrainConfig(**{**tc.to_dict(), "lr": 0.001}), tr, va, tmp_path / "b", progress=False)
    train(TrainConfig(**{**tc.to_dict(), "seed": 1}), tr, va, tmp_path / "c", progress=False)
    stems = [tmp_path / "a" / "last", tmp_path / "b" / "last"]
    a, b = (load_trained_net(s)[0] for s in stems)
    avg, meta = average_checkpoints(stems, tmp_path / "avg")
    assert meta["kind"] == "physics" and isinstance(avg, type(a))
    back, back_meta = load_trained_net(tmp_path / "avg")
    assert back_meta["averaged_from"] == [str(s) for s in stems]
    pa, pb, pm = (dict(n.named_parameters()) for n in (a, b, back))
    assert any(not torch.equal(pa[k], pb[k]) for k in pa)  # two different nets
    for k in pm:
        torch.testing.assert_close(pm[k], (pa[k] + pb[k]) / 2)
    btc = TrainConfig(net="belief", joints="fixed", max_steps=1, eval_every=1, batch_size=2,
                      window=8, loss_from=2, val_max_traj=2)  # fmt: skip
    train(btc, tr, va, tmp_path / "bel", progress=False)
    with pytest.raises(ValueError, match="not the same net"):
        average_checkpoints([stems[0], tmp_path / "bel" / "last"], tmp_path / "bad")
    with pytest.raises(ValueError, match="different buffer"):  # norms fitted on other samples
        average_checkpoints([stems[0], tmp_path / "c" / "last"], tmp_path / "bad")
    with pytest.raises(ValueError, match="at least one"):
        average_checkpoints([], tmp_path / "bad")
    assert not (tmp_path / "bad.json").exists()


# ---------------------------------------------------------------------- symmetry augmentation
def _gram(*parts: np.ndarray) -> np.ndarray:
    """Per-sample inner products of every 2-vector of the sample (positions, displacements,
    hand, targets). Shapes: parts (S, ..., 2) -> (S, K, K)."""
    v = np.concatenate([p.reshape(p.shape[0], -1, 2) for p in parts], 1)
    return v @ v.transpose(0, 2, 1)


def _explicit_map(x: np.ndarray, theta: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """Mirror (y -> -y where ``flip``), then rotate by ``theta``, with complex numbers."""
    z = x[..., 0] + 1j * x[..., 1]
    shape = (-1,) + (1,) * (z.ndim - 1)
    z = np.where(flip.reshape(shape), np.conj(z), z) * np.exp(1j * theta).reshape(shape)
    return np.stack([z.real, z.imag], -1)


def _explicit_draws(seed: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)  # the draws of brdpn.data.random_orthogonal, in order
    return rng.uniform(0.0, 2.0 * np.pi, size), rng.random(size) < 0.5


def test_augmentation_is_one_orthogonal_map_per_sample_and_keeps_labels(toy: tuple) -> None:
    from brdpn.data import augment_belief, augment_physics, belief_batch

    tr, _ = toy
    b = physics_batch(tr, np.random.default_rng(3), 200, 3, 2)
    a = augment_physics(b, "rotate_mirror", np.random.default_rng(5))
    # every inner product of every vector of a sample is kept: distances between objects,
    # hand and targets, displacement lengths and angles, all under one map per sample
    np.testing.assert_allclose(
        _gram(a.pos0, a.disp0, a.hand, a.target), _gram(b.pos0, b.disp0, b.hand, b.target),
        atol=1e-12,
    )  # fmt: skip
    assert np.abs(a.pos0 - b.pos0).max() > 0.05 and np.abs(a.target - b.target).max() > 0.05
    for name in ("diameters", "hand_diameter", "relations", "counts"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name

    # mirrored samples flip the orientation of (object 0 -> object 1, object 0 -> hand)
    def orient(x: PhysicsBatch) -> np.ndarray:
        u, w = x.pos0[:, 1] - x.pos0[:, 0], x.hand[:, 0] - x.pos0[:, 0]
        return np.sign(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0])

    flipped = orient(a) != orient(b)
    assert 0.3 < flipped.mean() < 0.7
    # the augmented sample is exactly the explicit rotation/mirror of the original
    theta, flip = _explicit_draws(5, 200)
    assert np.array_equal(flipped, flip)
    for name in ("pos0", "disp0", "hand", "target"):
        want = _explicit_map(getattr(b, name), theta, flip)
        np.testing.assert_allclose(getattr(a, name), want, atol=1e-12, err_msg=name)
    bb = belief_batch(tr, np.random.default_rng(4), 50, 12)
    ab = augment_belief(bb, "rotate_mirror", np.random.default_rng(6))
    np.testing.assert_allclose(_gram(ab.pos, ab.hand), _gram(bb.pos, bb.hand), atol=1e-12)
    assert np.abs(ab.pos - bb.pos).max() > 0.05
    assert np.array_equal(ab.joint_type, bb.joint_type) and np.array_equal(ab.counts, bb.counts)
    with pytest.raises(ValueError, match="augment"):
        augment_physics(b, "rotate", np.random.default_rng(0))


def test_augment_none_leaves_batches_and_the_rng_untouched(toy: tuple) -> None:
    from brdpn.data import augment_belief, augment_physics, belief_batch

    tr, _ = toy
    b = physics_batch(tr, np.random.default_rng(3), 8, 2, 2)
    bb = belief_batch(tr, np.random.default_rng(3), 4, 10)
    rng = np.random.default_rng(9)
    state = rng.bit_generator.state
    assert augment_physics(b, "none", rng) is b and augment_belief(bb, "none", rng) is bb
    assert rng.bit_generator.state == state  # runs without augmentation draw what they drew


def test_belief_observation_noise_is_per_window_and_spares_padding(toy: tuple) -> None:
    from dataclasses import replace

    from brdpn.data import belief_batch, noisy_belief

    tr, _ = toy
    bb = belief_batch(tr, np.random.default_rng(4), 400, 12)
    n = bb.pos.shape[2]
    assert n >= 2
    counts = np.where(np.arange(400) % 2 == 0, 1, bb.counts)  # half the windows: 1 real object
    bb = replace(bb, counts=counts)
    rng = np.random.default_rng(9)
    state = rng.bit_generator.state
    assert noisy_belief(bb, 0.0, rng) is bb and rng.bit_generator.state == state
    nb = noisy_belief(bb, 0.004, np.random.default_rng(10))
    d = nb.pos - bb.pos  # (S, W+1, N, 2)
    one = counts == 1
    assert np.all(d[one][:, :, 1:] == 0.0)  # padding slots are never perturbed
    assert np.all(np.abs(d[~one]).max(axis=(1, 2, 3)) > 0)
    # one sigma per window, the same for objects and hand, spread over (0, 4 mm)
    sig_obj = d[~one].reshape(int((~one).sum()), -1).std(1)
    sig_hand = (nb.hand - bb.hand)[~one].reshape(int((~one).sum()), -1).std(1)
    assert np.corrcoef(sig_obj, sig_hand)[0, 1] > 0.8
    assert sig_obj.max() < 0.006 and sig_obj.min() < 0.001 and sig_obj.max() > 0.003
    assert 0.0015 < sig_obj.mean() < 0.0025  # E[U(0, 4 mm)] = 2 mm
    for name in ("joint_type", "counts", "diameters", "hand_diameter"):
        assert np.array_equal(getattr(nb, name), getattr(bb, name)), name
    assert TrainConfig(net="belief", belief_noise_m=0.003).belief_noise_m == 0.003
    old = {k: v for k, v in TrainConfig(net="belief").to_dict().items() if k != "belief_noise_m"}
    assert TrainConfig.from_dict(old).belief_noise_m == 0.0  # older runs trained clean
    for bad in (-0.001, 0.5, float("nan")):
        with pytest.raises(ValueError, match="belief_noise_m"):
            TrainConfig(net="belief", belief_noise_m=bad)


def test_losses_on_augmented_batches_are_the_losses_of_rotated_inputs(toy: tuple) -> None:
    from dataclasses import replace

    from brdpn.data import augment_belief, augment_physics, belief_batch
    from brdpn.train import belief_loss, physics_loss

    tr, _ = toy
    model = BRDPN.untrained("fixed", seed=0)
    net = model.physics.train(False)
    tc = TrainConfig(net="physics", joints="fixed", rollout_steps=3, noise="none",
                     augment="rotate_mirror")  # fmt: skip
    b = physics_batch(tr, np.random.default_rng(3), 16, 3, 2)
    theta, flip = _explicit_draws(7, 16)
    rot = replace(b, **{k: _explicit_map(getattr(b, k), theta, flip)
                        for k in ("pos0", "disp0", "hand", "target")})  # fmt: skip
    with torch.no_grad():
        aug = augment_physics(b, tc.augment, np.random.default_rng(7))
        la = float(physics_loss(net, aug, tc, np.random.default_rng(0), (1.0, 1.0)))
        lr_ = float(physics_loss(net, rot, tc, np.random.default_rng(0), (1.0, 1.0)))
        l0 = float(physics_loss(net, b, tc, np.random.default_rng(0), (1.0, 1.0)))
    assert la == pytest.approx(lr_, rel=1e-5)
    assert abs(la - l0) > 1e-4 * l0  # the (untrained) net is not rotation invariant
    bnet = model.belief_net.train(False)
    btc = TrainConfig(net="belief", joints="fixed", window=12, loss_from=2)
    bb = belief_batch(tr, np.random.default_rng(4), 8, 12)
    theta, flip = _explicit_draws(8, 8)
    brot = replace(bb, pos=_explicit_map(bb.pos, theta, flip),
                   hand=_explicit_map(bb.hand, theta, flip))  # fmt: skip
    with torch.no_grad():
        ba = float(
            belief_loss(
                bnet, augment_belief(bb, "rotate_mirror", np.random.default_rng(8)), btc, None
            )
        )
        br = float(belief_loss(bnet, brot, btc, None))
        b0 = float(belief_loss(bnet, bb, btc, None))
    assert ba == pytest.approx(br, rel=1e-5)
    assert abs(ba - b0) > 1e-6


def test_augment_field_round_trips_and_old_configs_load_as_none(toy: tuple, tmp_path: Path) -> None:
    from brdpn.train import average_checkpoints

    tc = TrainConfig(net="physics", joints="fixed", augment="rotate_mirror")
    assert TrainConfig.from_dict(tc.to_dict()) == tc
    old = {k: v for k, v in tc.to_dict().items() if k != "augment"}
    assert TrainConfig.from_dict(old).augment == "none"  # saved before the field: no augmentation
    assert TrainConfig.from_dict(old, saved=False).augment == TrainConfig().augment
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(augment="rotate")
    tr, va = toy
    run = TrainConfig(net="physics", joints="fixed", max_steps=4, eval_every=2, batch_size=4,
                      val_horizon=10, val_max_traj=2, augment="rotate_mirror")  # fmt: skip
    train(run, tr, va, tmp_path / "a", progress=False)
    _, meta = load_trained_net(tmp_path / "a" / "last")
    assert meta["train_config"]["augment"] == "rotate_mirror"
    # a checkpoint written before the field existed
    js = tmp_path / "a" / "best.json"
    m = json.loads(js.read_text())
    del m["train_config"]["augment"]
    js.write_text(json.dumps(m))
    _, avg_meta = average_checkpoints([tmp_path / "a" / "best"], tmp_path / "avg")
    saved = json.loads((tmp_path / "avg.json").read_text())
    assert saved["train_config"]["augment"] == "none" and avg_meta["kind"] == "physics"
    bad = ["physics", "--joints", "fixed", "--toy", "4", "--out", str(tmp_path / "x"),
           "--set", "augment=rotate"]  # fmt: skip
    assert train_main(bad) == 2


def test_recipe_trains_all_four_packages_both_and_resumes(tmp_path: Path) -> None:
    """`brdpn-train recipe` on toy data: four runs (two at a time), two loadable models,
    the time used booked per run; a second call skips finished runs; another seed on the
    same directory is refused."""
    from brdpn.recipe import JOBS, run_recipe

    out = tmp_path / "recipe"
    assert train_main(["recipe", "--toy", "8", "--out", str(out), "--cpu-min", "0.2"]) == 0
    state = json.loads((out / "recipe.json").read_text())
    assert set(state["runs"]) == {j.name for j in JOBS}
    for name, run in state["runs"].items():
        assert run["done"] and run["minutes"] > 0, name
        assert (out / name / "best.safetensors").is_file()
    for joints in ("fixed", "mixed"):
        m = BRDPN.load(out / f"model-{joints}")
        assert m.joints == joints and m.version == f"recipe-{joints}-s0"
    before = {n: r["minutes"] for n, r in state["runs"].items()}
    again = run_recipe(Path("data"), out, cpu_min=0.2, toy=8, package=False)
    assert {n: r["minutes"] for n, r in again["runs"].items()} == before  # nothing re-ran
    # an interrupted run: resumed from its last checkpoint with the rest of its budget
    # 0.3 min of wall clock left: enough for a new evaluation on a loaded machine too (with
    # 0.06 min the resumed process could spend all of it starting up)
    used = 0.2 / 4 - 0.3
    state["runs"]["belief-mixed"] = {"minutes": used, "done": False}
    (out / "recipe.json").write_text(json.dumps(state))
    evals = len((out / "belief-mixed" / "metrics.jsonl").read_text().splitlines())
    resumed = run_recipe(Path("data"), out, cpu_min=0.2, toy=8, package=False, poll_s=0.2)
    assert resumed["runs"]["belief-mixed"]["done"]
    assert resumed["runs"]["belief-mixed"]["minutes"] > used
    assert len((out / "belief-mixed" / "metrics.jsonl").read_text().splitlines()) > evals
    others = {n: r["minutes"] for n, r in resumed["runs"].items() if n != "belief-mixed"}
    assert others == {n: m for n, m in before.items() if n != "belief-mixed"}
    with pytest.raises(ValueError, match="another budget, seed or data"):
        run_recipe(Path("data"), out, cpu_min=0.2, seed=1, toy=8)
    with pytest.raises(ValueError, match="another budget, seed or data"):
        run_recipe(Path("elsewhere"), out, cpu_min=0.2, toy=8)


# ---------------------------------------------------------------------- command line checks
@pytest.fixture(scope="module")
def val_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-trajectory data set made with the real simulator (fixed joints)."""
    from sim.generate import GenConfig, generate

    root = tmp_path_factory.mktemp("val") / "sparse-fixed-3"
    generate(GenConfig("sparse", "fixed", objects=3, scenes=1, seed=1, trajectories=1, frames=20),
             root, workers=1)  # fmt: skip
    return root


TINY = ["--joints", "fixed", "--toy", "4", "--max-steps", "2", "--budget-min", "2",
        "--set", "eval_every=1", "val_horizon=5", "batch_size=2", "val_max_traj=2"]  # fmt: skip


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *words: str) -> None:
    """``argv`` exits 2 with a message naming ``words``: one line on stderr (an argparse
    refusal: its usage, then one line)."""
    capsys.readouterr()
    try:
        rc = train_main(argv)
        usage = False
    except SystemExit as e:
        rc, usage = e.code, True
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (argv, err)
    assert err and all(w in err[-1] for w in words), (argv, err)
    if not usage:
        assert len(err) == 1, err  # no traceback


def test_settings_are_converted_to_their_field_types() -> None:
    from brdpn.belief_net import BeliefConfig
    from brdpn.configio import coerce_fields, parse_assignments
    from brdpn.physics import PhysicsConfig

    for text, want in (("true", True), ("True", True), ("1", True), ("false", False),
                       ("False", False), ("0", False)):  # fmt: skip
        assert parse_assignments(PhysicsConfig, [f"layernorm={text}"], "--override") == {
            "layernorm": want
        }
    got = parse_assignments(
        PhysicsConfig, ["relation_encoder=[8, 8]", "cutoff=.3", "steps=3"], "--override"
    )
    assert got == {"relation_encoder": (8, 8), "cutoff": 0.3, "steps": 3}
    assert type(got["cutoff"]) is float and type(got["steps"]) is int
    sets = parse_assignments(
        TrainConfig,
        ["lr=.001", "class_weighting=False", "max_steps=none", "init=release:/x", "augment=none"],
        "--set",
    )
    assert sets == {"lr": 0.001, "class_weighting": False, "max_steps": None,
                    "init": "release:/x", "augment": "none"}  # fmt: skip
    bad = {
        "layernorm=maybe": "layernorm", "steps=abc": "steps", "state_size=1.5": "state_size",
        "relation_encoder=[8.5]": "relation_encoder", "nosuch=1": "nosuch",
        "dropout=nan": "dropout", "scaler={\"bogus\": 1}": "scaler", "steps": "key=value",
    }  # fmt: skip
    for item, key in bad.items():
        with pytest.raises(ValueError, match=key):
            parse_assignments(BeliefConfig if "bogus" in item else PhysicsConfig, [item], "--o")
    # a new run's dict settings are converted too, overrides by the net's config
    tc = TrainConfig.from_dict(
        {"net": "belief", "lr": "0.01", "overrides": {"layernorm": "false", "steps": 3}},
        saved=False,
    )
    assert tc.lr == 0.01 and tc.overrides == {"layernorm": False, "steps": 3}
    for d in ({"overrides": {"nosuch": 1}}, {"overrides": {"steps": 0}}, {"seed": "x"}):
        with pytest.raises(ValueError):
            TrainConfig.from_dict(d, saved=False)
    assert coerce_fields(TrainConfig, {"max_steps": 5, "budget_min": 2}) == {
        "max_steps": 5, "budget_min": 2.0,
    }  # fmt: skip


def test_cli_settings_reach_the_run_with_their_types(tmp_path: Path) -> None:
    """`--override layernorm=False` turns LayerNorm off (the string "False" turned it on);
    `--set class_weighting=False lr=.001` are a bool and a float."""
    argv = ["belief", *TINY, "window=8", "loss_from=2", "class_weighting=False", "lr=.001",
            "--override", "layernorm=False", "relation_encoder=[16,16]", "--out",
            str(tmp_path / "b")]  # fmt: skip
    assert train_main(argv) == 0
    meta = json.loads((tmp_path / "b" / "last.json").read_text())
    assert meta["net_config"]["layernorm"] is False
    assert meta["net_config"]["relation_encoder"] == [16, 16]
    assert meta["train_config"]["class_weighting"] is False
    assert meta["train_config"]["lr"] == 0.001


def test_cli_refuses_bad_settings_before_loading_data(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ["--out", str(tmp_path / "r"), "--data", "/nope", "--val", "/nope"]
    for argv, key in (
        (["--override", "layernorm=maybe"], "--override layernorm"),
        (["--override", "steps=abc"], "--override steps"),
        (["--override", "state_size=1.5"], "--override state_size"),
        (["--override", "nosuch=1"], "--override nosuch"),
        (["--override", "steps=0"], "steps"),
        (["--set", "lr=abc"], "--set lr"),
        (["--set", "batch_size"], "--set"),
    ):
        _refused(capsys, ["physics", *out, *argv], key)
    assert not (tmp_path / "r").exists()


def test_cli_refuses_bad_arguments_up_front(
    tmp_path: Path, val_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    run = ["physics", *TINY]
    out = ["--out", str(tmp_path / "r")]
    _refused(capsys, ["physics", *out, "--data", "/nope", "--val", str(val_dir)], "--data /nope")
    _refused(capsys, ["physics", *out, "--data", str(val_dir), "--val", "/nope"], "--val /nope")
    _refused(capsys, ["physics", *out, "--data", str(tmp_path), "--val", str(val_dir)],
             "--data", "not a data set")  # fmt: skip
    for threads in ("0", "-2"):
        _refused(capsys, [*run, *out, "--threads", threads], "--threads")
    _refused(capsys, [*run, *out, "--device", "gpu0"], "--device")
    if not torch.cuda.is_available():
        _refused(capsys, [*run, *out, "--device", "cuda"], "--device", "CUDA")
    _refused(capsys, ["physics", "--toy", "-3", *out], "--toy")
    _refused(capsys, ["physics", "--toy", "4", "--seed", "-1", *out], "--seed")
    for minutes in ("nan", "0", "-5", "ten"):  # a NaN budget never ran out
        _refused(capsys, ["physics", "--toy", "4", "--budget-min", minutes, *out], "--budget-min")
    _refused(capsys, ["physics", "--toy", "4", "--budget-min", "inf", *out], "inf only with")
    recipe = ["recipe", "--out", str(tmp_path / "rec")]
    _refused(capsys, [*recipe, "--cpu-min", "nan"], "--cpu-min")
    _refused(capsys, [*recipe, "--parallel", "0"], "--parallel")
    _refused(capsys, [*recipe, "--toy", "-1"], "--toy")
    assert not (tmp_path / "rec").exists()
    _refused(capsys, [*run, "--out", str(afile)], "--out", "not a directory")
    _refused(capsys, [*run, "--out", str(afile / "sub")], "--out", "not a directory")
    _refused(capsys, [*run, *out, "--resume", "--force"], "--force")
    pkg = ["package", "--physics", "/nope", "--belief", "/nope", "--out", str(tmp_path / "m")]
    _refused(capsys, pkg, "package", "/nope")
    _refused(capsys, [*pkg[:-1], str(afile / "m")], "package", "--out")
    from brdpn.api import MODELS_DIR

    shipped = str(MODELS_DIR / "default-mixed")  # a packaged model, not a training run
    pkg = ["package", "--physics", shipped, "--belief", shipped, "--out", str(tmp_path / "m")]
    _refused(capsys, pkg, "--physics", "not a training checkpoint")
    assert not (tmp_path / "r").exists()


def test_a_run_is_kept_unless_resume_or_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    run, out = tmp_path / "run", ["--out", str(tmp_path / "run")]

    def step() -> int:
        return json.loads((run / "last.json").read_text())["step"]

    def evaluations() -> int:
        return len((run / "metrics.jsonl").read_text().splitlines())

    assert train_main(["physics", *TINY, *out]) == 0
    assert step() == 2 and evaluations() == 2
    _refused(capsys, ["physics", *TINY, *out], "already holds a run", "--resume", "--force")
    assert step() == 2 and evaluations() == 2  # untouched
    assert train_main(["physics", *TINY, *out, "--resume", "--max-steps", "3"]) == 0
    assert step() == 3 and evaluations() == 3
    assert train_main(["physics", *TINY, *out, "--force"]) == 0
    assert step() == 2 and evaluations() == 2  # a new run, its own history only
    caplog.clear()
    with caplog.at_level("WARNING", logger="brdpn.train_cli"):
        assert train_main(["physics", *TINY, "--out", str(tmp_path / "empty"), "--resume"]) == 0
    assert f"no run to resume in {tmp_path / 'empty'}; starting fresh" in caplog.text


def test_a_run_with_a_list_valued_override_resumes(tmp_path: Path) -> None:
    """``--override relation_encoder=[32,32]`` (``--help``'s own example) comes back from
    the checkpoint as a JSON list: the resume check compared it with the parsed tuple and
    refused every such run."""
    out = ["--out", str(tmp_path / "run"), "--override", "relation_encoder=[32,32]"]
    assert train_main(["physics", *TINY, *out]) == 0
    assert train_main(["physics", *TINY, *out, "--resume", "--max-steps", "3"]) == 0
    assert json.loads((tmp_path / "run" / "last.json").read_text())["step"] == 3


def test_a_resume_with_other_settings_is_refused_before_any_data_loads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The settings check ran only after the data sets had loaded (minutes for real sets):
    here the data do not even exist, and the refusal still names the setting."""
    out = ["--out", str(tmp_path / "run")]
    assert train_main(["physics", *TINY, *out]) == 0
    real = [a for a in TINY if a not in ("--toy", "4")]
    again = ["physics", *real, "lr=0.5", "--data", str(tmp_path / "nope"), "--val",
             str(tmp_path / "nope"), *out, "--resume"]  # fmt: skip
    _refused(capsys, again, "was trained with lr=")
    assert json.loads((tmp_path / "run" / "last.json").read_text())["step"] == 2


def test_evaluate_reads_shipped_models_and_refuses_bad_numbers(
    val_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    argv = ["evaluate", "default-fixed", "--val", str(val_dir), "--horizon", "5"]
    assert train_main(argv) == 0
    res = json.loads(capsys.readouterr().out)["default-fixed"]
    assert res["physics"]["horizon"] == 5.0 and 0.0 <= res["belief"]["acc_mean"] <= 1.0
    for flag, value in (("--horizon", "0"), ("--horizon", "-5"), ("--max-traj", "0")):
        _refused(capsys, [*argv, flag, value], flag)
    _refused(capsys, ["evaluate", "no-such-model", "--val", str(val_dir)], "no-such-model")
    _refused(capsys, ["evaluate", "default-fixed", "--val", "/nope"], "--val /nope")


def test_train_help_gives_units_and_a_plain_description(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import argparse

    from brdpn.train_cli import build_parser

    with pytest.raises(SystemExit):
        train_main(["--help"])
    top = capsys.readouterr().out
    assert "``" not in top and "train the physics or belief net" in top
    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))

    def help_of(command: str, flag: str) -> str:
        action = next(a for a in subs.choices[command]._actions if flag in a.option_strings)
        return action.help or ""

    for flag, words in (
        ("--budget-min", "minutes"),
        ("--max-steps", "optimiser steps"),
        ("--seed", "seeds"),
        ("--force", "replace"),
        ("--resume", "continue"),
        ("--out", "--force"),
    ):
        assert words in help_of("physics", flag), flag
    for command in ("evaluate", "package"):
        assert "frames" in help_of(command, "--horizon")
        assert "first N trajectories" in help_of(command, "--max-traj")
