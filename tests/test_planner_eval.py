"""The planner's evaluation suite on the real simulator: oracle, episodes, report, CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from brdpn.api import BRDPN
from brdpn.joints import JointType
from planner import candidates as cand
from planner.config import PushSpace
from planner.eval_report import BEGIN, END, markdown, replace_block, summarise
from planner.evaluate import EvalConfig, Task, main, make_task, run, task_episode, weights_hash
from planner.oracle import PyBulletDynamics
from sim.scenes import Scene, make_joint
from sim.world import World, WorldConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fixed_model() -> BRDPN:
    return BRDPN.load("default-fixed")


def _hinged_scene() -> Scene:
    """Objects 0 and 1 hinged (revolute), object 2 alone."""
    pos = np.array([[0.0, 0.0], [0.105, 0.0], [-0.2, 0.1]])
    joint = make_joint(
        np.random.default_rng(0), JointType.REVOLUTE, 0, 1, pos[0], pos[1], 0.05, 0.05
    )
    return Scene(np.full(3, 0.1), pos, (joint,))


def test_oracle_copies_the_world_and_predicts_the_arm_push() -> None:
    scene = _hinged_scene()
    space = PushSpace()
    with World(WorldConfig(arm=True)) as world, PyBulletDynamics(scene, 0.2) as oracle:
        world.reset(scene)
        world.execute_push(np.array([[0.1, -0.12], [0.1, 0.05]]), 0.2, approach="lift")
        xyz, _, _ = world.object_states()
        assert np.linalg.norm(xyz[1, :2] - scene.positions[1]) > 0.05  # the hinge turned
        oracle.sync(world)
        U = np.array([[-0.2, -0.02, np.pi / 2, 0.1, 0.0, 0.0]])  # object 2 pushed 10 cm up
        paths, length = cand.contact_paths(U, space)
        hand, _ = cand.hand_frames(paths, length, 0.2, space, 0.05)
        pred = oracle(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)), hand, np.zeros((2, 3, 3), int))
        assert pred.shape == (2, 1, hand.shape[1], 3, 2)
        np.testing.assert_allclose(pred[0, 0, 0], xyz[:, :2], atol=1e-4)  # synced state
        np.testing.assert_array_equal(pred[0], pred[1])  # the hypotheses are ignored
        rec = world.execute_push(paths[0], 0.2, approach="lift")  # the arm does it for real
    n = min(len(rec.pos), hand.shape[1]) - 1
    assert np.linalg.norm(rec.pos[n, 2] - xyz[2, :2]) > 0.05
    np.testing.assert_allclose(pred[0, 0, n], rec.pos[n], atol=0.01)
    with (
        World(WorldConfig(arm=False)) as other,
        PyBulletDynamics(scene, 0.2) as oracle,
        pytest.raises(ValueError, match="world"),
    ):
        other.reset(_hinged_scene())
        oracle.sync(other)


def test_oracle_reaches_a_trivially_reachable_goal(fixed_model: BRDPN) -> None:
    pos = np.array([[0.0, 0.0], [-0.25, 0.15]])
    scene = Scene(np.array([0.1, 0.1]), pos)
    task = Task(scene, 0, (0.07, 0.0), 0.03, "sparse", "fixed", 0, seed=3)
    cfg = EvalConfig(max_pushes=2, sample_budget=16, planners=("oracle",))
    rec = task_episode(task, "oracle", fixed_model, cfg)
    assert rec["success"], rec["rounds"]
    assert 1 <= rec["pushes"] <= 2 == cfg.max_pushes
    assert rec["final_m"] <= 0.03 < rec["start_m"]
    assert rec["rounds"][-1]["status"] == "success"
    assert rec["rounds"][-1]["n_scored"] >= 16


def test_tasks_are_seeded_and_inside_the_table() -> None:
    cfg = EvalConfig(seed=4)
    for family in ("sparse", "dense"):
        a, b = make_task(family, "mixed", 2, cfg), make_task(family, "mixed", 2, cfg)
        np.testing.assert_array_equal(a.scene.positions, b.scene.positions)
        assert a.target == b.target and a.index == b.index
        tgt = np.asarray(a.target)
        assert np.linalg.norm(tgt) <= 0.35
        dist = np.linalg.norm(tgt - a.scene.positions[a.index])
        assert dist == pytest.approx(cfg.target_distance)
        c = make_task(family, "mixed", 3, cfg)
        assert not np.array_equal(c.scene.positions, a.scene.positions)
    with pytest.raises(ValueError, match="planners"):
        EvalConfig(planners=("magic",))


def test_planner_episodes_are_reproducible(fixed_model: BRDPN) -> None:
    cfg = EvalConfig(n_objects=4, max_pushes=2, sample_budget=8, n_hypotheses=2)
    task = make_task("sparse", "fixed", 0, cfg)
    a = task_episode(task, "propnet_gt", fixed_model, cfg)
    b = task_episode(task, "propnet_gt", fixed_model, cfg)
    assert [r["distance_m"] for r in a["rounds"]] == [r["distance_m"] for r in b["rounds"]]
    assert a["success"] == b["success"] and a["pushes"] == b["pushes"] >= 1


def test_results_block_replacement_is_idempotent() -> None:
    head = "# Results\n\nmade by brdpn-eval\n"
    once = replace_block(head, "## Planner\nfirst")
    assert once.startswith(head) and once.count(BEGIN) == once.count(END) == 1
    assert replace_block(once, "## Planner\nfirst") == once
    tail = "\n## More from brdpn-eval\n"
    middle = once + tail
    again = replace_block(middle, "## Planner\nsecond")
    assert again.startswith(head) and again.endswith(tail)
    assert "second" in again and "first" not in again
    assert replace_block(again, "## Planner\nsecond") == again
    assert replace_block("", "x") == f"{BEGIN}\nx\n{END}\n"
    assert replace_block("no newline", "x") == f"no newline\n\n{BEGIN}\nx\n{END}\n"


def test_suite_end_to_end_resumes_and_reports_consistently(tmp_path) -> None:
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nthe model engineer's part\n")
    out, figs = tmp_path / "out", tmp_path / "figures"
    argv = [
        "--scenes", "1", "--families", "sparse", "--variants", "fixed", "--objects", "4",
        "--pushes", "1", "--sample-budget", "6", "--hypotheses", "2",
        "--planners", "random,brdpn,brdpn_auto,propnet_f,oracle", "--explore-scenes", "1",
        "--explore-pushes", "1", "--explore-families", "sparse", "--explore-budget", "6",
        "--out", str(out), "--results", str(results), "--figures", str(figs),
    ]  # fmt: skip
    main(argv)
    data = json.loads((out / "results.json").read_text())
    eps = data["episodes"]
    task = [e for e in eps if e["suite"] == "task"]
    planners = ["brdpn", "brdpn_auto", "oracle", "propnet_f", "random"]
    assert sorted(e["planner"] for e in task) == planners
    assert sorted(e["planner"] for e in eps if e["suite"] == "explore") == ["explore", "random"]
    for e in task:
        assert e["pushes"] == len(e["rounds"]) <= 1
        if e["planner"] == "brdpn_auto":  # one push of a budget of one: never exploring
            assert e["rounds"][0]["mode"] == "task"
            assert e["rounds"][0]["mode_reason"].startswith("auto: task, ")
        assert e["success"] == (e["final_m"] <= e["tolerance"])
        assert 1 <= e["goal_group"] <= e["n_joints"] + 1
    for p, s in data["summary"]["task"]["all"].items():
        recs = [e for e in task if e["planner"] == p]
        assert s["successes"] == sum(e["success"] for e in recs)
        assert s["episodes"] == len(recs) == 1
    for e in (e for e in eps if e["suite"] == "explore"):
        assert len(e["curve"]) == 2 and 0.0 <= e["curve"][-1]["accuracy"] <= 1.0
    assert json.dumps(data["summary"]) == json.dumps(summarise(eps, data["meta"]))
    text = results.read_text()
    assert text.startswith("# Results\n\nthe model engineer's part\n")
    assert text.count(BEGIN) == 1 and "python -m planner.evaluate" in text
    assert data["meta"]["models"]["fixed"] in text
    for name in ("planner-task-success.png", "planner-task-progress.png", "planner-explore.png"):
        assert (figs / name).stat().st_size > 1000
        assert f"({figs.name}/{name})" in text

    log = next(out.glob("episodes-*.jsonl"))
    lines = log.read_text().splitlines()
    assert len(lines) == len(eps) == 7
    log.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])  # cut off
    main(argv)  # resumes: only the damaged episode runs again
    again = json.loads((out / "results.json").read_text())["episodes"]
    assert len(again) == 7
    assert [e["final_m"] for e in again if e["suite"] == "task"] == [e["final_m"] for e in task]
    final = results.read_text()
    assert final.count(BEGIN) == 1 and final.startswith("# Results\n\nthe model engineer's part\n")


def test_run_returns_this_configurations_records(tmp_path, fixed_model: BRDPN) -> None:
    cfg = EvalConfig(
        scenes=1, families=("dense",), variants=("fixed",), max_pushes=1, sample_budget=4,
        n_hypotheses=1, planners=("random",), explore_scenes=0,
    )  # fmt: skip
    records, meta = run(cfg, tmp_path)
    assert len(records) == 1 and records[0]["family"] == "dense" and records[0]["n_objects"] == 6
    meta = {**meta, "command": "python -m planner.evaluate", "results_json": "r.json"}
    text = markdown(summarise(records, meta), meta, {})  # no exploration episodes: no section
    assert "### Task suite: dense-fixed" in text and "### Exploration" not in text
    assert meta["fingerprint"] == cfg.fingerprint() != EvalConfig().fingerprint()
    assert meta["models"]["fixed"] == fixed_model.version
    # more scenes: the first episode is reused (not run again), the second one added
    bigger, _ = run(replace(cfg, scenes=2), tmp_path)
    same = json.dumps(records[0])  # (NaN != NaN: compare the JSON)
    assert [r["scene"] for r in bigger] == [0, 1] and json.dumps(bigger[0]) == same
    again, _ = run(cfg, tmp_path)
    assert [json.dumps(r) for r in again] == [same]  # only this configuration's episodes
    assert replace(cfg, scenes=5).fingerprint() == cfg.fingerprint()
    assert replace(cfg, max_pushes=2).fingerprint() != cfg.fingerprint()


def test_a_replaced_model_runs_its_episodes_again(tmp_path) -> None:
    stem = tmp_path / "model"
    BRDPN.untrained("fixed", seed=0).save(stem)
    cfg = EvalConfig(
        scenes=1, families=("sparse",), variants=("fixed",), n_objects=3, max_pushes=1,
        sample_budget=4, n_hypotheses=1, planners=("propnet_n", "random"), explore_scenes=0,
        models=(("fixed", str(stem)), ("mixed", "default-mixed")),
    )  # fmt: skip
    first, _ = run(cfg, tmp_path / "out")
    assert [r["planner"] for r in first] == ["propnet_n", "random"]
    assert [r["model"] for r in first] == ["untrained-fixed-seed0"] * 2
    other = BRDPN.untrained("fixed", seed=1)  # the same name and version, other weights
    other.meta["version"] = "untrained-fixed-seed0"
    other.save(stem)
    second, meta = run(cfg, tmp_path / "out")
    assert [r["model"] for r in second] == ["untrained-fixed-seed0"] * 2
    assert second[0]["model_hash"] == meta["model_hashes"]["fixed"] != first[0]["model_hash"]
    # random pushes never read the weights: that episode is the first run's, not rerun
    assert json.dumps(second[1]) == json.dumps(first[1])
    lines = next((tmp_path / "out").glob("episodes-*.jsonl")).read_text().splitlines()
    assert len(lines) == 3  # the old propnet_n episode is kept in the file, not reported
    third, _ = run(cfg, tmp_path / "out")
    assert json.dumps(third) == json.dumps(second)  # nothing new to run


def test_parallel_workers_give_the_serial_records(tmp_path, monkeypatch) -> None:
    import planner.evaluate as ev

    cfg = EvalConfig(
        scenes=2, families=("sparse",), variants=("fixed",), n_objects=4, max_pushes=2,
        sample_budget=6, n_hypotheses=2, planners=("brdpn", "random"), explore_scenes=1,
        explore_pushes=1, explore_families=("sparse",), explore_budget=6,
    )  # fmt: skip
    serial, meta = run(cfg, tmp_path / "serial")
    assert meta["workers"] == 1
    pools: list[int] = []
    real = ev._run_parallel

    def counting(jobs, *args, **kw):  # runs in this process: count what went to the pool
        pools.append(len(jobs))
        return real(jobs, *args, **kw)

    monkeypatch.setattr(ev, "_run_parallel", counting)
    first, _ = run(replace(cfg, scenes=1), tmp_path / "parallel", workers=2)
    assert pools == [4] and len(first) == 4  # scene 0's two tasks and two explorations
    parallel, meta = run(cfg, tmp_path / "parallel", workers=2)  # resumes: scene 1 only
    assert pools == [4, 2] and meta["workers"] == 2

    def outcome(r: dict) -> str:  # everything but the times
        keep = {k: v for k, v in r.items() if k not in ("wall_s", "rounds", "curve")}
        rounds = [{k: v for k, v in x.items() if k != "planning_s"} for x in r["rounds"]]
        return json.dumps([keep, rounds, r.get("curve")], sort_keys=True)

    def key(r: dict) -> tuple:
        return r["suite"], r["scene"], r["planner"]

    assert len(serial) == len(parallel) == 6
    assert [outcome(r) for r in parallel] == [outcome(r) for r in serial]  # serial order
    assert [key(r) for r in parallel] == [key(r) for r in serial]
    lines = next((tmp_path / "parallel").glob("episodes-*.jsonl")).read_text().splitlines()
    assert len(lines) == 6  # every episode once: nothing ran twice on resume
    again, meta = run(cfg, tmp_path / "parallel", workers=2)  # nothing left to run
    assert pools == [4, 2] and meta["workers"] == 1
    assert [outcome(r) for r in again] == [outcome(r) for r in parallel]


def test_episode_model_hash_follows_weights_and_the_belief_rules() -> None:
    a, b = BRDPN.untrained("fixed", seed=0), BRDPN.untrained("fixed", seed=1)
    assert weights_hash(a) == weights_hash(BRDPN.untrained("fixed", seed=0))
    assert weights_hash(a) != weights_hash(b)
    before = weights_hash(a)
    a.fixed_veto_m = float("inf")  # the same weights, another belief: episodes must rerun
    assert weights_hash(a) != before
    off = weights_hash(a)
    a.evidence_weight = 0.5
    assert weights_hash(a) != off
    tempered = weights_hash(a)
    a.prior_correction = 0.5
    assert weights_hash(a) != tempered


def test_the_explore_rule_is_left_out_of_the_fingerprint(monkeypatch: pytest.MonkeyPatch) -> None:
    import planner.evaluate as pe

    cfg = EvalConfig(scenes=1)
    before, rule = cfg.fingerprint(), pe.explore_rule()
    score = replace(pe.DEFAULT_CONFIG.score, coverage_weight=rule["coverage_weight"] + 1.0)
    monkeypatch.setattr(pe, "DEFAULT_CONFIG", replace(pe.DEFAULT_CONFIG, score=score))
    assert cfg.fingerprint() == before  # task episodes stay reusable
    assert pe.explore_rule()["coverage_weight"] == rule["coverage_weight"] + 1.0
    opt = replace(pe.DEFAULT_CONFIG.opt, explore_search_hypotheses=3)
    monkeypatch.setattr(pe, "DEFAULT_CONFIG", replace(pe.DEFAULT_CONFIG, opt=opt))
    assert cfg.fingerprint() == before
    assert pe.explore_rule()["explore_search_hypotheses"] == 3
    opt = replace(pe.DEFAULT_CONFIG.opt, search_hypotheses=3)  # read by every mode
    monkeypatch.setattr(pe, "DEFAULT_CONFIG", replace(pe.DEFAULT_CONFIG, opt=opt))
    assert cfg.fingerprint() != before


def test_stored_episodes_are_reused_only_under_the_same_model_and_explore_rule() -> None:
    from planner.evaluate import _RULE_BEFORE_COVERAGE, is_current

    versions, hashes = {"fixed": "f1", "mixed": "m1"}, {"fixed": "hf", "mixed": "hm"}
    rule = {**_RULE_BEFORE_COVERAGE, "coverage_weight": 0.3}
    task = {"suite": "task", "variant": "fixed", "planner": "brdpn", "model": "f1",
            "model_hash": "hf"}  # fmt: skip
    assert is_current(task, versions, hashes, rule)
    assert not is_current({**task, "model_hash": "old"}, versions, hashes, rule)
    assert is_current({**task, "planner": "oracle", "model": "f0"}, versions, hashes, rule)
    ex = {"suite": "explore", "variant": "mixed", "planner": "explore", "model": "m1",
          "model_hash": "hm"}  # fmt: skip
    assert not is_current(ex, versions, hashes, rule)  # unstamped: made without coverage
    assert is_current(ex, versions, hashes, _RULE_BEFORE_COVERAGE)
    assert is_current({**ex, "explore_rule": rule}, versions, hashes, rule)
    assert not is_current({**ex, "explore_rule": rule}, versions, hashes, _RULE_BEFORE_COVERAGE)
    # a stamp from before a field existed has the field's earlier value
    coverage_only = {k: rule[k] for k in ("coverage_weight", "coverage_move", "coverage_relative")}
    now = {**rule, "explore_search_hypotheses": 8, "pair_info_weight": 0.1}
    assert not is_current({**ex, "explore_rule": coverage_only}, versions, hashes, now)
    assert is_current({**ex, "explore_rule": coverage_only}, versions, hashes, rule)
    session9 = {k: v for k, v in rule.items() if k != "explore_search_hypotheses"}
    assert is_current({**ex, "explore_rule": session9}, versions, hashes, rule)
    all8 = {**rule, "explore_search_hypotheses": 8}
    assert not is_current({**ex, "explore_rule": session9}, versions, hashes, all8)
    assert is_current({**ex, "explore_rule": all8}, versions, hashes, all8)
    assert is_current({**ex, "planner": "random"}, versions, hashes, rule)  # never explores
