"""``ctt_rl.envs.lanes``: points along a polyline, points beside the road pulled back
onto it."""

from __future__ import annotations

import math

import torch
from helpers import SIM_LANES

from ctt_rl.envs.lanes import (
    aim_along_lanes,
    along_path,
    lane_links,
    near_lane_projection,
    onto_road,
    path_onto_road,
    point_along_polyline,
    value_along,
)
from ctt_rl.geometry import project_to_polyline
from ctt_rl.scene import LaneRelation


def test_point_along_polyline_interpolates_and_extrapolates():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    s = torch.tensor([-1.0, 0.5, 2.0, 4.0])
    want = torch.tensor([[-1.0, 0.0], [0.5, 0.0], [1.0, 1.0], [1.0, 3.0]])
    assert torch.allclose(point_along_polyline(line, s), want)


def test_path_onto_road_keeps_the_cars_sides_on_the_road():
    # lanes at y = 0, 3.5, 7 (3.5 m wide: the road spans y in [-1.75, 8.75]); a car of
    # half width 0.9 m
    width = torch.full((1, 3), 3.5)
    valid = torch.ones(1, 3, dtype=torch.bool)
    x = torch.linspace(20.0, 60.0, 9)

    def path(y: float) -> torch.Tensor:
        return torch.stack([x, torch.full_like(x, y)], -1)[None, None]  # (1, 1, 9, 2)

    # 1.2 m right of the right lane's centre: its right side (-2.1) is off the road, so
    # the path moves to where that side is on the edge (-1.75 + 0.9 = -0.85)
    out = path_onto_road(path(-1.2), SIM_LANES, width, valid, 0.9)
    assert torch.allclose(out[..., 1], torch.full((1, 1, 9), -0.85), atol=1e-4)
    assert torch.allclose(out[..., 0], x)
    # on a lane, and on the line between two lanes (a lane change): unchanged
    for y in (0.0, 1.75, 5.0):
        assert torch.equal(path_onto_road(path(y), SIM_LANES, width, valid, 0.9), path(y))
    # no map: unchanged
    assert torch.equal(
        path_onto_road(path(-3.0), SIM_LANES[:, :0], width[:, :0], valid[:, :0], 0.9),
        path(-3.0),
    )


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


def _reference_near_lanes(xy, lane_xy, lane_valid, count):
    """The torch formulation: nearest points in float64, then project_to_polyline."""
    b, n = xy.shape[:2]
    m, p = lane_xy.shape[1:3]
    d = (xy[:, :, None, None].double() - lane_xy[:, None].double()).norm(dim=-1).amin(-1)
    d = torch.where(lane_valid[:, None], d, math.inf)
    near, lane = d.topk(min(count, m), dim=-1, largest=False, sorted=True)
    rows = torch.arange(b)[:, None, None]
    return project_to_polyline(xy[:, :, None], lane_xy[rows, lane]), lane, torch.isfinite(near)


def test_near_lane_projection_equals_the_torch_formulation():
    g = torch.Generator().manual_seed(0)
    b, n, m, p = 5, 7, 9, 12
    steps = torch.randn(b, m, p, 2, generator=g) * 2 + torch.tensor([3.0, 0.0])
    lane_xy = steps.cumsum(2) + torch.randn(b, m, 1, 2, generator=g) * 20
    lane_xy[0, 2, 4] = lane_xy[0, 2, 3]  # a zero-length segment
    lane_valid = torch.rand(b, m, generator=g) > 0.2
    lane_valid[1, 3:] = False  # fewer valid lanes than candidates
    lane_valid[2] = False  # no valid lane
    xy = torch.randn(b, n, 2, generator=g) * 25
    got, lane, ok = near_lane_projection(xy, lane_xy, lane_valid, count=4)
    want, want_lane, want_ok = _reference_near_lanes(xy, lane_xy, lane_valid, 4)
    assert torch.equal(ok, want_ok)
    assert torch.equal(lane[ok], want_lane[ok])
    assert not bool(lane_valid.gather(1, lane.flatten(1)).view_as(ok)[~ok].any())
    for name, x, y in zip(got._fields, got, want, strict=True):
        assert torch.equal(x[ok], y[ok]), name
    # padding lanes are the invalid ones, lowest index first
    pads = lane[1, 0][~ok[1, 0]].tolist()
    assert pads and pads == [i for i in range(m) if not lane_valid[1, i]][: len(pads)]
    assert lane[2, 0].tolist() == [0, 1, 2, 3]


