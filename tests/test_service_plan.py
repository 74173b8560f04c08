"""plan / explore through the service: the planner's request and result mapped onto the wire."""

from __future__ import annotations

import numpy as np
import pytest

from clients.client import BrdpnClient, ServiceError
from planner.ur10 import REST_Q
from service import wire
from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig

POS = np.array([[0.0, 0.0], [0.13, 0.02], [-0.15, 0.12], [0.1, 0.2]])
IDS = ("cup", "box", "can", "jar")


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory):
    port = free_port()
    cfg = ServiceConfig(
        state_dir=tmp_path_factory.mktemp("state"), model="untrained", listen=(endpoint(port),)
    )
    with (
        Service(cfg, load_backend("untrained")),
        BrdpnClient(connect=[endpoint(port)], timeout=120) as c,
    ):
        sid = c.create(wire.Scene(IDS, np.array([0.1, 0.12, 0.09, 0.1]), POS)).session.session_id
        c.observe(
            sid,
            wire.Frames(
                np.array([0.0, 0.05, 0.1]),
                np.repeat(POS[None], 3, 0),
                np.tile([[0.0, -0.3]], (3, 1)),
            ),
        )
        yield c, sid


def _q(**kw: object) -> wire.PlanQuery:
    base = {
        "q_start": tuple(float(x) for x in REST_Q),
        "mode": "task",
        "time_budget_s": None,
        "sample_budget": 16,
        "n_hypotheses": 4,
        "seed": 3,
        "goal": {"targets": [{"object": "cup", "position": [0.0, 0.1], "tolerance": 0.03}]},
    }
    base.update(kw)
    return wire.PlanQuery(**base)


def test_plan_returns_a_seeded_trajectory_and_prediction(session) -> None:
    c, sid = session
    r = c.plan(sid, _q())
    b = r.body
    assert r.status == "success", b["message"]
    assert b["mode"] == "task" and b["seed"] == 3 and b["object_ids"] == list(IDS)
    S = len(b["trajectory"]["t"])
    assert b["trajectory"]["q"].shape == (S, 6) and b["pusher_xyz"].shape == (S, 3)
    np.testing.assert_allclose(b["trajectory"]["q"][0], REST_Q)
    T1 = len(b["pred_t"])
    assert b["pred_mean"].shape == (T1, 4, 2)
    np.testing.assert_allclose(b["pred_mean"][0], POS, atol=1e-6)
    assert [p["name"] for p in b["phases"]] == ["approach", "contact", "retreat"]
    assert b["push"]["path_xy"].shape[1] == 2 and b["n_scored"] >= 1
    again = c.plan(sid, _q())
    assert again.body["push"]["params"] == b["push"]["params"]


def test_explore_needs_no_goal(session) -> None:
    c, sid = session
    r = c.explore(sid, _q(goal=None, mode="task"))
    assert r.status == "success", r.body["message"]
    assert r.body["mode"] == "explore" and r.body["info_gain"] > 0  # the belief is unsure
    with pytest.raises(ServiceError) as e:  # a bad goal is refused on explore too
        c.explore(sid, _q(goal={"keep_out": [{"lo": [0.1, 0.1], "hi": [0.0, 0.0]}]}))
    assert e.value.code in ("invalid_field", "out_of_range") and e.value.field.startswith(
        "goal.keep_out[0]"
    )


@pytest.mark.parametrize(
    ("q", "code", "field"),
    [
        (
            {"goal": {"targets": [{"object": "mug", "position": [0, 0]}]}},
            "invalid_field",
            "goal.targets[0].object",
        ),
        (
            {"goal": {"targets": [{"object": "cup", "position": [0, 0]}], "still": ["cup"]}},
            "invalid_field",
            "goal.still[0]",
        ),
        ({"q_start": [0.0, 1.0]}, "invalid_field", "q_start"),
        ({"q_start": [0.0, -1.57, 3.5, -1.57, 0.0, 0.0]}, "invalid_field", "q_start[2]"),
        (
            {"goal": {"groups": [{"objects": [], "region": {"lo": [0, 0], "hi": [0.1, 0.1]}}]}},
            "invalid_field",
            "goal.groups[0].objects",
        ),
        ({"speed": 3.0}, "out_of_range", "speed"),
        ({"goal": None}, "invalid_field", "goal"),  # mode task needs a goal
        ({"time_budget_s": 1e4}, "out_of_range", "time_budget_s"),
        ({"qd_start": (0.0,) * 5}, "invalid_field", "qd_start"),
        ({"qd_start": (0.0, 0.0, 9.0, 0.0, 0.0, 0.0)}, "invalid_field", "qd_start[2]"),
        ({"qdd_start": (0.0, 0.0, 0.0, 0.0, 0.0, 1e4)}, "out_of_range", "qdd_start[5]"),
    ],
)
def test_bad_plan_requests_name_the_field(session, q: dict, code: str, field: str) -> None:
    c, sid = session
    with pytest.raises(ServiceError) as e:
        c.plan(sid, _q(**q))
    assert (e.value.code, e.value.field) == (code, field)


def test_a_plan_from_a_moving_arm_starts_in_its_state(session) -> None:
    c, sid = session
    qd, qdd = (0.3, -0.2, 0.1, 0.0, 0.2, -0.4), (0.4, 0.0, -0.3, 0.0, 0.1, 0.0)
    r = c.plan(sid, _q(qd_start=qd, qdd_start=qdd))
    assert r.status == "success", r.body["message"]
    tr = r.trajectory  # the body's fields read as attributes
    assert tr is r.body["trajectory"] and r.mode == "task"
    with pytest.raises(AttributeError, match="no field 'trajectroy'"):
        r.trajectroy  # noqa: B018
    np.testing.assert_allclose(tr["q"][0], REST_Q)
    np.testing.assert_allclose(tr["qd"][0], qd, atol=1e-9)
    np.testing.assert_allclose(tr["qdd"][0], qdd, atol=1e-9)
    assert np.abs(tr["qd"][-1]).max() < 1e-9


def test_a_replan_is_warm_started_from_the_last_sequence(session) -> None:
    """What a controller does after executing a plan's first push: hand the rest of the
    sequence back as warm_start (the service keeps no optimiser state per session)."""
    c, sid = session
    first = c.plan(sid, _q(n_pushes=2))
    assert first.status == "success" and len(first.body["sequence"]) == 2
    rest = tuple(tuple(p["params"]) for p in first.body["sequence"][1:])
    again = c.plan(sid, _q(warm_start=rest, seed=4))
    assert again.status == "success", again.body["message"]
    with pytest.raises(ServiceError) as e:
        c.plan(sid, _q(warm_start=((0.0,) * 3,)))  # not a push of this planner
    assert (e.value.code, e.value.field) == ("invalid_field", "warm_start")


def test_plan_errors_name_objects_by_id(session) -> None:
    c, sid = session
    twice = [{"object": "cup", "position": [0, 0]}, {"object": "cup", "position": [0.1, 0]}]
    with pytest.raises(ServiceError) as e:
        c.plan(sid, _q(goal={"targets": twice}))
    assert e.value.field.startswith("goal.targets[1]") and "'cup'" in str(e.value)


def test_pushes_left_reaches_the_planner(session) -> None:
    c, sid = session
    r = c.plan(sid, _q(mode="auto", pushes_left=1))
    assert r.body["mode"] == "task"
    assert "1 push(es) left" in r.body["mode_reason"]
    with pytest.raises(ServiceError) as e:
        c.plan(sid, _q(mode="auto", pushes_left=0))
    assert (e.value.code, e.value.field) == ("out_of_range", "pushes_left")
