"""``brdpn-eval``: one seeded command that evaluates models on the test sets and writes
``docs/RESULTS.md`` with its figures.

    brdpn-eval --models default-fixed,default-mixed,release-fixed,release-mixed \\
        --data data/test --out docs/RESULTS.md --figures docs/figures --seed 0

Models: ``default-fixed`` / ``default-mixed`` (shipped checkpoints), ``release-fixed`` /
``release-mixed`` (the authors' Keras weights through ``brdpn.keras_import``, read from
``--release-dir``), ``untrained-fixed`` / ``untrained-mixed`` (``BRDPN.untrained(seed)``)
or a checkpoint path stem. Test sets are the entries of ``--data`` named
``{sparse,dense}-{fixed,mixed}-{size}`` or ``shifted-fixed``; each is evaluated by the
models of its joint variant (a fixed set by mixed models only when no fixed model is
given). ``--max-trajectories`` subsamples each set (seeded) to keep the run short.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import multiprocessing as mp
import re
import shlex
import subprocess
import sys
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from brdpn import eval as ev
from brdpn.api import BRDPN
from brdpn.data import TrajectorySet
from brdpn.rescore import RescoreConfig

log = logging.getLogger(__name__)

SET_NAME = re.compile(r"^(sparse|dense)-(fixed|mixed)-(\w+)$|^(shifted)-(fixed)$")

PAPER_PHYSICS: dict[tuple[str, str], float] = {
    ("fixed", "sparse-6"): 4.5, ("fixed", "sparse-9"): 5.1, ("fixed", "sparse-12"): 5.6,
    ("mixed", "sparse-6"): 7.0, ("mixed", "sparse-9"): 8.2, ("mixed", "sparse-12"): 9.3,
    ("fixed", "dense-2x3"): 2.2, ("fixed", "dense-2x4"): 2.5, ("fixed", "dense-3x3"): 2.7,
    ("mixed", "dense-2x3"): 3.8, ("mixed", "dense-2x4"): 3.6, ("mixed", "dense-3x3"): 4.1,
}  # fmt: skip
"""Paper Fig. 3, mean error in cm of the physics net with true joints (MODEL_NOTES.md)."""
PAPER_QUERY50: dict[tuple[str, str], float] = {
    ("fixed", "brdpn"): 5.0, ("fixed", "propnet_gt"): 4.5, ("fixed", "propnet_f"): 9.5,
    ("fixed", "propnet_n"): 12.4, ("mixed", "brdpn"): 9.8, ("mixed", "propnet_gt"): 8.3,
}  # fmt: skip
"""Paper Figs. 6-7, sparse, error of the remaining trajectory for a query at t = 50 (cm)."""
PAPER_BELIEF: dict[str, str] = {"fixed": "0.98 -> 0.997", "mixed": "0.87-0.91 -> 0.98"}
PAPER_MOTION: dict[str, float] = {"sparse": 40.0, "dense": 18.0, "shifted": 19.5}
PAPER_REAL = "BRDPN 6.6 cm, true joints about 4 cm, for 19.5 cm of mean motion (102 real pushes)"

TARGET_PHYSICS_SPARSE9: dict[str, float] = {"fixed": 5.1, "mixed": 8.2}
TARGET_PHYSICS_DENSE: dict[str, float] = {"fixed": 2.5, "mixed": 3.8}
TARGET_BELIEF: dict[str, float] = {"fixed": 0.99, "mixed": 0.98}
TARGET_GT_RATIO: float = 1.10
SHIFTED_COLUMNS: tuple[int, ...] = (0, 5, 10, 20, 30)
"""Offsets from first contact shown in the sim-to-real table (all are pooled in "all")."""


@dataclass(frozen=True)
class EvalConfig:
    """What one ``brdpn-eval`` run does (built from the command line).

    Attributes:
        models: model specs (see the module docstring).
        data: directory holding the test sets.
        out: the Markdown report to write.
        figures: directory for the PNG/GIF figures.
        seed: seeds the subsampling and the untrained models.
        max_trajectories: per set, at most this many trajectories (seeded subsample).
        family_max: per-family overrides of ``max_trajectories``, e.g. (("dense", 16),).
        query_max: of those, at most this many run the relation comparison (the costly
            rollouts at several query frames); 0: all.
        query_family_max: per-family overrides of ``query_max``.
        sets: only these set names (empty: every set found).
        release_dir: where ``PN_*.hdf5``, ``TPN_*.hdf5`` and ``scalers.json`` live.
        gifs: how many trajectory GIFs to write.
        allow_partial: evaluate sets whose generator has not finished.
        quick: shorter protocols (tests and wiring).
        workers: processes evaluating (model, set) jobs in parallel (1: in this process).
        threads: torch CPU threads per process.
        belief_stride: read the belief every this many frames from first contact (every
            frame is still observed; the query frames are always read).
        rescore: how the ``brdpn_rs*`` variants rescore the belief (``brdpn.rescore``).
        physics_ablation: (label, training-checkpoint stem) pairs of extra physics nets
            measured with true joints only on the sparse and dense sets of their joint
            variant (the ablation section); empty: none.
        ablation_sets: name prefixes of the sets the ablation checkpoints are measured on
            (e.g. ("sparse-fixed-9", "dense")); empty: every sparse and dense set.
        variants: the relation variants to compare (ids or labels of
            ``brdpn.eval.VARIANTS``); empty: all of them (`variants_for`).
        command: the command line recorded in the report.
    """

    models: tuple[str, ...]
    data: Path
    out: Path
    figures: Path
    seed: int = 0
    max_trajectories: int = 12
    family_max: tuple[tuple[str, int], ...] = ()
    query_max: int = 0
    query_family_max: tuple[tuple[str, int], ...] = ()
    sets: tuple[str, ...] = ()
    release_dir: Path | None = None
    gifs: int = 2
    allow_partial: bool = False
    quick: bool = False
    workers: int = 1
    threads: int = 1
    belief_stride: int = 1
    rescore: RescoreConfig = field(default_factory=RescoreConfig)
    physics_ablation: tuple[tuple[str, str], ...] = ()
    ablation_sets: tuple[str, ...] = ()
    variants: tuple[str, ...] = ()
    command: str = ""

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("models: give at least one model")
        ids = tuple(dict.fromkeys(ev.variant_id(v) for v in self.variants))  # ValueError
        object.__setattr__(self, "variants", ids)
        if self.max_trajectories < 1:
            raise ValueError(f"max_trajectories must be >= 1, got {self.max_trajectories}")
        if self.query_max < 0:
            raise ValueError(f"query_trajectories must be >= 0, got {self.query_max}")
        for fam, k in self.family_max + self.query_family_max:
            if fam not in ev.PROTOCOLS or k < 1:
                raise ValueError(
                    f"max_trajectories: {fam}={k}: need a family of {tuple(ev.PROTOCOLS)} and >= 1"
                )
        if self.gifs < 0:
            raise ValueError(f"gifs must be >= 0, got {self.gifs}")
        if self.belief_stride < 1:
            raise ValueError(f"belief_stride must be >= 1, got {self.belief_stride}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        for label, stem in self.physics_ablation:
            if not label or not stem:
                raise ValueError(f"physics_ablation: need LABEL=STEM, got {label!r}={stem!r}")

    def limit(self, family: str) -> int:
        """Trajectories to evaluate per set of this family."""
        return dict(self.family_max).get(family, self.max_trajectories)

    def query_limit(self, family: str) -> int | None:
        """Trajectories per set of this family that run the relation comparison (None: all)."""
        k = dict(self.query_family_max).get(family, self.query_max)
        return None if k == 0 else k


@dataclass(frozen=True)
class TestSet:
    """A test set found under the data directory."""

    name: str
    path: Path
    family: str
    variant: str
    size: str


def parse_limits(
    text: str, name: str = "max_trajectories"
) -> tuple[int, tuple[tuple[str, int], ...]]:
    """ "8" or "8,dense=16,shifted=24" -> (8, (("dense", 16), ("shifted", 24))).

    Raises:
        ValueError: naming ``name`` (the option) if the text is malformed.
    """
    default, overrides = None, []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        fam, eq, num = part.partition("=")
        try:
            if eq:
                overrides.append((fam.strip(), int(num)))
            else:
                default = int(part)
        except ValueError:
            raise ValueError(f"{name}: cannot read {part!r}") from None
    if default is None:
        raise ValueError(f"{name}: {text!r} gives no default count")
    return default, tuple(overrides)


def parse_set_name(name: str) -> tuple[str, str, str] | None:
    """("sparse", "fixed", "9") from "sparse-fixed-9"; None for other names."""
    m = SET_NAME.match(name)
    if m is None:
        return None
    if m.group(4):
        return "shifted", "fixed", ""
    return m.group(1), m.group(2), m.group(3)


def _set_order(s: TestSet) -> tuple:
    fam = {"sparse": 0, "dense": 1, "shifted": 2}[s.family]
    size = int(s.size) if s.size.isdigit() else s.size
    return fam, s.variant, isinstance(size, str), size


def discover_sets(data: Path, only: Sequence[str] = ()) -> list[TestSet]:
    """Test sets under ``data`` (directories or shard files named like a set).

    Raises:
        ValueError: if ``data`` is not a directory or ``only`` names a set not found.
    """
    if not data.is_dir():
        raise ValueError(f"data: {data} is not a directory")
    found = []
    for p in sorted(data.iterdir()):
        parsed = parse_set_name(p.stem if p.is_file() else p.name)
        if parsed is not None:
            found.append(TestSet(p.stem if p.is_file() else p.name, p, *parsed))
    if only:
        missing = sorted(set(only) - {s.name for s in found})
        if missing:
            raise ValueError(f"sets: {missing} not found under {data}")
        found = [s for s in found if s.name in only]
    return sorted(found, key=_set_order)


def load_model(spec: str, release_dir: Path | None, seed: int) -> BRDPN:
    """A model from its spec (see the module docstring).

    Raises:
        ValueError: for a release model without ``release_dir``; FileNotFoundError for a
        missing checkpoint.
    """
    m = re.fullmatch(r"(release|untrained)-(fixed|mixed)", spec)
    if m and m.group(1) == "untrained":
        return BRDPN.untrained(m.group(2), seed=seed)
    if m:
        if release_dir is None:
            raise ValueError(f"models: {spec} needs --release-dir")
        from brdpn.keras_import import import_release

        j = m.group(2)
        return import_release(
            release_dir / f"PN_{j}.hdf5",
            release_dir / f"TPN_{j}.hdf5",
            release_dir / "scalers.json",
        )
    return BRDPN.load(spec)


def describe_model(spec: str, model: BRDPN) -> str:
    """One line on where a model comes from (for the report)."""
    if spec.startswith("untrained-"):
        return "random initialisation (`BRDPN.untrained`), a floor"
    if spec.startswith("release-"):
        return "the authors' released Keras weights, imported by `brdpn.keras_import`"
    physics = model.physics.config
    size = "release" if tuple(physics.relation_encoder) == (150, 150, 150, 150) else "session"
    note = str(model.meta.get("note", "")).replace("|", "/")
    return f"checkpoint `{spec}` ({size}-size physics net){': ' + note if note else ''}"


def load_set(s: TestSet, allow_partial: bool) -> TrajectorySet:
    """Read a test set with the simulator's reader (arm trajectories skipped)."""
    from sim import dataset as sim_dataset  # evaluation-time only

    ds = sim_dataset.load(s.path, allow_partial=allow_partial, load_arm=False)
    return TrajectorySet.from_trajectories(list(ds))


