"""Render scenes and trajectories like the paper's figures: top view, objects as discs,
the pusher as an orange disc, joints as lines between the centres (fixed: solid,
prismatic: dashed, revolute: dotted with its pivot), the hand track as a thin line.

Shapes: N objects, T frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle
from PIL import Image

from brdpn.joints import JointType
from sim.dataset import Trajectory

_STYLE = {
    JointType.FIXED: {"color": "black", "linestyle": "-"},
    JointType.PRISMATIC: {"color": "tab:blue", "linestyle": "--"},
    JointType.REVOLUTE: {"color": "tab:red", "linestyle": ":"},
}
_TRACK_COLORS = ("tab:orange", "tab:green", "tab:purple", "tab:brown")


def _draw_frame(ax: plt.Axes, traj: Trajectory, k: int, alpha: float = 1.0) -> None:
    pos = traj.pos[k]
    for i in range(traj.n_objects):
        ax.add_patch(Circle(pos[i], traj.diameters[i] / 2, fc="#9ecae1", ec="#3182bd",
                            alpha=alpha, lw=1))  # fmt: skip
        ax.text(pos[i, 0], pos[i, 1], str(i), ha="center", va="center", fontsize=7)
    jt = traj.joint_type
    for i, j in zip(*np.nonzero(np.triu(jt)), strict=True):
        kind = JointType(int(jt[i, j]))
        ax.plot(*zip(pos[i], pos[j], strict=True), lw=2, alpha=alpha, **_STYLE[kind])
        if kind == JointType.REVOLUTE and k == 0:
            ax.plot(*traj.joint_pivot[i, j], "x", color="tab:red", ms=6)
    ax.add_patch(Circle(traj.hand[k], traj.hand_diameter / 2, fc="tab:orange", ec="k",
                        alpha=0.9 * alpha, lw=1))  # fmt: skip


def _extent(trajs: Sequence[Trajectory]) -> float:
    """Half-width of a view that shows every object and the pusher [m]."""
    reach = [np.abs(t.pos).max() + t.diameters.max() / 2 for t in trajs]
    reach += [np.abs(t.hand).max() + t.hand_diameter / 2 for t in trajs]
    return max(0.5, float(max(reach)) + 0.02)


def _setup(ax: plt.Axes, title: str, lim: float = 0.5) -> None:
    ax.set_aspect("equal")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.add_patch(Circle((0, 0), 0.45, fill=False, ls=":", ec="grey", lw=0.8))
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def render_scene(trajs: Sequence[Trajectory], out: str | Path) -> Path:
    """PNG of a scene's initial state with every trajectory's hand track and end state."""
    out = Path(out)
    t0 = trajs[0]
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    lim = _extent(trajs)
    _setup(axes[0], f"{t0.family}/{t0.joints} scene {t0.scene_id}: start and hand tracks", lim)
    _draw_frame(axes[0], t0, 0)
    for k, tr in enumerate(trajs):
        c = _TRACK_COLORS[k % len(_TRACK_COLORS)]
        axes[0].plot(tr.hand[:, 0], tr.hand[:, 1], color=c, lw=1, label=f"traj {k}")
        axes[0].plot(*tr.hand[0], "o", color=c, ms=4)
    axes[0].legend(fontsize=7, loc="upper right")
    _setup(axes[1], f"trajectory 0, last frame (T={t0.n_frames})", lim)
    _draw_frame(axes[1], t0, 0, alpha=0.15)
    _draw_frame(axes[1], t0, t0.n_frames - 1)
    for i in range(t0.n_objects):
        axes[1].plot(t0.pos[:, i, 0], t0.pos[:, i, 1], lw=0.6, color="#3182bd")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def render_gif(traj: Trajectory, out: str | Path, stride: int = 2, fps: int = 10) -> Path:
    """Animated GIF of one trajectory (every `stride`-th frame)."""
    out = Path(out)
    frames = []
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    lim = _extent([traj])
    for k in range(0, traj.n_frames, max(1, stride)):
        ax.clear()
        _setup(ax, f"{traj.family}/{traj.joints} scene {traj.scene_id}  t={k * 0.05:.2f} s", lim)
        ax.plot(traj.hand[: k + 1, 0], traj.hand[: k + 1, 1], color="tab:orange", lw=0.8)
        _draw_frame(ax, traj, k)
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3].copy()).quantize(colors=64))
    plt.close(fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps),
                   loop=0)  # fmt: skip
    return out
