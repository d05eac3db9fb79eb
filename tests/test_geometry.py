import math

import pytest
import torch

from ctt_rl.geometry import (
    nearest_point_distance,
    polyline_distance,
    polyline_headings,
    project_to_polyline,
    relative_pose,
    resample_polyline,
    rotate,
    wrap_angle,
)


def test_wrap_angle_range_and_identity():
    a = torch.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    assert torch.allclose(torch.sin(w), torch.sin(a), atol=1e-5)
    assert torch.allclose(torch.cos(w), torch.cos(a), atol=1e-5)
    assert float(wrap_angle(torch.tensor(3 * math.pi / 2))) == pytest.approx(-math.pi / 2)


def test_relative_pose_matches_appendix_formula():
    # frame 1 at (1, 1) facing north; 2 at (1, 3) facing west: 2 m straight ahead, turned left
    d = relative_pose(
        torch.tensor([1.0, 1.0]),
        torch.tensor(math.pi / 2),
        torch.tensor([1.0, 3.0]),
        torch.tensor(math.pi),
    )
    assert torch.allclose(d, torch.tensor([2.0, 0.0, 1.0, 0.0]), atol=1e-6)
    # agent to the left of a north-facing frame has dy > 0
    d = relative_pose(
        torch.zeros(2),
        torch.tensor(math.pi / 2),
        torch.tensor([-3.0, 0.0]),
        torch.tensor(math.pi / 2),
    )
    assert torch.allclose(d, torch.tensor([0.0, 3.0, 0.0, 1.0]), atol=1e-6)


def test_relative_pose_is_invariant_to_rigid_motion():
    g = torch.Generator().manual_seed(0)
    p1, p2 = torch.randn(5, 2, generator=g), torch.randn(5, 2, generator=g)
    h1, h2 = torch.randn(5, generator=g), torch.randn(5, generator=g)
    ang, shift = torch.tensor(1.1), torch.tensor([4.0, -7.0])
    a = relative_pose(p1, h1, p2, h2)
    b = relative_pose(rotate(p1, ang) + shift, h1 + ang, rotate(p2, ang) + shift, h2 + ang)
    assert torch.allclose(a, b, atol=1e-5)


def test_projection_on_a_straight_line():
    line = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    pts = torch.tensor([[5.0, 2.0], [15.0, -1.0], [-4.0, 1.0], [25.0, 0.5]])
    p = project_to_polyline(pts, line)
    assert torch.allclose(p.s, torch.tensor([5.0, 15.0, -4.0, 25.0]))
    assert torch.allclose(p.lateral, torch.tensor([2.0, -1.0, 1.0, 0.5]))  # + is left
    assert torch.allclose(
        p.distance, torch.tensor([2.0, 1.0, math.hypot(4, 1), math.hypot(5, 0.5)])
    )
    assert torch.allclose(p.length, torch.full((4,), 20.0))
    assert torch.allclose(p.heading, torch.zeros(4))


def test_projection_on_a_circle_and_broadcasting():
    ang = torch.linspace(0, math.pi / 2, 50)
    arc = torch.stack([10 * torch.cos(ang), 10 * torch.sin(ang)], -1)  # counterclockwise
    p = project_to_polyline(
        torch.tensor([[0.0, 0.0], [12.0 * math.cos(0.5), 12.0 * math.sin(0.5)]]), arc
    )
    assert p.lateral[0] > 9.5  # the centre is on the left of a ccw arc
    assert float(p.lateral[1]) == pytest.approx(-2.0, abs=0.05)
    assert float(p.s[1]) == pytest.approx(5.0, abs=0.05)
    assert float(p.heading[1]) == pytest.approx(0.5 + math.pi / 2, abs=0.05)
    # (K, 1, 2) points against (L, P, 2) lines -> (K, L)
    lines = torch.stack([arc, arc + 1.0, arc * 2])
    out = project_to_polyline(torch.randn(7, 1, 2), lines[None])
    assert out.s.shape == (7, 3) and out.length.shape == (7, 3)


def test_polyline_distance_is_the_projections_distance_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    lines = torch.randn(5, 8, 2, generator=g).cumsum(-2) * 4
    lines[1, 3] = lines[1, 2]  # a repeated point (zero-length segment)
    pts = torch.randn(9, 1, 2, generator=g) * 10
    want = project_to_polyline(pts, lines[None]).distance
    got = polyline_distance(pts, lines[None])
    assert got.shape == (9, 5) and torch.equal(got, want)
    assert float(polyline_distance(torch.tensor([5.0, 2.0]), torch.tensor([[0.0, 0], [9, 0]]))) == 2


