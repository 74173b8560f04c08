"""The simulated robot cell against a real service: frames streamed by put, table, plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.client import BrdpnClient
from clients.robot_cell import CellConfig, format_table, run_cell
from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig


def test_cell_streams_every_frame_and_reports_each_push(tmp_path: Path) -> None:
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp_path / "state", model="untrained", listen=(endpoint(port),))
    with (
        Service(cfg, load_backend("untrained")) as svc,
        BrdpnClient(connect=[endpoint(port)], timeout=60) as c,
    ):
        report = run_cell(
            c,
            CellConfig(
                n_objects=4,
                n_pushes=2,
                arm=True,
                seed=1,
                plot=tmp_path / "cell.png",
                close_session=False,
            ),
        )
        sess = svc.sessions[report.session_id]
        n_sent = sum(r.frames for r in report.rows)
        assert sess.snapshot.frames_received == n_sent and sess.put_errors == 0
        # 20 Hz recordings land one to one on the model's frame grid
        assert sess.snapshot.n_frames == n_sent
        # each push's first put said new_push: the model closed one segment per push
        assert sess.snapshot.model_state.n_segments == 2
    assert [r.push for r in report.rows] == [0, 1, 2]
    assert [r.chosen_by for r in report.rows] == ["", "random", "random"]
    for r in report.rows[1:]:
        assert r.frames > 10 and r.moved >= 1
        assert np.isfinite([r.pred_final_err, r.pred_mean_err, r.static_final_err]).all()
        assert 0 <= r.accuracy <= 1 and 0 <= r.p_true <= 1 and 0 <= r.entropy_bits <= 2
    table = format_table(report)
    assert "UNTRAINED" in table and len(table.splitlines()) == 2 + 3
    assert report.plot is not None and report.plot.read_bytes()[:4] == b"\x89PNG"


def test_cell_can_let_the_service_choose_informative_pushes(tmp_path: Path) -> None:
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp_path / "state", model="untrained", listen=(endpoint(port),))
    with (
        Service(cfg, load_backend("untrained")) as svc,
        BrdpnClient(connect=[endpoint(port)], timeout=120) as c,
    ):
        report = run_cell(
            c,
            CellConfig(
                n_objects=3,
                n_pushes=1,
                policy="explore",
                plan_samples=8,
                seed=2,
                close_session=False,
            ),
        )
        assert svc.sessions[report.session_id].snapshot.frames_received == report.rows[1].frames
    assert report.rows[1].chosen_by == "explore" and report.rows[1].frames > 5


def test_cell_pushes_an_object_to_a_goal_with_the_services_plans(tmp_path: Path) -> None:
    """The task policy: the service plans (auto mode) and the arm runs each plan's
    trajectory, re-planned after every push, until the goal is met or pushes run out."""
    port = free_port()
    cfg = ServiceConfig(state_dir=tmp_path / "state", model="untrained", listen=(endpoint(port),))
    with (
        Service(cfg, load_backend("untrained")),
        BrdpnClient(connect=[endpoint(port)], timeout=120) as c,
    ):
        report = run_cell(
            c, CellConfig(n_objects=3, n_pushes=2, policy="task", plan_samples=8, seed=3)
        )
        assert c.list_sessions() == []  # the run closed its session
    assert report.goal is not None and len(report.rows) >= 2
    for r in report.rows[1:]:
        assert r.chosen_by in ("task", "explore") and r.frames > 5
        assert np.isfinite(r.goal_dist)
    tol = report.goal["targets"][0]["tolerance"]
    assert report.goal_met == (report.rows[-1].goal_dist <= tol)
    table = format_table(report)
    assert "goal_cm" in table.splitlines()[1] and table.splitlines()[-1].startswith("goal: o")


def test_cell_options_out_of_range_are_refused_naming_them() -> None:
    for kw, field in (
        ({"n_objects": 0}, "objects"), ({"n_objects": 40}, "objects"), ({"n_pushes": 0}, "pushes"),
        ({"push_length": -0.1}, "length"), ({"speed": 0.0}, "speed"),
        ({"policy": "explore", "arm": False}, "no-arm"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=field):
            CellConfig(**kw)
