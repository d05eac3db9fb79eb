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


def tiny_merge_dataset(out):
    """Generate 2 merge episodes of 8 s (a few windows in 2 shards) into ``out``."""
    from ctt_rl.data.highway import TrafficConfig
    from ctt_rl.train.generate import GenerateConfig, generate_dataset

    cfg = GenerateConfig(
        scenario="merge", episodes=2, episodes_per_shard=1, traffic=TrafficConfig(duration=8.0)
    )
    generate_dataset(cfg, out, workers=1, progress=False)
    return out