@pytest.mark.parametrize(
    ("pts_shape", "line_shape"),
    [
        ((9, 2), (8, 2)),
        ((7, 1, 2), (1, 5, 8, 2)),
        ((3, 4, 1, 2), (3, 1, 6, 5, 2)),
        ((2,), (4, 6, 2)),
    ],
)
def test_compiled_projection_is_the_torch_one_bit_for_bit(pts_shape, line_shape) -> None:
    """The compiled loop (float32, no gradient) against the torch operations, with
    repeated points, a single-point polyline, ties, NaN and infinite points."""
    from ctt_rl.polylines import _project_torch

    g = torch.Generator().manual_seed(sum(pts_shape) + sum(line_shape))
    lines = torch.randn(*line_shape, generator=g).cumsum(-2) * 4
    flat = lines.view(-1, line_shape[-2], 2)
    flat[0, 3] = flat[0, 2]  # a zero-length segment
    if flat.shape[0] > 2:
        flat[1] = 3.0  # a polyline that is one point repeated: every segment ties
        flat[2, 1, 0] = float("nan")
    pts = torch.randn(*pts_shape, generator=g) * 10
    if pts.dim() > 1:
        flat_pts = pts.view(-1, 2)
        flat_pts[0] = float("nan")
        flat_pts[-1, 0] = float("inf")
        flat_pts[1] = flat[0, 2, :] if line_shape[:-2] == pts_shape[:-1] else flat_pts[1]
    got = project_to_polyline(pts, lines)
    want = _project_torch(pts, lines)
    for name, a, b in zip(got._fields, got, want, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), name
        assert torch.equal(a.isnan(), b.isnan()), name
    # with a gradient asked for, the torch path runs and differentiates
    q = pts.clone().requires_grad_(True)
    project_to_polyline(q, lines).lateral.nan_to_num(0.0, 0.0, 0.0).sum().backward()
    assert q.grad is not None


def test_resample_polyline_equal_spacing():
    line = torch.tensor([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    r = resample_polyline(line, 8)
    gaps = (r[1:] - r[:-1]).norm(dim=-1)
    assert r.shape == (8, 2) and torch.allclose(gaps, torch.full((7,), 1.0), atol=1e-5)
    assert torch.equal(r[0], line[0]) and torch.allclose(r[-1], line[-1])
    with pytest.raises(ValueError, match="distinct"):
        resample_polyline(torch.zeros(3, 2), 5)


def test_polyline_headings():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert torch.allclose(polyline_headings(line), torch.tensor([0.0, math.pi / 2, math.pi / 2]))


def test_a_repeated_point_is_a_point_not_a_magnet():
    # a zero-length segment has no direction; it used to give distance 0 to every point
    line = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    pts = torch.tensor([[100.0, 50.0], [5.0, 8.0], [15.0, -6.0], [10.0, 3.0]])
    p = project_to_polyline(pts, line)
    want = torch.tensor([math.hypot(80.0, 50.0), 8.0, 6.0, 3.0])
    assert torch.allclose(p.distance, want)
    assert torch.allclose(p.s, torch.tensor([100.0, 5.0, 15.0, 10.0]))
    assert torch.allclose(p.lateral, torch.tensor([50.0, 8.0, -6.0, 3.0]))
    # a polyline that is one point repeated: the distance to that point
    one = project_to_polyline(torch.tensor([33.0, 43.0]), torch.full((5, 2), 3.0))
    assert torch.allclose(one.distance, torch.tensor(50.0))


def test_nearest_point_distance_is_the_torch_formulation_bit_for_bit():
    g = torch.Generator().manual_seed(1)
    lines = torch.randn(3, 6, 7, 2, generator=g).cumsum(-2) * 5
    lines[0, 2, 4] = lines[0, 2, 3]  # a zero-length segment
    pts = torch.randn(3, 11, 2, generator=g) * 15
    ok = torch.rand(3, 11, generator=g) < 0.6
    ok[2] = False  # a scene with no valid point: inf
    want = polyline_distance(pts[:, None], lines[:, :, None])  # (B, M, A)
    want = torch.where(ok[:, None], want, math.inf).amin(-1)
    got = nearest_point_distance(pts, ok, lines)
    assert torch.equal(got, want) and torch.isinf(got[2]).all()
    with pytest.raises(TypeError, match="float32"):
        nearest_point_distance(pts.double(), ok, lines)
