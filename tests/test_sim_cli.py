"""`brdpn-sim` end to end: generate (tiny), info, show (PNG and GIF)."""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from sim import dataset as ds
from sim.cli import main


def test_generate_info_show(tmp_path: Path, capsys) -> None:
    out = tmp_path / "dense"
    args = ["generate", "--family", "dense", "--joints", "mixed", "--grid", "2x3",
            "--scenes", "1", "--seed", "3", "--frames", "10", "--trajectories", "2",
            "--out", str(out), "--workers", "1", "--quiet"]  # fmt: skip
    assert main(args) == 0
    data = ds.load(out)
    assert len(data) == 2 and data[0].pos.shape == (10, 6, 2) and data[0].grid == "2x3"
    assert main(["info", str(out)]) == 0
    assert main(args) == 0  # rerun: already complete, nothing duplicated
    assert len(ds.load(out)) == 2
    show = tmp_path / "show"
    assert main(["show", str(out), "--scene", "0", "--out", str(show), "--stride", "5"]) == 0
    png = Image.open(show / "scene_000000.png")
    assert png.size[0] > 400
    gif = Image.open(show / "scene_000000_traj0.gif")
    assert getattr(gif, "n_frames", 1) == 2
    capsys.readouterr()
    assert main(["show", str(out), "--scene", "5", "--out", str(show)]) == 2
    assert "no scene 5" in capsys.readouterr().err
    assert main(["info", str(tmp_path)]) == 2  # not a data set: clear error, exit 2


def test_bad_generate_arguments_are_refused_before_anything_is_written(
    tmp_path: Path, capsys
) -> None:
    """Values the simulator would fail on at the first scene are refused up front, and a
    run that wrote no scene does not lock its folder to its config."""
    out = tmp_path / "set"
    base = ["generate", "--scenes", "1", "--seed", "0", "--frames", "10", "--trajectories", "1",
            "--out", str(out), "--workers", "1", "--quiet"]  # fmt: skip
    for bad in (["--speed", "0"], ["--seed", "-1"], ["--solver-iterations", "0"],
                ["--objects", "4", "--joints-per-scene", "9"]):  # fmt: skip
        assert main([*base, *bad]) == 2, bad
        assert not (out / ds.MANIFEST).exists(), bad
    capsys.readouterr()
    assert main([*base, "--objects", "40"]) != 0  # fails at its first scene: no room
    assert main([*base, "--objects", "3"]) == 0  # the corrected command is not refused
    assert len(ds.load(out)) == 1


def test_bad_arguments_exit_2_with_one_line(tmp_path: Path, capsys) -> None:
    """Out-of-range values and a path that is not a folder: exit 2 and one line on stderr,
    no traceback, nothing written."""
    out = tmp_path / "set"
    base = ["generate", "--family", "dense", "--grid", "2x3", "--scenes", "1", "--seed", "0",
            "--frames", "5", "--trajectories", "1", "--out", str(out), "--workers", "1",
            "--quiet"]  # fmt: skip
    for bad, field in ((["--joints-per-scene", "-7"], "joints_per_scene"),
                       (["--joints-per-scene", "6"], "joints_per_scene"),
                       (["--workers", "-3"], "workers"), (["--workers", "0"], "workers"),
                       (["--seed", str(2**64)], "seed")):  # fmt: skip
        capsys.readouterr()
        assert main([*base, *bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith(f"brdpn-sim: error: {field}") and err.count("\n") == 1, err
        assert not out.exists(), bad
    assert main([*base[:-1], "--workers", "0"]) == 2  # no progress bar for a refused run
    assert capsys.readouterr().err.count("\n") == 1
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main([*base[:-5], "--out", str(afile), "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not a directory" in err and err.count("\n") == 1
    assert main([*base[:-5], "--out", str(afile / "sub"), "--workers", "1", "--quiet"]) == 2
    assert capsys.readouterr().err.count("\n") == 1  # the OSError of mkdir, in one line
    assert main(base) == 0
    show = ["show", str(out), "--scene", "0", "--out", str(tmp_path / "show")]
    for traj in ("5", "1", "-1"):
        assert main([*show, "--trajectory", traj]) == 2
        assert "trajectory: scene 0 has trajectories 0 to 0" in capsys.readouterr().err
    assert main([*show, "--stride", "0"]) == 2
    assert "stride" in capsys.readouterr().err
    assert not (tmp_path / "show").exists()
