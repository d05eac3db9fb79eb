import math

import pytest
import torch

torch.set_num_threads(1)

from helpers import NUM_HIST, make_scene, straight_lanes, track  # noqa: E402

from ctt_rl.envs.lanes import near_lane_projection, onto_road, point_along_polyline  # noqa: E402
from ctt_rl.envs.sim import Scripted, step, step_unicycle  # noqa: E402
from ctt_rl.envs.state import (  # noqa: E402
    DEFAULT_SIM_CONFIG,
    SimConfig,
    SimState,
    SimStateValidationError,
    lane_candidates,
)
from ctt_rl.envs.tracking import track_trajectory, ttc  # noqa: E402
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, rollout, yaw_rate_limit  # noqa: E402
from ctt_rl.scene import collate  # noqa: E402

DT = 0.1
LANES = straight_lanes()[0][None, :, :, :2].contiguous()  # (1, 3, 20, 2): y = 0, 3.5, 7


def state_of(xy, heading, speed, lanes=LANES, **kw) -> SimState:
    xy = torch.as_tensor(xy, dtype=torch.float32)
    if xy.dim() == 2:
        xy = xy[None]
    b, n = xy.shape[:2]
    heading = torch.as_tensor(heading, dtype=torch.float32).expand(b, n)
    speed = torch.as_tensor(speed, dtype=torch.float32).expand(b, n)
    lanes = None if lanes is None else lanes.expand(b, *lanes.shape[1:])
    return SimState.create(xy, heading, speed, lane_xy=lanes, **kw)


def zeros(state: SimState) -> torch.Tensor:
    return torch.zeros_like(state.speed)


def run(state, accel, yaw_rate, steps, config=DEFAULT_SIM_CONFIG):
    out = [state]
    for _ in range(steps):
        out.append(step(out[-1], accel, yaw_rate, DT, config))
    return out


# ---------------------------------------------------------------------------- state
def test_from_scene_takes_current_frame():
    a = make_scene(torch.stack([track(0, 0, 10), track(20, 3.5, 8)]))
    valid = torch.ones(1, 26, dtype=torch.bool)
    valid[0, NUM_HIST - 1] = False
    b = make_scene(track(5, 7, 12)[None], valid=valid)
    batch = collate([a, b])
    s = SimState.from_scene(batch)
    c = NUM_HIST - 1
    assert s.xy.shape == (2, 2, 2) and s.lane_xy.shape == (2, 3, 20, 2)
    assert torch.equal(s.valid, torch.tensor([[True, True], [False, False]]))
    assert torch.allclose(s.xy[0], batch.agent_xy[0, :, c])
    assert torch.allclose(s.speed[0], torch.tensor([10.0, 8.0]), atol=1e-4)
    assert torch.equal(s.xy[1], torch.zeros(2, 2))
    assert torch.allclose(s.accel[0], torch.zeros(2), atol=1e-3)
    assert torch.equal(s.t, torch.zeros(2, dtype=torch.int64))
    assert not s.crashed.any() and not s.off_road.any()
    assert torch.equal(s.lane_relation, batch.lane_relation)
    single = SimState.from_scene(a)
    assert torch.equal(single.xy, s.xy[:1])


def test_validation_rejects_bad_tensors():
    s = state_of([[0.0, 0.0], [10.0, 0.0]], 0.0, 5.0)
    with pytest.raises(SimStateValidationError, match="non-finite"):
        s.replace(speed=torch.tensor([[1.0, math.nan]]))
    with pytest.raises(SimStateValidationError, match="dtype"):
        s.replace(speed=s.speed.double())
    with pytest.raises(SimStateValidationError, match="disagrees"):
        s.replace(heading=torch.zeros(1, 3))
    with pytest.raises(SimStateValidationError, match="shape"):
        s.replace(xy=torch.zeros(1, 2, 3))
    with pytest.raises(TypeError):
        s.to(torch.float64)


