"""``brdpn-train``: train the physics or belief net, or package two trained nets as a model.

Examples::

    brdpn-train physics --joints mixed --data data/train/sparse-mixed-9 \\
        --val data/val/sparse-mixed-9 --out runs/physics-mixed --budget-min 20 --seed 0
    brdpn-train belief --joints fixed ... --resume   # continue the run in --out
    brdpn-train belief --joints fixed ... --force    # replace it (else: refused, exit 2)
    brdpn-train physics ... --set rollout_steps=3 --override layernorm=false   # ablation
    brdpn-train package --physics runs/physics-mixed/best --belief runs/belief-mixed/best \\
        --out brdpn/models/default-mixed
    brdpn-train recipe --data data --out runs/recipe --cpu-min 88 --seed 0   # all four, resumable

``--set``/``--override`` values are converted to the declared type of their field
(``brdpn.configio.parse_assignments``). Bad arguments (a setting, a path, a device, a
count) exit 2 with one line on stderr before any data set is read.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from brdpn import checkpoint
from brdpn.api import BRDPN, loss_weighting_prior, prior_correction_factor
from brdpn.belief_net import BeliefConfig, BeliefNet
from brdpn.configio import parse_assignments
from brdpn.data import TrajectorySet, load_dataset
from brdpn.physics import PhysicsConfig, PhysicsNet
from brdpn.toy import toy_set
from brdpn.train import ResumeError, TrainConfig, check_resumable, load_trained_net, train

log = logging.getLogger("brdpn.train_cli")


class UsageError(Exception):
    """A bad argument found before the work starts: one line, exit status 2."""


RUN_FILES: tuple[str, ...] = (
    "last.safetensors", "last.json", "best.safetensors", "best.json", "metrics.jsonl",
)  # fmt: skip
"""What a training run writes in its ``--out`` (``--force`` removes them first)."""


def _minutes(text: str) -> float:
    """An argparse type: minutes > 0, not NaN (inf: no time limit, with --max-steps)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected minutes > 0, got {text!r}")
    return value


def _int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``lo``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lo - 1
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {text!r}")
        return value

    parse.__name__ = f"integer >= {lo}"
    return parse


def _device(text: str) -> str:
    """``--device``: a torch device this machine has (cpu, cuda, cuda:N or mps)."""
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(
            f"not a torch device: {text!r} (cpu, cuda, cuda:N or mps)"
        ) from None
    if dev.type == "cpu":
        return text
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise argparse.ArgumentTypeError(f"{text}: CUDA is not available on this machine")
        if dev.index is not None and dev.index >= n:
            raise argparse.ArgumentTypeError(f"{text}: this machine has {n} CUDA device(s)")
        return text
    if dev.type == "mps" and torch.backends.mps.is_available():
        return text
    raise argparse.ArgumentTypeError(f"{text}: not available on this machine (cpu, cuda or mps)")


def output_problem(path: str | os.PathLike, directory: bool) -> str | None:
    """Why ``path`` cannot be written as an output file (``directory`` False: its parent
    folders are created as needed) or as an output directory, or None if it can: an
    existing path of the other kind, or a nearest existing ancestor that is not a
    writable directory. Nothing is created."""
    p = Path(path)
    if directory and p.exists() and not p.is_dir():
        return "exists and is not a directory"
    if not directory and p.is_dir():
        return "is a directory"
    if not directory and p.exists() and not os.access(p, os.W_OK):
        return "is not writable"
    folder = p if directory else p.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        return f"{folder} is not a directory"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{folder} is not writable"
    return None


def _check_output(path: str | os.PathLike, flag: str, directory: bool) -> None:
    problem = output_problem(path, directory)
    if problem:
        raise UsageError(f"{flag} {path}: {problem}")


