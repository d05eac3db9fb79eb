"""Hand-built scenes with obvious answers, shared by the tests."""

from __future__ import annotations

import math

import torch

from ctt_rl.geometry import resample_polyline
from ctt_rl.scene import LaneRelation, Scene

LANE_Y = (0.0, 3.5, 7.0)  # right, middle, left lane centres (left = +y)
DT, NUM_HIST, NUM_FUT = 0.2, 6, 20


def straight_lanes(
    ys: tuple[float, ...] = LANE_Y, x0: float = -30.0, x1: float = 170.0, points: int = 20
) -> tuple[torch.Tensor, torch.Tensor]:
    """Parallel eastbound lanes: ``(M, P, 4)`` points and ``(M, M)`` relations."""
    xysc = []
    for y in ys:
        line = resample_polyline(torch.tensor([[x0, y], [x1, y]], dtype=torch.float64), points)
        feat = torch.cat([line, torch.zeros(points, 1), torch.ones(points, 1)], -1)
        xysc.append(feat.float())
    m = len(ys)
    rel = torch.zeros(m, m, dtype=torch.int64)
    for i in range(m - 1):  # lane i+1 is left of lane i
        rel[i, i + 1] = LaneRelation.LEFT
        rel[i + 1, i] = LaneRelation.RIGHT
    return torch.stack(xysc), rel


def make_scene(
    xy: torch.Tensor,
    valid: torch.Tensor | None = None,
    heading: torch.Tensor | None = None,
    lanes: tuple[torch.Tensor, torch.Tensor] | None = None,
    num_hist: int = NUM_HIST,
) -> Scene:
    """A scene from agent positions ``(N, T, 2)``; headings follow the motion."""
    n, t, _ = xy.shape
    if valid is None:
        valid = torch.ones(n, t, dtype=torch.bool)
    d = xy[:, 1:] - xy[:, :-1]
    if heading is None:
        h = torch.atan2(d[..., 1], d[..., 0])
        heading = torch.cat([h[:, :1], h], 1)
    speed = torch.cat([d[:, :1].norm(dim=-1), d.norm(dim=-1)], 1) / DT
    lane_xysc, rel = lanes if lanes is not None else straight_lanes()
    m = lane_xysc.shape[0]
    zero = torch.zeros_like
    return Scene(
        agent_xy=torch.where(valid[..., None], xy, zero(xy)).float(),
        agent_heading=torch.where(valid, heading, zero(heading)).float(),
        agent_speed=torch.where(valid, speed, zero(speed)).float(),
        agent_valid=valid,
        agent_length=torch.full((n,), 4.5),
        agent_width=torch.full((n,), 1.8),
        agent_type=torch.zeros(n, dtype=torch.int64),
        agent_id=torch.arange(n, dtype=torch.int64),
        lane_xysc=lane_xysc,
        lane_width=torch.full((m,), 3.5),
        lane_valid=torch.ones(m, dtype=torch.bool),
        lane_id=torch.arange(m, dtype=torch.int64) + 100,
        lane_source_id=torch.arange(m, dtype=torch.int64),
        lane_relation=rel,
        t0=torch.tensor(1.0),
        dt=DT,
        num_hist=num_hist,
    )


def track(x0: float, y0: float, vx: float, dy_total: float = 0.0) -> torch.Tensor:
    """``(T, 2)`` constant-speed track along x, with a smooth lateral move over the future."""
    t = torch.arange(NUM_HIST + NUM_FUT, dtype=torch.float64) - (NUM_HIST - 1)
    x = x0 + vx * DT * t
    frac = (t.clamp(0, NUM_FUT) / NUM_FUT).double()
    y = y0 + dy_total * (1 - torch.cos(math.pi * frac)) / 2
    return torch.stack([x, y], -1)


