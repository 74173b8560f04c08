"""Distil a shipped model's physics net into a narrower, faster one (a "fast" model).

The student is a `PhysicsNet` with the teacher's input handling (scaler, feature layout,
cutoff, input and target standardisation, copied) and narrower relation layers, trained
to reproduce the teacher's next-step output, not the simulator's: its targets are the
teacher's own predictions, so no data set is needed and the student learns the function
the rest of the product was tuned against. Training states come from the teacher's
rollouts of random pushes on random scenes of the simulator's generators (`sim.scenes`:
sparse 3-12 objects and the dense grids, fixed and mixed joints), under the true joints or under
random joint hypotheses (as `predict` and the planner roll hypotheses out), with small
Gaussian perturbations of positions and velocities so that the student also sees states
a little off the teacher's path (its own rollouts drift there). The loss is the mean
squared difference of the two nets' standardised outputs on object nodes.

The belief net is the teacher's, unchanged; the result is a whole model (``stem.json`` +
``stem.safetensors``) that `BRDPN.load` and the service take by path.

    brdpn-distill --teacher default-mixed --out runs/distill/mixed --steps 9000 \\
        --budget-min 48 --seed 0
    brdpn-distill ... --resume                    # continues from runs/.../last

Checkpoints (student weights + optimiser + step) go to ``OUT/last`` every
``--every`` steps and at the end; ``--resume`` continues from there (the step count and
the learning-rate schedule go on; the pool of teacher rollouts and the random stream are
rebuilt from (seed, step), so a resumed run is not bit-identical to an uninterrupted
one), so a run that is stopped loses at most that many steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch

from brdpn import checkpoint
from brdpn.api import BRDPN
from brdpn.physics import PhysicsConfig, PhysicsNet
from brdpn.system import physics_features, prepare_nodes, rollout

log = logging.getLogger("brdpn.distill")

__all__ = ["StudentShape", "distil", "main", "make_student", "sample_pushes"]


@dataclasses.dataclass(frozen=True)
class StudentShape:
    """Layer sizes and edge cutoff of the student (the rest of the config is the
    teacher's; ``cutoff`` None: the teacher's)."""

    relation_encoder: tuple[int, ...] = (64, 64)
    relation_propagator: tuple[int, ...] = (64, 64)
    cutoff: float | None = None


def make_student(teacher: PhysicsNet, shape: StudentShape, seed: int) -> PhysicsNet:
    """A fresh student with the teacher's config apart from ``shape`` and its input and
    target standardisation copied (so both read the same features the same way)."""
    cfg = dataclasses.replace(
        teacher.config,
        relation_encoder=tuple(shape.relation_encoder),
        relation_propagator=tuple(shape.relation_propagator),
        cutoff=teacher.config.cutoff if shape.cutoff is None else float(shape.cutoff),
        dropout=0.0,
    )
    torch.manual_seed(seed)
    student = PhysicsNet(PhysicsConfig.from_dict(cfg.to_dict()))
    for name in ("edge_norm", "object_norm", "target_norm"):
        getattr(student, name).load_state_dict(getattr(teacher, name).state_dict())
    return student


def _scene(rng: np.random.Generator):  # -> sim.scenes.Scene
    from sim.scenes import dense_scene, sparse_scene

    variant = "mixed" if rng.random() < 0.75 else "fixed"
    if rng.random() < 0.6:
        return sparse_scene(rng, int(rng.integers(3, 13)), variant)
    return dense_scene(rng, str(rng.choice(["2x3", "2x4", "3x3"])), variant)


def sample_pushes(
    rng: np.random.Generator, n: int, frames: int, n_max: int = 12
) -> dict[str, torch.Tensor]:
    """``n`` random scenes with a straight push each (1 cm per frame, 0.2 m/s, starting
    0.5-3 cm behind a random object with the pusher's disc clear of every object, aimed
    within 0.6 rad of its centre, for 50-100 % of ``frames``, then resting), padded to
    ``n_max`` objects, with relations: the true joints (half of them) or a random
    hypothesis (each pair closer than 3 cm surface to surface jointed with probability
    0.3, of a random class).

    Shapes: -> pos0 (n, n_max, 2), hand (n, frames + 1, 2), diameters (n, n_max),
    relations (n, n_max, n_max, 4) one-hot, counts (n,)
    """
    pos0 = np.zeros((n, n_max, 2))
    dia = np.full((n, n_max), 0.1)
    rel = np.zeros((n, n_max, n_max, 4))
    rel[..., 0] = 1.0
    hand = np.zeros((n, frames + 1, 2))
    counts = np.zeros(n, dtype=np.int64)
    for k in range(n):
        sc = _scene(rng)
        N = len(sc.diameters)
        counts[k] = N
        pos0[k, :N], dia[k, :N] = sc.positions, sc.diameters
        cls = sc.relation_arrays()[0].astype(int)
        if rng.random() < 0.5:
            gap = np.linalg.norm(sc.positions[:, None] - sc.positions[None], axis=-1)
            gap -= 0.5 * (sc.diameters[:, None] + sc.diameters[None])
            iu, ju = np.triu_indices(N, 1)
            near = gap[iu, ju] < 0.03
            pick = near & (rng.random(len(iu)) < 0.3)
            c = np.where(pick, rng.integers(1, 4, len(iu)), 0)
            cls = np.zeros((N, N), dtype=int)
            cls[iu, ju] = cls[ju, iu] = c
        rel[k, :N, :N] = np.eye(4)[cls]
        for _ in range(20):  # a start whose pusher disc (5 cm) clears every object
            i = int(rng.integers(N))
            ang = rng.uniform(-np.pi, np.pi)
            d = np.array([np.cos(ang), np.sin(ang)])
            aim = rng.uniform(-0.6, 0.6)
            back = 0.5 * sc.diameters[i] + 0.05 + rng.uniform(0.005, 0.03)
            side = np.array([-d[1], d[0]]) * np.sin(aim) * 0.5 * sc.diameters[i]
            start = sc.positions[i] - back * d + side
            clear = np.linalg.norm(sc.positions - start, axis=-1) - 0.5 * sc.diameters
            if clear.min() > 0.052:
                break
        else:  # no room around this scene's objects: start off to the side, pushing nothing
            start = sc.positions.mean(0) + np.array([1.0, 0.0])
        steps = np.minimum(np.arange(frames + 1), int(rng.integers(frames // 2, frames + 1)))
        hand[k] = start + 0.01 * steps[:, None] * d  # stops part-way for the rest (settling)
    f32 = torch.float32
    return {
        "pos0": torch.tensor(pos0, dtype=f32),
        "hand": torch.tensor(hand, dtype=f32),
        "diameters": torch.tensor(dia, dtype=f32),
        "relations": torch.tensor(rel, dtype=f32),
        "counts": torch.tensor(counts),
    }


class _Pool:
    """Teacher rollouts to draw training states from; refreshed a part at a time."""

    def __init__(self, teacher: PhysicsNet, rng: np.random.Generator, size: int, frames: int):
        self.teacher, self.rng, self.frames = teacher, rng, frames
        self.items = [self._make() for _ in range(size)]

    def _make(self) -> dict[str, torch.Tensor]:
        b = sample_pushes(self.rng, 16, self.frames)
        n = b["pos0"].shape[0]
        with torch.no_grad():
            traj = rollout(
                self.teacher, b["pos0"], torch.zeros_like(b["pos0"]), b["hand"],
                b["diameters"], torch.full((n,), 0.10), b["relations"], b["counts"],
            )  # fmt: skip
        b["traj"] = torch.cat([b["pos0"][:, None], traj], 1)  # (n, T+1, N, 2)
        return b

    def refresh(self, k: int) -> None:
        for _ in range(k):
            self.items[int(self.rng.integers(len(self.items)))] = self._make()

    def batch(self, per_item: int, pos_noise: float, vel_noise: float) -> dict[str, torch.Tensor]:
        """States at random frames of every rollout (noised), as a padded scene batch."""
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("pos", "disp", "hand", "d", "r", "c")}
        for b in self.items:
            n, T1 = b["traj"].shape[:2]
            t = torch.as_tensor(self.rng.integers(1, T1 - 1, (n, per_item)))
            rows = torch.arange(n)[:, None].expand(n, per_item)
            pos = b["traj"][rows, t]
            disp = pos - b["traj"][rows, t - 1]
            pos = pos + pos_noise * torch.randn_like(pos)
            disp = disp + vel_noise * torch.randn_like(disp)
            h = torch.stack([b["hand"][rows, t], b["hand"][rows, t + 1]], 2)  # (n, k, 2, 2)
            out["pos"].append(pos.flatten(0, 1))
            out["disp"].append(disp.flatten(0, 1))
            out["hand"].append(h.flatten(0, 1))
            out["d"].append(b["diameters"][rows].flatten(0, 1))
            out["r"].append(b["relations"][rows].flatten(0, 1))
            out["c"].append(b["counts"][rows].flatten(0, 1))
        return {k: torch.cat(v, 0) for k, v in out.items()}


def _outputs(
    teacher: PhysicsNet, student: PhysicsNet, s: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Both nets' standardised outputs on the object nodes of one state batch (each net
    on its own edges: the student's cutoff may be smaller)."""
    B = s["pos"].shape[0]
    hand = s["hand"]
    graph, nodes = prepare_nodes(
        s["pos"], s["disp"], hand, s["d"], torch.full((B,), 0.10), s["r"], s["c"]
    )
    args = (graph, nodes["diameter"], nodes["is_hand"], nodes["pos"], nodes["disp"], nodes["rel"])
    inputs = physics_features(teacher, *args)
    with torch.no_grad():
        want = teacher(*inputs)
    if student.config.cutoff != teacher.config.cutoff:
        inputs = physics_features(student, *args)
    got = student(*inputs)
    keep = nodes["is_hand"] == 0
    return got[keep], want[keep]


