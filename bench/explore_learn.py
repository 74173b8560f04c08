"""Which predicted quantities tell which exploratory push the belief net will read well?

The explorer ranks candidate pushes by a weighted sum of terms computed from the model's
rollouts under the sampled joint hypotheses (`planner.shell._Objective`, explore mode).
`bench/explore_ceiling.py` showed that in most scenes a single first push exists that
brings the belief to 95 % pair accuracy, and that the explorer finds it in a minority of
them: its terms rank the candidates poorly. This script measures the ranking directly.

``collect``: for each scene of the exploration suite (``planner.evaluate.explore_scene``,
``--seeds``, both families) it draws ``--candidates`` pushes from the explorer's own
candidate prior (`planner.candidates.prior_sample`, explore-mode layout), rolls each out
under the planner's hypotheses, computes every candidate feature below, then executes
each push in the simulated world with the arm from the same start and records the
belief's pair accuracy after it. One JSON line per scene; a rerun skips scenes already
in the file.

``fit``: on the scenes of ``--train`` seeds, a least-squares fit of the accuracy on the
features within each scene (scene means removed: only the ranking inside a scene
matters), then, on the scenes of ``--test`` seeds, the mean accuracy of the push each
rule picks among the same candidates: the explorer's current score, each feature alone,
the fitted combination, a random pick and the best in hindsight; and how the current
score's pick improves with the number of candidates it picks from (``--pools``).

    python bench/explore_learn.py collect --seeds 1,2,3,4,5,6,7,8 --scenes 30 --candidates 40 \\
        --out bench/out/explore-learn.jsonl
    python bench/explore_learn.py fit --data bench/out/explore-learn.jsonl --train 1,2,3,4,5,6 \\
        --test 7,8
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

from brdpn.api import BRDPN
from planner import candidates as cand
from planner.api import PlanMode, PlanRequest
from planner.evaluate import EvalConfig, _belief_stats, _execute, _seed, explore_scene
from planner.hypotheses import pair_entropy, sample_hypotheses
from planner.loop import observe_at_rest
from planner.scoring import coverage_gain, info_gain, pair_info_gain
from planner.shell import DEFAULT_CONFIG, _hold, _layout, model_dynamics, scene_from_state
from planner.trajectory import FRAME_DT
from planner.ur10 import PUSHER_DIAMETER, REST_Q
from sim.world import World, WorldConfig

log = logging.getLogger("bench.explore_learn")

FEATURES = (
    "info", "pair_info", "cover", "cover_rel", "cover_3cm", "err_cover", "err_cover_rel",
    "n_moved", "disp", "spread", "length",
)  # fmt: skip
"""Candidate features, each a (K,) array from `features`."""


def features(
    traj: np.ndarray, w: np.ndarray, hyps: np.ndarray, belief: np.ndarray,
    length: np.ndarray, frames: np.ndarray,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Every candidate feature from the rollouts under the hypotheses.

    ``err_cover`` is `coverage_gain` with each pair's error probability 1 - max_c b_ij in
    place of its entropy (what a push that moves the pair can correct of the belief's
    argmax); ``spread`` the weighted std across hypotheses of the final object positions,
    summed over objects (m); ``disp`` the expected summed final displacement (m).

    Shapes: traj (H, K, T+1, N, 2), w (H,), hyps (H, N, N), belief (N, N, C), length (K,),
    frames (K,) -> (K,) each.
    """
    sc = DEFAULT_CONFIG.score
    ent = pair_entropy(belief)
    err = 1.0 - belief.max(-1)
    np.fill_diagonal(err, 0.0)
    final = traj[:, np.arange(traj.shape[1]), frames - 1]  # (H, K, N, 2)
    dist = np.linalg.norm(traj - traj[:, :, :1], axis=-1).max(2)  # (H, K, N)
    mean_final = np.einsum("h,hknd->knd", w, final)
    var = np.einsum("h,hknd->kn", w, (final - mean_final[None]) ** 2)
    return {
        "info": info_gain(traj, w, sc.info_sigma, sc.info_frames, frames),
        "pair_info": pair_info_gain(traj, w, hyps, sc.info_sigma, sc.info_frames, frames),
        "cover": coverage_gain(traj, w, ent, 0.01, frames),
        "cover_rel": coverage_gain(traj, w, ent, 0.01, frames, relative=True),
        "cover_3cm": coverage_gain(traj, w, ent, 0.03, frames),
        "err_cover": coverage_gain(traj, w, err, 0.01, frames),
        "err_cover_rel": coverage_gain(traj, w, err, 0.01, frames, relative=True),
        "n_moved": np.einsum("h,hkn->k", w, (dist > 0.01).astype(float)),
        "disp": np.einsum("h,hkn->k", w, np.linalg.norm(final - traj[:, :, 0], axis=-1)),
        "spread": np.sqrt(np.maximum(var, 0.0)).sum(-1),
        "length": np.asarray(length, dtype=float),
    }  # fmt: skip


