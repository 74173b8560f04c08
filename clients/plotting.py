"""Plots of service replies (matplotlib, Agg backend: files only, no display).

Shapes: N objects, T frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from service import wire


def _draw_prediction(
    ax: plt.Axes,
    c: wire.CandidatePrediction,
    object_ids: Sequence[str],
    diameters: np.ndarray | None,
    actual: np.ndarray | None = None,
    pusher_diameter: float | None = None,
) -> None:
    """One candidate: pusher path, mean object tracks with a 2-sigma spread, actual tracks.

    With ``diameters``: each object's outline at its first predicted frame (dashed) and
    its last (solid); with ``pusher_diameter``: the pusher's at both ends of its path.
    """
    ax.plot(c.pusher[:, 0], c.pusher[:, 1], "k--", lw=1, label="pusher")
    if pusher_diameter is not None:
        for xy, ls in ((c.pusher[0], "--"), (c.pusher[-1], "-")):
            ax.add_patch(plt.Circle(tuple(xy), pusher_diameter / 2, color="k", fill=False, ls=ls))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, oid in enumerate(object_ids):
        col = colors[i % len(colors)]
        m, s = c.mean[:, i], c.std[:, i]
        ax.plot(m[:, 0], m[:, 1], color=col, lw=1.5, label=f"{oid} predicted")
        r = 2 * np.hypot(s[:, 0], s[:, 1])
        ax.scatter(m[::5, 0], m[::5, 1], s=(r[::5] * 400) ** 2 + 1, color=col, alpha=0.15, lw=0)
        if diameters is not None:
            for xy, ls in ((m[0], "--"), (m[-1], "-")):
                ax.add_patch(
                    plt.Circle(tuple(xy), diameters[i] / 2, color=col, fill=False, lw=1, ls=ls)
                )
        if actual is not None:
            ax.plot(actual[:, i, 0], actual[:, i, 1], color=col, lw=1, ls=":")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


MAX_PANELS: int = 6
"""Candidates `plot_prediction` draws, one panel each."""


def plot_prediction(
    reply: wire.PredictReply,
    path: str | Path,
    diameters: np.ndarray | None = None,
    actual: np.ndarray | None = None,
    title: str = "",
    pusher_diameter: float | None = None,
) -> Path:
    """Save one panel per candidate (the first `MAX_PANELS`; the figure's title says so
    when there are more): predicted tracks and their spread, and with ``diameters`` /
    ``pusher_diameter`` (m) the outlines at the start and end. Returns the file written
    (a path without a known image suffix gets ``.png``, as matplotlib saves it).

    Shapes: diameters (N,); actual (T, N, 2) observed tracks of candidate 0 (dotted).
    """
    if diameters is not None and np.shape(diameters) != (len(reply.object_ids),):
        raise ValueError(
            f"diameters: expected one per object ({len(reply.object_ids)}), "
            f"got shape {np.shape(diameters)}"
        )
    cands = reply.candidates[:MAX_PANELS]
    fig, axes = plt.subplots(1, len(cands), figsize=(5 * len(cands), 5), squeeze=False)
    for k, (ax, c) in enumerate(zip(axes[0], cands, strict=True)):
        _draw_prediction(
            ax, c, reply.object_ids, diameters, actual if k == 0 else None, pusher_diameter
        )
        ax.set_title(f"{title} candidate {k}".strip())
    if len(reply.candidates) > MAX_PANELS:
        fig.suptitle(f"the first {MAX_PANELS} of {len(reply.candidates)} candidates")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    out = Path(path)
    if out.suffix.lstrip(".").lower() not in fig.canvas.get_supported_filetypes():
        out = out.with_name(out.name + ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
