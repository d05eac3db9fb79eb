"""Top-down rendering of a driving scene (matplotlib, Agg) and GIF writing.

A frame shows, around the first controlled agent: the lane centrelines (grey), every
car as its oriented box (controlled agents red, crashed cars black, others blue), every
car's current plan (thin lines: the decoded CTT trajectory, or the ego's lane plan), and
for ``mode`` decisions the chosen mode: the target lane highlighted in green and the
relevant agent ringed, labelled with the homotopy (``S`` / ``CW`` / ``CCW``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["HumanViewer", "render_scene", "write_gif"]

_HOMOTOPY = ("S", "CW", "CCW")
_CAR_Z = 3
"""Drawing order of the cars: above the lanes and plans (lines, zorder 2), which matplotlib
would otherwise draw over patches (zorder 1), hiding every car under its lane."""


def render_scene(
    core: Any,
    index: int = 0,
    size: int = 480,
    view: float = 40.0,
    center: tuple[float, float] | None = None,
) -> np.ndarray:
    """Draw scene ``index`` of a :class:`~ctt_rl.envs.core.DrivingCore`.

    Args:
        core: the core (after ``reset``).
        index: the scene.
        size: image side [px].
        view: half-width of the view [m].
        center: the view's centre in the world frame [m] (``None``: the first controlled
            agent).

    Returns:
        ``(size, size, 3)`` uint8 RGB.
    """
    # a Figure on its own Agg canvas: the process-wide backend (a user's window or
    # notebook) is left alone
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Polygon

    st, ep, lane_map = core.state, core.episode, core.lanes
    if st is None or ep is None or lane_map is None:
        raise RuntimeError("reset the environment before rendering")
    i = index
    xy = st.xy[i].numpy()
    heading = st.heading[i].numpy()
    valid = st.valid[i].numpy()
    crashed = st.crashed[i].numpy()
    length, width = st.length[i].numpy(), st.width[i].numpy()
    cx, cy = xy[0] if center is None else center
    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(cx - view, cx + view)
    ax.set_ylim(cy - view, cy + view)
    ax.set_aspect("equal")
    ax.set_facecolor("#f4f4f0")
    ax.set_xticks([])
    ax.set_yticks([])
    lanes = lane_map.xysc[i, ..., :2].numpy()  # the whole map, not the simulator's window
    lane_ok = lane_map.valid[i].numpy()
    pt_per_m = size / (2 * view) * 72 / 100  # line widths are in points
    lane_w = lane_map.width[i].numpy()
    for m in np.flatnonzero(lane_ok):
        lw = float(lane_w[m]) * pt_per_m
        ax.plot(lanes[m, :, 0], lanes[m, :, 1], color="#b0b0b0", lw=lw, solid_capstyle="butt")
        ax.plot(lanes[m, :, 0], lanes[m, :, 1], color="#ffffff", lw=0.6, ls="--")
    k = core.k
    dec = core.render_info
    if dec is not None:
        for m in dec["target_lane"][i]:
            if 0 <= m < lanes.shape[0]:
                ax.plot(lanes[m, :, 0], lanes[m, :, 1], color="#3cb44b", lw=0.5 * lw, alpha=0.6)
    plan = ep.plan_xy[i].numpy()
    for a in np.flatnonzero(valid):
        ax.plot(plan[a, :, 0], plan[a, :, 1], color="#e6194b" if a < k else "#4363d8", lw=0.8)
    for a in np.flatnonzero(valid):
        c, s = np.cos(heading[a]), np.sin(heading[a])
        hx, hy = length[a] / 2, width[a] / 2
        corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        rot = corners @ np.array([[c, s], [-s, c]]) + xy[a]
        color = "#222222" if crashed[a] else ("#e6194b" if a < k else "#4363d8")
        ax.add_patch(Polygon(rot, closed=True, fc=color, ec="k", lw=0.5, zorder=_CAR_Z))
    if dec is not None:
        j, h = int(dec["relevant"][i, 0]), int(dec["homotopy"][i, 0])
        if j >= 0 and valid[j]:
            ax.add_patch(Circle(xy[j], 4.0, fill=False, ec="#f58231", lw=1.5, zorder=_CAR_Z + 1))
            ax.text(
                xy[j, 0],
                xy[j, 1] + 5,
                _HOMOTOPY[h],
                color="#f58231",
                ha="center",
                zorder=_CAR_Z + 1,
            )
    t = float(ep.ep_t[i]) * core.cfg.dt
    ax.text(
        0.01,
        0.99,
        f"{core.cfg.scenario} | {core.cfg.action_type} | {core.cfg.traffic} | t={t:.1f}s",
        transform=ax.transAxes,
        va="top",
        fontsize=8,
    )
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return img


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 5) -> Path:
    """Write RGB frames as an animated GIF (Pillow); returns the path."""
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


class HumanViewer:
    """A matplotlib window showing frames (``render_mode="human"``)."""

    def __init__(self) -> None:
        import matplotlib.pyplot as plt

        self._plt = plt
        self._fig, self._ax = plt.subplots()
        self._im = None

    def show(self, frame: np.ndarray) -> None:
        """Display ``frame``."""
        if self._im is None:
            self._im = self._ax.imshow(frame)
            self._ax.axis("off")
        else:
            self._im.set_data(frame)
        self._plt.pause(0.001)

    def close(self) -> None:
        """Close the window."""
        self._plt.close(self._fig)