def test_generic_ops():
    s = SimState.cat([state_of([[float(b), 0.0]], 0.0, 1.0) for b in range(3)])
    assert s.batch_size == 3 and s.num_agents == 1 and s.num_lanes == 3
    one = s.index(1)
    assert one.batch_size == 1 and float(one.xy[0, 0, 0]) == 1.0
    assert float(s.index(-1).xy[0, 0, 0]) == 2.0
    assert s.index(torch.tensor([True, False, True])).batch_size == 2
    assert s.to("cpu").xy.device.type == "cpu"
    moved = step(s, zeros(s) + 1, zeros(s), DT)
    mixed = s.where(torch.tensor([True, False, False]), moved)
    assert torch.equal(mixed.t, torch.tensor([1, 0, 0]))
    assert torch.equal(mixed.xy[1:], s.xy[1:]) and torch.equal(mixed.xy[0], moved.xy[0])
    with pytest.raises(IndexError):
        s.index(3)


def test_lane_candidates_are_computed_once_per_state_and_stay_right():
    s = state_of([[0.0, 0.2], [30.0, 6.0]], 0.0, 5.0)
    first = lane_candidates(s)
    assert lane_candidates(s) is first  # kept on the state
    nxt = step(s, zeros(s), zeros(s), DT)
    kept = lane_candidates(nxt)  # the step's off-road test computed it already
    fresh = near_lane_projection(nxt.xy, nxt.lane_xy, nxt.lane_valid)
    for got, want in zip((*kept[0], *kept[1:]), (*fresh[0], *fresh[1:]), strict=True):
        assert torch.equal(got, want)
    assert torch.equal(kept[1][0, :, 0], torch.tensor([0, 2]))  # nearest: y = 0 and y = 7
    # an in-place move is seen: the candidates are computed again
    nxt.xy[0, 0, 1] = 7.0
    moved = lane_candidates(nxt)
    assert moved is not kept and int(moved[1][0, 0, 0]) == 2
    # where() with an all-true or all-false mask returns a state that keeps its candidates
    assert s.where(torch.tensor([False]), nxt) is s
    assert s.where(torch.tensor([True]), nxt) is nxt


def test_where_mixes_the_lane_candidates_of_both_states():
    xy = torch.tensor(
        [[[0.0, 0.2], [30.0, 6.0]], [[5.0, 3.0], [50.0, 0.5]], [[9.0, 7.2], [1.0, 1.0]]]
    )
    s = state_of(xy, 0.3, 5.0)
    nxt = step(s, zeros(s) + 1.0, zeros(s) + 0.4, 10 * DT)
    lane_candidates(s), lane_candidates(nxt)  # both hold theirs
    mask = torch.tensor([True, False, True])
    mixed = s.where(mask, nxt)
    kept = mixed.__dict__["_lane_candidates"][1]  # carried over, not computed
    fresh = near_lane_projection(mixed.xy, mixed.lane_xy, mixed.lane_valid)
    for got, want in zip((*kept[0], *kept[1:]), (*fresh[0], *fresh[1:]), strict=True):
        assert torch.equal(got, want)
    assert lane_candidates(mixed) is kept
    # without candidates on one side the mixed state computes its own when asked
    made = state_of(xy + 1.0, 0.0, 5.0)
    assert lane_candidates(made) is made.__dict__["_lane_candidates"][1]  # create() kept its
    # replace() keeps them only while positions and map are the same tensors
    assert lane_candidates(made.replace(speed=made.speed + 1)) is lane_candidates(made)
    shifted = made.replace(xy=made.xy + 5.0)
    assert "_lane_candidates" not in shifted.__dict__
    bare = SimState(**made.tensors())
    other = s.where(mask, bare)
    assert "_lane_candidates" not in other.__dict__
    got = lane_candidates(other)
    assert torch.equal(got[1], near_lane_projection(other.xy, other.lane_xy, other.lane_valid)[1])


