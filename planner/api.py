"""The planner as the service and the robot cell see it: requests, goals, results, entry points.

Everything here is a frozen value built from plain Python numbers, tuples and numpy
arrays (no torch), so the service can map it onto its wire schema field by field. The two
entry points are:

    plan(model, state, req)     -> PlanResult   # mode "task", "explore" or "auto"
    explore(model, state, req)  -> PlanResult   # same request, mode forced to "explore"

Units are SI in the table frame (metres, seconds, radians; x, y on the table top, z up).
Object indices refer to the objects of the belief state (0..N-1; the pusher is not an
object). Bad input raises `PlanRequestError` (a `ValueError`) whose message starts with the
offending field's dotted name, e.g. ``goal.targets[0].index: ...``; nothing is planned then.

Shapes (dims legend in docs/ARCHITECTURE.md): D arm joints (6), N objects, S trajectory
samples, M pusher path samples, T model frames, H hypotheses, C joint classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from brdpn.api import BRDPN, BeliefState
    from planner.timing import JointTrajectory

__all__ = [
    "Alternative",
    "Goal",
    "GroupTarget",
    "LimitsApplied",
    "ObjectTarget",
    "Phase",
    "PlanMode",
    "PlanRequest",
    "PlanRequestError",
    "PlanResult",
    "PlanStatus",
    "PushSpec",
    "Region",
    "explore",
    "plan",
    "validate_request",
]


class PlanMode(str, Enum):
    """What a plan optimises. ``AUTO`` is a request-only value: a result says which one it used."""

    TASK = "task"
    EXPLORE = "explore"
    AUTO = "auto"


class PlanStatus(str, Enum):
    """Outcome code of a plan (after MoveIt's error codes)."""

    SUCCESS = "success"
    GOAL_ALREADY_MET = "goal_already_met"  # met now and where the objects come to rest
    NO_REACHABLE_CANDIDATE = "no_reachable_candidate"  # every candidate failed IK/limits/timing
    TIMED_OUT = "timed_out"  # the budget ran out before any candidate was scored and verified
    INVALID_GOAL = "invalid_goal"  # used by the service when plan() raises for a goal field
    INVALID_REQUEST = "invalid_request"  # ... for any other request field
    PLANNING_FAILED = "planning_failed"  # anything else (model error, NaN predictions)


class PlanRequestError(ValueError):
    """A request or goal field is invalid; ``field`` is its dotted name, ``status`` its code."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.status = (
            PlanStatus.INVALID_GOAL if field_name.startswith("goal") else PlanStatus.INVALID_REQUEST
        )


# --------------------------------------------------------------------------- goals


@dataclass(frozen=True)
class Region:
    """An axis-aligned box on the table: ``lo <= (x, y) <= hi`` (metres, table frame)."""

    lo: tuple[float, float]
    hi: tuple[float, float]


@dataclass(frozen=True)
class ObjectTarget:
    """Bring object ``index`` to ``position`` (x, y), within ``tolerance`` metres of it."""

    index: int
    position: tuple[float, float]
    tolerance: float = 0.03


@dataclass(frozen=True)
class GroupTarget:
    """Bring every object of ``indices`` inside ``region`` (their centres)."""

    indices: tuple[int, ...]
    region: Region


@dataclass(frozen=True)
class Goal:
    """What the task should achieve; every part is optional but a task needs a target.

    Attributes:
        targets: per-object target positions with tolerances.
        groups: target regions for groups of objects.
        keep_out: table regions the low pusher's disc never overlaps (a hard limit, on
            the planned path and the executed trajectory; the lift out of a low start
            is exempt) and object centres should not enter (a cost:
            `ScoreConfig.keep_out_weight`).
        still: objects that must not move (more than ``still_tolerance`` metres). The
            pusher never comes within 1 cm of one (a hard limit, `candidates.feasible`);
            their predicted motion, through other objects or joints, is a cost.
        still_tolerance: allowed displacement of a ``still`` object, metres.
    """

    targets: tuple[ObjectTarget, ...] = ()
    groups: tuple[GroupTarget, ...] = ()
    keep_out: tuple[Region, ...] = ()
    still: tuple[int, ...] = ()
    still_tolerance: float = 0.01

    @property
    def has_target(self) -> bool:
        """True when the goal asks for some object to end somewhere."""
        return bool(self.targets or self.groups)

    def relevant_objects(self) -> tuple[int, ...]:
        """Objects a task cost looks at (targets, groups, still objects), sorted, unique."""
        idx = {t.index for t in self.targets} | set(self.still)
        for g in self.groups:
            idx |= set(g.indices)
        return tuple(sorted(idx))


# --------------------------------------------------------------------------- request


@dataclass(frozen=True)
class PlanRequest:
    """One planning query.

    Attributes:
        q_start: (D,) current joint positions of the arm, radians; the returned trajectory
            starts here.
        goal: what the task should achieve; required for mode "task" and "auto", optional
            for "explore" (there it focuses the exploration on the goal's objects).
        mode: "task", "explore" or "auto" (plan the task push under the belief, and explore
            instead only when the goal-relevant uncertainty is at stake for it and an
            exploring push resolves much more of it: a value-of-information rule, see
            docs/PLANNER.md; the result's ``mode`` and ``mode_reason`` say which and why).
        time_budget_s: wall-clock budget for the search; None for no time limit.
        sample_budget: number of candidate pushes to score; None for no sample limit. At
            least one of the two budgets must be set; the search stops at the first reached.
            (In "auto" the task search gets the whole sample budget, as in "task"; an
            exploring search, when the rule considers one, gets
            ``ScoreConfig.auto_task_share``'s complement of it on top.)
        seed: seeds every random choice; the same request on the same model and belief
            gives the same plan when the sample budget (not the time budget) binds.
        n_hypotheses: joint hypotheses sampled from the belief to score candidates (H).
        n_pushes: length of the planned push sequence (the first is returned in full; the
            caller executes it, observes and plans again).
        n_alternatives: ranked alternatives returned besides the best push.
        risk_aversion: weight of the cost's spread across hypotheses (score = mean + w std).
        speed: pushing speed along the path, m/s.
        warm_start: push parameters of an earlier plan (``PushSpec.params`` rows) to seed
            the search with, e.g. the remaining pushes of the previous sequence.
        pushes_left: how many pushes the caller may still execute for this goal, this one
            included (None: unknown). "auto" never explores with fewer than
            ``ScoreConfig.explore_min_pushes_left`` left.
        qd_start, qdd_start: (D,) current joint velocities (rad/s) and accelerations
            (rad/s^2) of the arm, within its limits (None: at rest). The trajectory starts
            in this state (its first sample's qd and qdd) and brakes into the approach, so
            a controller can re-plan while the arm is still moving.
    """

    q_start: tuple[float, ...]
    goal: Goal | None = None
    mode: PlanMode = PlanMode.AUTO
    time_budget_s: float | None = 2.0
    sample_budget: int | None = None
    seed: int = 0
    n_hypotheses: int = 8
    n_pushes: int = 1
    n_alternatives: int = 3
    risk_aversion: float = 0.5
    speed: float = 0.2
    warm_start: tuple[tuple[float, ...], ...] = ()
    pushes_left: int | None = None
    qd_start: tuple[float, ...] | None = None
    qdd_start: tuple[float, ...] | None = None


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class Phase:
    """One phase of the returned joint trajectory: samples ``i0 <= i < i1``, times t0..t1 s."""

    name: str  # "approach" | "contact" | "retreat"
    t0: float
    t1: float
    i0: int
    i1: int


@dataclass(frozen=True)
class LimitsApplied:
    """The limits the trajectory respects (joint: (D,) arrays; Cartesian push: scalars).

    ``push_speed``, ``push_accel`` and ``push_jerk`` bound the 1-D profile along the path
    (Ruckig) that places the contact phase's waypoints, every `timing.WAYPOINT_DT`; the
    joint trajectory between waypoints is Ruckig's in joint space, so the pusher's own
    Cartesian speed and acceleration can exceed them a little (acceleration up to about
    twice). ``contact_speed_max`` and ``contact_accel_max`` are what the returned
    trajectory really does during contact (forward kinematics, finite differences at its
    step; NaN without a trajectory), for a controller that checks.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray
    push_speed: float  # m/s along the path
    push_accel: float  # m/s^2
    push_jerk: float  # m/s^3
    contact_speed_max: float = float("nan")  # m/s, realised
    contact_accel_max: float = float("nan")  # m/s^2, realised


@dataclass(frozen=True)
class PushSpec:
    """One parametrised push and its contact path.

    Attributes:
        params: the optimiser's vector (x0, y0, heading, length, via offsets...).
        path_xy: (M, 2) pusher contact path at table height (start: pre-contact point).
        speed: pushing speed, m/s.
    """

    params: tuple[float, ...]
    path_xy: np.ndarray
    speed: float


@dataclass(frozen=True)
class Alternative:
    """A ranked alternative push (rank 0 is the returned plan's first push).

    Ranked best first among those scored under all the plan's hypotheses, then best
    first among those the search scored under its first ``n_hypotheses`` only (their
    numbers are over fewer hypotheses, so the two groups' scores do not compare).
    """

    push: PushSpec
    score: float  # what the optimiser minimised (lower is better)
    expected_cost: float
    cost_std: float
    info_gain: float  # nats
    reachable: bool  # passed IK, joint limits and timing
    n_hypotheses: int = 0  # how many of the plan's hypotheses the numbers above are over


@dataclass(frozen=True)
class PlanResult:
    """What a robot controller needs to run the first push of a plan, and why it was chosen.

    Attributes:
        status, message: outcome code and a human-readable line.
        mode: the mode the plan is in ("task" or "explore"); ``mode_reason`` says why.
        joint_names: (D,) arm joint names, base to wrist 3.
        q_start: (D,) the start state used.
        trajectory: the time-stamped joint trajectory at a fixed step (t (S,), q, qd, qdd
            (S, D), dt), from q_start through approach, contact, retreat; None on failure.
        phases: approach / contact / retreat markers into ``trajectory``.
        pusher_xyz: (S, 3) pusher tip along ``trajectory``, in ``frame``.
        frame: the frame of every Cartesian quantity ("table").
        push: the first push (its contact path at table height and speed).
        sequence: every planned push, first included (later ones are re-planned anyway).
        limits: the limits applied.
        pred_t: (T+1,) times of the predicted frames on the trajectory's clock, s (frame 0
            at the start of the contact phase, then every 50 ms).
        pred_hand: (T+1, 2) pusher positions fed to the model (m, table frame; NaN in a
            reply without a push).
        pred_mean, pred_std: (T+1, N, 2) predicted object positions (frame 0: now) and
            their spread across the belief's hypotheses.
        expected_cost, cost_std: task cost under the belief and its spread (without a
            goal only the effort term is left: 0.02 per metre of push).
        info_gain: expected information about the joints from this push, nats.
        goal_probability: share of the hypotheses' weight under which the goal is met
            (NaN when the goal has no target or there is no goal).
        hypotheses, hypothesis_weights: (H, N, N) joint classes and (H,) weights scored.
        alternatives: ranked alternatives, best first (the plan itself first).
        planning_time_s: wall-clock time of the call; ``timings`` splits it (s) into
            "sample", "model", "score", "ik", "ruckig", "other".
        n_scored: candidate pushes scored.
        model_version, seed: the model that predicted and the seed used.
    """

    status: PlanStatus
    message: str
    mode: PlanMode
    mode_reason: str
    joint_names: tuple[str, ...]
    q_start: np.ndarray
    trajectory: JointTrajectory | None
    phases: tuple[Phase, ...]
    pusher_xyz: np.ndarray
    frame: str
    push: PushSpec | None
    sequence: tuple[PushSpec, ...]
    limits: LimitsApplied
    pred_t: np.ndarray
    pred_hand: np.ndarray
    pred_mean: np.ndarray
    pred_std: np.ndarray
    expected_cost: float
    cost_std: float
    info_gain: float
    goal_probability: float
    hypotheses: np.ndarray
    hypothesis_weights: np.ndarray
    alternatives: tuple[Alternative, ...]
    planning_time_s: float
    timings: dict[str, float] = field(default_factory=dict)
    n_scored: int = 0
    model_version: str = ""
    seed: int = 0

    @property
    def ok(self) -> bool:
        """True when the result carries a trajectory to execute."""
        return self.status is PlanStatus.SUCCESS and self.trajectory is not None


# --------------------------------------------------------------------------- validation


def _finite(name: str, values: tuple[float, ...] | list[float], n: int | None = None) -> None:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise PlanRequestError(name, f"must be numbers, got {values!r}") from None
    if n is not None and arr.shape != (n,):
        raise PlanRequestError(name, f"must have {n} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PlanRequestError(name, f"must be finite, got {values!r}")


START_TIP_TOLERANCE_M: float = 0.005
"""How far below the table top a start state's tool point may read (m): a pose measured
on a real arm at the end of a push (5 mm above the table) with some calibration error."""


def _arm_start(q: np.ndarray) -> None:
    """Refuse a UR10 start state outside the joint limits, with an arm joint under the
    table top, or with the tool point (the pusher's bottom) more than
    `START_TIP_TOLERANCE_M` under it (``q_start``); a pose of another arm (not 6 joints)
    is not checked."""
    from planner.ur10 import LIMITS, NUM_JOINTS, pose_margins

    if q.shape != (NUM_JOINTS,):
        return
    out = np.flatnonzero((q < LIMITS.q_min) | (q > LIMITS.q_max))
    if len(out):
        j = int(out[0])
        raise PlanRequestError(
            f"q_start[{j}]",
            f"{q[j]:.4f} rad is outside the joint's limits [{LIMITS.q_min[j]:.4f},"
            f" {LIMITS.q_max[j]:.4f}]",
        )
    tool, _, low = pose_margins(q[None])
    lowest = float(low[0])
    if lowest < 0.0:
        raise PlanRequestError(
            "q_start", f"puts an arm joint {-lowest:.3f} m below the table top (forward kinematics)"
        )
    tip = float(tool[0, 2])
    if tip < -START_TIP_TOLERANCE_M:
        raise PlanRequestError(
            "q_start",
            f"puts the pusher's tip {-tip:.3f} m below the table top (forward kinematics; "
            f"{START_TIP_TOLERANCE_M} m allowed)",
        )


def _within_limit(name: str, v: np.ndarray, limit: str, what: str) -> None:
    """Refuse a UR10 start velocity or acceleration above the arm's ``limit`` (an
    `ArmLimits` field) in any joint; another arm's (not 6 joints) is not checked."""
    from planner.ur10 import LIMITS, NUM_JOINTS

    bound = np.asarray(getattr(LIMITS, limit), dtype=float)
    if v.shape != (NUM_JOINTS,):
        return
    over = np.flatnonzero(np.abs(v) > bound + 1e-9)
    if len(over):
        j = int(over[0])
        raise PlanRequestError(
            f"{name}[{j}]", f"|{v[j]:.6g}| is above the joint's {what} limit {bound[j]:.6g}"
        )


def _can_level_off(qd: np.ndarray, qdd: np.ndarray) -> None:
    """Refuse a UR10 start whose velocity passes its limit before the jerk limit can bring
    the acceleration to zero: the velocity then is ``qd + qdd |qdd| / (2 jerk_max)``."""
    from planner.ur10 import LIMITS, NUM_JOINTS

    if qd.shape != (NUM_JOINTS,) or qdd.shape != (NUM_JOINTS,):
        return
    peak = qd + qdd * np.abs(qdd) / (2.0 * LIMITS.qddd_max)
    over = np.flatnonzero(np.abs(peak) > LIMITS.qd_max + 1e-9)
    if len(over):
        j = int(over[0])
        raise PlanRequestError(
            f"qdd_start[{j}]",
            f"{qdd[j]:.6g} with qd_start[{j}] = {qd[j]:.6g} takes the joint to {peak[j]:.6g},"
            f" over its velocity limit {LIMITS.qd_max[j]:.6g}, before the jerk limit"
            f" {LIMITS.qddd_max[j]:g} can level it off",
        )


def _index(name: str, i: object, n_objects: int) -> None:
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
        raise PlanRequestError(name, f"must be an object index (int), got {i!r}")
    if not 0 <= int(i) < n_objects:
        raise PlanRequestError(name, f"object {i} does not exist (N = {n_objects})")


def _region(name: str, r: Region) -> None:
    _finite(f"{name}.lo", r.lo, 2)
    _finite(f"{name}.hi", r.hi, 2)
    if not (r.lo[0] < r.hi[0] and r.lo[1] < r.hi[1]):
        raise PlanRequestError(name, f"lo {r.lo} must be below hi {r.hi} in x and y")


def validate_goal(goal: Goal, n_objects: int) -> None:
    """Check a goal against a scene of ``n_objects``; raises `PlanRequestError` (field named)."""
    seen: set[int] = set()
    for k, t in enumerate(goal.targets):
        _index(f"goal.targets[{k}].index", t.index, n_objects)
        _finite(f"goal.targets[{k}].position", t.position, 2)
        if not (math.isfinite(t.tolerance) and t.tolerance > 0):
            raise PlanRequestError(f"goal.targets[{k}].tolerance", "must be > 0")
        if t.index in seen:
            raise PlanRequestError(f"goal.targets[{k}].index", f"object {t.index} targeted twice")
        seen.add(t.index)
    for k, g in enumerate(goal.groups):
        if not g.indices:
            raise PlanRequestError(f"goal.groups[{k}].indices", "must name at least one object")
        for m, i in enumerate(g.indices):
            _index(f"goal.groups[{k}].indices[{m}]", i, n_objects)
        _region(f"goal.groups[{k}].region", g.region)
    for k, r in enumerate(goal.keep_out):
        _region(f"goal.keep_out[{k}]", r)
    for k, i in enumerate(goal.still):
        _index(f"goal.still[{k}]", i, n_objects)
        moved = seen | {j for g in goal.groups for j in g.indices}
        if i in moved:
            raise PlanRequestError(f"goal.still[{k}]", f"object {i} must move and stay still")
    if not (math.isfinite(goal.still_tolerance) and goal.still_tolerance > 0):
        raise PlanRequestError("goal.still_tolerance", "must be > 0")


def validate_request(req: PlanRequest, n_objects: int, n_joints: int = 6) -> None:
    """Check a request against a scene of ``n_objects``; raises `PlanRequestError` (field named).

    Mode "task" needs a goal with a target; "auto" needs a goal (a goal without a target
    but with keep-out/still parts makes "auto" explore within those constraints).
    """
    try:
        mode = PlanMode(req.mode)
    except ValueError:
        msg = f"must be one of task/explore/auto, got {req.mode!r}"
        raise PlanRequestError("mode", msg) from None
    _finite("q_start", req.q_start, n_joints)
    _arm_start(np.asarray(req.q_start, dtype=float))
    for name, limit, what in (
        ("qd_start", "qd_max", "velocity"), ("qdd_start", "qdd_max", "acceleration"),
    ):  # fmt: skip
        if getattr(req, name) is not None:
            _finite(name, getattr(req, name), n_joints)
            _within_limit(name, np.asarray(getattr(req, name), dtype=float), limit, what)
    if req.qd_start is not None and req.qdd_start is not None:
        _can_level_off(np.asarray(req.qd_start, dtype=float), np.asarray(req.qdd_start, float))
    if req.time_budget_s is None and req.sample_budget is None:
        raise PlanRequestError("time_budget_s", "set a time budget, a sample budget or both")
    if req.time_budget_s is not None and not (
        math.isfinite(req.time_budget_s) and req.time_budget_s > 0
    ):
        raise PlanRequestError("time_budget_s", f"must be > 0 s, got {req.time_budget_s!r}")
    for name in (
        "sample_budget", "n_hypotheses", "n_pushes", "seed", "n_alternatives", "pushes_left",
    ):  # fmt: skip
        v = getattr(req, name)
        if name in ("sample_budget", "pushes_left") and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise PlanRequestError(name, f"must be an int, got {v!r}")
    if req.sample_budget is not None and req.sample_budget < 1:
        raise PlanRequestError("sample_budget", "must be >= 1")
    if not 1 <= req.n_hypotheses <= 256:
        raise PlanRequestError("n_hypotheses", "must be in 1..256")
    if not 1 <= req.n_pushes <= 8:
        raise PlanRequestError("n_pushes", "must be in 1..8")
    if not 0 <= req.n_alternatives <= 32:
        raise PlanRequestError("n_alternatives", "must be in 0..32")
    if req.seed < 0:
        raise PlanRequestError("seed", "must be >= 0")
    if req.pushes_left is not None and req.pushes_left < 1:
        raise PlanRequestError("pushes_left", "must be >= 1 (or None: unknown)")
    if not (math.isfinite(req.risk_aversion) and req.risk_aversion >= 0):
        raise PlanRequestError("risk_aversion", "must be >= 0")
    if not (math.isfinite(req.speed) and 0.01 <= req.speed <= 0.5):
        raise PlanRequestError("speed", "must be in 0.01..0.5 m/s")
    for k, w in enumerate(req.warm_start):
        _finite(f"warm_start[{k}]", w)
        if np.ndim(w) != 1:
            raise PlanRequestError(f"warm_start[{k}]", f"must be a row of numbers, got {w!r}")
        if len(w) != len(req.warm_start[0]):
            msg = f"has {len(w)} values, warm_start[0] has {len(req.warm_start[0])}"
            raise PlanRequestError(f"warm_start[{k}]", msg)
    if req.goal is None:
        if mode is not PlanMode.EXPLORE:
            raise PlanRequestError("goal", f"mode {mode.value!r} needs a goal")
        return
    if not isinstance(req.goal, Goal):
        raise PlanRequestError("goal", f"must be a Goal, got {type(req.goal).__name__}")
    validate_goal(req.goal, n_objects)
    if mode is PlanMode.TASK and not req.goal.has_target:
        raise PlanRequestError("goal.targets", "mode 'task' needs a target or a group region")


# --------------------------------------------------------------------------- entry points


def plan(model: BRDPN, state: BeliefState, req: PlanRequest) -> PlanResult:
    """Plan the next push (and a sequence after it) for ``req`` under the belief ``state``.

    Raises:
        PlanRequestError: (a ValueError) for an invalid request or goal, field named.
    """
    from planner.shell import run_plan  # the heavy machinery, imported on first use

    return run_plan(model, state, req)


def explore(model: BRDPN, state: BeliefState, req: PlanRequest) -> PlanResult:
    """Plan the most informative push about the joints (``plan`` with mode "explore")."""
    from dataclasses import replace

    return plan(model, state, replace(req, mode=PlanMode.EXPLORE))