def rigid(scene: Scene, angle: float, shift: tuple[float, float]) -> Scene:
    """Rotate by ``angle`` and translate by ``shift`` every position and heading."""
    c, s = math.cos(angle), math.sin(angle)
    r = torch.tensor([[c, -s], [s, c]])
    sh = torch.tensor(shift)

    def tf(p: torch.Tensor) -> torch.Tensor:
        return p @ r.T + sh

    xy = torch.where(scene.agent_valid[..., None], tf(scene.agent_xy), scene.agent_xy)
    head = torch.where(scene.agent_valid, scene.agent_heading + angle, scene.agent_heading)
    lane_h = scene.lane_heading + angle
    lanes = torch.cat(
        [tf(scene.lane_xy), torch.sin(lane_h)[..., None], torch.cos(lane_h)[..., None]], -1
    )
    return scene.replace(agent_xy=xy, agent_heading=head, lane_xysc=lanes)


def tiny_ctt_config():
    """A CTT configuration small enough for unit tests of the training pipelines."""
    from ctt_rl.model.config import CTTConfig

    return CTTConfig(
        d_model=16,
        d_edge=8,
        heads=2,
        enc_blocks=1,
        refine_rounds=1,
        num_modes=4,
        train_modes=4,
        decode_train_modes=1,
        free_factors=2,
        values_per_factor=2,
    )


TINY_RL_ENV = {"num_agents": 6, "num_modes": 2, "episode_sec": 4.0}
"""Env fields of the tiny ``train_rl`` runs (:func:`tiny_rl_options`)."""


def tiny_rl_options(**over) -> dict:
    """``train_rl`` options of a run of seconds: IDM traffic, 2 small scenes, short PPO."""
    kw = {
        "traffic": "idm",
        "num_envs": 2,
        "eval_every": 32,
        "eval_episodes": 2,
        "ckpt_every": 32,
        "quiet": True,
        "env_kwargs": TINY_RL_ENV,
        "algo_kwargs": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
    }
    return {**kw, **over}


def tiny_merge_dataset(out):
    """Generate 2 merge episodes of 8 s (a few windows in 2 shards) into ``out``."""
    from ctt_rl.data.highway import TrafficConfig
    from ctt_rl.train.generate import GenerateConfig, generate_dataset

    cfg = GenerateConfig(
        scenario="merge", episodes=2, episodes_per_shard=1, traffic=TrafficConfig(duration=8.0)
    )
    generate_dataset(cfg, out, workers=1, progress=False)
    return out