def scene_row(model: BRDPN, family: str, seed: int, number: int, n_cand: int) -> dict:
    """One scene: the candidates' features and the accuracy each gives when executed."""
    cfg = EvalConfig(seed=seed)
    scene, sseed = explore_scene(family, number, cfg)
    truth = scene.relation_arrays()[0].astype(int)
    speed = PlanRequest(q_start=tuple(REST_Q)).speed
    start = observe_at_rest(
        model, model.new_belief(scene.diameters, PUSHER_DIAMETER), scene.positions
    )
    sc = scene_from_state(model, start)
    rng = np.random.default_rng(_seed(sseed, 41))
    hyps, w = sample_hypotheses(sc.belief, cfg.n_hypotheses, rng)
    space = DEFAULT_CONFIG.push
    layout = _layout(sc, sc.pos, None, PlanMode.EXPLORE)
    U = cand.prior_sample(rng, 4 * n_cand, layout, space)
    paths, length = cand.contact_paths(U, space)
    ok = np.flatnonzero(cand.feasible(paths, layout, space) == cand.FEASIBLE)[:n_cand]
    paths, length = paths[ok], length[ok]
    hand, frames = cand.hand_frames(paths, length, speed, space, FRAME_DT)
    dyn = model_dynamics(model, sc.diameters, sc.hand_diameter, DEFAULT_CONFIG.rollout_chunk)
    H = len(w)
    traj = _hold(dyn(np.repeat(sc.pos[None], H, 0), np.repeat(sc.vel[None], H, 0), hand,
                     hyps), frames)  # fmt: skip
    feats = features(traj, w, hyps, sc.belief, length, frames)
    acc = []
    with World(WorldConfig(arm=cfg.arm)) as world:
        for path in paths:
            world.reset(scene)
            try:
                rec = _execute(world, path, speed, cfg.arm)
            except ValueError:
                acc.append(None)
                continue
            state = model.observe(start, rec.pos, rec.hand, new_push=cfg.push_segments)
            acc.append(_belief_stats(model.belief(state), truth)["accuracy"])
    return {
        "family": family, "seed": seed, "scene": number, "n_objects": int(scene.n),
        "prior": _belief_stats(sc.belief, truth)["accuracy"], "accuracy": acc,
        "features": {k: [float(x) for x in v] for k, v in feats.items()},
    }  # fmt: skip


_MODEL: BRDPN | None = None


def _init(model_name: str) -> None:
    global _MODEL
    torch.set_num_threads(1)
    _MODEL = BRDPN.load(model_name)


def _job(job: tuple[str, int, int, int]) -> dict:
    assert _MODEL is not None
    return scene_row(_MODEL, *job)


def collect(a: argparse.Namespace) -> None:
    done = set()
    if a.out.exists():
        for line in a.out.read_text().splitlines():
            r = json.loads(line)
            done.add((r["family"], r["seed"], r["scene"]))
    jobs = [(f, s, k, a.candidates) for s in a.seeds for f in ("sparse", "dense")
            for k in range(a.scenes) if (f, s, k) not in done]  # fmt: skip
    a.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.workers, _init, (a.model,)) as pool, a.out.open("a") as fh:
        for i, row in enumerate(pool.imap_unordered(_job, jobs)):
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            if i % 10 == 0:
                print(f"{i + 1}/{len(jobs)} scenes, {time.perf_counter() - t0:.0f} s", flush=True)


def _scenes(data: Path, seeds: tuple[int, ...]) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(features (K, F), accuracy (K,), family) of each scene of ``seeds``, executed
    candidates only."""
    out = []
    for line in data.read_text().splitlines():
        r = json.loads(line)
        if r["seed"] not in seeds:
            continue
        acc = np.array([np.nan if x is None else x for x in r["accuracy"]])
        X = np.stack([np.asarray(r["features"][f]) for f in FEATURES], -1)
        keep = np.isfinite(acc)
        if keep.sum() >= 2:
            out.append((X[keep], acc[keep], r["family"]))
    return out


CURRENT = {"info": 1.0, "cover": DEFAULT_CONFIG.score.coverage_weight,
           "pair_info": DEFAULT_CONFIG.score.pair_info_weight}  # fmt: skip
"""The explorer's score today (explore mode, no goal), as feature weights."""