# ---------------------------------------------------------------------------- physics
def test_straight_line_analytic():
    h, v0, a = 0.7, 5.0, 1.0
    s = state_of([[2.0, -1.0]], h, v0)
    states = run(s, zeros(s) + a, zeros(s), 30)
    for k, st in enumerate(states):
        t = k * DT
        dist = v0 * t + 0.5 * a * t * t
        want = torch.tensor([2.0 + dist * math.cos(h), -1.0 + dist * math.sin(h)])
        assert torch.allclose(st.xy[0, 0], want, atol=1e-4)
        assert abs(float(st.speed[0, 0]) - (v0 + a * t)) < 1e-4
        assert abs(float(st.progress[0, 0]) - dist) < 1e-3
        assert abs(float(st.heading[0, 0]) - h) < 1e-6
        assert int(st.t[0]) == k
    assert torch.allclose(states[-1].accel, torch.tensor([[a]]), atol=1e-3)


def test_step_unicycle_is_one_rollout_step():
    g = torch.Generator().manual_seed(0)
    xy, h, v = torch.randn(5, 2, generator=g), torch.randn(5, generator=g), torch.rand(5) * 20
    a, w = torch.randn(5, generator=g) * 5, torch.randn(5, generator=g)
    p1, h1, v1 = step_unicycle(xy, h, v, a, w, DT)
    p2, h2, v2 = rollout(xy, h, v, a[:, None], w[:, None], DT)
    assert torch.equal(p1, p2[:, 0]) and torch.equal(h1, h2[:, 0]) and torch.equal(v1, v2[:, 0])


def test_bounds_respected():
    s = state_of([[0.0, 0.0], [0.0, 50.0], [0.0, 100.0]], 0.0, torch.tensor([[28.0, 10.0, 1.0]]))
    accel = torch.tensor([[100.0, 0.0, -100.0]])
    yaw = torch.tensor([[0.0, 10.0, 0.0]])
    states = run(s, accel, yaw, 20, SimConfig())
    lo, hi = DEFAULT_BOUNDS.accel
    for prev, st in zip(states, states[1:], strict=False):
        assert (st.accel >= lo - 1e-4).all() and (st.accel <= hi + 1e-4).all()
        assert (st.speed <= DEFAULT_BOUNDS.speed[1]).all()
        assert (st.speed >= DEFAULT_BOUNDS.speed[0]).all()
        dpsi = (st.heading[0, 1] - prev.heading[0, 1]).abs()
        assert float(dpsi) <= float(yaw_rate_limit(prev.speed[0, 1])) * DT + 1e-5
    assert float(states[1].accel[0, 0]) == pytest.approx(4.0, abs=1e-3)
    assert float(states[-1].speed[0, 0]) == pytest.approx(30.0)
    assert float(states[1].accel[0, 2]) == pytest.approx(-6.0, abs=1e-3)
    assert float(states[-1].speed[0, 2]) == pytest.approx(-10.0)  # reversing, bounded


def test_control_shape_checked():
    s = state_of([[0.0, 0.0]], 0.0, 1.0)
    with pytest.raises(ValueError, match="must be"):
        step(s, torch.zeros(2), torch.zeros(1, 1), DT)
    with pytest.raises(ValueError, match="positive"):
        step(s, zeros(s), zeros(s), 0.0)


# ---------------------------------------------------------------------------- events
def test_crash_detection_is_sticky_and_stops():
    s = state_of([[0.0, 0.0], [20.0, 0.0], [0.0, 7.0]], torch.tensor([[0.0, math.pi, 0.0]]), 5.0)
    states = run(s, zeros(s), zeros(s), 40)
    crashed = torch.stack([st.crashed[0] for st in states])  # (41, 3)
    first = int(crashed[:, 0].float().argmax())
    # centres 20 - 10 t apart, boxes 4.5 long: overlap from t > 1.55 s
    assert first == 16
    assert crashed[first:, :2].all() and not crashed[:first].any()
    assert not crashed[:, 2].any()
    after = states[first:]
    for st in after:
        assert torch.equal(st.xy[0, :2], states[first].xy[0, :2])
        if st is not states[first]:
            assert torch.equal(st.speed[0, :2], torch.zeros(2))
            assert torch.equal(st.accel[0, :2], torch.zeros(2))
    assert float(states[-1].xy[0, 2, 0]) > 15.0  # the bystander keeps driving