def _check_sets(paths: list[str], flag: str) -> None:
    """Each data set path has a readable manifest of the simulator's format (cheap; the
    set is read later)."""
    from sim.dataset import DatasetError, read_manifest  # training-time only

    for p in paths:
        if not Path(p).is_dir():
            raise UsageError(f"{flag} {p}: no such data set directory")
        try:
            read_manifest(Path(p))
        except DatasetError as e:  # names the path
            raise UsageError(f"{flag} {e}") from None


def _load_sets(paths: list[str], allow_partial: bool) -> TrajectorySet:
    sets = [load_dataset(p, allow_partial=allow_partial) for p in paths]
    if len(sets) == 1:
        return sets[0]
    trajs = []
    for s in sets:  # re-pack to a common padding
        for m in range(len(s)):
            n, L = s.counts[m], s.lengths[m]
            trajs.append(_row(s, m, n, L))
    return TrajectorySet.from_trajectories(trajs)


def _row(s: TrajectorySet, m: int, n: int, L: int) -> Any:
    from brdpn.data import Record

    return Record(
        diameters=s.diameters[m, :n],
        pos=s.pos[m, :L, :n],
        hand=s.hand[m, :L],
        joint_type=s.joint_type[m, :n, :n],
        hand_diameter=float(s.hand_diameter[m]),
    )


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The run's `TrainConfig` from the flags, ``--set`` (TrainConfig fields) and
    ``--override`` (net config fields), each value converted to its field's declared type.

    Raises:
        ValueError: one line naming the flag and key of a bad setting.
    """
    sets = parse_assignments(TrainConfig, args.set, "--set")
    net_cls = PhysicsConfig if sets.get("net", args.net) == "physics" else BeliefConfig
    fields = {
        "net": args.net,
        "joints": args.joints,
        "arch": args.arch,
        "seed": args.seed,
        "budget_min": args.budget_min,
        "max_steps": args.max_steps,
        "overrides": parse_assignments(net_cls, args.override, "--override"),
        **sets,
    }
    return TrainConfig.from_dict(fields, saved=False)


def _check_out(out: Path, resume: bool, force: bool) -> bool:
    """Refuse an ``--out`` that cannot be written, or that holds a run (``last.json``)
    without ``--resume`` or ``--force``; returns whether it holds one."""
    _check_output(out, "--out", directory=True)
    has_run = checkpoint.meta_path(out / "last").is_file()
    if has_run and not (resume or force):
        raise UsageError(
            f"--out {out} already holds a run (last.json): pass --resume to continue it "
            "or --force to replace it"
        )
    return has_run


def _start_out(out: Path, resume: bool, force: bool, has_run: bool) -> None:
    """Just before training: say that a ``--resume`` finds nothing to resume, and remove
    the run that ``--force`` replaces (so that its history is not mixed into the new)."""
    if resume and not has_run:
        log.warning("no run to resume in %s; starting fresh", out)
    if force and has_run:
        for name in RUN_FILES:
            for f in (out / name, out / f"{name}.tmp"):
                if f.is_file():
                    f.unlink()
        log.warning("--force: removed the run in %s; starting a new one", out)


def _train(args: argparse.Namespace) -> int:
    try:
        tc = _train_config(args)
    except (TypeError, ValueError) as e:
        print(f"brdpn-train: invalid configuration: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    has_run = _check_out(out, args.resume, args.force)
    if args.resume and has_run:  # other settings than the run's: refused before the data
        try:
            saved = json.loads(checkpoint.meta_path(out / "last").read_text())["train_config"]
            check_resumable(tc, saved, out / "last")
        except ResumeError as e:
            print(f"brdpn-train: {e}", file=sys.stderr)
            return 2
        except (OSError, ValueError, KeyError, TypeError):
            pass  # unreadable here: train's own load says why (or repairs a cut save)
    if not args.toy:
        if not args.data or not (args.val or args.val_split > 0):
            print("brdpn-train: --data and --val (or --val-split) are required", file=sys.stderr)
            return 2
        if not args.val and not 0.0 < args.val_split < 1.0:
            print(f"brdpn-train: --val-split must be in (0, 1), got {args.val_split}",
                  file=sys.stderr)  # fmt: skip
            return 2
        _check_sets(args.data, "--data")
        _check_sets([args.val] if args.val else [], "--val")
    if args.toy:
        train_set = TrajectorySet.from_trajectories(toy_set(args.toy, seed=args.seed))
        val_set = TrajectorySet.from_trajectories(
            toy_set(max(4, args.toy // 4), seed=args.seed + 1)
        )
        recipe: dict[str, Any] = {"toy": args.toy}
    else:
        train_set = _load_sets(args.data, args.allow_partial)
        recipe = {"train": args.data, "val": args.val, "allow_partial": args.allow_partial}
        if args.val:
            val_set = _load_sets([args.val], args.allow_partial)
        else:  # hold out the last scenes of the training set (trajectories are scene-major)
            n_val = max(1, round(len(train_set) * args.val_split))
            n_val = max(4, n_val - n_val % 4)
            idx = np.arange(len(train_set))
            if n_val >= len(train_set):
                print(f"brdpn-train: --val-split {args.val_split} holds out all "
                      f"{len(train_set)} trajectories (4 at least): nothing left to train on",
                      file=sys.stderr)  # fmt: skip
                return 2
            val_set, train_set = train_set.subset(idx[-n_val:]), train_set.subset(idx[:-n_val])
            recipe["val"] = f"last {n_val} trajectories of the training set (held out)"
        recipe["n_train_trajectories"] = len(train_set)
    _start_out(out, args.resume, args.force, has_run)
    try:
        result = train(
            tc, train_set, val_set, out, resume=args.resume, data_recipe=recipe,
            device=args.device,
        )  # fmt: skip
    except ResumeError as e:  # a --resume with other settings than the run's
        print(f"brdpn-train: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1))
    return 0


def _net_source(spec: str, kind: str, joints: str | None) -> tuple[Any, dict[str, Any]]:
    """A trained net from a training checkpoint stem or from ``release:DIR``."""
    if spec.startswith("release:"):
        from brdpn.keras_import import import_belief, import_physics, read_scaler

        if joints is None:
            raise UsageError("--joints is needed with release: sources")
        root = Path(spec.split(":", 1)[1])
        scaler = read_scaler(root / "scalers.json", joints)
        if kind == "physics":
            net = import_physics(root / f"PN_{joints}.hdf5", scaler, joints)
        else:
            net = import_belief(root / f"TPN_{joints}.hdf5", scaler, joints)
        name = f"{'PN' if kind == 'physics' else 'TPN'}_{joints}.hdf5"
        return net, {"source": f"original release weights {name} (Keras import, unchanged)"}
    try:
        net, meta = load_trained_net(spec)
    except ValueError as e:  # e.g. a packaged model, not a training run's checkpoint
        raise UsageError(
            f"--{kind}: {e}; give a run's best/last checkpoint (or release:DIR)"
        ) from None
    keys = ("train_config", "recipe", "metrics", "step")
    return net, {"source": spec, **{k: meta.get(k) for k in keys}}


def _alphas(text: str) -> list[float]:
    """``--prior-correction`` of ``evaluate``: comma-separated values in [0, 1]."""
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers in [0, 1], got {text!r}") from None
    if not out or not all(0.0 <= a <= 1.0 for a in out):
        raise argparse.ArgumentTypeError(f"expected numbers in [0, 1], got {text!r}")
    return out


def _alpha(text: str) -> float:
    """``--prior-correction`` of ``package``: one value in [0, 1]."""
    out = _alphas(text)
    if len(out) != 1:
        raise argparse.ArgumentTypeError(f"expected one number in [0, 1], got {text!r}")
    return out[0]


def _class_scale(meta: dict[str, Any], net: BeliefNet, alpha: float | None) -> np.ndarray | None:
    """`BRDPN.prior_correction`'s factor (C,) for a belief net under a model's metadata
    (``meta["belief_training"]``), or None (alpha None or 0, or no class weighting)."""
    prior = loss_weighting_prior(meta, net.config.n_classes)
    if prior is None and alpha:
        log.warning("prior_correction %s has no effect: the belief net was trained without "
                    "class weighting", alpha)  # fmt: skip
    factor = prior_correction_factor(prior, alpha or 0.0)
    return None if factor is None else factor[: net.config.n_classes]


def _package(args: argparse.Namespace) -> int:
    _check_output(checkpoint.meta_path(args.out), "--out", directory=False)
    if args.val:
        _check_sets([args.val], "--val")
    physics, pinfo = _net_source(args.physics, "physics", args.joints)
    belief, binfo = _net_source(args.belief, "belief", args.joints)
    if not isinstance(physics, PhysicsNet) or not isinstance(belief, BeliefNet):
        print("brdpn-train package: --physics/--belief are of the wrong kind", file=sys.stderr)
        return 2
    prior = (binfo.get("recipe") or {}).get("class_prior") or (pinfo.get("recipe") or {}).get(
        "class_prior"
    )
    meta: dict[str, Any] = {
        "version": args.version or Path(args.out).name,
        "class_prior": prior,
        "physics_training": pinfo,
        "belief_training": binfo,
        "note": args.note,
    }
    if args.prior_correction is not None:
        meta["prior_correction"] = args.prior_correction
    if args.val:
        from brdpn.train import evaluate_belief, evaluate_physics

        val = _load_sets([args.val], False)
        n = min(len(val), args.max_traj)
        meta["validation"] = {
            "set": args.val,
            "n_trajectories": n,
            "physics_true_joints": evaluate_physics(physics, val, args.horizon, n),
            "belief": evaluate_belief(
                belief, val, n, class_scale=_class_scale(meta, belief, args.prior_correction)
            ),
            "command": "brdpn-train " + " ".join(args.argv),
        }
    model = BRDPN(physics, belief, meta)
    stem = model.save(args.out)
    print(json.dumps(meta.get("validation", {}), indent=1))
    print(f"wrote {stem}.safetensors and {stem}.json")
    return 0


def _evaluated_nets(spec: str, joints: str) -> tuple[list[Any], dict[str, Any]]:
    """The nets of an ``evaluate`` argument and the metadata that says how the belief net
    was trained: ``release:DIR`` (both released nets of ``joints``), a model stem or a
    shipped model's name (both nets; names resolved by ``BRDPN.load``, e.g.
    ``default-mixed``), or a training checkpoint stem (its net).

    Raises:
        FileNotFoundError: if there is no such checkpoint or model.
    """
    if spec.startswith("release:"):
        from brdpn.keras_import import import_release

        root = Path(spec.split(":", 1)[1])
        m = import_release(
            root / f"PN_{joints}.hdf5", root / f"TPN_{joints}.hdf5", root / "scalers.json"
        )
        return [m.physics, m.belief_net], m.meta
    meta_file = checkpoint.meta_path(spec)
    local = meta_file.is_file()
    if not local or "physics_config" in json.loads(meta_file.read_text()):
        # a model: this stem (absolute, so that BRDPN.load reads this one and not a
        # shipped model of the same name), else a name BRDPN.load resolves
        m = BRDPN.load(Path(spec).absolute() if local else spec)
        return [m.physics, m.belief_net], m.meta
    net, cmeta = load_trained_net(spec)
    return [net], {"belief_training": cmeta}


def _evaluate(args: argparse.Namespace) -> int:
    from brdpn.train import evaluate_belief, evaluate_physics

    _check_sets([args.val], "--val")
    # the nets first: a bad name fails before the data set is read
    loaded = {spec: _evaluated_nets(spec, args.joints) for spec in args.checkpoint}
    val = _load_sets([args.val], args.allow_partial)
    out: dict[str, Any] = {"val": args.val, "n_val": len(val)}
    for stem, (nets, bmeta) in loaded.items():
        res: dict[str, Any] = {}
        for net in nets:
            if isinstance(net, PhysicsNet):
                res["physics"] = evaluate_physics(net, val, args.horizon, args.max_traj)
            elif args.prior_correction is None:
                res["belief"] = evaluate_belief(net, val, args.max_traj)
            else:  # one figure per alpha, under the model's (or checkpoint's) loss weighting
                res["belief"] = {
                    str(a): evaluate_belief(
                        net, val, args.max_traj, class_scale=_class_scale(bmeta, net, a)
                    )
                    for a in args.prior_correction
                }
        out[stem] = res
    print(json.dumps(out, indent=1))
    return 0


DESCRIPTION = "train the physics or belief net, or package two trained nets as a model"

POSITIVE = _int_at_least(1)
NON_NEGATIVE = _int_at_least(0)


def _add_validation_flags(s: argparse.ArgumentParser) -> None:
    """``--horizon`` and ``--max-traj`` of ``evaluate`` and ``package``."""
    s.add_argument(
        "--horizon", type=POSITIVE, default=100,
        help="frames of each physics validation rollout, from frame 1 (at most the "
        "trajectory's length - 2; default 100)",
    )  # fmt: skip
    s.add_argument(
        "--max-traj", type=POSITIVE, default=10_000,
        help="validate on the first N trajectories of --val (default 10000: all)",
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="brdpn-train", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    for net in ("physics", "belief"):
        s = sub.add_parser(net, help=f"train the {net} net")
        s.set_defaults(net=net)
        s.add_argument("--joints", choices=("fixed", "mixed"), default="mixed")
        s.add_argument("--data", nargs="+", help="training set path(s)")
        s.add_argument("--val", help="validation set path")
        s.add_argument(
            "--val-split", type=float, default=0.0,
            help="without --val: hold out this fraction of the training scenes (the last ones)",
        )  # fmt: skip
        s.add_argument(
            "--toy", type=NON_NEGATIVE, default=0,
            help="train on N toy trajectories instead of --data (default 0: off)",
        )  # fmt: skip
        s.add_argument(
            "--out", required=True,
            help="run directory (checkpoints, metrics); one that holds a run needs --resume "
            "or --force",
        )  # fmt: skip
        s.add_argument(
            "--budget-min", type=_minutes, default=10.0,
            help="wall-clock budget in minutes, counted from the start of training in this "
            "invocation (a resumed run gets this much more; default 10)",
        )  # fmt: skip
        s.add_argument(
            "--max-steps", type=int, default=None,
            help="stop at this many optimiser steps in all, those of a resumed run included "
            "(default: no limit, the budget alone)",
        )  # fmt: skip
        s.add_argument(
            "--seed", type=NON_NEGATIVE, default=0,
            help="seeds numpy, torch and the toy data (default 0)",
        )  # fmt: skip
        s.add_argument("--arch", choices=("session", "release"), default="session")
        again = s.add_mutually_exclusive_group()
        again.add_argument(
            "--resume", action="store_true",
            help="continue the run in OUT (OUT/last); with none there, start fresh",
        )  # fmt: skip
        again.add_argument(
            "--force", action="store_true",
            help="replace the run in OUT (its last/best checkpoints and metrics.jsonl)",
        )  # fmt: skip
        s.add_argument("--allow-partial", action="store_true", help="use incomplete data sets")
        s.add_argument("--threads", type=POSITIVE, default=1, help="torch threads (default 1)")
        s.add_argument(
            "--device", type=_device, default="cpu",
            help="torch device: cpu (default), cuda, cuda:N or mps",
        )  # fmt: skip
        s.add_argument(
            "--set", nargs="*", default=[],
            help="TrainConfig fields key=value (bool: true/false/1/0; lists: [64,64])",
        )  # fmt: skip
        s.add_argument(
            "--override", nargs="*", default=[],
            help="net config fields key=value, e.g. layernorm=false relation_encoder=[64,64]",
        )  # fmt: skip
    s = sub.add_parser("evaluate", help="validation figures of checkpoints or models")
    s.add_argument(
        "checkpoint", nargs="+",
        help="training checkpoint stems, model stems, shipped model names (default-mixed) "
        "or release:DIR",
    )  # fmt: skip
    s.add_argument("--val", required=True)
    s.add_argument("--joints", choices=("fixed", "mixed"), default="mixed", help="for release:")
    _add_validation_flags(s)
    s.add_argument("--allow-partial", action="store_true")
    s.add_argument("--threads", type=POSITIVE, default=1, help="torch threads (default 1)")
    s.add_argument(
        "--prior-correction", type=_alphas, default=None,
        help="comma-separated BRDPN.prior_correction values: belief figures for each "
        "(without it: the net's own output, alpha 0, whatever a model's prior_correction)",
    )  # fmt: skip
    s = sub.add_parser("average", help="average the parameters of checkpoints of one net")
    s.add_argument("checkpoint", nargs="+", help="training checkpoint stems")
    s.add_argument("--out", required=True, help="checkpoint stem to write")
    s = sub.add_parser("recipe", help="the default CPU recipe: all four nets, then both models")
    s.add_argument("--data", default="data", help="root with train/ and val/ sparse-*-9 sets")
    s.add_argument("--out", required=True, help="recipe directory")
    s.add_argument("--cpu-min", type=_minutes, default=88.0, help="process-minutes, all four runs")
    s.add_argument("--parallel", type=POSITIVE, default=2, help="runs at a time (1 thread each)")
    s.add_argument("--seed", type=NON_NEGATIVE, default=0, help="seed of every run (default 0)")
    s.add_argument("--toy", type=NON_NEGATIVE, default=0, help="toy trajectories instead of --data")
    s = sub.add_parser("package", help="combine a physics and a belief checkpoint into a model")
    s.add_argument("--physics", required=True)
    s.add_argument("--belief", required=True)
    s.add_argument("--out", required=True, help="model stem, e.g. brdpn/models/default-mixed")
    s.add_argument("--version", default=None)
    s.add_argument("--note", default="")
    s.add_argument("--joints", choices=("fixed", "mixed"), default=None, help="for release:")
    s.add_argument("--val", default=None, help="embed validation figures on this set")
    s.add_argument(
        "--prior-correction", type=_alpha, default=None,
        help="BRDPN.prior_correction written into the model (0-1; default: none written)",
    )  # fmt: skip
    _add_validation_flags(s)
    return p


def main(argv: list[str] | None = None) -> int:
    """Console entry point (``brdpn-train``); a bad argument or an unreadable or
    unwritable path exits 2 with one line on stderr."""
    from sim.dataset import DatasetError

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    where = "brdpn-train"
    if args.command not in ("physics", "belief"):
        where += f" {args.command}"
    try:
        return _run(args)
    except (UsageError, DatasetError, OSError) as e:  # OSError: FileNotFoundError included
        print(f"{where}: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.command == "package":
        return _package(args)
    if args.command == "recipe":
        from brdpn.recipe import POLL_S, run_recipe

        try:
            state = run_recipe(
                Path(args.data), Path(args.out), cpu_min=args.cpu_min, parallel=args.parallel,
                seed=args.seed, toy=args.toy, poll_s=0.2 if args.toy else POLL_S,
            )  # fmt: skip
        except (ValueError, RuntimeError) as e:
            print(f"brdpn-train recipe: {e}", file=sys.stderr)
            return 2
        print(json.dumps(state, indent=1))
        return 0
    if args.command == "average":
        from brdpn.train import average_checkpoints

        try:
            average_checkpoints(args.checkpoint, args.out)
        except (ValueError, FileNotFoundError) as e:
            print(f"brdpn-train average: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}.safetensors and {args.out}.json")
        return 0
    torch.set_num_threads(args.threads)
    if args.command == "evaluate":
        return _evaluate(args)
    return _train(args)


if __name__ == "__main__":
    raise SystemExit(main())
