"""Figures of the evaluation report: small PNGs (matplotlib Agg) and GIFs (Pillow).

Every function takes plain numbers (or ``brdpn.eval`` results), writes one file and
returns its path; nothing is shown on screen. Figures are kept small (low dpi, few GIF
frames, adaptive palette) so that the whole report stays at a few hundred KB.

Shapes: T frames, N objects, Q query frames.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle
from matplotlib.ticker import NullFormatter, ScalarFormatter
from PIL import Image

from brdpn.eval import VARIANT_LABELS, BeliefResult, ErrorStats, Reliability

log = logging.getLogger(__name__)

DPI: int = 80
_COLORS = plt.get_cmap("tab10").colors


def _save(fig: plt.Figure, path: str | os.PathLike) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    # an adaptive palette keeps line plots at a few tens of KB
    Image.open(buf).convert("RGB").quantize(colors=64).save(p, optimize=True)
    log.info("wrote %s (%d bytes)", p, p.stat().st_size)
    return p


def physics_bars(
    ours: Mapping[str, Mapping[str, float]],
    paper: Mapping[str, float],
    path: str | os.PathLike,
    title: str = "Physics predictor with true joints",
) -> Path:
    """Grouped bars: mean Euclidean error per data set, one bar per model, paper as marks.

    Args:
        ours: {model: {set name: mean error cm}}.
        paper: {set name: the paper's error cm} (sets without a paper figure omitted).
    """
    sets = list(dict.fromkeys(s for v in ours.values() for s in v))
    models = list(ours)
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(sets) + 2), 3.2))
    w = 0.8 / max(len(models), 1)
    x = np.arange(len(sets))
    for k, name in enumerate(models):
        vals = [ours[name].get(s, np.nan) for s in sets]
        ax.bar(x + (k - (len(models) - 1) / 2) * w, vals, w, label=name, color=_COLORS[k % 10])
    px = [i for i, s in enumerate(sets) if s in paper]
    ax.scatter(px, [paper[sets[i]] for i in px], marker="_", s=400, c="k", label="paper", zorder=3)
    ax.set_xticks(x, sets, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("mean Euclidean error [cm]")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def error_growth(
    panels: Mapping[str, Mapping[str, np.ndarray]],
    path: str | os.PathLike,
    title: str = "Error against rollout step, true joints",
) -> Path:
    """One panel per group (e.g. "sparse 9"), one line per model: mean error at each step.

    Args:
        panels: {panel title: {model: (T,) mean error per rollout step in cm}}.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 2.6), squeeze=False)
    for ax, (name, lines) in zip(axes[0], panels.items(), strict=True):
        for k, (m, e) in enumerate(lines.items()):
            ax.plot(np.arange(1, len(e) + 1), e, label=m, color=_COLORS[k % 10], lw=1.1)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("rollout step (frames)", fontsize=7)
        ax.set_ylabel("mean error [cm]", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def belief_curves(
    curves: Mapping[tuple[str, str], BeliefResult],
    path: str | os.PathLike,
    title: str = "Belief accuracy from first contact",
    min_share: float = 0.5,
) -> Path:
    """Pair accuracy against frames since first contact: one panel per model, one line
    per data set. Offsets reached by fewer than ``min_share`` of the pairs seen at the
    best-covered offset are not drawn (a handful of trajectories would make them noise).

    Args:
        curves: {(model, set): BeliefResult}.
    """
    models = list(dict.fromkeys(m for m, _ in curves))
    ncols = min(2, len(models))
    nrows = -(-len(models) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.4 * ncols, 2.4 * nrows + 0.3),
                             squeeze=False, sharey=True)  # fmt: skip
    for ax in axes.flat[len(models) :]:
        ax.set_visible(False)
    for ax, m in zip(axes.flat, models, strict=False):
        sets = [s for mm, s in curves if mm == m]
        for k, s in enumerate(sets):
            r = curves[(m, s)]
            n = r.pairs_vs_contact
            keep = np.isfinite(r.accuracy_vs_contact) & (n >= min_share * n.max())
            ax.plot(r.offsets[keep], r.accuracy_vs_contact[keep], label=s,
                    color=_COLORS[k % 10], lw=1.1)  # fmt: skip
        ax.axvline(0, color="k", lw=0.6, ls=":")
        ax.set_title(m, fontsize=8)
        ax.set_xlabel("frames since first contact", fontsize=7)
        ax.set_ylabel("pair accuracy", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def reliability_diagram(
    diagrams: Mapping[str, Reliability], path: str | os.PathLike, title: str = "Calibration"
) -> Path:
    """Accuracy against confidence per bin, one line per model (with its ECE)."""
    fig, ax = plt.subplots(figsize=(3.8, 3.4))
    ax.plot([0, 1], [0, 1], color="k", lw=0.6, ls=":")
    for k, (name, r) in enumerate(diagrams.items()):
        ok = r.count > 0
        ax.plot(
            r.confidence[ok],
            r.accuracy[ok],
            marker="o",
            ms=3,
            color=_COLORS[k % 10],
            label=f"{name} (ECE {r.ece:.3f})",
        )
    ax.set_xlabel("confidence (top class)")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def query_grid(
    panels: Mapping[tuple[str, str], Mapping[tuple, ErrorStats]],
    path: str | os.PathLike,
    xlabel: str = "query frame",
    title: str = "Error of the remaining trajectory",
    ncols: int = 3,
) -> Path:
    """One panel per (model, set): mean error against query frame, one line per variant.

    The error axis is logarithmic (a diverging baseline would otherwise flatten the rest).

    Args:
        panels: {(model, set): {(query, variant): ErrorStats}}, drawn in this order.
    """
    keys = list(panels)
    ncols = max(1, min(ncols, len(keys)))
    nrows = -(-len(keys) // ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(2.6 * ncols + 0.4, 2.1 * nrows + 0.6), squeeze=False
    )
    for ax in axes.flat[len(keys) :]:
        ax.set_visible(False)
    for ax, (m, s) in zip(axes.flat, keys, strict=False):
        for k, v in enumerate(VARIANT_LABELS):
            pts = sorted((q, st.mean_cm) for (q, vv), st in panels[(m, s)].items() if vv == v)
            pts = [(q, e) for q, e in pts if np.isfinite(e) and e > 0]
            if pts:
                q, e = zip(*pts, strict=True)
                ax.plot(q, e, marker="o", ms=2.5, lw=1, color=_COLORS[k % 10],
                        label=VARIANT_LABELS[v])  # fmt: skip
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"{m} / {s}", fontsize=7)
        ax.tick_params(labelsize=6, which="both")
        ax.grid(alpha=0.3, which="both")
        ax.set_ylabel("mean error [cm]", fontsize=6)
        ax.set_xlabel(xlabel, fontsize=6)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    top = 1 - 0.55 / (2.1 * nrows + 0.6)
    fig.tight_layout(rect=(0, 0, 1, top))
    fig.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, top), ncol=7,
               fontsize=6, frameon=False, title=title, title_fontsize=8)  # fmt: skip
    return _save(fig, path)


