"""``ctt_rl.envs.lanes``: points along a polyline, points beside the road pulled back
onto it."""

from __future__ import annotations

import math

import torch
from helpers import SIM_LANES

from ctt_rl.envs.lanes import onto_road, point_along_polyline


def test_point_along_polyline_interpolates_and_extrapolates():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    s = torch.tensor([-1.0, 0.5, 2.0, 4.0])
    want = torch.tensor([[-1.0, 0.0], [0.5, 0.0], [1.0, 1.0], [1.0, 3.0]])
    assert torch.allclose(point_along_polyline(line, s), want)


def test_onto_road_pulls_points_beside_the_road_back_and_leaves_the_rest():
    width = torch.full((1, 3), 3.5)
    valid = torch.ones(1, 3, dtype=torch.bool)
    pts = torch.tensor(
        [
            [50.0, 9.5],  # 2.5 m left of the left lane (y = 7): beyond 1.75 - 0.5
            [50.0, 8.0],  # 1.0 m: on the road
            [50.0, -2.0],  # right of the right lane (y = 0)
            [50.0, 1.75],  # between two lanes
            [180.0, 0.0],  # beyond the lanes' end (x = 170): the map stops, not a curve
            [-40.0, 9.0],  # before their start
        ]
    )[None]
    out = onto_road(pts, SIM_LANES, width, valid, inset=0.5)
    want = pts.clone()
    want[0, 0, 1] = 7.0 + 1.25
    want[0, 2, 1] = -1.25
    assert torch.allclose(out, want, atol=1e-4)
    # a curve: a quarter circle of radius 20; a point at radius 24 cuts outside it
    ang = torch.linspace(0, math.pi / 2, 40)
    arc = torch.stack([20 * torch.cos(ang), 20 * torch.sin(ang)], -1)[None, None]
    p = torch.tensor([[[24 * math.cos(0.7), 24 * math.sin(0.7)], [5.0, 5.0]]])
    q = onto_road(p, arc, torch.full((1, 1), 4.0), torch.ones(1, 1, dtype=torch.bool))
    assert abs(float(q[0, 0].norm()) - 21.5) < 0.05  # 2 m half-width - 0.5 m inset
    assert abs(math.atan2(float(q[0, 0, 1]), float(q[0, 0, 0])) - 0.7) < 1e-3  # radially
    assert abs(float(q[0, 1].norm()) - 18.5) < 0.05  # inside the curve: pulled out
    # no lanes: unchanged
    none = onto_road(p, arc[:, :0], torch.zeros(1, 0), torch.zeros(1, 0, dtype=torch.bool))
    assert torch.equal(none, p)