def straight_road_start(
    cars: list[tuple[float, float, float]],
    lanes_y: tuple[float, ...] = (0.0, 3.5),
    length: float = 600.0,
    segment: float = 50.0,
    dt: float = 0.2,
    num_fut: int = 100,
):
    """A hand-built environment start on a straight eastbound road.

    Args:
        cars: ``(x, y, speed)`` of every car at the start [m, m, m/s]; car 0 is the ego.
            Each has driven at constant speed for the 1 s history, and its logged future
            (``traffic="replay"``) keeps that speed.
        lanes_y: lane centre ``y`` [m]; lane ``i + 1`` is left of lane ``i``.
        length: road length [m], from ``x = -100``.
        segment: lane segment length [m] (consecutive segments are ``NEXT``).
        dt: frame step [s].
        num_fut: logged future frames.

    Returns:
        :class:`ctt_rl.envs.scenarios.Start`.
    """
    import numpy as np

    from ctt_rl.envs.config import NUM_HIST
    from ctt_rl.envs.scenarios import Start

    nseg = int(length // segment)
    xysc, width, ids = [], [], []
    for li, y in enumerate(lanes_y):
        for k in range(nseg):
            x = np.linspace(-100 + k * segment, -100 + (k + 1) * segment, 20)
            xysc.append(np.stack([x, np.full(20, y), np.zeros(20), np.ones(20)], -1))
            width.append(3.5)
            ids.append(li * nseg + k)
    m = len(ids)
    rel = np.zeros((m, m), dtype=np.int64)
    for li in range(len(lanes_y)):
        for k in range(nseg):
            i = li * nseg + k
            if k + 1 < nseg:
                rel[i, i + 1] = LaneRelation.NEXT
                rel[i + 1, i] = LaneRelation.PREVIOUS
            if li + 1 < len(lanes_y):
                rel[i, i + nseg] = LaneRelation.LEFT
                rel[i + nseg, i] = LaneRelation.RIGHT
    n = len(cars)
    t_hist = (np.arange(NUM_HIST) - (NUM_HIST - 1)) * dt
    t_fut = np.arange(1, num_fut + 1) * dt
    x0 = np.array([c[0] for c in cars])[:, None]
    y0 = np.array([c[1] for c in cars])[:, None]
    v0 = np.array([c[2] for c in cars])[:, None]

    def xy(t):
        return np.stack([x0 + v0 * t[None], np.broadcast_to(y0, (n, len(t)))], -1)

    f32 = np.float32
    return Start(
        name="straight_road",
        hist_xy=xy(t_hist).astype(f32),
        hist_heading=np.zeros((n, NUM_HIST), f32),
        hist_speed=np.broadcast_to(v0, (n, NUM_HIST)).astype(f32),
        hist_valid=np.ones((n, NUM_HIST), bool),
        length=np.full(n, 4.5, f32),
        width=np.full(n, 1.8, f32),
        agent_id=np.arange(n),
        fut_xy=xy(t_fut).astype(f32),
        fut_heading=np.zeros((n, num_fut), f32),
        fut_speed=np.broadcast_to(v0, (n, num_fut)).astype(f32),
        fut_valid=np.ones((n, num_fut), bool),
        lane_xysc=np.stack(xysc).astype(f32),
        lane_width=np.array(width, f32),
        lane_relation=rel,
        lane_id=np.array(ids),
        lane_source_id=np.array(ids),
        goal_m=1000.0,
    )


SIM_DT = 0.1
"""The step of :func:`run_steps` [s]."""

SIM_LANES = straight_lanes()[0][None, :, :, :2].contiguous()
"""``(1, 3, 20, 2)`` lane centrelines along x from -30 to 170 m at y = 0, 3.5, 7."""


def sim_state(xy, heading, speed, lanes=SIM_LANES, **kw):
    """A :class:`~ctt_rl.envs.state.SimState` of agents at ``xy`` (``(N, 2)`` or
    ``(B, N, 2)``), ``heading`` and ``speed`` broadcast over them, on ``lanes`` (``None``:
    no map); ``kw`` as for ``SimState.create``."""
    from ctt_rl.envs.state import SimState

    xy = torch.as_tensor(xy, dtype=torch.float32)
    if xy.dim() == 2:
        xy = xy[None]
    b, n = xy.shape[:2]
    heading = torch.as_tensor(heading, dtype=torch.float32).expand(b, n)
    speed = torch.as_tensor(speed, dtype=torch.float32).expand(b, n)
    lanes = None if lanes is None else lanes.expand(b, *lanes.shape[1:])
    return SimState.create(xy, heading, speed, lane_xy=lanes, **kw)


def zero_controls(state) -> torch.Tensor:
    """``(B, N)`` zeros: no acceleration or yaw rate for any agent of ``state``."""
    return torch.zeros_like(state.speed)


def run_steps(state, accel, yaw_rate, steps, config=None):
    """``state`` and the states of ``steps`` :func:`~ctt_rl.envs.sim.step` calls of
    :data:`SIM_DT` with the same controls (``config``: the default ``SimConfig``)."""
    from ctt_rl.envs.sim import step
    from ctt_rl.envs.state import DEFAULT_SIM_CONFIG

    out = [state]
    for _ in range(steps):
        out.append(step(out[-1], accel, yaw_rate, SIM_DT, config or DEFAULT_SIM_CONFIG))
    return out


FAST_ENV = {"num_agents": 8, "num_modes": 2}
"""Env fields of small, fast environments for agents tests (8 agent slots, 2 modes)."""