def _pick(scenes: list, wvec: np.ndarray) -> dict[str, float]:
    """Mean accuracy of the argmax-score candidate, overall and by family."""
    got: dict[str, list[float]] = {"all": [], "sparse": [], "dense": []}
    for X, acc, fam in scenes:
        v = float(acc[int(np.argmax(X @ wvec))])
        got["all"].append(v)
        got[fam].append(v)
    return {k: float(np.mean(v)) if v else float("nan") for k, v in got.items()}


def fit(a: argparse.Namespace) -> None:
    train, test = _scenes(a.data, a.train), _scenes(a.data, a.test)
    use = [FEATURES.index(f) for f in a.features]
    Xs = [X[:, use] - X[:, use].mean(0) for X, _, _ in train]
    ys = [y - y.mean() for _, y, _ in train]
    X, y = np.concatenate(Xs), np.concatenate(ys)
    scale = X.std(0) + 1e-12
    Z = X / scale
    coef = np.linalg.solve(Z.T @ Z + a.ridge * len(Z) * np.eye(len(use)), Z.T @ y) / scale
    wfit = np.zeros(len(FEATURES))
    wfit[use] = coef
    wcur = np.array([CURRENT.get(f, 0.0) for f in FEATURES])
    print(f"train scenes {len(train)} (seeds {a.train}), test scenes {len(test)} (seeds {a.test})")
    print("fitted weights (accuracy per unit):",
          ", ".join(f"{f} {c:+.4g}" for f, c in zip(a.features, coef, strict=True)))  # fmt: skip
    rows = {"current": wcur, "fitted": wfit}
    for i, f in enumerate(FEATURES):
        e = np.zeros(len(FEATURES))
        e[i] = 1.0
        rows[f] = e
    print(f"{'rule':<16} {'train all':>9} {'test all':>9} {'sparse':>7} {'dense':>7}")
    for name, wv in rows.items():
        tr, te = _pick(train, wv), _pick(test, wv)
        print(
            f"{name:<16} {tr['all']:9.4f} {te['all']:9.4f} {te['sparse']:7.4f} {te['dense']:7.4f}"
        )
    for name, sel in (("random (mean)", np.mean), ("best (hindsight)", np.max)):
        v = {k: [float(sel(acc)) for _, acc, fam in test if k in ("all", fam)]
             for k in ("all", "sparse", "dense")}  # fmt: skip
        print(f"{name:<16} {'':>9} {np.mean(v['all']):9.4f} {np.mean(v['sparse']):7.4f} "
              f"{np.mean(v['dense']):7.4f}")  # fmt: skip
    print("the current score's pick among the first n candidates, every scene of --train and"
          " --test (mean accuracy; share of scenes at 95 %):")  # fmt: skip
    every = train + test
    for n in a.pools:
        got = np.array([acc[:n][int(np.argmax(X[:n] @ wcur))] for X, acc, _ in every])
        print(f"  n = {n:3d}: {got.mean():.4f}; {(got >= 0.95).mean():.3f}")


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="features and executed accuracy of candidate pushes")
    c.add_argument("--seeds", type=_ints, default=(1, 2))
    c.add_argument("--scenes", type=int, default=30)
    c.add_argument("--candidates", type=int, default=32)
    c.add_argument("--model", default="default-mixed")
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--out", type=Path, default=Path("bench/out/explore-learn.jsonl"))
    f = sub.add_parser("fit", help="fit a ranking of the features; compare picks on test seeds")
    f.add_argument("--data", type=Path, default=Path("bench/out/explore-learn.jsonl"))
    f.add_argument("--train", type=_ints, default=(1, 2, 3, 4))
    f.add_argument("--test", type=_ints, default=(5, 6))
    f.add_argument("--features", type=lambda s: tuple(s.split(",")), default=FEATURES)
    f.add_argument("--ridge", type=float, default=1e-3)
    f.add_argument("--pools", type=_ints, default=(1, 5, 10, 20, 40), help="pool sizes")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if a.cmd == "collect":
        collect(a)
    else:
        bad = [x for x in a.features if x not in FEATURES]
        if bad:
            raise SystemExit(f"--features: unknown {bad}; known: {', '.join(FEATURES)}")
        fit(a)


if __name__ == "__main__":
    main()
