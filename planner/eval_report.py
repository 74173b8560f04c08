"""The evaluation's report: summaries of the episode records, the markdown block, figures.

`summarise(records)` pools the task episodes per cell (family, joint variant) and planner
and the exploration curves per explorer; `markdown(summary, meta)` renders them with the
targets of issue 5; `replace_block(text, body)` puts the body between the planner-eval
markers of docs/RESULTS.md (the rest of that file belongs to brdpn-eval and is never
touched); `write_report` does all of it and the planner-*.png figures.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

__all__ = [
    "BEGIN",
    "END",
    "explore_summary",
    "markdown",
    "pushes_to",
    "replace_block",
    "summarise",
    "task_summary",
    "write_report",
]

log = logging.getLogger(__name__)

BEGIN = "<!-- planner-eval:begin -->"
END = "<!-- planner-eval:end -->"
ACCURACY_TARGET = 0.95
ORACLE_SHARE_TARGET = 0.9
ALL = "all"


# --------------------------------------------------------------------------- summaries


def _cell(rec: dict) -> str:
    return f"{rec['family']}-{rec['variant']}"


def _task_stats(recs: list[dict]) -> dict[str, float]:
    rounds = [r for e in recs for r in e["rounds"]]
    plan_s = [r["planning_s"] for r in rounds]
    ok = [e for e in recs if e["success"]]
    return {
        "episodes": len(recs),
        "successes": len(ok),
        "success_rate": len(ok) / len(recs) if recs else float("nan"),
        "final_m_mean": float(np.mean([e["final_m"] for e in recs])),
        "final_m_median": float(np.median([e["final_m"] for e in recs])),
        "pushes_mean": float(np.mean([e["pushes"] for e in recs])),
        "pushes_success_mean": float(np.mean([e["pushes"] for e in ok])) if ok else float("nan"),
        "planning_s_median": float(np.median(plan_s)) if plan_s else float("nan"),
        "planning_s_mean": float(np.mean(plan_s)) if plan_s else float("nan"),
        "failed_rounds": sum(1 for r in rounds if r["status"] != "success"),
        "rounds": len(rounds),
    }


def task_summary(records: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """{cell or "all": {planner: stats}} over the task episodes (cells in run order)."""
    task = [r for r in records if r["suite"] == "task"]
    order = {f"{f}-{v}": k for k, (f, v) in enumerate(
        (f, v) for f in ("sparse", "dense", "shifted") for v in ("fixed", "mixed"))}  # fmt: skip
    cells = sorted(dict.fromkeys(_cell(r) for r in task), key=lambda c: order.get(c, 99))
    rank = {p: k for k, p in enumerate(LABELS)}  # the table's fixed order, not the file's
    planners = sorted(dict.fromkeys(r["planner"] for r in task), key=lambda p: rank.get(p, 99))
    out: dict[str, dict[str, dict[str, float]]] = {}
    for cell in [*cells, ALL]:
        rows = {}
        for p in planners:
            recs = [r for r in task if r["planner"] == p and cell in (ALL, _cell(r))]
            if recs:
                rows[p] = _task_stats(recs)
        out[cell] = rows
    return out


def jointed_goal_summary(records: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """{"jointed" | "free": {planner: stats}}: tasks whose goal object is in a jointed
    group, and the others (pooled over cells)."""
    task = [r for r in records if r["suite"] == "task" and "goal_group" in r]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name, want in (("jointed", True), ("free", False)):
        rows = {}
        rank = {p: k for k, p in enumerate(LABELS)}
        for p in sorted(dict.fromkeys(r["planner"] for r in task), key=lambda p: rank.get(p, 99)):
            recs = [r for r in task if r["planner"] == p and (r["goal_group"] > 1) == want]
            if recs:
                rows[p] = _task_stats(recs)
        out[name] = rows
    return out


def pushes_to(curve: np.ndarray, level: float) -> int | None:
    """First push count at which ``curve`` (value after 0, 1, ... pushes) reaches ``level``."""
    hit = np.flatnonzero(np.asarray(curve) >= level - 1e-9)
    return int(hit[0]) if hit.size else None


def explore_summary(records: list[dict]) -> dict[str, dict[str, dict[str, object]]]:
    """{family or "all": {explorer: mean curves, pushes to 95 %, share of scenes there}}."""
    ex = [r for r in records if r["suite"] == "explore"]
    families = list(dict.fromkeys(r["family"] for r in ex))
    out: dict[str, dict[str, dict[str, object]]] = {}
    for fam in [*families, ALL]:
        rows = {}
        for e in dict.fromkeys(r["planner"] for r in ex):
            recs = [r for r in ex if r["planner"] == e and fam in (ALL, r["family"])]
            if not recs:
                continue
            L = min(len(r["curve"]) for r in recs)
            acc = np.array([[c["accuracy"] for c in r["curve"][:L]] for r in recs])
            jacc = np.array([[c["jointed_accuracy"] for c in r["curve"][:L]] for r in recs])
            ent = np.array([[c["entropy"] for c in r["curve"][:L]] for r in recs])
            per_scene = [pushes_to(a, ACCURACY_TARGET) for a in acc]
            first = np.array([np.inf if k is None else k for k in per_scene])
            rows[e] = {
                "scenes": len(recs),
                "accuracy": acc.mean(0).tolist(),
                "jointed_accuracy": np.nanmean(jacc, 0).tolist(),
                "entropy": ent.mean(0).tolist(),
                "pushes_to_target": pushes_to(acc.mean(0), ACCURACY_TARGET),
                "scenes_at_target": (acc >= ACCURACY_TARGET - 1e-9).mean(0).tolist(),
                "per_scene_pushes_to_target": per_scene,
                "median_first_at_target": float(np.median(first)),
                "planning_s_median": float(
                    np.median([x["planning_s"] for r in recs for x in r["rounds"]])
                ),
            }
        out[fam] = rows
    return out


def _targets(task: dict, explore: dict, budget: int) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    rows = task.get(ALL, {})
    if "oracle" in rows and "brdpn" in rows:
        o, b = rows["oracle"]["success_rate"], rows["brdpn"]["success_rate"]
        share = b / o if o > 0 else float("nan")
        out["task"] = {"oracle": o, "brdpn": b, "share": share,
                       "met": bool(o > 0 and share >= ORACLE_SHARE_TARGET)}  # fmt: skip
    ex = explore.get(ALL, {})
    if "explore" in ex and "random" in ex:
        ke, kr = ex["explore"]["pushes_to_target"], ex["random"]["pushes_to_target"]
        bound = kr if kr is not None else budget + 1  # random needs more than the budget
        out["explore"] = {"explore_pushes": ke, "random_pushes": kr, "budget": budget,
                          "met": bool(ke is not None and 2 * ke <= bound)}  # fmt: skip
    return out


def summarise(records: list[dict], meta: dict) -> dict[str, object]:
    """Task and exploration summaries and the targets (met or not)."""
    task, explore = task_summary(records), explore_summary(records)
    budget = int(meta.get("config", {}).get("explore_pushes", 0))
    return {"task": task, "explore": explore, "targets": _targets(task, explore, budget),
            "goal_jointed": jointed_goal_summary(records)}  # fmt: skip


# --------------------------------------------------------------------------- markdown

LABELS = {
    "random": "random pushes",
    "brdpn": "BRDPN (belief)",
    "brdpn_auto": "BRDPN, auto mode",
    "propnet_n": "PropNet_n (no joints)",
    "propnet_f": "PropNet_f (contact = fixed)",
    "propnet_gt": "PropNet_gt (true joints)",
    "oracle": "PyBullet oracle (true joints)",
    "explore": "information-driven (`explore`)",
}


def _fmt(x: float | None, spec: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, spec)


def _task_table(rows: dict[str, dict[str, float]], oracle: float | None) -> list[str]:
    lines = [
        "| planner | success | of oracle | final dist. m (mean, median) | pushes (all, successes) "
        "| plan s/push (median) | failed rounds |",
        "|---|---|---|---|---|---|---|",
    ]
    for p, s in rows.items():
        share = s["success_rate"] / oracle if oracle else float("nan")
        lines.append(
            f"| {LABELS.get(p, p)} | {s['successes']}/{s['episodes']} ({s['success_rate']:.1%}) "
            f"| {_fmt(share, '.1%')} | {s['final_m_mean']:.3f}, {s['final_m_median']:.3f} "
            f"| {s['pushes_mean']:.1f}, {_fmt(s['pushes_success_mean'], '.1f')} "
            f"| {_fmt(s['planning_s_median'])} | {s['failed_rounds']}/{s['rounds']} |"
        )
    return lines


def markdown(summary: dict, meta: dict, figures: dict[str, str]) -> str:
    """The planner-eval block's body."""
    cfg = meta["config"]
    task, explore, targets = summary["task"], summary["explore"], summary["targets"]
    explore = {fam: rows for fam, rows in explore.items() if rows}  # --explore-scenes 0
    arm = "the simulated UR10 (`World(arm=True)`, \"lift\" approach)" if cfg["arm"] else (
        "the kinematic pusher (`World(arm=False)`: fallback, not the arm)")  # fmt: skip
    models = ", ".join(f"{v}: `{name}`" for v, name in sorted(meta["models"].items()))
    ep_models = ", ".join(f"`{m}`" for m in meta.get("episode_models", []))
    dirty = ""
    if meta.get("dirty"):
        names = ", ".join(f"`{d}`" for d in meta["dirty"])
        dirty = f' ("+dirty": uncommitted changes in {names} when the report was written)'
    n_ep = max((s["episodes"] for s in task.get(ALL, {}).values()), default=0)
    se = 100 * np.sqrt(0.9 * 0.1 / n_ep) if n_ep else float("nan")
    L = [
        "## Push planner: closed-loop evaluation (issue 5)",
        "",
        "Made by (seed, commit, wall time below):",
        "",
        "```bash",
        meta["command"],
        "```",
        "",
        f"Seed {cfg['seed']}; commit `{meta['commit']}` (episodes run at "
        f"{', '.join(f'`{c}`' for c in meta.get('episode_commits', [meta['commit']]))}); wall time "
        f"{meta['wall_s_episodes'] / 60:.1f} min summed over episodes "
        f"({meta['wall_s_this_call'] / 60:.1f} min in the last call, which resumes from "
        f"`{meta['episodes']}`){dirty}; the last call ran {meta.get('workers', 1)} process(es) "
        f"of {meta.get('threads', 1)} torch thread(s) on a {os.cpu_count()}-core machine. "
        f"Models (`BRDPN.version`) of the episodes: {ep_models} (loaded as {models}). "
        f"Raw per-episode results: `{meta['results_json']}` "
        "(git-ignored).",
        "",
        f"**The suite**: {cfg['scenes']} scenes per family and joint variant "
        f"(sparse: {cfg['n_objects']} objects, {cfg['n_objects'] - 3} joints; dense: "
        f"{cfg['grid']} grid, 3 joints), one goal each: a random object to a target "
        f"{cfg['target_distance'] * 100:.0f} cm away (tolerance {cfg['tolerance'] * 100:.0f} "
        f"cm), at most {cfg['max_pushes']} pushes, executed closed loop with {arm}; each "
        f"plan scores {cfg['sample_budget']} candidates (a sample budget, not a time budget, "
        "so every plan is reproducible and every predictor gets the same search). With "
        f"{n_ep} task episodes per planner, one standard error of a success rate near 90 % "
        f"is {_fmt(se, '.1f')} points: read differences of a few points as noise. "
        "Scale it up with `--scenes`, `--pushes`, `--explore-scenes`, `--sample-budget`.",
        "",
        "Every model planner is `planner.shell.plan_scene` in task mode with the same request; "
        "only the dynamics and the joints it is told differ. *BRDPN*: the physics net under "
        f"{cfg['n_hypotheses']} hypotheses from its belief (observed online, risk-aware); "
        "*PropNet_n / _f / _gt*: the same physics net with no joints / every pair within "
        "2.5 cm fixed (re-derived before each plan) / the true joints; *oracle*: PyBullet "
        "itself (a copy of the world synced before each plan, true joints, kinematic pusher) "
        "as the dynamics; *random*: a uniformly random object-centred push (any object, any "
        "heading) that passes the reach, IK and timing checks. A round whose plan fails "
        "still uses up a push.",
        "",
    ]
    oracle_all = task.get(ALL, {}).get("oracle", {}).get("success_rate")
    for cell, rows in ((c, r) for c, r in task.items() if r):
        title = "All task episodes" if cell == ALL else f"Task suite: {cell}"
        oracle = rows.get("oracle", {}).get("success_rate")
        L += [f"### {title}", "", *_task_table(rows, oracle), ""]
    split = summary.get("goal_jointed", {})
    for name, what in (("jointed", "is jointed to others"), ("free", "is not jointed")):
        rows = split.get(name)
        if rows:
            oracle = rows.get("oracle", {}).get("success_rate")
            n = next(iter(rows.values()))["episodes"]
            L += [f"### Tasks whose goal object {what} ({n} per planner, all cells)", "",
                  *_task_table(rows, oracle), ""]  # fmt: skip
    if "task" in figures:
        L += [f"![task success]({figures['task']}) ![task progress]({figures['progress']})", ""]
    if explore:
        L += [
            "### Exploration: joint accuracy vs pushes (mixed joints)",
            "",
            f"{cfg['explore_scenes']} mixed-joint scenes per family, {cfg['explore_pushes']} "
            "pushes each, the default-mixed BRDPN belief after each push; accuracy = share of "
            "unordered object pairs whose argmax class is the true one (most pairs are "
            "unjointed, so even the belief before any push scores 0.6-0.8); *jointed* = over "
            "the truly jointed pairs only. Explorer: `planner.api.explore`, "
            f"{cfg['explore_budget']} candidates per plan; random: as in the task suite.",
            "",
        ]
        for fam, rows in explore.items():
            K = max(len(r["accuracy"]) for r in rows.values())
            ks = sorted({0, 1, 2, K // 2, K - 1} & set(range(K)))
            acc_h = " | ".join(f"acc. {k}" for k in ks)
            j_h = " | ".join(f"jointed {k}" for k in ks)
            L += [f"**{'all scenes' if fam == ALL else fam}** (after k pushes)", "",
                  f"| pushes | {acc_h} | {j_h} | entropy {ks[0]} -> {ks[-1]} "
                  f"| pushes to {ACCURACY_TARGET:.0%} (mean curve) | first {ACCURACY_TARGET:.0%} "
                  f"per scene (median) | scenes at {ACCURACY_TARGET:.0%} after {ks[-1]} |",
                  "|---|" + "---|" * (2 * len(ks) + 4)]  # fmt: skip
            for e, r in rows.items():
                acc = " | ".join(f"{r['accuracy'][k]:.3f}" for k in ks)  # 0.947 is not 0.95
                jacc = " | ".join(_fmt(r["jointed_accuracy"][k]) for k in ks)
                ent = f"{r['entropy'][0]:.1f} -> {r['entropy'][ks[-1]]:.1f}"
                m = r["median_first_at_target"]
                med = f"{m:.1f}" if np.isfinite(m) else f"> {ks[-1]}"
                L.append(f"| {LABELS.get(e, e)} | {acc} | {jacc} | {ent} | "
                         f"{_fmt(r['pushes_to_target'], 'd')} | {med} | "
                         f"{r['scenes_at_target'][ks[-1]]:.0%} |")  # fmt: skip
            L.append("")
        if "explore" in figures:
            L += [f"![exploration]({figures['explore']})", ""]
    L += ["### Targets of issue 5", ""]
    t = targets.get("task")
    if t:
        verdict = "**met**" if t["met"] else "**not met**"
        L.append(
            f"- Success at least {ORACLE_SHARE_TARGET:.0%} of the PyBullet oracle's: BRDPN "
            f"{t['brdpn']:.1%} vs oracle {t['oracle']:.1%} = {_fmt(t['share'], '.1%')} of it: "
            f"{verdict}."
        )
    e = targets.get("explore")
    if e:
        verdict = "**met**" if e["met"] else "**not met**"
        kr = e["random_pushes"]
        rtxt = f"{kr}" if kr is not None else f"not within {e['budget']} (so > {e['budget']})"
        ketxt = e["explore_pushes"] if e["explore_pushes"] is not None else (
            f"not within {e['budget']}")  # fmt: skip
        L.append(
            f"- Explorer reaches {ACCURACY_TARGET:.0%} joint accuracy (mean over scenes) with at "
            f"most half the pushes random pushes need: explorer {ketxt}, random {rtxt}: "
            f"{verdict} on these {cfg['explore_scenes']} scenes per family (docs/PLANNER.md "
            "says whether it holds on more)."
        )
        for fam, rows in explore.items():
            if fam == ALL or not {"explore", "random"} <= set(rows):
                continue
            parts = []
            for name in ("explore", "random"):
                r = rows[name]
                m = r["median_first_at_target"]
                med = f"{m:.1f}" if np.isfinite(m) else f"> {e['budget']}"
                k = r["pushes_to_target"]
                parts.append(f"{LABELS.get(name, name)}: mean curve at {ACCURACY_TARGET:.0%} "
                             f"{'after ' + str(k) if k is not None else 'never'}, per-scene "
                             f"median {med}, final {r['accuracy'][-1]:.2f}")  # fmt: skip
            L.append(f"  - {fam}: " + "; ".join(parts) + ".")
    if oracle_all is not None and oracle_all < 0.5:
        L.append(
            "- The oracle itself succeeds in under half of the tasks: the push budget, the "
            "search size or the goals (targets behind jointed groups) limit every planner "
            "here, not only the learned predictors."
        )
    return "\n".join(L).rstrip() + "\n"


def replace_block(text: str, body: str) -> str:
    """``text`` with the planner-eval block replaced by ``body`` (appended at the end when
    the markers are absent); everything outside the block is kept byte for byte."""
    block = f"{BEGIN}\n{body.rstrip()}\n{END}"
    i = text.find(BEGIN)
    j = text.find(END, i) if i >= 0 else -1
    if i >= 0 and j >= 0:
        return text[:i] + block + text[j + len(END) :]
    if not text:
        return block + "\n"
    sep = "\n" if text.endswith("\n") else "\n\n"  # one blank line before the block
    return text + sep + block + "\n"


# --------------------------------------------------------------------------- figures

_COLORS = {
    "random": "0.6", "brdpn": "tab:blue", "brdpn_auto": "tab:purple", "propnet_n": "tab:orange",
    "propnet_f": "tab:brown", "propnet_gt": "tab:green", "oracle": "k", "explore": "tab:blue",
}  # fmt: skip


def _progress(recs: list[dict], max_pushes: int) -> tuple[np.ndarray, np.ndarray]:
    """Share of episodes whose goal is met after k pushes, and the mean distance to the
    goal after k pushes (a finished episode keeps its final distance), k = 0..max."""
    met = np.zeros((len(recs), max_pushes + 1))
    dist = np.zeros((len(recs), max_pushes + 1))
    for e, r in enumerate(recs):
        d = [r["start_m"]] + [x["distance_m"] for x in r["rounds"]]
        d += [d[-1]] * (max_pushes + 1 - len(d))
        dist[e] = d[: max_pushes + 1]
        if r["success"]:
            met[e, r["pushes"] :] = 1.0
    return met.mean(0), dist.mean(0)


def figures(summary: dict, records: list[dict], meta: dict, fig_dir: Path) -> dict[str, Path]:
    """Write the planner-*.png figures; returns {name: path}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    task = {cell: rows for cell, rows in summary["task"].items() if rows}
    if task:
        cells = list(task)
        planners = list(dict.fromkeys(p for rows in task.values() for p in rows))
        fig, ax = plt.subplots(figsize=(8, 3.4))
        w = 0.8 / len(planners)
        for k, p in enumerate(planners):
            y = [task[c].get(p, {}).get("success_rate", np.nan) for c in cells]
            ax.bar(np.arange(len(cells)) + (k - (len(planners) - 1) / 2) * w, y, w,
                   label=LABELS.get(p, p), color=_COLORS.get(p))  # fmt: skip
        ax.set_xticks(np.arange(len(cells)), cells)
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1.3)  # room for the legend above the bars
        ax.set_yticks(np.linspace(0, 1, 6))
        ax.set_title(f"Push-to-goal success, closed loop (≤ {meta['config']['max_pushes']} pushes)")
        ax.legend(fontsize=7, ncol=3, loc="upper center")
        fig.tight_layout()
        out["task"] = fig_dir / "planner-task-success.png"
        fig.savefig(out["task"], dpi=110)
        plt.close(fig)

        K = int(meta["config"]["max_pushes"])
        fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
        for p in planners:
            recs = [r for r in records if r["suite"] == "task" and r["planner"] == p]
            met, dist = _progress(recs, K)
            kw = {"label": LABELS.get(p, p), "color": _COLORS.get(p), "marker": "o", "ms": 3}
            axes[0].plot(range(K + 1), met, **kw)
            axes[1].plot(range(K + 1), dist, **kw)
        axes[1].axhline(meta["config"]["tolerance"], color="0.5", ls=":", lw=1)
        axes[0].set(xlabel="pushes", ylabel="goals met", ylim=(0, 1))
        axes[1].set(xlabel="pushes", ylabel="mean distance to goal (m)")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        out["progress"] = fig_dir / "planner-task-progress.png"
        fig.savefig(out["progress"], dpi=110)
        plt.close(fig)
    ex = summary["explore"].get(ALL)
    if ex:
        fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
        for e, r in ex.items():
            kw = {"label": LABELS.get(e, e), "color": _COLORS.get(e), "marker": "o", "ms": 3}
            axes[0].plot(r["accuracy"], **kw)
            axes[1].plot(r["jointed_accuracy"], **kw)
            axes[2].plot(r["entropy"], **kw)
        styles = iter(("--", ":", "-."))
        for fam, rows in summary["explore"].items():  # each family, thin
            if fam == ALL:
                continue
            ls = next(styles, "--")
            for e, r in rows.items():
                axes[0].plot(r["accuracy"], color=_COLORS.get(e), ls=ls, lw=0.8,
                             label=f"{LABELS.get(e, e)}, {fam}")  # fmt: skip
        axes[0].axhline(ACCURACY_TARGET, color="0.5", ls=":", lw=1)
        axes[0].set(xlabel="pushes", ylabel="pair accuracy (all pairs)")
        axes[1].set(xlabel="pushes", ylabel="accuracy on jointed pairs", ylim=(0, 1))
        axes[2].set(xlabel="pushes", ylabel="summed pair entropy (nats)")
        axes[0].legend(fontsize=6)
        fig.suptitle("Exploration, mixed joints: BRDPN belief vs true joints", fontsize=9)
        fig.tight_layout()
        out["explore"] = fig_dir / "planner-explore.png"
        fig.savefig(out["explore"], dpi=110)
        plt.close(fig)
    return out


def write_report(
    records: list[dict],
    meta: dict,
    results_json: Path,
    results_md: Path | None,
    fig_dir: Path,
) -> dict[str, object]:
    """Summaries, the raw JSON, the figures and (when ``results_md``) its planner-eval block."""
    meta = {**meta, "results_json": str(results_json)}
    summary = summarise(records, meta)
    results_json.parent.mkdir(parents=True, exist_ok=True)
    results_json.write_text(json.dumps({"meta": meta, "summary": summary, "episodes": records},
                                       indent=1))  # fmt: skip
    paths = figures(summary, records, meta, fig_dir)
    if results_md is not None:
        base = results_md.parent
        rel = {k: Path(os.path.relpath(v, base)).as_posix() for k, v in paths.items()}
        body = markdown(summary, meta, rel)
        text = results_md.read_text() if results_md.exists() else ""
        results_md.write_text(replace_block(text, body))
        log.info("wrote the planner-eval block of %s", results_md)
    log.info("wrote %s and %d figures", results_json, len(paths))
    return summary
