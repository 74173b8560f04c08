"""``brdpn-demo``, the README's first command: service process + robot cell, exit 0."""

from __future__ import annotations

from pathlib import Path

import pytest

from clients.demo import main


def test_demo_runs_end_to_end_and_saves_its_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rc = main(["--pushes", "2", "--objects", "3", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    lines = out.splitlines()
    assert lines[1].startswith("push  by")
    assert [ln.split()[0] for ln in lines[2:5]] == ["0", "1", "2"]
    assert (tmp_path / "demo_robot_cell.png").read_bytes()[:4] == b"\x89PNG"
    assert "brdpn-service ready" in (tmp_path / "demo-service.log").read_text()


def test_demo_refuses_bad_options_before_starting_anything(tmp_path: Path) -> None:
    for bad in (["--objects", "0"], ["--objects", "40"], ["--policy", "explore", "--no-arm"]):
        with pytest.raises(SystemExit) as e:
            main([*bad, "--out", str(tmp_path / "o")])
        assert e.value.code == 2
    assert not (tmp_path / "o" / "demo-service.log").exists()


def test_demo_with_a_model_that_does_not_load_fails_naming_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    assert main(["--model", "default-mixd", "--pushes", "1", "--out", str(tmp_path)]) == 2
    assert "cannot load 'default-mixd'" in (tmp_path / "demo-service.log").read_text()
    assert "service exited with 2" in caplog.text
    assert "cannot load 'default-mixd'" in caplog.text  # the reason, not only the log's path


def test_demo_with_the_fixed_model_pushes_a_fixed_joint_scene(tmp_path: Path) -> None:
    """A mixed scene's prismatic and revolute joints are beyond a fixed-joint model."""
    from clients.demo import _run
    from clients.robot_cell import CellConfig

    report = _run("default-fixed", tmp_path, CellConfig(n_objects=4, n_pushes=1, plot=None))
    assert report.variant == "fixed" and report.model.joint_classes == ("none", "fixed")
    assert report.rows[-1].accuracy == 1.0  # after one push: what a fixed scene allows