def test_off_road_per_step():
    s = state_of([[0.0, 7.0]], math.pi / 2, 2.0)  # northwards off the left lane (y = 7)
    states = run(s, zeros(s), zeros(s), 20)
    off = [bool(st.off_road[0, 0]) for st in states]
    # lane half-width 1.75 + margin 1.0: off road once y > 9.75 (y = 7 + 0.2 k)
    assert off == [False] * 14 + [True] * 7
    back = states[-1].replace(heading=torch.tensor([[-math.pi / 2]]))
    back_states = run(back, zeros(back), zeros(back), 10)
    assert bool(back_states[0].off_road[0, 0]) and not bool(back_states[-1].off_road[0, 0])
    # driving past the end of the lanes (x1 = 170) is off road as well
    end = state_of([[160.0, 0.0]], 0.0, 10.0)
    end_states = run(end, zeros(end), zeros(end), 20)
    off_end = [bool(st.off_road[0, 0]) for st in end_states]
    assert off_end.index(True) == 13  # x = 160 + k > 172.75
    # a larger margin keeps it on the road longer
    far = run(s, zeros(s), zeros(s), 20, SimConfig(off_road_margin=3.0))
    assert not any(bool(st.off_road[0, 0]) for st in far)  # y <= 11 < 11.75
    # no map: nobody is off road
    nomap = state_of([[0.0, 100.0]], 0.0, 1.0, lanes=None)
    assert nomap.num_lanes == 0 and not step(nomap, zeros(nomap), zeros(nomap), DT).off_road.any()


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
    out = onto_road(pts, LANES, width, valid, inset=0.5)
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


def test_invalid_agents_never_move_or_collide():
    valid = torch.tensor([[True, False, True]])
    s = state_of([[0.0, 0.0], [10.0, 0.0], [30.0, 7.0]], 0.0, 10.0, valid=valid)
    g = torch.Generator().manual_seed(1)
    st = s
    for _ in range(30):
        accel = torch.randn(1, 3, generator=g) * 3
        accel[0, 1] = math.nan  # controls of invalid agents are ignored
        st = step(st, accel.abs(), torch.randn(1, 3, generator=g) * 0.01, DT)
        assert torch.equal(st.xy[0, 1], s.xy[0, 1])
        assert not st.crashed.any() and not st.off_road[0, 1]
    for name in ("heading", "speed", "accel", "progress"):
        assert torch.equal(getattr(st, name)[0, 1], getattr(s, name)[0, 1])
    assert float(st.xy[0, 0, 0]) > 30.0  # drove through the invalid agent's spot
    assert math.isinf(float(ttc(s)[0, 0])) and math.isinf(float(ttc(s)[0, 1]))


# ---------------------------------------------------------------------------- batching
def random_batch(b: int, n: int, seed: int) -> SimState:
    g = torch.Generator().manual_seed(seed)
    xy = torch.stack([torch.rand(b, n, generator=g) * 150, torch.rand(b, n, generator=g) * 7], -1)
    heading = (torch.rand(b, n, generator=g) - 0.5) * 0.4
    speed = torch.rand(b, n, generator=g) * 20
    valid = torch.rand(b, n, generator=g) > 0.2
    # scene 0: agent 1 starts 3 m behind agent 0 in its lane, much faster (a crash)
    xy[0, 1] = xy[0, 0] - torch.tensor([3.0, 0.0])
    heading[0, 1], speed[0, 1], speed[0, 0] = heading[0, 0], 20.0, 0.0
    valid[0, :2] = True
    lanes = LANES.expand(b, -1, -1, -1)
    return SimState.create(xy, heading, speed, valid=valid, lane_xy=lanes)


