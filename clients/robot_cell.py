"""A simulated robot cell that uses the belief service the way a real cell would.

The PyBullet world (sim/) plays the robot and the camera: the UR10 executes straight
pushes toward random objects (``policy="random"``) or runs the joint trajectory (approach,
contact, retreat) of the push the service's planner finds most informative
(``policy="explore"``, the ``explore`` operation), as a robot controller would; the
contact phase is filmed. ``policy="task"`` pushes a random object to a target with the
service's ``plan`` (auto mode), closed loop until the goal is met. Each push's
frames (object and pusher positions, with timestamps) are streamed to the service by
``put`` on the session's frames key, as a perception node would. Before
the frames of a push are sent, the cell asks the service to predict that push (the
realised pusher track, under the belief held before it) and compares the prediction
with what happened. So the printed table shows, push after push, the belief converging
on the true joints and the predictions improving.

Timestamps: the cell's clock runs on; the arm's approach between pushes is not filmed,
so the first frame of a push follows the last frame of the previous one by one frame
(the pusher jumps once, objects are at rest). The first put of each push says
``new_push``, so the service neither interpolates across that jump nor learns from it,
and keeps each push's evidence (docs/PROTOCOL.md).

Shapes: N objects, T frames.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import BrdpnClient, ServiceError
from service import wire

log = logging.getLogger(__name__)

MAX_CELL_OBJECTS: int = 12
"""The most objects a cell scene holds (a sparse scene places up to 12 in its disc)."""


@dataclass(frozen=True)
class CellConfig:
    """Settings of one cell run.

    Attributes:
        n_objects, variant, seed: the scene (``sim.scenes.sparse_scene``).
        n_pushes, push_length, speed: the straight pushes (m, m/s), toward random objects.
        arm: push with the simulated UR10 (else a kinematic pusher, faster).
        chunk: frames per ``put`` (a camera delivering a few frames at a time).
        n_hypotheses: joint hypotheses per prediction.
        policy: "random" (a straight push toward a random object), "explore" (the
            service's ``explore`` operation picks the most informative push) or "task"
            (push a random object to a target ``target_distance`` away: the service's
            ``plan`` in auto mode, re-planned after every push until the goal is met).
        plan_samples: candidate pushes the planner scores per push (explore and task).
        target_distance, tolerance: the task's goal (m).
        plot: where to save the figure (None: no figure).
    """

    n_objects: int = 5
    variant: str = "mixed"
    seed: int = 0
    n_pushes: int = 5
    push_length: float = 0.25
    speed: float = 0.15
    arm: bool = True
    chunk: int = 5
    n_hypotheses: int = 8
    policy: str = "random"
    plan_samples: int = 64
    target_distance: float = 0.12
    tolerance: float = 0.03
    plot: Path | None = None
    close_session: bool = True  # close the belief session when the run ends

    def __post_init__(self) -> None:
        if not 1 <= self.n_objects <= MAX_CELL_OBJECTS:
            raise ValueError(f"objects: 1 to {MAX_CELL_OBJECTS}, got {self.n_objects}")
        if self.n_pushes < 1:
            raise ValueError(f"pushes: at least 1, got {self.n_pushes}")
        if not 0.0 < self.push_length <= 0.6:
            raise ValueError(f"length: metres in (0, 0.6], got {self.push_length}")
        if not 0.01 <= self.speed <= 0.5:  # the planner's range (PlanRequest.speed)
            raise ValueError(f"speed: m/s in [0.01, 0.5], got {self.speed}")
        if self.policy not in ("random", "explore", "task"):
            raise ValueError(f"policy: random, explore or task, got {self.policy!r}")
        if not 1 <= self.plan_samples <= 4096:  # the service's default max_plan_samples
            raise ValueError(f"plan_samples: 1 to 4096, got {self.plan_samples}")
        if self.policy != "random" and not self.arm:
            raise ValueError(
                f"policy {self.policy!r} runs the planner's arm trajectories: drop --no-arm"
            )


@dataclass(frozen=True)
class PushRow:
    """What one push showed (errors in metres, over the objects that moved > 1 cm)."""

    push: int
    frames: int
    moved: int
    pred_final_err: float
    pred_mean_err: float
    static_final_err: float
    accuracy: float  # fraction of object pairs whose most likely joint is the true one
    p_true: float  # mean probability of the true joint type over pairs
    entropy_bits: float  # mean entropy over pairs
    chosen_by: str = ""  # "random", "explore" or "task" (the push itself; "" for row 0)
    goal_dist: float = float("nan")  # task policy: goal object to its target after the push


@dataclass(frozen=True)
class CellReport:
    """The whole run: one row per push (row 0 is the belief before any push)."""

    session_id: str
    model: wire.ModelInfo
    rows: tuple[PushRow, ...] = field(default_factory=tuple)
    plot: Path | None = None
    goal: dict | None = None  # the task policy's goal (wire form)
    goal_met: bool = False
    variant: str = "mixed"  # the scene's joint types (`CellConfig.variant`)


def _belief_scores(b: wire.BeliefReply, truth: np.ndarray) -> tuple[float, float, float]:
    n = len(b.object_ids)
    iu, ju = np.triu_indices(n, 1)
    if len(iu) == 0:
        return 1.0, 1.0, 0.0
    acc = float(np.mean(b.most_likely[iu, ju] == truth[iu, ju]))
    p_true = float(np.mean(b.probabilities[iu, ju, truth[iu, ju]]))
    return acc, p_true, float(np.mean(b.entropy_bits[iu, ju]))


def _wait_frames(client: BrdpnClient, sid: str, n: int, timeout: float = 60.0) -> wire.BeliefReply:
    deadline = time.monotonic() + timeout
    while True:
        b = client.belief(sid)
        if b.frames_received >= n:
            return b
        if time.monotonic() > deadline:
            raise TimeoutError(f"the service saw {b.frames_received} of {n} streamed frames")
        time.sleep(0.02)


def run_cell(client: BrdpnClient, cfg: CellConfig) -> CellReport:
    """Run the cell against the service reachable through ``client``; its session is
    closed at the end (also when the run fails) unless ``cfg.close_session`` is off."""
    opened: list[str] = []
    try:
        return _run_cell(client, cfg, opened)
    finally:
        if cfg.close_session:  # a cell run leaves nothing behind on the service
            for sid in opened:
                _close_quietly(client, sid)


def _run_cell(client: BrdpnClient, cfg: CellConfig, opened: list[str]) -> CellReport:
    """`run_cell`'s body; appends the session it creates to ``opened``."""
    from sim.pushes import straight_push
    from sim.scenes import sparse_scene
    from sim.world import World, WorldConfig

    rng = np.random.default_rng(cfg.seed)
    scene = sparse_scene(rng, cfg.n_objects, cfg.variant)
    truth = scene.relation_arrays()[0].astype(int)
    ids = tuple(f"o{i}" for i in range(scene.n))
    model = client.info().models[0]
    rows: list[PushRow] = []
    last_pred: tuple[wire.PredictReply, np.ndarray] | None = None
    with World(WorldConfig(arm=cfg.arm, speed=cfg.speed)) as world:
        world.reset(scene)
        wscene = wire.Scene(ids, scene.diameters, scene.positions, world.config.pusher_diameter)
        sid = client.create(wscene).session.session_id
        opened.append(sid)
        b = client.belief(sid)
        goal, g_obj, target = None, -1, np.zeros(2)
        if cfg.policy == "task":
            g_obj, target = _task_target(rng, scene.positions, cfg.target_distance)
            goal = {"targets": [{"object": ids[g_obj], "position": target.tolist(),
                                 "tolerance": cfg.tolerance}]}  # fmt: skip
        start_goal = float(np.linalg.norm(scene.positions[g_obj] - target)) if goal else np.nan
        nan = float("nan")
        row0 = PushRow(0, 0, 0, nan, nan, nan, *_belief_scores(b, truth), goal_dist=start_goal)
        rows.append(row0)
        t_clock, sent = 0.0, 0
        met = False
        for k in range(1, cfg.n_pushes + 1):
            xyz, _, _ = world.object_states()
            # where the objects are now (settled contacts may interpenetrate by more than
            # a Scene layout accepts): the same draws as a Scene at these positions
            path = straight_push(scene, rng, cfg.push_length, positions=xyz[:, :2])
            chosen = "random"
            if cfg.policy != "random":
                plan = _ask_plan(client, sid, cfg, k, goal, world.arm.joint_positions())
                if plan.status == "goal_already_met":
                    met = True
                    break
                if plan.status == "success":
                    chosen = "task" if plan.body["mode"] == "task" else "explore"
                else:
                    log.warning("%s found no push (%s); pushing at random", cfg.policy, plan.status)
            if chosen != "random":  # run the plan's joint trajectory, as a controller would
                tr = plan.body["trajectory"]
                c = next(ph for ph in plan.body["phases"] if ph["name"] == "contact")
                rec = world.execute_trajectory(
                    tr["t"], tr["q"], tr["qd"], (c["t0"], c["t1"]), len(plan.body["pred_t"])
                )
            else:
                rec = world.execute_push(
                    path, cfg.speed, approach="lift" if cfg.arm else "teleport"
                )
            t = t_clock + rec.t
            # predict this push under the belief held before it (frame 0: pusher at its start)
            pred = client.predict(sid, [wire.TimedPath(t, rec.hand)], cfg.n_hypotheses, seed=k)
            mean = pred.candidates[0].mean  # (T-1, N, 2), frames 1..T-1 of rec
            actual = rec.pos[1 : 1 + len(mean)]
            disp = np.linalg.norm(rec.pos[-1] - rec.pos[0], axis=-1)
            moved = disp > 0.01
            sel = moved if moved.any() else np.ones_like(moved)
            err_t = np.linalg.norm(mean - actual, axis=-1)[:, sel]  # (T-1, n_moved)
            static_final = float(np.mean(disp[sel]))
            last_pred = (pred, rec.pos)
            for i in range(0, len(t), cfg.chunk):  # the camera streams
                sl = slice(i, i + cfg.chunk)
                frames = wire.Frames(t[sl], rec.pos[sl], rec.hand[sl])
                client.put_frames(sid, frames, new_push=i == 0)
            sent += len(t)
            b = _wait_frames(client, sid, sent)
            rows.append(
                PushRow(
                    k,
                    len(t),
                    int(moved.sum()),
                    float(np.mean(err_t[-1])),
                    float(np.mean(err_t)),
                    static_final,
                    *_belief_scores(b, truth),
                    chosen,
                    float(np.linalg.norm(rec.pos[-1, g_obj] - target)) if goal else float("nan"),
                )
            )
            if goal is not None and rows[-1].goal_dist <= cfg.tolerance:
                met = True
                break
            log.debug("push %d: %s", k, rows[-1])
            t_clock = float(t[-1]) + 0.05
    plot = _plot(rows, last_pred, scene.diameters, model, cfg.plot) if cfg.plot else None
    return CellReport(sid, model, tuple(rows), plot, goal, met, cfg.variant)


def _close_quietly(client: BrdpnClient, sid: str) -> None:
    """Close the run's session; a failure is logged, not raised (the run's report stands)."""
    try:
        client.close_session(sid)
    except ServiceError as e:
        log.warning("could not close session %s: %s", sid, e)


def _ask_plan(
    client: BrdpnClient, sid: str, cfg: CellConfig, k: int, goal: dict | None, q: np.ndarray
) -> wire.PlanReply:
    """Push ``k``'s plan from the arm's joints ``q``: with a goal, ``plan`` in auto mode
    (``pushes_left`` counted down); without one, ``explore``."""
    query = wire.PlanQuery(
        q_start=tuple(float(x) for x in q), goal=goal, time_budget_s=None,
        sample_budget=cfg.plan_samples, seed=cfg.seed + k, n_hypotheses=cfg.n_hypotheses,
        speed=cfg.speed, pushes_left=None if goal is None else cfg.n_pushes - k + 1,
    )  # fmt: skip
    return client.explore(sid, query) if goal is None else client.plan(sid, query)


def _task_target(
    rng: np.random.Generator, pos: np.ndarray, distance: float, disc: float = 0.4
) -> tuple[int, np.ndarray]:
    """A random object and a target ``distance`` away, inside the table's ``disc`` (m).

    Shapes: pos (N, 2) -> (index, (2,) target).
    """
    for _ in range(100):
        i = int(rng.integers(len(pos)))
        a = rng.uniform(-np.pi, np.pi)
        target = pos[i] + distance * np.array([np.cos(a), np.sin(a)])
        if np.linalg.norm(target) <= disc:
            return i, target
    return 0, pos[0] * (1 - distance / max(np.linalg.norm(pos[0]), distance))


def format_table(report: CellReport) -> str:
    """The run as a fixed-width text table (errors in cm)."""
    lines = [
        f"session {report.session_id}  model {report.model.name} "
        f"({'trained' if report.model.trained else 'UNTRAINED'}, {report.model.version})",
        "push  by       frames  moved  pred_final_cm  pred_mean_cm  static_cm  belief_acc  p_true  "
        "entropy_bits",
    ]
    if report.goal is not None:
        lines[1] += "  goal_cm"

    def cm(x: float) -> str:
        return "    -" if np.isnan(x) else f"{100 * x:5.1f}"

    for r in report.rows:
        lines.append(
            f"{r.push:4d}  {r.chosen_by or '-':7s}  {r.frames:6d}  {r.moved:5d}  "
            f"{cm(r.pred_final_err):>13}  "
            f"{cm(r.pred_mean_err):>12}  {cm(r.static_final_err):>9}  {r.accuracy:10.2f}  "
            f"{r.p_true:6.2f}  {r.entropy_bits:12.2f}"
            + (f"  {cm(r.goal_dist):>7}" if report.goal is not None else "")
        )
    if report.goal is not None:
        t = report.goal["targets"][0]
        lines.append(
            f"goal: {t['object']} to {np.round(t['position'], 3).tolist()} within "
            f"{100 * t['tolerance']:.0f} cm: {'met' if report.goal_met else 'not met'}"
        )
    return "\n".join(lines)


TABLE_LEGEND = """\
by: who chose the push (random, or the service's explore / task plan); frames: observed
frames streamed by put; moved: objects that moved more than 1 cm; pred_final_cm /
pred_mean_cm: error of the service's prediction of the push (made before its frames were
sent) at its last frame / over its frames, over the moved objects; static_cm: the error of
assuming nothing moves (what the prediction must beat); belief_acc: share of object pairs
whose most likely joint type is the true one; p_true: mean probability of the true type;
entropy_bits: mean pair entropy (at most log2 of the model's joint classes: 2 bits for a
mixed model, 1 for a fixed one); goal_cm: goal object to target."""
"""What `format_table`'s columns mean (the mains print it after the table)."""


def _plot(
    rows: list[PushRow],
    last: tuple[wire.PredictReply, np.ndarray] | None,
    diameters: np.ndarray,
    model: wire.ModelInfo,
    path: Path,
) -> Path:
    from matplotlib.ticker import MaxNLocator

    from clients.plotting import _draw_prediction, plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    k = [r.push for r in rows]
    axes[0].plot(k, [r.accuracy for r in rows], "o-", label="most likely = true")
    axes[0].plot(k, [r.p_true for r in rows], "s-", label="p(true joint)")
    top = float(np.log2(max(2, len(model.joint_classes))))  # the entropy's maximum, bits
    ent = [r.entropy_bits / top for r in rows]
    unit = "bit" if top == 1 else "bits"
    axes[0].plot(k, ent, "^-", label=f"pair entropy / its maximum ({top:g} {unit})")
    axes[0].set_xlabel("pushes observed")
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(fontsize=8)
    axes[0].set_title("belief over object pairs")
    kp = [r.push for r in rows[1:]]
    axes[1].plot(kp, [100 * r.pred_final_err for r in rows[1:]], "o-", label="BRDPN, final")
    axes[1].plot(kp, [100 * r.pred_mean_err for r in rows[1:]], "s-", label="BRDPN, mean over push")
    axes[1].plot(
        kp, [100 * r.static_final_err for r in rows[1:]], "x--", label="objects stay put, final"
    )
    axes[1].set_xlabel("push (predicted before its frames were sent)")
    axes[1].set_ylabel("error of moved objects [cm]")
    axes[1].legend(fontsize=8)
    axes[1].set_title("prediction error")
    if last is not None:
        pred, actual = last
        _draw_prediction(axes[2], pred.candidates[0], pred.object_ids, diameters, actual[1:])
        axes[2].set_title(
            "last push: predicted (solid) vs actual (dotted)\n"
            "outlines: predicted start (dashed) and end (solid)", fontsize=10,
        )  # fmt: skip
        axes[2].legend(fontsize=7, loc="best")
    for ax in axes[:2]:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(
        f"simulated robot cell, model {model.name}{'' if model.trained else ' (UNTRAINED)'}"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="brdpn-cell", description="simulated robot cell client")
    p.add_argument(
        "--connect", action="append", help="service endpoint (default tcp/127.0.0.1:7447)"
    )
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config of this client")
    p.add_argument("--prefix", default=wire.PROTOCOL, help="the service's key prefix")
    add_cell_options(p, objects=CellConfig.n_objects, pushes=CellConfig.n_pushes)
    p.add_argument(
        "--variant", default=CellConfig.variant, choices=("fixed", "mixed"),
        help="joint types of the scene (fixed: fixed joints only)",
    )  # fmt: skip
    p.add_argument(
        "--length", type=float, default=CellConfig.push_length,
        help=f"random pushes' length, metres (default {CellConfig.push_length})",
    )  # fmt: skip
    p.add_argument(
        "--speed", type=float, default=CellConfig.speed,
        help=f"push speed, m/s (default {CellConfig.speed})",
    )  # fmt: skip
    p.add_argument("--plot", default="out/robot_cell.png", help="PNG to save ('' for none)")
    p.add_argument(
        "--keep-session", action="store_true",
        help="leave the belief session on the service (default: closed at the end)",
    )  # fmt: skip
    return p


def add_cell_options(p: argparse.ArgumentParser, objects: int, pushes: int) -> None:
    """The options ``brdpn-cell`` and ``brdpn-demo`` share: size, pushes, seed, arm, policy."""
    p.add_argument(
        "--objects", type=int, default=objects,
        help=f"objects on the table, 1 to {MAX_CELL_OBJECTS} (default {objects}; a sparse "
        "scene with max(N - 3, 0) random joints)",
    )  # fmt: skip
    p.add_argument(
        "--pushes", type=int, default=pushes, help=f"pushes to execute (default {pushes})"
    )
    p.add_argument("--seed", type=int, default=0, help="scene, pushes and plans (default 0)")
    p.add_argument("--no-arm", action="store_true", help="kinematic pusher instead of the UR10")
    p.add_argument(
        "--policy",
        choices=("random", "explore", "task"),
        default="random",
        help="how pushes are chosen (explore: the service's most informative push; task: "
        "the service's plans that push a random object to a target 12 cm away)",
    )
    p.add_argument(
        "--plan-samples", type=int, default=CellConfig.plan_samples,
        help="candidate pushes each explore / task plan scores "
        f"(default {CellConfig.plan_samples})",
    )  # fmt: skip


def cell_config(args: argparse.Namespace, **more: Any) -> CellConfig:
    """A `CellConfig` from the options of `add_cell_options`, plus ``more`` fields.

    Raises:
        ValueError: a value out of range (`CellConfig`).
    """
    return CellConfig(
        n_objects=args.objects, seed=args.seed, n_pushes=args.pushes, arm=not args.no_arm,
        policy=args.policy, plan_samples=args.plan_samples, **more,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``brdpn-cell``: run against a running service, print the table."""
    p = _parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    try:
        cfg = cell_config(
            args,
            variant=args.variant,
            push_length=args.length,
            speed=args.speed,
            plot=Path(args.plot) if args.plot else None,
            close_session=not args.keep_session,
        )
    except ValueError as e:
        p.error(str(e))
    where = ", ".join(args.connect or ["tcp/127.0.0.1:7447"])
    try:
        with BrdpnClient(
            connect=args.connect, zenoh_config=args.zenoh_config, prefix=args.prefix
        ) as c:
            print(f"waiting for the service at {where} ...", file=sys.stderr, flush=True)
            c.wait_ready()
            report = run_cell(c, cfg)
    except ServiceError as e:
        print(f"brdpn-cell: {e} (service at {where})", file=sys.stderr)
        return 3 if e.code in ("unavailable", "timeout") else 2
    except KeyboardInterrupt:
        print("brdpn-cell: interrupted", file=sys.stderr)
        return 130
    print(format_table(report))
    print(TABLE_LEGEND)
    if report.plot:
        print(f"plot saved to {report.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
