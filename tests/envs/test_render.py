"""Top-down frames (``ctt_rl.envs.render``): shape and dtype, the cars drawn where they are
in their colours (above the lanes), crashed cars in black, GIF writing, and rendering
that leaves matplotlib's backend alone."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import straight_road_start
from PIL import Image

import ctt_rl  # noqa: F401  (registers the ids)
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.render import render_scene, write_gif

torch.set_num_threads(1)

TINY = {"traffic": "idm", "num_agents": 6, "num_modes": 2}
# the colours of render.py: controlled agents, other cars, crashed cars (RGB)
EGO, TRAFFIC, CRASHED = (0xE6, 0x19, 0x4B), (0x43, 0x63, 0xD8), (0x22, 0x22, 0x22)


def _core(cars: list[tuple[float, float, float]], action_type: str = "meta") -> DrivingCore:
    cfg = EnvConfig(scenario="highway", action_type=action_type, traffic="idm", num_agents=4)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
    return core


def _pixels(frame: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """``(n, 2)`` rows and columns of the pixels of ``colour`` (anti-aliasing aside)."""
    close = np.abs(frame.astype(int) - np.array(colour)).sum(-1) < 30
    return np.argwhere(close)


def _pixel_of(x: float, y: float, centre: tuple[float, float], size: int, view: float):
    """Row and column of the point ``(x, y)`` [m] in a frame centred on ``centre``."""
    scale = size / (2 * view)  # px per m
    return (size / 2 - (y - centre[1]) * scale, size / 2 + (x - centre[0]) * scale)


def test_a_frame_is_rgb_uint8_of_the_asked_size() -> None:
    core = _core([(0.0, 0.0, 10.0), (20.0, 3.5, 10.0)])
    frame = render_scene(core)
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    small = render_scene(core, size=200, view=20.0)
    assert small.shape == (200, 200, 3) and small.dtype == np.uint8
    empty = DrivingCore(core.cfg, 1)
    with pytest.raises(RuntimeError, match="reset the environment before rendering"):
        render_scene(empty)


def test_cars_are_drawn_where_they_are_in_their_colours_above_the_lanes() -> None:
    # the ego (controlled, red) at the origin, a traffic car (blue) 20 m ahead in the left
    # lane; both lie on lanes, which are drawn as grey bands of the lane's width
    core = _core([(0.0, 0.0, 10.0), (20.0, 3.5, 10.0)])
    size, view = 480, 40.0
    frame = render_scene(core, size=size, view=view)
    box_px = (4.5 * size / (2 * view)) * (1.8 * size / (2 * view))  # 27 px x 10.8 px
    for colour, (x, y) in ((EGO, (0.0, 0.0)), (TRAFFIC, (20.0, 3.5))):
        px = _pixels(frame, colour)
        assert len(px) > 0.6 * box_px, (colour, len(px))  # the box, not a hidden sliver
        row, col = _pixel_of(x, y, (0.0, 0.0), size, view)
        # their centre is the car's: within a pixel and a half (edges, anti-aliasing)
        np.testing.assert_allclose(px.mean(0), [row, col], atol=1.5)
        assert np.ptp(px[:, 1]) == pytest.approx(4.5 * size / (2 * view), abs=3)  # along x
        assert np.ptp(px[:, 0]) == pytest.approx(1.8 * size / (2 * view), abs=3)


def test_the_view_follows_the_ego_and_crashed_cars_are_black() -> None:
    # two cars overlapping at the start: the first step crashes both
    core = _core([(100.0, 0.0, 10.0), (103.0, 0.0, 10.0), (75.0, 3.5, 10.0)], "control")
    core.step(np.zeros((1, 1, 2), np.float32))
    assert core.state.crashed[0, :2].all() and not core.state.crashed[0, 2]
    frame = render_scene(core)
    assert len(_pixels(frame, EGO)) == 0  # the ego is crashed: black, not red
    black = _pixels(frame[30:], CRASHED) + [30, 0]  # below the caption's black text
    ego_xy = core.state.xy[0, 0].tolist()
    row, col = _pixel_of(*core.state.xy[0, :2].mean(0).tolist(), ego_xy, 480, 40.0)
    assert len(black) > 300  # two boxes
    np.testing.assert_allclose(black.mean(0), [row, col], atol=3.0)
    blue = _pixels(frame, TRAFFIC)
    row, col = _pixel_of(*core.state.xy[0, 2].tolist(), ego_xy, 480, 40.0)
    np.testing.assert_allclose(blue.mean(0), [row, col], atol=1.5)  # 25 m behind, left


def test_write_gif_writes_every_frame(tmp_path) -> None:
    core = _core([(0.0, 0.0, 10.0), (20.0, 3.5, 10.0)])
    frames = [render_scene(core, size=120)]
    core.step(np.array([[1]]))
    frames.append(render_scene(core, size=120))
    path = write_gif(frames, tmp_path / "sub" / "ep.gif", fps=2)
    with Image.open(path) as im:
        assert im.n_frames == 2 and im.size == (120, 120)
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "none.gif")


def test_render_leaves_the_matplotlib_backend_alone() -> None:
    import matplotlib

    old = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        env = gym.make("ctt_rl/Highway-v0", action_type="meta", render_mode="rgb_array", **TINY)
        env.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == (480, 480, 3)
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(old)