def controls(b: int, n: int, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(steps, b, n, generator=g) * 3, torch.randn(steps, b, n, generator=g) * 0.3


def test_batched_equals_single_scenes():
    s = random_batch(3, 5, seed=2)
    accel, yaw = controls(3, 5, 60, seed=3)
    batched = s
    singles = [s.index(i) for i in range(3)]
    for k in range(60):
        batched = step(batched, accel[k], yaw[k], DT)
        singles = [
            step(x, accel[k, i : i + 1], yaw[k, i : i + 1], DT) for i, x in enumerate(singles)
        ]
    joined = SimState.cat(singles)
    for name, value in batched.tensors().items():
        other = getattr(joined, name)
        if value.is_floating_point():
            assert torch.allclose(value, other, atol=1e-6), name
        else:
            assert torch.equal(value, other), name
    assert batched.crashed[0, :2].all()  # the batch exercises the crash path


def test_deterministic():
    accel, yaw = controls(2, 4, 50, seed=5)

    def go() -> SimState:
        st = random_batch(2, 4, seed=4)
        for k in range(50):
            st = step(st, accel[k], yaw[k], DT)
        return st

    a, b = go(), go()
    for name, value in a.tensors().items():
        assert torch.equal(value, getattr(b, name)), name


def test_random_control_soak_stays_finite():
    st = random_batch(4, 8, seed=6)
    g = torch.Generator().manual_seed(7)
    for _ in range(1000):
        accel = torch.randn(4, 8, generator=g) * 4
        yaw = torch.randn(4, 8, generator=g)
        st = step(st, accel, yaw, DT)  # SimState validation rejects any NaN / inf
    for value in st.tensors().values():
        if value.is_floating_point():
            assert torch.isfinite(value).all()
    assert torch.equal(st.t, torch.full((4,), 1000))
    assert not torch.isnan(ttc(st)).any()  # ttc may be inf, never NaN


# ---------------------------------------------------------------------------- control
def test_point_along_polyline_interpolates_and_extrapolates():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    s = torch.tensor([-1.0, 0.5, 2.0, 4.0])
    want = torch.tensor([[-1.0, 0.0], [0.5, 0.0], [1.0, 1.0], [1.0, 3.0]])
    assert torch.allclose(point_along_polyline(line, s), want)


def follow(target_xy, start_xy, start_heading, speed, steps=40, target_speed=None):
    st = state_of(start_xy[None], start_heading, speed, lanes=None)
    states = [st]
    for _ in range(steps):
        a, w = track_trajectory(st, target_xy[None, None], target_speed, DT)
        st = step(st, a, w, DT)
        states.append(st)
    return states


def test_track_straight_reference():
    h, v = 0.3, 10.0
    k = torch.arange(1, 81, dtype=torch.float32)
    u = torch.tensor([math.cos(h), math.sin(h)])
    ref = (v * DT * k)[:, None] * u
    normal = torch.tensor([-math.sin(h), math.cos(h)])
    states = follow(ref, torch.zeros(2), h, v)
    err = [abs(float(st.xy[0, 0] @ normal)) for st in states]
    assert max(err) < 0.3
    assert abs(float(states[-1].speed[0, 0]) - v) < 0.2
    # from a 1 m lateral offset it converges
    states = follow(ref, normal * 1.0, h, v)
    err = [abs(float(st.xy[0, 0] @ normal)) for st in states]
    assert err[-1] < 0.3 and max(err) <= 1.0 + 1e-4


def test_track_curved_reference():
    r, v = 30.0, 8.0  # constant curvature 1/30, yaw rate 0.27 rad/s
    k = torch.arange(1, 81, dtype=torch.float32)
    ang = v * DT * k / r
    ref = torch.stack([r * torch.sin(ang), r * (1 - torch.cos(ang))], -1)  # CCW from origin
    states = follow(ref, torch.zeros(2), 0.0, v)
    centre = torch.tensor([0.0, r])
    err = [abs(float((st.xy[0, 0] - centre).norm()) - r) for st in states]
    assert max(err) < 0.3
    assert abs(float(states[-1].speed[0, 0]) - v) < 0.2
    assert float(states[-1].progress[0, 0]) == pytest.approx(40 * v * DT, rel=0.02)


def test_track_speed_profile():
    k = torch.arange(1, 81, dtype=torch.float32)
    t = k * DT
    v_ref = (5.0 + 1.0 * t).clamp_max(9.0)  # accelerate at 1 m/s² then hold
    x = torch.cumsum(v_ref * DT, 0)
    ref = torch.stack([x, torch.zeros_like(x)], -1)
    states = follow(ref, torch.zeros(2), 0.0, 5.0, steps=60, target_speed=v_ref[None, None])
    speeds = torch.tensor([float(st.speed[0, 0]) for st in states])
    assert abs(float(speeds[-1]) - 9.0) < 0.2
    assert (speeds <= 9.0 + 0.2).all()
    # during the ramp it accelerates at about the reference rate
    assert float(states[20].accel[0, 0]) == pytest.approx(1.0, abs=0.3)


def test_track_trajectory_shapes_checked():
    s = state_of([[0.0, 0.0]], 0.0, 1.0)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 1, 1, 2), None, DT)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 2, 5, 2), None, DT)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 1, 5, 2), torch.zeros(1, 1, 4), DT)