def test_near_lane_projection_breaks_ties_to_the_lower_lane():
    line = torch.stack([torch.linspace(0, 50, 11), torch.zeros(11)], -1)
    lane_xy = torch.stack([line + torch.tensor([0.0, 3.5]), line, line, line], 0)[None]
    xy = torch.tensor([[[20.0, 1.0]]])
    _, lane, ok = near_lane_projection(xy, lane_xy, torch.ones(1, 4, dtype=torch.bool), 3)
    assert lane[0, 0].tolist() == [1, 2, 3] and bool(ok.all())
    empty = near_lane_projection(xy, lane_xy[:, :0], torch.zeros(1, 0, dtype=torch.bool))
    assert empty[1].shape == (1, 1, 0)


def test_aim_along_lanes_equals_the_torch_formulation():
    g = torch.Generator().manual_seed(1)
    b, n, m, p = 4, 6, 8, 10
    steps = torch.randn(b, m, p, 2, generator=g) + torch.tensor([4.0, 0.0])
    lane_xy = steps.cumsum(2) + torch.randn(b, m, 1, 2, generator=g) * 15
    lane_xy[1, 2, 5] = lane_xy[1, 2, 4]  # a zero-length segment
    lane_valid = torch.rand(b, m, generator=g) > 0.1
    rel = torch.randint(0, 5, (b, m, m), generator=g)
    xy = torch.randn(b, n, 2, generator=g) * 20
    near = near_lane_projection(xy, lane_xy, lane_valid, count=3)
    proj, cand, ok = near
    follow = ok & (torch.rand(ok.shape, generator=g) > 0.3)
    links = lane_links(lane_xy, lane_valid, rel)
    assert lane_links(lane_xy, lane_valid, rel) is links  # kept per map
    aim, has = aim_along_lanes(near, follow, 25.0, lane_xy, links, 4)
    # the torch formulation (IDMPolicy.lane_keep_yaw_rate before the kernel)
    j = torch.where(follow, proj.distance, math.inf).argmin(-1, keepdim=True)
    lane = torch.gather(cand, 2, j)[..., 0]
    s = torch.gather(proj.s, 2, j)[..., 0] + 25.0
    nxt_mask = (rel == LaneRelation.NEXT) & lane_valid[:, None]
    has_next, nxt = nxt_mask.any(-1), nxt_mask.to(torch.float32).argmax(-1)
    lane_len = (lane_xy[:, :, 1:] - lane_xy[:, :, :-1]).norm(dim=-1).sum(-1)
    rows = torch.arange(b)[:, None]
    for _ in range(4):
        move = (s > lane_len[rows, lane]) & has_next[rows, lane]
        s = torch.where(move, s - lane_len[rows, lane], s)
        lane = torch.where(move, nxt[rows, lane], lane)
    assert torch.equal(has, follow.any(-1))
    assert torch.equal(aim, point_along_polyline(lane_xy[rows, lane], s))


def test_along_path_equals_project_value_and_point_along():
    g = torch.Generator().manual_seed(2)
    b, n, t = 6, 5, 9
    path = (torch.randn(b, n, t, 2, generator=g) + torch.tensor([2.0, 0.0])).cumsum(2)
    path[0, 1, 3] = path[0, 1, 2]  # a zero-length segment
    path[1, 2] = path[1, 2, :1]  # a path standing still
    xy = path[:, :, 0] + torch.randn(b, n, 2, generator=g) * 4
    xy[2, 0] = path[2, 0, -1] + 5.0  # beyond the end
    values = torch.rand(b, n, t, generator=g) * 20
    ahead = torch.rand(b, n, generator=g) * 8
    s, value, slope, aim = along_path(xy, path, values, ahead)
    want_s = project_to_polyline(xy, path).s
    want_v, want_slope = value_along(path, values, want_s)
    assert torch.equal(s, want_s)
    assert torch.equal(value, want_v) and torch.equal(slope, want_slope)
    assert torch.equal(aim, point_along_polyline(path, want_s + ahead))