def distil(
    teacher_name: str,
    out: Path,
    budget_min: float,
    seed: int = 0,
    shape: StudentShape = StudentShape(),
    resume: bool = False,
    lr: float = 2e-3,
    every: int = 200,
    max_steps: int | None = None,
    steps: int = 9000,
    per_item: int = 2,
) -> Path:
    """Train a student against ``teacher_name``'s physics net until ``max_steps`` (None:
    ``steps``, the length of the cosine learning-rate schedule) or ``budget_min`` minutes
    of wall clock, whichever comes first, checkpointing to ``out/last``; each step takes
    ``per_item`` states from every rollout of the pool (24 x 16 rollouts). Returns the
    path of the packaged model (``out/model``: the teacher with the student's physics
    net)."""
    out.mkdir(parents=True, exist_ok=True)
    model = BRDPN.load(teacher_name)
    teacher = model.physics.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    student = make_student(teacher, shape, seed)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    step = 0
    rng = np.random.default_rng(seed)
    last = out / "last"
    if resume and checkpoint.meta_path(last).exists():
        tensors, meta = checkpoint.load(last)
        if (meta.get("teacher"), meta.get("seed")) != (model.version, seed):
            raise ValueError(
                f"{last} is a run of teacher {meta.get('teacher')} with seed "
                f"{meta.get('seed')}, not {model.version} with seed {seed}"
            )
        student.load_state_dict(checkpoint.unprefixed("student", tensors))
        checkpoint.optimizer_from_flat(opt, tensors, meta["optimizer"])
        step = int(meta["step"])
        rng = np.random.default_rng([seed, step])
        torch.manual_seed(seed + step)
        log.info("resumed at step %d", step)
    pool = _Pool(teacher, rng, size=24, frames=60)
    t_end = time.monotonic() + 60.0 * budget_min
    sched_total = steps  # --max-steps only stops earlier; the schedule stays
    ema = None
    student.train()
    stop = max_steps or steps
    while time.monotonic() < t_end and step < stop:
        for g in opt.param_groups:  # cosine to 5 % of lr over the nominal run
            g["lr"] = lr * (
                0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, step / sched_total)))
            )
        got, want = _outputs(teacher, student, pool.batch(per_item, 0.002, 0.0005))
        loss = torch.mean((got - want) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
        opt.step()
        step += 1
        value = float(loss.detach())
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        if step % 10 == 0:
            pool.refresh(1)
        if step % every == 0:
            _save(student, opt, step, last, ema, model.version, seed)
            log.info("step %d: loss %.5f (ema)", step, ema)
    _save(student, opt, step, last, ema, model.version, seed)
    student.eval()
    teacher_version = model.version
    model.physics = student
    meta = {k: v for k, v in model.meta.items() if k not in _TEACHER_PHYSICS_META}
    if "belief" in model.meta.get("validation", {}):  # the belief net is the teacher's
        meta["teacher_belief_validation"] = model.meta["validation"]["belief"]
    model.meta = {
        **meta,
        "version": f"{teacher_version}-fast-{_tag(student.config)}",
        "distilled_from": teacher_version,
        "note": f"physics net distilled from {teacher_version} by brdpn.distill; belief net "
        "unchanged (teacher_belief_validation); no physics validation recorded here",
        "distill": {
            "teacher": teacher_name, "steps_done": step, "steps": steps, "seed": seed,
            "lr": lr, "per_item": per_item, "budget_min": budget_min,
            "loss_ema": ema, **dataclasses.asdict(shape),
        },
    }  # fmt: skip
    return model.save(out / "model")


def _tag(c: PhysicsConfig) -> str:
    """The student's shape in its version string, e.g. ``e64.64-p64.64-c0.35``."""
    enc = ".".join(map(str, c.relation_encoder))
    prop = ".".join(map(str, c.relation_propagator))
    return f"e{enc}-p{prop}-c{c.cutoff:g}"


_TEACHER_PHYSICS_META = ("physics_training", "note", "validation")
"""Model meta keys that describe the teacher (its physics net's training and figures),
dropped from the student's."""


def _save(
    student: PhysicsNet, opt: torch.optim.Optimizer, step: int, last: Path, ema: float | None,
    teacher: str, seed: int,
) -> None:  # fmt: skip
    opt_tensors, opt_rest = checkpoint.optimizer_to_flat(opt)
    checkpoint.save(
        last,
        {**checkpoint.prefixed("student", student.state_dict()), **opt_tensors},
        {
            "step": step,
            "loss_ema": ema,
            "config": student.config.to_dict(),
            "optimizer": opt_rest,
            "teacher": teacher,
            "seed": seed,
        },
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--teacher", default="default-mixed")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--budget-min", type=float, default=40.0)
    ap.add_argument("--steps", type=int, default=9000, help="schedule length and step limit")
    ap.add_argument("--max-steps", type=int, default=None, help="stop earlier (tests)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--encoder", default="64,64", help="student relation encoder widths")
    ap.add_argument("--propagator", default="64,64", help="student relation propagator widths")
    ap.add_argument("--cutoff", type=float, default=None, help="student edge cutoff, m")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(a.threads)
    shape = StudentShape(
        tuple(int(x) for x in a.encoder.split(",")),
        tuple(int(x) for x in a.propagator.split(",")),
        a.cutoff,
    )
    path = distil(
        a.teacher, a.out, a.budget_min, a.seed, shape, a.resume, max_steps=a.max_steps,
        steps=a.steps,
    )  # fmt: skip
    print(path)


if __name__ == "__main__":
    main()