def subsample(n: int, k: int, seed: int, name: str) -> np.ndarray:
    """At most ``k`` of ``n`` indices, sorted, seeded by (seed, set name)."""
    if n <= k:
        return np.arange(n)
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    return np.sort(rng.choice(n, size=k, replace=False))


def protocol_for(s: TestSet, quick: bool) -> ev.Protocol:
    """The paper's protocol of a set's family (``quick``: fewer query frames)."""
    p = ev.PROTOCOLS[s.family]
    if quick:
        return dataclasses.replace(
            p, query_frames=p.query_frames[:3], contact_offsets=p.contact_offsets[:2]
        )
    return p


def models_for_set(s: TestSet, models: dict[str, BRDPN]) -> list[str]:
    """Models of the set's variant (a fixed set falls back to mixed models)."""
    same = [k for k, m in models.items() if m.joints == s.variant]
    if same or s.variant == "mixed":
        return same
    return [k for k, m in models.items() if m.joints == "mixed"]


# --------------------------------------------------------------------------- report
def _f(x: float, nd: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass
class Run:
    """Results of one evaluation run, keyed by (model, set)."""

    config: EvalConfig
    sets: list[TestSet]
    sizes: dict[str, int]
    results: dict[tuple[str, str], ev.SetResult]
    joints: dict[str, str]
    versions: dict[str, str]
    sources: dict[str, str]
    seconds: float
    figures: list[Path]
    ablation: dict[tuple[str, str], ev.ErrorStats] = field(default_factory=dict)
    ablation_joints: dict[str, str] = field(default_factory=dict)


def _targets(run: Run) -> list[tuple[str, str, str, str, str]]:
    """(target, model, ours, required, met) rows for every trained model (untrained nets
    are a floor: they ignore relations, so "within 10% of PropNet_gt" would be vacuous)."""
    rows = []
    for model, j in run.joints.items():
        if model.startswith("untrained-"):
            continue
        mine = {n: r for (m, n), r in run.results.items() if m == model}
        r9 = mine.get(f"sparse-{j}-9")
        dense = [r.physics_gt.mean_cm for n, r in mine.items() if n.startswith(f"dense-{j}")]
        if r9 is not None:
            v, lim = r9.physics_gt.mean_cm, TARGET_PHYSICS_SPARSE9[j]
            rows.append(("physics, true joints, sparse 9", model, f"{_f(v)} cm", f"< {lim} cm",
                         _met(v < lim)))  # fmt: skip
        if dense:
            v, lim = max(dense), TARGET_PHYSICS_DENSE[j]
            rows.append(("physics, true joints, dense (worst grid)", model, f"{_f(v)} cm",
                         f"< {lim} cm", _met(v < lim)))  # fmt: skip
        if r9 is not None:
            v, lim = r9.belief.final, TARGET_BELIEF[j]
            rows.append(("belief accuracy after interaction (last frame), sparse 9", model,
                         _f(v, 3), f">= {lim}", _met(v >= lim)))  # fmt: skip
            v = r9.belief.final_rigid
            rows.append(("belief accuracy after interaction, rigid-equivalent (last frame; "
                         f"{r9.belief.rigid_ambiguous} of {r9.belief.pairs} pairs ambiguous), "
                         "sparse 9", model, _f(v, 3), f">= {lim}", _met(v >= lim)))  # fmt: skip
            v = r9.rescored[3]
            if math.isfinite(v):
                rows.append(("belief accuracy after interaction, rescored, sparse 9 "
                             f"(first {r9.n_query} trajectories; belief alone "
                             f"{_f(r9.rescored[2], 3)} on them)", model,
                             _f(v, 3), f">= {lim}", _met(v >= lim)))  # fmt: skip
        for variant, label in (("brdpn", ""), ("brdpn_rs", " with rescoring")):
            worst = _worst_ratio(mine, j, variant)
            if worst is not None:
                ratio, where = worst
                lim = TARGET_GT_RATIO
                rows.append((f"full system{label} within 10% of PropNet_gt, sparse, t >= 50 "
                             "(worst)", model, f"x{ratio:.2f} ({where})", f"<= x{lim:.2f}",
                             _met(ratio <= lim)))  # fmt: skip
        worst = _worst_ratio(mine, j, "propnet_obs")
        if worst is not None:  # the full system made right on every pair seen moving by t
            ratio, where = worst
            rows.append(("reference, not a target: BRDPN with the true joints of the pairs "
                         "seen moving by t (PropNet_obs), ratio to PropNet_gt, sparse, "
                         "t >= 50 (worst)", model, f"x{ratio:.2f} ({where})",
                         f"(x{TARGET_GT_RATIO:.2f})", "reference"))  # fmt: skip
    return rows


def _worst_ratio(
    mine: dict[str, ev.SetResult], joints: str, variant: str
) -> tuple[float, str] | None:
    """The worst (largest) error ratio of ``variant`` to PropNet_gt over the sparse sets
    and query frames t >= 50, and where it occurs (None: not measured)."""
    ratios = [
        (st.mean_cm / gt.mean_cm, f"{n}, t={q}")
        for n, r in mine.items()
        if n.startswith(f"sparse-{joints}")
        for (q, v), st in r.queries.items()
        if v == variant and q >= 50
        and (gt := r.queries.get((q, "propnet_gt"))) is not None and gt.mean_cm > 0
    ]  # fmt: skip
    return max(ratios) if ratios else None


def _headline(run: Run) -> list[list[str]]:
    """One row per model (and the paper's figures) of the headline table."""
    rows = []
    for model, j in run.joints.items():
        mine = {n: r for (m, n), r in run.results.items() if m == model}
        r9 = mine.get(f"sparse-{j}-9")
        dense = [r.physics_gt for n, r in mine.items() if n.startswith(f"dense-{j}")]
        shifted = mine.get("shifted-fixed")
        cells = [model]
        g = r9.physics_gt if r9 else None
        cells.append(f"{_f(g.mean_cm)} ({_f(g.rmse_cm)})" if g else "-")
        d = ev.pool_stats(dense) if dense else None
        cells.append(f"{_f(d.mean_cm)} ({_f(d.rmse_cm)})" if d else "-")
        cells.append(_f(r9.belief.final, 3) if r9 else "-")
        q = [r9.queries.get((50, v)) for v in ("brdpn", "propnet_gt")] if r9 else [None, None]
        cells.append(" / ".join(_f(s.mean_cm) if s else "-" for s in q))
        if shifted is not None:
            pooled = [
                ev.pool_stats([st for (k, vv), st in shifted.queries.items() if vv == v])
                for v in ("brdpn", "propnet_gt")
            ]
            cells.append(" / ".join(_f(p.mean_cm) if p.n_entries else "-" for p in pooled)
                         + f" (motion {_f(shifted.physics_gt.motion_cm, 1)})")  # fmt: skip
        else:
            cells.append("-")
        rows.append(cells)
    rows.append([
        "*paper, fixed / mixed*", "5.1 / 8.2", "2.2-2.7 / 3.6-4.1", "0.997 / 0.98 (hand incl.)",
        "fixed 5.0 / 4.5, mixed 9.8 / 8.3", "6.6 / about 4 (motion 19.5), real robot",
    ])  # fmt: skip
    return rows


def _met(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def _each(run: Run, family: str | None = None) -> list[tuple[TestSet, str, ev.SetResult]]:
    """(set, model, result) in set order, then model order."""
    out = []
    for s in run.sets:
        if family is not None and s.family != family:
            continue
        for m in run.joints:
            r = run.results.get((m, s.name))
            if r is not None:
                out.append((s, m, r))
    return out


def render_report(run: Run) -> str:
    """The Markdown report of a run."""
    c = run.config
    res = run.results
    models = list(run.joints)
    L: list[str] = []
    add = L.append
    add("# Evaluation results\n")
    add("Generated by `brdpn-eval` (do not edit by hand). Regenerate with:\n")
    add(f"```\n{c.command}\n```\n")
    add(
        "The test sets come from docs/DATA.md's recipe (`brdpn-sim generate`, seeded: the "
        "shards regenerate bit for bit). `--physics-ablation` names training runs under "
        "`runs/` (git-ignored; docs/MODEL.md, Training); without them, leave that option and "
        "`--ablation-sets` out: only the physics-ablation table is then missing.\n"
    )
    add(
        f"Commit `{_git_commit()}`, seed {c.seed}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"{run.seconds:.0f} s on CPU{' (quick mode)' if c.quick else ''}.\n"
    )
    add("## Models\n")
    add("| name | joints | version | what it is |\n|---|---|---|---|")
    for m in models:
        add(f"| {m} | {run.joints[m]} | {run.versions[m]} | {run.sources.get(m, '')} |")
    add("")
    add("## Data and protocol\n")
    limits = ", ".join(f"{f} {c.limit(f)}" for f in ev.PROTOCOLS)
    add(
        f"Test sets under `{c.data}` (our simulator; the paper's data set was never released). "
        f"Each set is subsampled to at most this many trajectories ({limits}), seeded by "
        f"(seed, set name), to keep the run within minutes on 2 CPU cores; the counts used "
        f"are below.\n"
    )
    add("| set | trajectories in set | evaluated | of which relation comparison |")
    add("|---|---|---|---|")
    for s in run.sets:
        r = next(r for (m, n), r in res.items() if n == s.name)
        add(f"| {s.name} | {run.sizes.get(s.name, 0)} | {len(r.trajectories)} | {r.n_query} |")
    add("")
    add(
        "- **Rollouts** start from the true state at the query frame t0 (true positions and "
        "the objects' previous displacement), impose the true pusher path, and predict every "
        "remaining frame from the model's own predictions.\n"
        "- **Error** per frame and object is the Euclidean distance e = |p_hat - p| in cm. "
        "*Mean Euclidean error* = mean of e pooled over all (trajectory, frame, object) "
        "entries of the rollouts; *RMSE* = sqrt(mean of e^2) over the same entries (so a "
        "trajectory with more objects or frames weighs more). *Normalised* = mean error / "
        "mean object motion, where motion is each object's net displacement between t0 "
        "and the rollout's last frame (averaged over the same trajectories and objects, "
        "including objects that never move, like the paper's 40 cm / 18 cm).\n"
        "- **Physics with true joints** (Fig. 3): t0 = 0, 200 frames (sparse), 50 frames "
        "(dense; the whole push), the whole push (shifted).\n"
        "- **Belief accuracy** (Fig. 4): the belief after frames 0..t, fed causally through "
        f"`BRDPN.observe` and read every {c.belief_stride} frame(s) from first contact (and "
        "at every query frame, first contact + 50 and the last frame); per-pair argmax "
        "against the true class over all "
        "*unordered object pairs* (the hand is not included: the paper's figures include "
        "the hand's pairs, which are always unjointed, so its numbers are higher for the "
        "same predictions). Time is aligned on the first contact (the hand's surface within "
        "5 mm of an object's). *After interaction* = at each trajectory's last frame. "
        "*Rigid-equivalent* = the same last-frame accuracy with the predicted and the true "
        "labels both closed over rigid clusters (`brdpn.eval.rigid_closure`: an unjointed "
        "pair whose objects are linked by a chain of fixed joints moves exactly like a fixed "
        "pair, so no observation can tell the two apart; such a pair counts as fixed on "
        "both sides); *ambiguous* = how many true 'none' pairs lie inside a rigid cluster. "
        "Calibration: top-label ECE over 10 equal-width confidence bins, over all pairs and "
        "all frames from first contact on.\n"
        "- **Relation choices** (Figs. 6-7) at query frames t0, predicting the rest of the "
        "trajectory: BRDPN = belief after frames 0..t0 thresholded as the release does "
        "(fixed models: p(fixed) >= 0.7; mixed: the likeliest joint class if p >= 0.4 and "
        "p(none) < 0.5); BRDPN most-likely = per-pair argmax; BRDPN probabilities = the "
        "belief itself as the relation input; BRDPN + rescoring (most-likely) = the same as "
        "BRDPN (most-likely) on the belief rescored by reconstruction of the last observed "
        "frames (see the belief section); 1-step BRDPN = a fresh belief that saw frames "
        "t0-1 and t0 only, thresholded; PropNet_gt = true joints; PropNet_f = every pair "
        "whose surfaces are closer than 2.5 cm at t0 fixed; PropNet_n = no joints.\n"
        "- **Sim-to-real stand-in** (shifted set: 2-5 objects, 1-3 fixed joints, perturbed "
        "friction/mass/damping, 2-4 mm observation noise, one straight 30-60 cm push): "
        "error of the final position only, for queries at first contact + k frames.\n"
    )
    add("## Headline\n")
    add(
        "Mean Euclidean error in cm (RMSE in parentheses). Sparse: 9 objects, 200-frame "
        "rollouts; dense: pooled over the three grids, 50-frame pushes; belief: unordered object "
        "pairs at the last frame; t=50: error of the remaining trajectory for a query at "
        "frame 50 (sparse 9); sim-to-real: final position, pooled over query frames from "
        "first contact on.\n"
    )
    add("| model | physics, true joints, sparse | physics, dense | belief | BRDPN / PropNet_gt "
        "at t=50 | sim-to-real BRDPN / PropNet_gt |")  # fmt: skip
    add("|---|---|---|---|---|---|")
    for row in _headline(run):
        add("| " + " | ".join(row) + " |")
    add("")
    add("## Targets\n")
    trows = _targets(run)
    add(
        "Targets of issue 3, on our data, checked for every trained model (untrained "
        "models are shown only as a floor).\n"
    )
    if not trows:
        add("No target could be checked (no trained model with sparse-9 / dense results).\n")
    else:
        add("| target | model | ours | required | |\n|---|---|---|---|---|")
        for t in trows:
            add("| " + " | ".join(t) + " |")
        add("")
    add("## Physics predictor with true joints (paper Fig. 3)\n")
    add(
        "Mean Euclidean error / RMSE in cm, normalised error, mean object motion; paper: mean "
        "error read off its Fig. 3.\n"
    )
    add("| set | model | mean [cm] | RMSE [cm] | normalised | motion [cm] | paper [cm] |")
    add("|---|---|---|---|---|---|---|")
    for s, m, r in _each(run):
        g = r.physics_gt
        paper = PAPER_PHYSICS.get((s.variant, f"{s.family}-{s.size}"))
        add(
            f"| {s.name} | {m} | {_f(g.mean_cm)} | {_f(g.rmse_cm)} | {_f(g.normalised, 3)} "
            f"| {_f(g.motion_cm, 1)} | {_f(paper, 1) if paper else '-'} |"
        )
    add("\n![physics](figures/physics_gt.png)\n")
    if any(p.name == "physics_growth.png" for p in run.figures):
        add("![error growth](figures/physics_growth.png)\n")
    add("## Belief accuracy (paper Fig. 4) and calibration\n")
    add(
        f"Paper (ordered pairs, hand included, t = 0 -> 240): fixed {PAPER_BELIEF['fixed']}, "
        f"mixed {PAPER_BELIEF['mixed']}.\n"
    )
    add(
        "Object pairs, unordered (ours); *paper-style* = ordered pairs with the hand's pairs "
        "counted as right, at first contact and at the last frame (what the paper's Fig. 4, "
        "'t = 0 -> 240' from first contact, counts).\n"
    )
    add("| set | model | at first contact | +50 frames | last frame | rigid-equivalent "
        "(ambiguous pairs) | ECE | pairs | paper-style contact -> last |")  # fmt: skip
    add("|---|---|---|---|---|---|---|---|---|")
    for s, m, r in _each(run):
        b = r.belief
        k50 = np.nonzero(b.offsets == 50)[0]
        a50 = float(b.accuracy_vs_contact[k50[0]]) if k50.size else float("nan")
        add(
            f"| {s.name} | {m} | {_f(b.at_contact, 3)} | {_f(a50, 3)} | {_f(b.final, 3)} "
            f"| {_f(b.final_rigid, 3)} ({b.rigid_ambiguous}) "
            f"| {_f(b.reliability.ece, 3)} | {b.pairs} "
            f"| {_f(b.paper_style[0], 3)} -> {_f(b.paper_style[1], 3)} |"
        )
    add("\n![belief](figures/belief_accuracy.png) ![calibration](figures/calibration.png)\n")
    for fam, title in (("sparse", "sparse (Fig. 6)"), ("dense", "dense (Fig. 7)")):
        fam_res = [(s, m, r) for s, m, r in _each(run, fam) if r.queries]
        if not fam_res:
            continue
        add(f"## Relation choices at query frames, {title}\n")
        add("Mean Euclidean error (cm) of the remaining trajectory; RMSE in parentheses.\n")
        for s, m, r in fam_res:
            qs = sorted({q for q, _ in r.queries})
            add(f"**{s.name}, {m}**\n")
            add("| variant | " + " | ".join(f"t={q}" for q in qs) + " |")
            add("|---|" + "---|" * len(qs))
            for v in _shown(r):
                cells = []
                for q in qs:
                    st = r.queries.get((q, v))
                    cells.append(f"{_f(st.mean_cm)} ({_f(st.rmse_cm)})" if st else "-")
                add(f"| {ev.VARIANT_LABELS[v]} | " + " | ".join(cells) + " |")
            mot = [r.queries.get((q, "propnet_gt")) for q in qs]
            add(
                "| *mean motion* | "
                + " | ".join(_f(x.motion_cm, 1) if x else "-" for x in mot)
                + " |"
            )
            add("")
        if fam == "sparse":
            add(
                "Paper, sparse, query at t=50 (cm): "
                + ", ".join(
                    f"{j} {ev.VARIANT_LABELS[v]} {x}" for (j, v), x in PAPER_QUERY50.items()
                )
                + ".\n"
            )
        add(f"![{fam}](figures/queries_{fam}.png)\n")
    shifted = [(m, r) for (m, n), r in res.items() if n == "shifted-fixed"]
    if shifted:
        add("## Sim-to-real stand-in: final-position error (shifted set)\n")
        add(
            f"Paper: {PAPER_REAL}. The paper does not say at which query time its 6.6 cm is "
            "measured (its real-robot figure plots the error against time since first "
            "contact). We report the final-position error for queries at first contact + k "
            "frames, and *all*: pooled over every k = 0, 5, 10, ... that is still before the "
            "push ends. Motion = mean net displacement of the objects over the whole push.\n"
        )
        add("| model | variant | " + " | ".join(f"+{k}" for k in SHIFTED_COLUMNS) + " | all |")
        add("|---|---|" + "---|" * (len(SHIFTED_COLUMNS) + 1))
        for m, r in shifted:
            for v in _shown(r):
                cells = [_f(r.queries[(k, v)].mean_cm) if (k, v) in r.queries else "-"
                         for k in SHIFTED_COLUMNS]  # fmt: skip
                pooled = ev.pool_stats([st for (k, vv), st in r.queries.items() if vv == v])
                add(f"| {m} | {ev.VARIANT_LABELS[v]} | " + " | ".join(cells)
                    + f" | {_f(pooled.mean_cm)} |")  # fmt: skip
            add(f"| {m} | *motion, whole push* | {_f(r.physics_gt.motion_cm, 1)} cm |"
                + " |" * len(SHIFTED_COLUMNS))  # fmt: skip
        add("")
        add("![sim-to-real](figures/final_position.png)\n")
    L.extend(_ablations(run))
    gifs = [p for p in run.figures if p.suffix == ".gif"]
    if gifs:
        add("## Predicted against true trajectories\n")
        add("Filled: true; outlined: predicted (solid BRDPN, dashed PropNet_gt); black: pusher.\n")
        add(" ".join(f"![{p.stem}](figures/{p.name})" for p in gifs) + "\n")
    total = sum(p.stat().st_size for p in run.figures if p.exists())
    add(f"Figures: {len(run.figures)} files, {total / 1024:.0f} KB in `{c.figures}`.\n")
    return "\n".join(L)


ABLATIONS_NOT_RUN: tuple[str, ...] = (
    "input/target standardisation (`standardise`)",
    "LayerNorm (`layernorm`)",
    "distance and gap edge features (`edge_extra`)",
    "noise-corrected targets and consistent input noise (`noise_corrected`, `noise`)",
    "symmetric edge logits of the belief net (`symmetric_logits`)",
    "class-balanced belief loss (`class_weighting`)",
    "L1 loss",
)
"""Later-work switches whose effect was not measured (each needs a full training run)."""


def _pooled(r_list: list[ev.SetResult], variant: str, min_q: int) -> ev.ErrorStats | None:
    stats = [st for r in r_list for (q, v), st in r.queries.items() if v == variant and q >= min_q]
    return ev.pool_stats(stats) if stats else None


def _ablations(run: Run) -> list[str]:
    """The ablation section: each later-work choice against its alternative."""
    L: list[str] = ["## Ablations: the effect of each later-work choice\n"]
    add = L.append
    trained = [m for m in run.joints if not m.startswith(("untrained-", "release-"))]
    if run.ablation:
        add(
            "**Multi-step training and checkpoint averaging** (physics net with true joints, "
            "same protocol and trajectories as above; each row is a "
            "training checkpoint given by `--physics-ablation LABEL=STEM`, see docs/MODEL.md "
            "for how each was trained). Mean Euclidean error in cm.\n"
        )
        sets = {s.name: s for s in run.sets}
        cols = list(dict.fromkeys((sets[n].family, sets[n].size) for _, n in run.ablation))
        add("| physics net | joints | " + " | ".join(f"{f} {z}" for f, z in cols) + " |")
        add("|---|---|" + "---|" * len(cols))
        for label, j in run.ablation_joints.items():
            cells = []
            for f, z in cols:
                st = run.ablation.get((label, f"{f}-{j}-{z}"))
                cells.append(_f(st.mean_cm) if st else "-")
            add(f"| {label} | {j} | " + " | ".join(cells) + " |")
        add("")
    rows = []
    for m in run.joints:
        mine = [r for (mm, n), r in run.results.items() if mm == m and n.startswith("sparse-")]
        if not mine or not any(r.queries for r in mine):
            continue
        cells = [m]
        for v in ("brdpn", "brdpn_rs", "brdpn_ml", "brdpn_rs_ml", "brdpn_prob", "propnet_gt"):
            st = _pooled(mine, v, 50)
            cells.append(_f(st.mean_cm) if st else "-")
        rows.append(cells)
    if rows:
        add(
            "**Rescoring and the relation input** (full system, error of the remaining "
            "trajectory in cm pooled over the sparse sets and the query frames t >= 50): "
            "thresholded belief (the release's rule) against the same with rescoring, the "
            "most likely assignment with and without rescoring, and the probabilities "
            "themselves as the physics net's relation input.\n"
        )
        add("| model | thresholded | thresholded + rescoring | most likely | most likely + "
            "rescoring | probabilities | PropNet_gt |")  # fmt: skip
        add("|---|---|---|---|---|---|---|")
        for cells in rows:
            add("| " + " | ".join(cells) + " |")
        add("")
    brows = []
    for (m, n), r in run.results.items():
        if n.startswith("sparse-") and math.isfinite(r.rescored[3]):
            brows.append(f"| {m} | {n} | {r.n_query} | {_f(r.rescored[0], 3)} -> "
                         f"{_f(r.rescored[1], 3)} | {_f(r.rescored[2], 3)} -> "
                         f"{_f(r.rescored[3], 3)} |")  # fmt: skip
    if brows:
        rc = run.config.rescore
        add(
            "**Rescoring, belief accuracy** (unordered object pairs, belief -> rescored, on "
            "the relation-comparison trajectories of each set): the belief rescored by how "
            f"well the physics net reconstructs the last {rc.window} observed frames under "
            f"each joint class of each pair (`brdpn.rescore`, open-loop segments of "
            f"{rc.segment} frames, noise {rc.noise_m * 1000:g} mm, prior power "
            f"{rc.prior_power:g}).\n"
        )
        add("| model | set | trajectories | first contact + 50 | last frame |")
        add("|---|---|---|---|---|")
        L.extend(brows)
        add("")
    pairs = [(m, f"release-{run.joints[m]}") for m in trained
             if f"release-{run.joints[m]}" in run.joints]  # fmt: skip
    if pairs:
        add(
            "**Session configuration against the release's** (our later-work switches, small "
            "nets, trained on our data, against the authors' released weights, trained on "
            "their V-REP data at the release's sizes: an imperfect proxy for the release's "
            "recipe, since data, simulator and budget differ as well): physics with true "
            "joints, sparse 9 (cm), dense worst grid (cm), belief at the last frame, sparse 9.\n"
        )
        add("| session model | release model | physics sparse 9 | physics dense worst | belief "
            "last frame |\n|---|---|---|---|---|")  # fmt: skip
        for m, rel in pairs:
            j = run.joints[m]
            cells = []
            for key in ("sparse", "dense", "belief"):
                vals = []
                for spec in (m, rel):
                    mine = {n: r for (mm, n), r in run.results.items() if mm == spec}
                    if key == "sparse":
                        r9 = mine.get(f"sparse-{j}-9")
                        vals.append(_f(r9.physics_gt.mean_cm) if r9 else "-")
                    elif key == "dense":
                        d = [
                            r.physics_gt.mean_cm
                            for n, r in mine.items()
                            if n.startswith(f"dense-{j}")
                        ]
                        vals.append(_f(max(d)) if d else "-")
                    else:
                        r9 = mine.get(f"sparse-{j}-9")
                        vals.append(_f(r9.belief.final, 3) if r9 else "-")
                cells.append(" / ".join(vals))
            add(f"| {m} | {rel} | " + " | ".join(cells) + " |")
        add("")
    add(
        "**Not measured** (each would need a full training run of its own, which the CPU "
        "budget of this session did not allow): " + "; ".join(ABLATIONS_NOT_RUN) + ".\n"
    )
    return L


# --------------------------------------------------------------------------- figures
def make_figures(run: Run) -> list[Path]:
    """Write every figure of the report and return their paths."""
    from brdpn import plots

    c, res = run.config, run.results
    out: list[Path] = []
    fig = c.figures
    bars: dict[str, dict[str, float]] = {}
    paper: dict[str, float] = {}
    for (m, n), r in res.items():
        bars.setdefault(m, {})[n] = r.physics_gt.mean_cm
    for s in run.sets:
        key = (s.variant, f"{s.family}-{s.size}")
        if key in PAPER_PHYSICS:
            paper[s.name] = PAPER_PHYSICS[key]
    if bars:
        out.append(plots.physics_bars(bars, paper, fig / "physics_gt.png"))
    growth: dict[str, dict[str, np.ndarray]] = {}
    for (m, n), r in res.items():
        parsed = parse_set_name(n)
        if parsed and parsed[2] in ("9", "3x3") and r.physics_gt.per_step_cm.size:
            growth.setdefault(f"{n}", {})[m] = r.physics_gt.per_step_cm
    if growth:
        out.append(plots.error_growth(growth, fig / "physics_growth.png"))
    curves = {(m, n): r.belief for (m, n), r in res.items() if n.startswith("sparse")}
    if not curves:
        curves = {(m, n): r.belief for (m, n), r in res.items()}
    if curves:
        out.append(plots.belief_curves(curves, fig / "belief_accuracy.png"))
        diagrams = {}
        for m in run.joints:
            rs = [r for (mm, n), r in res.items() if mm == m]
            if rs:
                # the largest sparse set of the model (or its first set)
                pick = next(
                    (r for (mm, n), r in res.items() if mm == m and n.startswith("sparse")), rs[0]
                )
                diagrams[m] = pick.belief.reliability
        out.append(plots.reliability_diagram(diagrams, fig / "calibration.png"))
    for fam in ("sparse", "dense"):
        panels = {(m, n): r.queries for (m, n), r in res.items() if n.startswith(fam) and r.queries}
        if panels:
            out.append(plots.query_grid(panels, fig / f"queries_{fam}.png"))
    panels = {(m, n): r.queries for (m, n), r in res.items() if n == "shifted-fixed"}
    if panels:
        out.append(
            plots.query_grid(
                panels,
                fig / "final_position.png",
                xlabel="frames after first contact",
                title="Final-position error",
            )
        )
    out.extend(_gifs(run, plots))
    return out


def _gifs(run: Run, plots: Any) -> list[Path]:
    """One GIF for each of the first ``gifs`` models: its first example trajectory on its
    sparse 9-object set (or its first set), at the third query frame."""
    written: list[Path] = []
    for old in run.config.figures.glob("traj_*.gif"):  # GIFs of an earlier run's models
        old.unlink()
    for m, j in list(run.joints.items())[: run.config.gifs]:
        mine = [(n, r) for (mm, n), r in run.results.items() if mm == m and r.examples]
        mine.sort(key=lambda nr: nr[0] != f"sparse-{j}-9")
        if not mine:
            continue
        n, r = mine[0]
        qs = sorted({k[0] for k in r.examples})
        q = qs[min(2, len(qs) - 1)]  # a query after some interaction
        pred = {lab: r.examples[(q, v, 0)] for lab, v in (("BRDPN", "brdpn"),
                ("PropNet_gt", "propnet_gt")) if (q, v, 0) in r.examples}  # fmt: skip
        if not pred:
            continue
        d = r.data
        nobj, L = int(d.counts[0]), int(d.lengths[0])
        t0 = L - 1 - next(iter(pred.values())).shape[0]
        safe = re.sub(r"[^A-Za-z0-9_-]", "_", f"{m}_{n}")
        written.append(plots.trajectory_gif(
            d.pos[0, t0:L, :nobj], pred, d.hand[0, t0:L], d.diameters[0, :nobj],
            float(d.hand_diameter[0]), run.config.figures / f"traj_{safe}.gif",
            title=f"{m} {n} t0={t0}", joints=d.joint_type[0, :nobj, :nobj],
        ))  # fmt: skip
    return written


# --------------------------------------------------------------------------- main
_CACHE: dict[tuple[str, str], Any] = {}
"""Per-process cache of loaded models and data sets (one process may run several jobs)."""


def _job_cost(spec: str, s: TestSet) -> float:
    """A rough relative cost, to start the longest jobs first."""
    fam = {"sparse": 5.0, "dense": 1.0, "shifted": 0.3}[s.family]
    size = {"6": 0.5, "9": 1.0, "12": 1.7}.get(s.size, 1.0)
    return fam * size * (2.5 if spec.startswith("release") else 1.0)


def _shown(r: ev.SetResult) -> tuple[str, ...]:
    """The variants measured in ``r``'s relation comparison, in ``VARIANTS`` order."""
    have = {v for _, v in r.queries}
    return tuple(v for v in ev.VARIANTS if v in have)


def variants_for(spec: str, chosen: Sequence[str] = ()) -> tuple[str, ...]:
    """The relation variants a model is evaluated with: ``chosen`` (ids, in
    ``VARIANTS`` order) when given, else all, except that the released weights skip the
    rescoring variants (they cost the most there and are not what the release does)."""
    if chosen:
        return tuple(v for v in ev.VARIANTS if v in chosen)
    if spec.startswith("release-"):
        return tuple(v for v in ev.VARIANTS if not v.startswith("brdpn_rs"))
    return ev.VARIANTS


def ablation_set(s: TestSet, joints: str, prefixes: Sequence[str] = ()) -> bool:
    """Whether a physics ablation checkpoint is measured on set ``s``: sparse and dense sets
    of its joint variant whose name starts with one of ``prefixes`` (empty: all)."""
    if s.variant != joints or s.family == "shifted":
        return False
    return not prefixes or any(s.name.startswith(p) for p in prefixes)


def _run_ablation_job(
    config: EvalConfig, label: str, stem: str, s: TestSet
) -> tuple[str, str, ev.ErrorStats]:
    """PropNet_gt of one physics ablation checkpoint on one set (here or in a worker)."""
    if ("ablation", stem) not in _CACHE:
        _CACHE[("ablation", stem)] = _ablation_model(stem, label)
    if ("data", s.name) not in _CACHE:
        _CACHE[("data", s.name)] = load_set(s, config.allow_partial)
    data = _CACHE[("data", s.name)]
    idx = subsample(len(data), config.limit(s.family), config.seed, s.name)
    st = ev.physics_true_joints(
        _CACHE[("ablation", stem)], data, protocol_for(s, config.quick), idx
    )
    return label, s.name, st


def _init_worker(threads: int, level: int) -> None:
    torch.set_num_threads(threads)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s[%(process)d] %(message)s")


def _run_job(config: EvalConfig, spec: str, s: TestSet) -> tuple[str, str, int, ev.SetResult]:
    """Evaluate one model on one set (in this process or a worker)."""
    if ("model", spec) not in _CACHE:
        _CACHE[("model", spec)] = load_model(spec, config.release_dir, config.seed)
    if ("data", s.name) not in _CACHE:
        _CACHE[("data", s.name)] = load_set(s, config.allow_partial)
    model, data = _CACHE[("model", spec)], _CACHE[("data", s.name)]
    idx = subsample(len(data), config.limit(s.family), config.seed, s.name)
    t0 = time.time()
    proto = protocol_for(s, config.quick)
    result = ev.evaluate_set(
        model, data, proto, idx, variants_for(spec, config.variants),
        query_trajectories=config.query_limit(s.family), belief_stride=config.belief_stride,
        rescore=config.rescore,
    )  # fmt: skip
    log.info("%s on %s: %d trajectories in %.1f s", spec, s.name, len(idx), time.time() - t0)
    return spec, s.name, len(data), result


def check_outputs(outputs: Sequence[tuple[Path, str, bool]]) -> None:
    """Refuse, before any work, outputs that could not be written at the end: each
    (path, name, is_directory) must be creatable where it is missing and writable where it
    exists (``brdpn.train_cli.output_problem``). Nothing is created.

    Raises:
        ValueError: naming the first output that cannot be written and why.
    """
    from brdpn.train_cli import output_problem

    for path, name, directory in outputs:
        problem = output_problem(path, directory)
        if problem:
            raise ValueError(f"{name}: {path}: {problem}")


def run_eval(config: EvalConfig) -> Run:
    """Evaluate every model on every matching set, write the figures and the report."""
    t_start = time.time()
    check_outputs(((config.out, "out", False), (config.figures, "figures", True)))
    sets = discover_sets(config.data, config.sets)
    if not sets:
        raise ValueError(f"data: no test sets (named like sparse-fixed-9) under {config.data}")
    models = {spec: load_model(spec, config.release_dir, config.seed) for spec in config.models}
    ablation_models = {  # loaded first: a bad stem fails before the long evaluation
        label: _ablation_model(stem, label) for label, stem in config.physics_ablation
    }
    for spec, m in models.items():
        _CACHE[("model", spec)] = m
    jobs = [(spec, s) for s in sets for spec in models_for_set(s, models)]
    skipped = [s.name for s in sets if not models_for_set(s, models)]
    if skipped:
        log.info("skipping %s: no model of their joint variant", skipped)
    jobs.sort(key=lambda j: -_job_cost(*j))
    ab_jobs = [
        (label, stem, s)
        for label, stem in config.physics_ablation
        for s in sets
        if ablation_set(s, ablation_models[label].joints, config.ablation_sets)
        and models_for_set(s, models)
    ]
    done: list[tuple[str, str, int, ev.SetResult]] = []
    ab_done: list[tuple[str, str, ev.ErrorStats]] = []
    if config.workers <= 1 or len(jobs) + len(ab_jobs) <= 1:
        done = [_run_job(config, spec, s) for spec, s in jobs]
        ab_done = [_run_ablation_job(config, *j) for j in ab_jobs]
    else:
        ctx = mp.get_context("spawn")
        level = logging.getLogger().getEffectiveLevel()
        with ProcessPoolExecutor(
            config.workers, mp_context=ctx, initializer=_init_worker,
            initargs=(config.threads, level),
        ) as pool:  # fmt: skip
            futures = [pool.submit(_run_job, config, spec, s) for spec, s in jobs]
            ab_futures = [pool.submit(_run_ablation_job, config, *j) for j in ab_jobs]
            done = [f.result() for f in futures]
            ab_done = [f.result() for f in ab_futures]
    sizes = {name: n for _, name, n, _ in done}
    results = {(spec, name): r for spec, name, _, r in done}
    order = {s.name: k for k, s in enumerate(sets)}
    results = dict(
        sorted(results.items(), key=lambda kv: (order[kv[0][1]], config.models.index(kv[0][0])))
    )
    used_sets = [s for s in sets if s.name in sizes]
    run = Run(
        config=config,
        sets=used_sets,
        sizes=sizes,
        results=results,
        joints={k: m.joints for k, m in models.items()},
        versions={k: m.version for k, m in models.items()},
        sources={k: describe_model(k, m) for k, m in models.items()},
        seconds=0.0,
        figures=[],
    )
    run.ablation_joints = {label: m.joints for label, m in ablation_models.items()}
    run.ablation = {(label, name): st for label, name, st in ab_done}
    run.figures = make_figures(run)
    run.seconds = time.time() - t_start
    config.out.parent.mkdir(parents=True, exist_ok=True)
    old = config.out.read_text() if config.out.is_file() else None
    config.out.write_text(keep_preserved_blocks(old, render_report(run)))
    log.info("wrote %s in %.0f s", config.out, run.seconds)
    return run


PRESERVED_BLOCKS: tuple[tuple[str, str], ...] = (
    ("<!-- planner-eval:begin -->", "<!-- planner-eval:end -->"),
)
"""Blocks that other tools write into the report; regenerating keeps them verbatim."""


def keep_preserved_blocks(old: str | None, new: str) -> str:
    """``new`` with every ``PRESERVED_BLOCKS`` block of ``old`` appended verbatim (begin
    and end markers included), unless ``new`` already holds that block."""
    if not old:
        return new
    out = new.rstrip("\n") + "\n"
    for begin, end in PRESERVED_BLOCKS:
        i = old.find(begin)
        j = old.find(end, i + len(begin)) if i >= 0 else -1
        if i < 0 or j < 0 or begin in new:
            continue
        out += "\n" + old[i : j + len(end)] + "\n"
    return out


def _ablation_model(stem: str, label: str) -> BRDPN:
    """A physics training checkpoint as a model (its belief net is an untrained stand-in:
    only the true-joint physics test is run on it)."""
    from brdpn.belief_net import BeliefNet
    from brdpn.configs import session_belief_config
    from brdpn.physics import PhysicsNet
    from brdpn.train import load_trained_net

    net, meta = load_trained_net(stem)
    if not isinstance(net, PhysicsNet):
        raise ValueError(f"physics_ablation: {stem} is a {meta.get('kind')} checkpoint")
    joints = "fixed" if net.config.n_classes == 2 else "mixed"
    belief = BeliefNet(session_belief_config(joints))
    return BRDPN(net, belief, {"version": label})


def summary(run: Run) -> dict[str, Any]:
    """Headline numbers of a run as plain JSON-able values."""
    out: dict[str, Any] = {}
    for (m, n), r in run.results.items():
        out[f"{m}/{n}"] = {
            "physics_gt_mean_cm": r.physics_gt.mean_cm,
            "physics_gt_rmse_cm": r.physics_gt.rmse_cm,
            "physics_gt_normalised": r.physics_gt.normalised,
            "belief_at_contact": r.belief.at_contact,
            "belief_final": r.belief.final,
            "belief_final_rigid": r.belief.final_rigid,
            "belief_rigid_ambiguous": r.belief.rigid_ambiguous,
            "belief_ece": r.belief.reliability.ece,
            "belief_rescored_50": r.rescored[1],
            "belief_rescored_final": r.rescored[3],
            "queries": {f"{q}/{v}": st.mean_cm for (q, v), st in r.queries.items()},
        }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (``brdpn-eval``)."""
    ap = argparse.ArgumentParser(
        prog="brdpn-eval", description=__doc__.split("\n\n")[0].replace("``", "")
    )
    ap.add_argument("--models", required=True, help="comma-separated model specs")
    ap.add_argument("--data", type=Path, required=True, help="directory of test sets")
    ap.add_argument("--out", type=Path, default=Path("docs/RESULTS.md"),
                    help="the Markdown report to write (default: docs/RESULTS.md, relative "
                    "to the current directory)")  # fmt: skip
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"),
                    help="directory for the PNG/GIF figures (default: docs/figures, relative "
                    "to the current directory)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-trajectories", default="12",
                    help='per set (seeded subsample): "8" or "8,dense=16,shifted=24"')  # fmt: skip
    ap.add_argument("--query-trajectories", default="0",
                    help='of those, how many run the relation comparison ("0": all; '
                    '"6,shifted=24")')  # fmt: skip
    ap.add_argument("--sets", default="", help="comma-separated set names (default: all)")
    ap.add_argument(
        "--release-dir",
        type=Path,
        default=None,
        help="the authors' released weights (PN_*.hdf5, TPN_*.hdf5, scalers.json)",
    )
    ap.add_argument("--belief-stride", type=int, default=1,
                    help="read the belief every N frames (all frames are observed)")  # fmt: skip
    ap.add_argument("--gifs", type=int, default=2)
    ap.add_argument("--allow-partial", action="store_true", help="use sets still being generated")
    ap.add_argument("--quick", action="store_true", help="fewer query frames (tests)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    ap.add_argument("--workers", type=int, default=1, help="parallel evaluation processes")
    ap.add_argument("--json", type=Path, default=None,
                    help="also write headline numbers here (default: none)")  # fmt: skip
    ap.add_argument("--physics-ablation", default="",
                    help="comma-separated LABEL=STEM physics training checkpoints measured "
                    "with true joints for the ablation section")  # fmt: skip
    ap.add_argument("--ablation-sets", default="",
                    help="comma-separated set-name prefixes for --physics-ablation "
                    "(default: every sparse and dense set)")  # fmt: skip
    ap.add_argument("--variants", default="",
                    help="comma-separated relation variants to compare, ids or labels ("
                    + ", ".join(ev.VARIANTS) + "; default: all)")  # fmt: skip
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(message)s",
    )
    torch.set_num_threads(max(1, a.threads))
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        max_default, family_max = parse_limits(a.max_trajectories)
        query_default, query_family_max = parse_limits(a.query_trajectories, "query_trajectories")
        config = EvalConfig(
            models=tuple(x for x in a.models.split(",") if x),
            data=a.data,
            out=a.out,
            figures=a.figures,
            seed=a.seed,
            max_trajectories=max_default,
            family_max=family_max,
            query_max=query_default,
            query_family_max=query_family_max,
            sets=tuple(x for x in a.sets.split(",") if x),
            release_dir=a.release_dir,
            gifs=a.gifs,
            allow_partial=a.allow_partial,
            quick=a.quick,
            workers=a.workers,
            threads=max(1, a.threads),
            belief_stride=a.belief_stride,
            physics_ablation=tuple(
                tuple(x.split("=", 1)) if "=" in x else (x, "")
                for x in a.physics_ablation.split(",")
                if x
            ),
            ablation_sets=tuple(x for x in a.ablation_sets.split(",") if x),
            variants=tuple(x.strip() for x in a.variants.split(",") if x.strip()),
            command="brdpn-eval " + shlex.join(args),
        )
        if a.json is not None:
            check_outputs(((a.json, "json", False),))
        run = run_eval(config)
        if a.json is not None:
            a.json.parent.mkdir(parents=True, exist_ok=True)
            a.json.write_text(json.dumps(summary(run), indent=1, sort_keys=True))
    except (ValueError, OSError) as e:  # OSError: FileNotFoundError and unwritable outputs
        print(f"brdpn-eval: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {config.out} and {len(run.figures)} figures in {run.seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
