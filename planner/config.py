"""Frozen configuration of the push planner (one dataclass per part, all SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["OptimiserConfig", "PlannerConfig", "PushSpace", "ScoreConfig"]


@dataclass(frozen=True)
class PushSpace:
    """How pushes are parametrised, where they may go and how they are timed.

    A push is the vector ``(x0, y0, heading, length, via_1..via_V)``: the pusher descends at
    (x0, y0), pushes ``length`` metres along ``heading`` (radians, table frame) and bends
    through V via points, offset sideways by ``via_j`` metres at even fractions of the
    length; the corners are rounded. Before the push it descends from ``approach_height``
    above the table, after it lifts back up.
    """

    n_via: int = 2
    length_min: float = 0.04
    length_max: float = 0.30
    via_max: float = 0.06
    standoff: float = 0.01  # gap between pusher and object where a sampled push starts
    workspace_radius: float = 0.45  # every pusher sample within this disc about the table
    # centre (sim.scenes.WORKSPACE_RADIUS)
    reach_min: float = 0.35  # pusher distance from the UR10 base axis, metres
    reach_max: float = 1.15
    path_points: int = 48  # samples of the smoothed contact path
    smooth_iterations: int = 3  # Chaikin corner cutting passes
    push_z: float = 0.005  # pusher tip height while pushing (sim.world.PUSH_Z)
    approach_height: float = 0.195  # descent / lift height above push_z (to sim.world.SAFE_Z)
    accel: float = 0.5  # Cartesian push profile along the path: m/s^2 (timing.time_push's)
    jerk: float = 2.0  # m/s^3 (timing.time_push's default, so the simulator times it alike)
    settle_frames: int = 2  # model frames predicted after the pusher stops

    def __post_init__(self) -> None:
        if not 0 < self.length_min < self.length_max:
            raise ValueError(f"length_min: must be in (0, length_max), got {self.length_min}")
        if not 0 < self.reach_min < self.reach_max:
            raise ValueError(f"reach_min: must be in (0, reach_max), got {self.reach_min}")
        for name in ("via_max", "standoff", "workspace_radius", "approach_height"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("accel", "jerk"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.n_via < 0 or self.path_points < 2 or self.settle_frames < 1:
            raise ValueError("n_via, path_points, settle_frames: need >= 0, >= 2, >= 1")


@dataclass(frozen=True)
class OptimiserConfig:
    """Cross-entropy method over push vectors, with elites kept and a seeded generator."""

    n_candidates: int = 24  # K per iteration
    first_population: int = 12  # K of the first iteration under a time budget (its cost
    # is not known yet)
    n_elites: int = 4
    max_iterations: int = 8
    fresh_fraction: float = 0.2  # share of each population drawn from the prior again
    init_std: tuple[float, float, float, float, float] = (0.02, 0.02, 0.35, 0.05, 0.02)
    min_std: tuple[float, float, float, float, float] = (0.003, 0.003, 0.03, 0.005, 0.003)
    # (x0, y0, heading, length, every via offset)
    patience: int = 2  # stop after this many iterations without improvement
    search_hypotheses: int = 2  # hypotheses (most likely first) scored during the search
    explore_search_hypotheses: int = 8  # the same for an explore-mode search: it scores how
    # hypotheses differ (information, coverage), which two of them show poorly (8: the
    # default n_hypotheses, so all of them; docs/PLANNER.md, "Session 10")
    rescore: int = 4  # best distinct candidates re-scored under all hypotheses at the end
    explore_focus: float = 0.0  # exploring searches: share of the candidate draws' object
    # weights given by each object's summed pair entropy (0: every object alike)

    def __post_init__(self) -> None:
        for name in (
            "n_candidates", "first_population", "n_elites", "max_iterations", "patience",
            "search_hypotheses", "explore_search_hypotheses", "rescore",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.fresh_fraction <= 1.0:
            raise ValueError(f"fresh_fraction: must be in [0, 1], got {self.fresh_fraction}")
        if not 0.0 <= self.explore_focus <= 1.0:
            raise ValueError(f"explore_focus: must be in [0, 1], got {self.explore_focus}")
        for name in ("init_std", "min_std"):
            v = getattr(self, name)
            if len(v) != 5 or min(v) <= 0:
                raise ValueError(f"{name}: need 5 positive stds (x0, y0, heading, length, via)")


@dataclass(frozen=True)
class ScoreConfig:
    """Weights of the task cost and the information gain, and auto mode's value-of-information
    rule (see docs/PLANNER.md, "Auto mode").

    Auto plans the task push under the belief first, then explores only if all of these
    hold: pushes are left for the task after exploring (``explore_min_pushes_left``); the
    uncertainty is at stake for the task push (it meets the goal under less than
    ``explore_goal_p`` of the belief, and its cost spread across hypotheses is at least
    ``explore_spread`` tolerances or knowing the hypothesis would save at least
    ``explore_regret`` tolerances of cost); and the best exploring push tells at least
    ``min_info_gain`` nats about the goal-relevant joints, ``explore_info_margin`` nats and
    ``explore_resolve`` of their entropy more than the task push itself does, without
    breaking the goal's keep-out and still constraints more than the task push would.
    """

    keep_out_weight: float = 10.0  # per metre of penetration
    still_weight: float = 10.0  # per metre of unwanted motion
    effort_weight: float = 0.02  # per metre of push length
    centre_weight: float = 0.1  # per metre of target distance inside the tolerance (aims
    # at the target, not at the tolerance's edge, where execution noise fails the goal)
    info_sigma: float = 0.01  # metres: observation noise of the information-gain estimate
    info_frames: int = 4  # frames (evenly spaced, last included) the estimate compares
    explore_task_weight: float = 1.0  # task score weight inside auto's exploring objective
    explore_constraint_weight: float = 10.0  # ... and of its keep-out/still violations on
    # top (an exploring push must not break what the goal needs kept); explore mode adds
    # the same on top of its constraint cost (since session 10)
    min_info_gain: float = 0.02  # nats: least goal-relevant gain of an exploring push
    explore_min_pushes_left: int = 3  # auto explores only with this many pushes left
    # (this one included): the exploring push and at least two task pushes after it
    explore_goal_p: float = 0.75  # no exploring when the task push meets the goal under
    # this share of the belief's weight
    explore_spread: float = 1.0  # tolerances: std_h of the task push's cost that is at stake
    explore_regret: float = 0.5  # tolerances: expected cost saved by knowing the hypothesis
    # before choosing among the candidates scored under every hypothesis (EVPI)
    explore_info_margin: float = 0.1  # nats the exploring push must tell beyond the task's
    explore_resolve: float = 0.25  # ... and as a share of the goal-relevant entropy
    cost_scale: float = 0.03  # metres: the "tolerance" of goals without targets (regions)
    auto_task_share: float = 0.6  # share of a time budget auto gives the task search when
    # it may explore; a sample budget goes whole to the task search, the exploring search
    # gets (1 - share) of it on top
    coverage_weight: float = 0.3  # explore mode: weight of the uncertainty a push puts in
    # motion (`scoring.coverage_gain`, nats) beside the information gain
    coverage_move: float = 0.01  # metres an object must move for its pairs to count as seen
    coverage_relative: bool = False  # count a pair only when its objects move relative to
    # each other (their centre offset changes by coverage_move), not when either moves
    pair_info_weight: float = 0.1  # explore mode: weight of the information about each
    # pair's joint, summed over pairs (`scoring.pair_info_gain`, nats); chosen on the
    # exploration suite's seed 1 (docs/PLANNER.md, "Session 10")

    def __post_init__(self) -> None:
        for name in (
            "keep_out_weight", "still_weight", "effort_weight", "centre_weight",
            "explore_task_weight", "explore_constraint_weight", "min_info_gain",
            "explore_spread", "explore_regret", "explore_info_margin", "explore_resolve",
            "coverage_weight", "pair_info_weight",
        ):  # fmt: skip
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("info_sigma", "cost_scale", "coverage_move"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        for name in ("coverage_weight", "pair_info_weight"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: must be finite, got {getattr(self, name)}")
        for name in ("info_frames", "explore_min_pushes_left"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("explore_goal_p", "auto_task_share"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must be in (0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner needs besides the request."""

    push: PushSpace = field(default_factory=PushSpace)
    opt: OptimiserConfig = field(default_factory=OptimiserConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    traj_dt: float = 0.008  # fixed step of the returned joint trajectory (UR CB3: 125 Hz)
    max_verify: int = 24  # candidates tried through IK + Ruckig, best first
    budget_margin: float = 0.1  # share of the time budget the search leaves unplanned
    rollout_chunk: int = 1024  # rollouts per model call
