"""``brdpn-client`` against a real service on loopback: JSON out, exit codes, PNG plot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service
from service.settings import ServiceConfig


@pytest.fixture(scope="module")
def port(tmp_path_factory: pytest.TempPathFactory):
    p = free_port()
    cfg = ServiceConfig(
        state_dir=tmp_path_factory.mktemp("state"), model="untrained", listen=(endpoint(p),)
    )
    with Service(cfg, load_backend("untrained")):
        yield p


def cli(port: int, *args: str, capsys: pytest.CaptureFixture) -> tuple[int, dict]:
    rc = main(["--connect", endpoint(port), "--timeout", "30", *args])
    return rc, json.loads(capsys.readouterr().out)


def test_cli_session_round_trip(port: int, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    scene = {
        "object_ids": ["box", "can"],
        "diameters": [0.1, 0.08],
        "positions": [[0.0, 0.0], [0.2, 0.1]],
        "pusher_diameter": 0.1,
        "priors": [{"a": "box", "b": "can", "forbidden": ["revolute"]}],
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    rc, out = cli(port, "health", capsys=capsys)
    assert rc == 0 and out["status"] == "degraded"
    rc, out = cli(port, "info", capsys=capsys)
    assert rc == 0 and out["limits"]["max_objects"] == 32
    rc, out = cli(port, "create", "--scene", str(tmp_path / "scene.json"), capsys=capsys)
    sid = out["session"]["session_id"]
    t = np.arange(8) * 0.05
    frames = {
        "t": t.tolist(),
        "positions": [scene["positions"]] * 8,
        "pusher": np.stack([-0.2 + t * 0.1, 0 * t], 1).tolist(),
    }
    (tmp_path / "frames.json").write_text(json.dumps(frames))
    rc, out = cli(port, "observe", sid, "--frames", str(tmp_path / "frames.json"), capsys=capsys)
    assert rc == 0 and out["n_frames"] == 8 and out["pairs"][0]["probabilities"][3] == 0.0
    later = {**frames, "t": (t + 1.0).tolist()}  # a second push after a 1 s unfilmed gap
    (tmp_path / "later.json").write_text(json.dumps(later))
    rc, out = cli(port, "observe", sid, "--frames", str(tmp_path / "later.json"), "--new-push",
                  capsys=capsys)  # fmt: skip
    assert rc == 0 and out["n_frames"] == 16  # the grid restarted: nothing bridges the gap
    rc, out = cli(port, "belief", sid, capsys=capsys)
    assert len(out["probabilities"]) == 2 and out["pairs"][0]["a"] == "box"
    full = out
    rc, out = cli(port, "belief", sid, "--summary", capsys=capsys)
    assert rc == 0 and "probabilities" not in out and out["n_frames"] == 16
    (pair,) = out["pairs"]
    assert pair["most_likely"] == full["pairs"][0]["most_likely"]
    assert pair["p"] == max(full["pairs"][0]["probabilities"])
    png = tmp_path / "pred.png"
    rc, out = cli(
        port,
        "predict",
        sid,
        "--straight=-0.2,0,0.1,0,0.1",
        "--straight=-0.2,0,-0.1,0.05,0.2",
        "--plot",
        str(png),
        "--summary",
        capsys=capsys,
    )
    assert rc == 0 and len(out["final_mean"]) == 2 and np.shape(out["final_mean"][0]) == (2, 2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, out = cli(port, "plan", sid, "--mode", "explore", "--sample-budget", "8", capsys=capsys)
    assert rc == 0 and out["mode"] == "explore" and out["n_scored"] >= 1
    assert out["status"] == "success" and len(out["push"]["path_xy"][0]) == 2
    goal = tmp_path / "goal.json"
    goal.write_text(json.dumps({"targets": [{"object": "box", "position": [0.0, 0.1]}]}))
    rc, out = cli(port, "plan", sid, "--mode", "auto", "--sample-budget", "8",
                  "--pushes-left", "1", "--goal", str(goal), capsys=capsys)  # fmt: skip
    assert rc == 0 and out["mode"] == "task" and "1 push(es) left" in out["mode_reason"]
    # the explore command, and no budget flag at all: the protocol's 2 s default
    rc, out = cli(port, "explore", sid, "--n-hypotheses", "4", "--n-alternatives", "1",
                  "--full", capsys=capsys)  # fmt: skip
    assert rc == 0 and out["mode"] == "explore" and out["status"] == "success"
    assert out["goal_probability"] is None  # NaN (no goal) printed as null: strict JSON
    assert len(out["hypothesis_weights"]) <= 4 and len(out["alternatives"]) <= 2  # plan + 1
    rc, out = cli(port, "plan", sid, "--goal", str(goal), "--speed", "0.1", "--full",
                  capsys=capsys)  # fmt: skip
    assert rc == 0 and out["status"] == "success" and out["push"]["speed"] == 0.1
    # joint vectors as copied from a robot: the first number negative, no "=" needed
    rest = "-1.7912,-1.3819,1.8855,-2.0745,-1.570796,0"
    rc, out = cli(port, "plan", sid, "--goal", str(goal), "--sample-budget", "8", "--full",
                  "--q-start", rest, "--qd-start", "-0.2,0,0,0,0,-0.3", capsys=capsys)  # fmt: skip
    assert rc == 0 and out["status"] == "success", out
    np.testing.assert_allclose(out["trajectory"]["q"][0], [float(x) for x in rest.split(",")])
    np.testing.assert_allclose(out["trajectory"]["qd"][0], [-0.2, 0, 0, 0, 0, -0.3], atol=1e-9)
    rc, out = cli(port, "plan", sid, "--goal", str(goal), "--sample-budget", "8", capsys=capsys)
    assert rc == 0 and set(out["pred_final"]) == {"box", "can"}  # where the objects end up
    # a plan that finds no push is printed and exits 1, as "nothing found"
    wall = tmp_path / "wall.json"
    wall.write_text(json.dumps({"targets": [{"object": "box", "position": [0.0, 0.1]}],
                                "keep_out": [{"lo": [-0.6, -0.6], "hi": [0.6, 0.6]}]}))  # fmt: skip
    rc, out = cli(port, "plan", sid, "--goal", str(wall), "--sample-budget", "8", capsys=capsys)
    assert rc == 1 and out["status"] == "no_reachable_candidate", out
    rc, out = cli(port, "list", capsys=capsys)
    assert [s["session_id"] for s in out["sessions"]] == [sid]
    rc, out = cli(port, "close", sid, capsys=capsys)
    assert out["closed"] is True
    rc, out = cli(port, "belief", sid, capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "not_found"


def test_cli_reports_service_errors(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    (tmp_path / "bad.json").write_text(
        json.dumps({"object_ids": ["a"], "diameters": [5.0], "positions": [[0, 0]]})
    )
    rc, out = cli(port, "create", "--scene", str(tmp_path / "bad.json"), capsys=capsys)
    assert rc == 2 and out["error"] == {
        "code": "out_of_range",
        "field": "scene.diameters[0]",
        "message": out["error"]["message"],
    }


def test_cli_reports_its_own_bad_input_apart_from_the_service(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A missing or malformed scene file is this side's error (bad_input, exit 2), not a
    service that is down (unavailable, exit 3)."""
    rc, out = cli(port, "create", "--scene", str(tmp_path / "missing.json"), capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "bad_input"
    assert "missing.json" in out["error"]["message"]
    (tmp_path / "broken.json").write_text("{not json")
    rc, out = cli(port, "create", "--scene", str(tmp_path / "broken.json"), capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "bad_input"


def test_cli_health_exit_code_when_nothing_answers(capsys: pytest.CaptureFixture) -> None:
    rc = main(["--connect", endpoint(free_port()), "--timeout", "1", "health"])
    assert rc == 3 and json.loads(capsys.readouterr().out)["error"]["code"] == "unavailable"


def test_console_script_module_runs() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "clients.cli", "--help"],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert res.returncode == 0 and "predict" in res.stdout


@pytest.mark.parametrize(
    ("file_text", "field", "words"),
    [
        ("[1, 2]", "--scene", "expected a JSON object"),
        ('{"object_ids": "ab", "diameters": [0.1, 0.1], "positions": [[0, 0], [0.2, 0]]}',
         "--scene", "object_ids: expected a list of strings"),
        ('{"object_ids": ["a"], "diameters": [0.1], "positions": [[0, 0]], "pusher_diam": 0.05}',
         "--scene", "unknown fields ['pusher_diam']"),
        ('{"object_ids": ["a", "b"], "diameters": [0.1, 0.1], "positions": [[0, 0], [0.2, 0]], '
         '"priors": [{"a": "a", "b": "b", "forbidden": "fixed"}]}',
         "--scene", "priors[0].forbidden: expected a list of strings"),
        ('{"object_ids": ["a"], "diameters": [0.1], "positions": [[0, 0], [1]]}',
         "--scene", "positions: expected nested lists of numbers"),
        ('{"object_ids": ["a"], "diameters": [0.1], "positions": [[0, 0]], '
         '"pusher_diameter": null}', "--scene", "pusher_diameter: expected a number"),
    ],
)  # fmt: skip
def test_cli_refuses_malformed_files_naming_the_option(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture, file_text: str, field: str,
    words: str,
) -> None:  # fmt: skip
    """Each used to be a traceback, a raw Python error, or silently changed input."""
    (tmp_path / "f.json").write_text(file_text)
    rc, out = cli(port, "create", "--scene", str(tmp_path / "f.json"), capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "bad_input", out
    assert out["error"]["field"] == field and words in out["error"]["message"], out


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--prefix", "", "info"], "--prefix"),
        (["--prefix", "brdpn/*", "info"], "--prefix"),
        (["--instance", "a#b", "info"], "--instance"),
        (["belief", "not-a-session"], "session_id"),
        (["belief", "$*"], "session_id"),
        (["belief", "0" * 32 + "\n"], "session_id"),  # a pasted id with its newline
        (["predict", "0" * 32, "--straight", "0,0,0.1"], "--straight"),
        (["predict", "0" * 32], "--straight"),
        (["plan", "0" * 32, "--q-start", "a,b"], "--q-start"),
        (["plan", "0" * 32, "--qd-start", "0,x"], "--qd-start"),
        (["explore", "0" * 32, "--qdd-start", "0;1"], "--qdd-start"),
        (["plan", "0" * 32, "--speed", "fast"], "--speed"),  # argparse's own, as JSON
        (["plan", "0" * 32, "--mode", "dance"], "--mode"),
        (["plan"], "session_id"),
        (["plan", "0" * 32, "--nosuch", "1"], "--nosuch"),
        (["--zenoh-config", "/nonexistent.json5", "info"], "--zenoh-config"),
    ],
)
def test_cli_refuses_malformed_options_before_asking(
    port: int, capsys: pytest.CaptureFixture, args: list[str], field: str
) -> None:
    rc, out = cli(port, *args, capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "bad_input" and out["error"]["field"] == field
    rc = main(["--connect", "127.0.0.1:7447", "info"])  # no tcp/
    out = json.loads(capsys.readouterr().out)
    assert rc == 2 and out["error"]["field"] == "--connect"


def test_cli_trailing_slash_prefix_and_frames_files_new_push(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    scene = {"object_ids": ["a"], "diameters": [0.1], "positions": [[0.0, 0.0]]}
    (tmp_path / "s.json").write_text(json.dumps(scene))
    rc, out = cli(port, "--prefix", "brdpn/v1/", "create", "--scene", str(tmp_path / "s.json"),
                  capsys=capsys)  # fmt: skip
    assert rc == 0, out
    sid = out["session"]["session_id"]
    frames = {"t": [0.0, 0.05], "positions": [[[0.0, 0.0]], [[0.0, 0.0]]],
              "pusher": [[-0.3, 0.0], [-0.29, 0.0]], "new_push": "yes"}  # fmt: skip
    (tmp_path / "f.json").write_text(json.dumps(frames))
    rc, out = cli(port, "observe", sid, "--frames", str(tmp_path / "f.json"), capsys=capsys)
    assert rc == 2 and "new_push: expected true or false" in out["error"]["message"]
    frames["new_push"] = True
    (tmp_path / "f.json").write_text(json.dumps(frames))
    rc, out = cli(port, "observe", sid, "--frames", str(tmp_path / "f.json"), capsys=capsys)
    assert rc == 0 and out["n_frames"] == 2


def test_cli_plot_reports_the_file_it_wrote(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    scene = {"object_ids": ["a"], "diameters": [0.1], "positions": [[0.0, 0.0]]}
    (tmp_path / "s.json").write_text(json.dumps(scene))
    _, out = cli(port, "create", "--scene", str(tmp_path / "s.json"), capsys=capsys)
    sid = out["session"]["session_id"]
    rc, out = cli(port, "predict", sid, "--straight=-0.2,0,0.1,0,0.2", "--summary",
                  "--plot", str(tmp_path / "noext"), capsys=capsys)  # fmt: skip
    assert rc == 0 and out["plot"] == str(tmp_path / "noext.png")
    assert (tmp_path / "noext.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_plot_outlines_come_from_the_scene_file(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """``--scene`` gives the plot its outlines; a file of another scene, or ``--scene``
    without ``--plot``, is refused as this side's input (exit 2), and nothing is written."""
    scene = {"object_ids": ["a", "b"], "diameters": [0.1, 0.06], "positions": [[0, 0], [0.2, 0]]}
    (tmp_path / "s.json").write_text(json.dumps(scene))
    _, out = cli(port, "create", "--scene", str(tmp_path / "s.json"), capsys=capsys)
    sid = out["session"]["session_id"]
    push = "--straight=-0.2,0,0.1,0,0.2"
    rc, out = cli(port, "predict", sid, push, "--summary", "--plot", str(tmp_path / "p.png"),
                  "--scene", str(tmp_path / "s.json"), capsys=capsys)  # fmt: skip
    assert rc == 0 and (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    other = {**scene, "object_ids": ["a", "c"]}
    (tmp_path / "o.json").write_text(json.dumps(other))
    rc, out = cli(port, "predict", sid, push, "--plot", str(tmp_path / "q.png"),
                  "--scene", str(tmp_path / "o.json"), capsys=capsys)  # fmt: skip
    assert rc == 2 and out["error"]["field"] == "--scene" and "'c'" in out["error"]["message"]
    assert not (tmp_path / "q.png").exists()
    rc, out = cli(port, "predict", sid, push, "--scene", str(tmp_path / "s.json"), capsys=capsys)
    assert rc == 2 and out["error"]["code"] == "bad_input" and "--plot" in out["error"]["message"]


def test_plot_draws_an_outline_per_object_and_pusher_at_both_ends() -> None:
    import matplotlib.pyplot as plt

    from clients.plotting import _draw_prediction
    from service import wire

    T = 5
    mean = np.zeros((T, 2, 2))
    mean[:, 1, 0] = np.linspace(0.2, 0.3, T)
    c = wire.CandidatePrediction(
        np.stack([np.linspace(-0.2, 0.1, T + 1), np.zeros(T + 1)], 1), mean, 0 * mean, mean
    )
    fig, ax = plt.subplots()
    _draw_prediction(ax, c, ("a", "b"), np.array([0.1, 0.06]), pusher_diameter=0.08)
    circles = [(p.center, p.radius) for p in ax.patches]
    plt.close(fig)
    assert len(circles) == 6
    assert ((0.3, 0.0), 0.03) in [(tuple(np.round(xy, 6)), round(r, 6)) for xy, r in circles]
    assert ((0.1, 0.0), 0.04) in [(tuple(np.round(xy, 6)), round(r, 6)) for xy, r in circles]


def test_cli_instances_exits_1_when_none_is_found(port: int, capsys: pytest.CaptureFixture) -> None:
    rc, out = cli(port, "instances", capsys=capsys)
    assert rc == 0 and len(out["instances"]) >= 1
    rc = main(["--connect", endpoint(free_port()), "--timeout", "0.5", "instances"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and out == {"instances": []}


def test_session_commands_with_no_service_running_say_unavailable(
    capsys: pytest.CaptureFixture,
) -> None:
    """Zero replies and no live instance: nothing is running (exit 3), not a lost session."""
    rc = main(["--connect", endpoint(free_port()), "--timeout", "0.5", "belief", "0" * 32])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and out["error"]["code"] == "unavailable", out


def test_cli_help_explains_the_commands_and_file_formats() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "clients.cli", "create", "--help"],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0 and "pusher_diameter" in res.stdout and "table frame" in res.stdout
    top = subprocess.run(
        [sys.executable, "-m", "clients.cli", "--help"],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert "per pair: joint-type probabilities" in top.stdout and "bad_input" in top.stdout


def test_instance_of_reads_the_state_directorys_instance(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rc, out = cli(port, "--instance-of", str(tmp_path / "none"), "health", capsys=capsys)
    assert rc == 2 and out["error"]["field"] == "--instance-of"
    (tmp_path / "INSTANCE").write_text("not an id!\n")
    rc, out = cli(port, "--instance-of", str(tmp_path), "health", capsys=capsys)
    assert rc == 2 and "holds no instance id" in out["error"]["message"]


def test_list_can_address_one_instance(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rc, info = cli(port, "info", capsys=capsys)
    iid = info["instance_id"]
    rc, everyone = cli(port, "list", capsys=capsys)
    rc1, mine = cli(port, "--instance", iid, "list", capsys=capsys)
    assert rc == rc1 == 0
    ids = {s["session_id"] for s in everyone["sessions"]}  # (idle_s moves between calls)
    assert {s["session_id"] for s in mine["sessions"]} == ids
    rc, out = cli(port, "--instance", "0" * 16, "list", capsys=capsys)
    assert rc != 0 and "error" in out  # nobody answers for that instance


def test_negative_number_lists_are_attached_to_their_option_only() -> None:
    from clients.cli import _attach_negative_lists

    argv = ["plan", "-", "--q-start", "-1.79,-1.38", "--qd-start", "-inf,0", "--goal", "-",
            "--straight", "-0.2,0,0.1,0,0.2", "--", "--qdd-start", "-1"]  # fmt: skip
    assert _attach_negative_lists(argv) == [
        "plan", "-", "--q-start=-1.79,-1.38", "--qd-start=-inf,0", "--goal", "-",
        "--straight=-0.2,0,0.1,0,0.2", "--", "--qdd-start", "-1",
    ]  # fmt: skip
