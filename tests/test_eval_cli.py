"""``brdpn-eval`` end to end on tiny data sets made here with the real simulator, with
untrained models (and the released weights when they are present)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from brdpn import eval as ev
from brdpn import eval_cli
from sim.generate import GenConfig, generate

RELEASE = Path("/work/shared/reference/brdpn-original")


@pytest.fixture(scope="module")
def test_sets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("test_sets")
    cfgs = {
        "sparse-fixed-4": GenConfig("sparse", "fixed", objects=4, scenes=1, seed=1,
                                    trajectories=2, frames=40),
        "dense-mixed-2x3": GenConfig("dense", "mixed", grid="2x3", scenes=1, seed=1,
                                     trajectories=1, frames=20),
        "shifted-fixed": GenConfig("shifted", "fixed", scenes=1, seed=1),
    }  # fmt: skip
    for name, cfg in cfgs.items():
        generate(cfg, root / name, workers=1)
    (root / "not-a-set").mkdir()  # ignored by name
    return root


def _run(test_sets: Path, out: Path, *extra: str) -> int:
    return eval_cli.main([
        "--models", "untrained-fixed,untrained-mixed", "--data", str(test_sets),
        "--out", str(out / "RESULTS.md"), "--figures", str(out / "figures"), "--seed", "0",
        "--quick", "--gifs", "1", "--json", str(out / "summary.json"), *extra,
    ])  # fmt: skip


def _table_rows(md: str, header_start: str) -> list[list[str]]:
    lines = md.splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[k + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_report_structure_and_finite_numbers(test_sets: Path, tmp_path: Path) -> None:
    assert _run(test_sets, tmp_path, "--query-trajectories", "1,dense=2") == 0
    md = (tmp_path / "RESULTS.md").read_text()
    counts = {r[0]: r[1:] for r in _table_rows(md, "| set | trajectories in set")}
    assert counts == {"sparse-fixed-4": ["2", "2", "1"], "dense-mixed-2x3": ["1", "1", "1"],
                      "shifted-fixed": ["1", "1", "1"]}  # fmt: skip
    sections = (
        "## Targets",
        "## Physics predictor with true joints",
        "## Belief accuracy",
        "## Relation choices at query frames, sparse",
        "## Relation choices at query frames, dense",
        "## Sim-to-real stand-in",
        "## Predicted against true trajectories",
    )
    for section in sections:
        assert section in md, section
    assert "No target could be checked" in md  # untrained models are not held to targets
    assert "| PropNet_obs (true joints of moved pairs) |" in md  # the perfect-belief reference
    assert "brdpn-eval --models untrained-fixed,untrained-mixed" in md
    # physics table: one row per (matching model, set), finite errors, RMSE >= mean
    rows = _table_rows(md, "| set | model | mean [cm]")
    assert {(r[0], r[1]) for r in rows} == {
        ("sparse-fixed-4", "untrained-fixed"),
        ("dense-mixed-2x3", "untrained-mixed"),
        ("shifted-fixed", "untrained-fixed"),
    }
    for r in rows:
        mean, rmse = float(r[2]), float(r[3])
        assert math.isfinite(mean) and mean > 0 and rmse >= mean
    assert rows[[r[0] for r in rows].index("dense-mixed-2x3")][6] == "3.8"  # paper column
    # belief table: accuracies in [0, 1]
    for r in _table_rows(md, "| set | model | at first contact"):
        assert 0.0 <= float(r[4]) <= 1.0 and 0.0 <= float(r[6]) <= 1.0  # last frame, ECE
        rigid, ambiguous = re.fullmatch(r"([0-9.]+) \((\d+)\)", r[5]).groups()
        assert 0.0 <= float(rigid) <= 1.0 and 0 <= int(ambiguous) <= int(r[7])
    # every figure the report links exists, and they stay small
    for link in re.findall(r"\(figures/([^)]+)\)", md):
        assert (tmp_path / "figures" / link).is_file(), link
    figs = list((tmp_path / "figures").iterdir())
    assert any(f.suffix == ".gif" for f in figs) and any(f.suffix == ".png" for f in figs)
    assert sum(f.stat().st_size for f in figs) < 600_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"untrained-fixed/sparse-fixed-4", "untrained-mixed/dense-mixed-2x3",
                            "untrained-fixed/shifted-fixed"}  # fmt: skip
    for v in summary.values():
        assert all(np.isfinite(x) for x in v["queries"].values()) and v["queries"]
        assert np.isfinite(v["physics_gt_mean_cm"]) and 0 <= v["belief_final"] <= 1


def test_worst_ratio_takes_sparse_cells_from_t_50_only() -> None:
    from types import SimpleNamespace as Ns

    def cell(mean: float) -> ev.ErrorStats:
        return ev.ErrorStats(mean, mean, 1.0, 1)

    r = Ns(queries={(0, "propnet_gt"): cell(1.0), (0, "propnet_obs"): cell(9.0),
                    (50, "propnet_gt"): cell(2.0), (50, "propnet_obs"): cell(2.4),
                    (100, "propnet_gt"): cell(1.0), (100, "propnet_obs"): cell(1.1)})  # fmt: skip
    dense = Ns(queries={(50, "propnet_gt"): cell(1.0), (50, "propnet_obs"): cell(5.0)})
    mine = {"sparse-mixed-6": r, "dense-mixed-2x3": dense}
    ratio, where = eval_cli._worst_ratio(mine, "mixed", "propnet_obs")  # type: ignore[arg-type]
    assert ratio == pytest.approx(1.2) and where == "sparse-mixed-6, t=50"
    assert eval_cli._worst_ratio(mine, "fixed", "propnet_obs") is None


def test_seeded_runs_agree_and_parallel_equals_serial(test_sets: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    (a / "figures").mkdir(parents=True)
    (a / "figures" / "traj_old-model_x.gif").write_bytes(b"GIF89a")  # an earlier run's GIF
    assert _run(test_sets, a, "--sets", "sparse-fixed-4,shifted-fixed", "--gifs", "0") == 0
    assert _run(test_sets, b, "--sets", "sparse-fixed-4,shifted-fixed", "--gifs", "0",
                "--workers", "2") == 0  # fmt: skip
    assert not (a / "figures" / "traj_old-model_x.gif").exists()
    sa = json.loads((a / "summary.json").read_text())
    sb = json.loads((b / "summary.json").read_text())
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k]["physics_gt_mean_cm"] == pytest.approx(sb[k]["physics_gt_mean_cm"])
        assert sa[k]["queries"] == pytest.approx(sb[k]["queries"])


@pytest.mark.skipif(not (RELEASE / "PN_fixed.hdf5").exists(), reason="released weights absent")
def test_released_weights_beat_an_untrained_net(test_sets: Path, tmp_path: Path) -> None:
    rc = eval_cli.main([
        "--models", "release-fixed,untrained-fixed", "--release-dir", str(RELEASE),
        "--data", str(test_sets), "--sets", "sparse-fixed-4", "--out", str(tmp_path / "R.md"),
        "--figures", str(tmp_path / "f"), "--quick", "--gifs", "0",
        "--json", str(tmp_path / "s.json"),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    rel, unt = s["release-fixed/sparse-fixed-4"], s["untrained-fixed/sparse-fixed-4"]
    assert rel["physics_gt_mean_cm"] < unt["physics_gt_mean_cm"]


def test_bad_input_is_refused_and_nothing_is_written(test_sets: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert _run(test_sets, out, "--sets", "sparse-fixed-99") == 2
    assert not (out / "RESULTS.md").exists()
    assert _run(tmp_path / "nowhere", out) == 2
    rc = eval_cli.main(["--models", "release-fixed", "--data", str(test_sets),
                        "--out", str(out / "RESULTS.md")])  # fmt: skip
    assert rc == 2  # a release model without --release-dir
    rc = eval_cli.main(["--models", "no/such/model", "--data", str(test_sets),
                        "--out", str(out / "RESULTS.md")])  # fmt: skip
    assert rc == 2
    assert not out.exists() or not (out / "RESULTS.md").exists()


def test_variants_choose_the_baselines_compared(test_sets: Path, tmp_path: Path) -> None:
    """--variants (ids or labels) restricts the relation comparison to those baselines;
    an unknown one is refused before anything runs."""
    assert _run(test_sets, tmp_path, "--sets", "sparse-fixed-4,shifted-fixed", "--gifs", "0",
                "--variants", "PropNet_gt,propnet_n") == 0  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    for cell in summary.values():
        assert {k.split("/")[1] for k in cell["queries"]} == {"propnet_gt", "propnet_n"}
    md = (tmp_path / "RESULTS.md").read_text()
    assert "| PropNet_n |" in md and "| BRDPN |" not in md
    out = tmp_path / "bad"
    assert _run(test_sets, out, "--variants", "propnet_x") == 2
    assert not (out / "RESULTS.md").exists()


def test_set_names_and_subsampling() -> None:
    assert eval_cli.parse_set_name("sparse-mixed-12") == ("sparse", "mixed", "12")
    assert eval_cli.parse_set_name("dense-fixed-2x4") == ("dense", "fixed", "2x4")
    assert eval_cli.parse_set_name("shifted-fixed") == ("shifted", "fixed", "")
    assert eval_cli.parse_set_name("train") is None
    a = eval_cli.subsample(100, 8, 0, "sparse-fixed-9")
    assert len(a) == 8 and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(a, eval_cli.subsample(100, 8, 0, "sparse-fixed-9"))
    assert not np.array_equal(a, eval_cli.subsample(100, 8, 1, "sparse-fixed-9"))
    np.testing.assert_array_equal(eval_cli.subsample(5, 8, 0, "x"), np.arange(5))
    assert eval_cli.parse_limits("8") == (8, ())
    assert eval_cli.parse_limits("8, dense=16,shifted=24") == (8, (("dense", 16), ("shifted", 24)))
    for bad in ("dense=4", "x", "8,dense=y"):
        with pytest.raises(ValueError, match="max_trajectories"):
            eval_cli.parse_limits(bad)
    cfg = eval_cli.EvalConfig(("m",), Path("d"), Path("o"), Path("f"), max_trajectories=8,
                              family_max=(("dense", 16),))  # fmt: skip
    assert cfg.limit("dense") == 16 and cfg.limit("sparse") == 8
    with pytest.raises(ValueError, match="max_trajectories"):
        eval_cli.EvalConfig(("m",), Path("d"), Path("o"), Path("f"), family_max=(("nope", 1),))
    for bad in ({"gifs": -1}, {"belief_stride": 0}, {"workers": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            eval_cli.EvalConfig(("m",), Path("d"), Path("o"), Path("f"), **bad)


PLANNER_BLOCK = (
    "<!-- planner-eval:begin -->\n## Planner evaluation\n\n| goal | success |\n|---|---|\n"
    "| push a to x | 7/8 |\n\n![p](figures/planner-success.png)\n<!-- planner-eval:end -->"
)


def test_regenerating_keeps_the_planner_block_and_reports_rescoring(
    test_sets: Path, tmp_path: Path
) -> None:
    from brdpn.data import TrajectorySet
    from brdpn.toy import toy_set
    from brdpn.train import TrainConfig, train

    toy = TrajectorySet.from_trajectories(toy_set(4, T=30, seed=0))
    tc = TrainConfig(net="physics", joints="fixed", max_steps=2, eval_every=2, batch_size=4,
                     val_horizon=10, val_max_traj=2)  # fmt: skip
    train(tc, toy, toy, tmp_path / "tiny", progress=False)
    out = tmp_path / "RESULTS.md"
    out.write_text("# old report\n\nstale numbers\n\n" + PLANNER_BLOCK + "\n\ntrailing junk\n")

    def regenerate(ablation: str) -> int:
        args = ("--sets", "sparse-fixed-4", "--gifs", "0", "--physics-ablation", ablation)
        return _run(test_sets, tmp_path, *args)

    stem = tmp_path / "tiny" / "best"

    for _ in range(2):  # twice: the block is kept once, verbatim, at the end
        assert regenerate(f"tiny=runs {stem}") == 2
        assert regenerate(f"tiny net={stem}") == 0
        md = out.read_text()
        assert md.count(PLANNER_BLOCK) == 1 and md.rstrip().endswith(PLANNER_BLOCK)
        assert "stale numbers" not in md and "trailing junk" not in md
        assert md.startswith("# Evaluation results")
    assert "## Ablations: the effect of each later-work choice" in md
    assert "| BRDPN + rescoring |" in md and "**Not measured**" in md
    tiny = _table_rows(md, "| physics net | joints |")
    assert len(tiny) == 1 and tiny[0][:2] == ["tiny net", "fixed"] and float(tiny[0][2]) > 0
    assert "'tiny net=" in md  # the recorded command quotes the label with its space
    rows = _table_rows(md, "| model | set | trajectories | first contact + 50")
    last = [float(x) for x in rows[0][4].split(" -> ")]  # belief -> rescored, last frame
    assert rows[0][:3] == ["untrained-fixed", "sparse-fixed-4", "2"]
    assert all(0.0 <= x <= 1.0 for x in last)
    s = json.loads((tmp_path / "summary.json").read_text())["untrained-fixed/sparse-fixed-4"]
    assert 0.0 <= s["belief_rescored_final"] <= 1.0
    assert any(k.endswith("/brdpn_rs") for k in s["queries"])
    assert all(np.isfinite(list(s["queries"].values())))
    # the pure merge: nothing to keep, or a block the new report already holds
    assert eval_cli.keep_preserved_blocks(None, "new\n") == "new\n"
    assert eval_cli.keep_preserved_blocks("no block here", "new\n") == "new\n"
    assert (
        eval_cli.keep_preserved_blocks(PLANNER_BLOCK, "x\n" + PLANNER_BLOCK).count(
            "planner-eval:begin"
        )
        == 1
    )
    # an unterminated block is not copied (nothing half-written is carried along)
    assert "planner" not in eval_cli.keep_preserved_blocks(PLANNER_BLOCK[:-30], "new\n")


def test_unwritable_outputs_are_refused_before_any_model_loads(
    test_sets: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--out, --figures and --json are checked first: a path under a file exits 2 with
    one line (it used to run the whole evaluation, then fail with a traceback)."""

    def no_load(*args: object) -> None:
        raise AssertionError("a model was loaded before the outputs were checked")

    monkeypatch.setattr(eval_cli, "load_model", no_load)
    afile = tmp_path / "afile"
    afile.write_text("x")
    base = ["--models", "untrained-fixed", "--data", str(test_sets), "--quick"]
    report, figures = str(tmp_path / "R.md"), str(tmp_path / "f")
    for extra, name in (
        (["--out", str(afile / "RESULTS.md"), "--figures", figures], "out"),
        (["--out", report, "--figures", str(afile)], "figures"),
        (["--out", report, "--figures", str(afile / "f")], "figures"),
        (["--out", str(tmp_path), "--figures", figures], "out"),  # a directory
        (["--out", report, "--figures", figures, "--json", str(afile / "s.json")], "json"),
    ):
        capsys.readouterr()
        assert eval_cli.main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"brdpn-eval: error: {name}: "), err
    assert not (tmp_path / "R.md").exists() and not (tmp_path / "f").exists()


def test_help_gives_the_default_output_paths(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        eval_cli.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: docs/RESULTS.md, relative to the current directory)" in text
    assert "(default: docs/figures, relative to the current directory)" in text