# ---------------------------------------------------------------------------- ttc
def test_ttc_known_values():
    xy = [[0.0, 0.0], [30.0, 0.0], [10.0, 3.5], [-20.0, 0.0], [50.0, 0.5]]
    speed = torch.tensor([[10.0, 5.0, 0.0, 30.0, 5.0]])
    s = state_of(xy, 0.0, speed)
    out = ttc(s)[0]
    assert float(out[0]) == pytest.approx((30 - 4.5) / 5)  # leader 1, not the one in lane 3.5
    assert math.isinf(float(out[1]))  # agent 4 ahead at the same speed
    assert math.isinf(float(out[2]))  # stationary, nothing ahead in its lane
    assert float(out[3]) == pytest.approx((20 - 4.5) / 20)  # closing on agent 0
    assert math.isinf(float(out[4]))
    # oncoming agent: closing speed adds up
    s2 = state_of([[0.0, 0.0], [40.0, 0.0]], torch.tensor([[0.0, math.pi]]), 10.0)
    assert float(ttc(s2)[0, 0]) == pytest.approx((40 - 4.5) / 20, rel=1e-5)
    # overlapping boxes: zero
    s3 = state_of([[0.0, 0.0], [3.0, 0.0]], 0.0, 0.0)
    assert float(ttc(s3)[0, 0]) == 0.0


def test_scripted_agents_follow_their_script_and_collide():
    """A replayed agent takes its logged pose (controls ignored), keeps moving when hit,
    and disappears when its log ends; collisions are checked at the scripted poses."""
    s = state_of([[0.0, 0.0], [30.0, 0.0]], torch.tensor([[0.0, 0.0]]), 0.0)  # both parked
    mask = torch.tensor([[False, True]])
    states = [s]
    for t in range(1, 8):
        x = 30.0 - 5.0 * t  # the scripted car backs into the parked one at 25 m/s
        script = Scripted(
            mask=mask,
            xy=torch.tensor([[[0.0, 0.0], [x, 0.0]]]),
            heading=torch.zeros(1, 2),
            speed=torch.tensor([[0.0, -25.0]]),
            valid=torch.tensor([[True, t < 7]]),
        )
        accel = torch.tensor([[0.0, 9.0]])  # ignored for the scripted car
        states.append(step(states[-1], accel, zeros(s), 0.2, scripted=script))
    xs = [float(st.xy[0, 1, 0]) for st in states[1:6]]
    assert xs == [25.0, 20.0, 15.0, 10.0, 5.0]  # the requested accel of 9 m/s² is ignored
    assert float(states[1].progress[0, 1]) == pytest.approx(5.0)
    # boxes of 4.5 m overlap once the centres are closer than 4.5 m: at x = 0 (t = 6)
    assert not states[5].crashed.any() and states[6].crashed[0].all()
    assert not bool(states[7].valid[0, 1]) and not bool(states[7].crashed[0, 1])
    assert float(states[7].xy[0, 0, 0]) == 0.0  # the parked car stays