def trajectory_gif(
    true_pos: np.ndarray,
    pred: Mapping[str, np.ndarray],
    hand: np.ndarray,
    diameters: np.ndarray,
    hand_diameter: float,
    path: str | os.PathLike,
    title: str = "",
    joints: np.ndarray | None = None,
    n_frames: int = 24,
    size_px: int = 240,
) -> Path:
    """An animation of true (filled) against predicted (outlined) object positions.

    Args:
        true_pos: true positions from the query frame on (frame 0 is the query frame).
        pred: {label: predicted positions of frames 1..T}.
        hand: the pusher's path over the same frames as ``true_pos``.
        joints: (N, N) true joint classes, drawn as grey links.

    Shapes:
        true_pos (T+1, N, 2), pred {label: (T, N, 2)}, hand (T+1, 2), diameters (N,)
    """
    T1 = true_pos.shape[0]
    frames = np.unique(np.linspace(0, T1 - 1, min(n_frames, T1)).round().astype(int))
    allp = np.concatenate(
        [true_pos.reshape(-1, 2), hand] + [p.reshape(-1, 2) for p in pred.values()]
    )
    lo, hi = allp.min(0) - 0.1, allp.max(0) + 0.1
    c, half = (lo + hi) / 2, max(hi - lo) / 2
    images = []
    inch = size_px / DPI
    for f in frames:
        fig, ax = plt.subplots(figsize=(inch, inch))
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        if joints is not None:
            for i, j in zip(*np.nonzero(np.triu(joints, 1)), strict=True):
                ax.plot(*true_pos[f, [i, j]].T, color="0.6", lw=1)
        for i, d in enumerate(diameters):
            ax.add_patch(Circle(true_pos[f, i], d / 2, color=_COLORS[i % 10], alpha=0.6))
        for k, (label, p) in enumerate(pred.items()):
            ls = ("-", "--", ":")[k % 3]
            pf = true_pos[0] if f == 0 else p[f - 1]
            for i, d in enumerate(diameters):
                ax.add_patch(Circle(pf[i], d / 2, fill=False, ec=_COLORS[i % 10], ls=ls, lw=1))
            ax.plot([], [], color="k", ls=ls, lw=1, label=label)
        ax.add_patch(Circle(hand[f], hand_diameter / 2, color="k", alpha=0.8))
        ax.set_title(f"{title} +{f}", fontsize=6)
        ax.legend(fontsize=5, loc="lower left")
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI)
        plt.close(fig)
        images.append(Image.open(buf).convert("RGB").quantize(colors=32))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(p, save_all=True, append_images=images[1:], duration=150, loop=0, optimize=True)
    log.info("wrote %s (%d bytes)", p, p.stat().st_size)
    return p


def figure_sizes(paths: Sequence[Path]) -> int:
    """Total bytes of the written figures."""
    return int(sum(Path(p).stat().st_size for p in paths))
