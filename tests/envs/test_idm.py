import math

import pytest
import torch

torch.set_num_threads(1)

from ctt_rl.envs.idm import (  # noqa: E402
    GUARD_PARAMS,
    IDMParams,
    IDMPolicy,
    find_conflict_leader,
    find_leader,
    find_path_leader,
    guard_accel,
    idm_accel,
    idm_equilibrium_gap,
    path_corridor_reach,
)
from ctt_rl.envs.sim import step  # noqa: E402
from ctt_rl.envs.state import SimState  # noqa: E402
from ctt_rl.scene import LaneRelation  # noqa: E402

DT = 0.1


def straight(ys=(0.0,), x0=-50.0, x1=2000.0, points=60, reverse=()) -> torch.Tensor:
    """``(1, M, P, 2)`` lanes along x (eastbound unless listed in ``reverse``)."""
    x = torch.linspace(x0, x1, points)
    lanes = []
    for m, y in enumerate(ys):
        lane = torch.stack([x, torch.full_like(x, y)], -1)
        lanes.append(lane.flip(0) if m in reverse else lane)
    return torch.stack(lanes)[None]


def make(xy, speed, heading=0.0, lanes=None, **kw) -> SimState:
    xy = torch.as_tensor(xy, dtype=torch.float32)[None]
    n = xy.shape[1]
    heading = torch.as_tensor(heading, dtype=torch.float32).expand(1, n)
    speed = torch.as_tensor(speed, dtype=torch.float32).expand(1, n)
    return SimState.create(xy, heading, speed, lane_xy=straight() if lanes is None else lanes, **kw)


def simulate(state: SimState, policy: IDMPolicy, steps: int) -> list[SimState]:
    out = [state]
    for _ in range(steps):
        a, w = policy.act(out[-1])
        out.append(step(out[-1], a, w, DT))
    return out


def gap(st: SimState, i: int = 0, j: int = 1) -> float:
    return float(st.xy[0, j, 0] - st.xy[0, i, 0]) - 4.5


# ---------------------------------------------------------------------------- IDM law
def test_idm_formula_known_values():
    p = IDMParams(desired_speed=20.0)
    free = make([[0.0, 0.0]], 0.0)
    assert float(idm_accel(free, p)[0, 0]) == pytest.approx(1.5)
    at_v0 = make([[0.0, 0.0]], 20.0)
    assert float(idm_accel(at_v0, p)[0, 0]) == pytest.approx(0.0, abs=1e-5)
    # follower 10 m/s, leader 8 m/s, centres 30 m apart: s = 25.5, dv = 2
    s = make([[0.0, 0.0], [30.0, 0.0]], torch.tensor([[10.0, 8.0]]))
    s_star = 2.0 + 10 * 1.5 + 10 * 2 / (2 * math.sqrt(1.5 * 2.0))
    want = 1.5 * (1 - (10 / 20) ** 4 - (s_star / 25.5) ** 2)
    assert float(idm_accel(s, p)[0, 0]) == pytest.approx(want, rel=1e-5)
    lead = find_leader(s)
    assert lead.index.tolist() == [[1, -1]] and lead.exists.tolist() == [[True, False]]
    assert float(lead.gap[0, 0]) == pytest.approx(25.5) and math.isinf(float(lead.gap[0, 1]))
    assert float(lead.speed[0, 0]) == pytest.approx(8.0)


def test_guard_accel_known_values():
    p = GUARD_PARAMS  # T = 0.6 s, s0 = 1 m, a_max = 1.5, b = 3
    # follower 20 m/s behind a car at 20 m/s, 20 m bumper to bumper: no need to brake
    s = make([[0.0, 0.0], [24.5, 0.0]], torch.tensor([[20.0, 20.0]]))
    cap = guard_accel(s, p, DT)
    assert float(cap[0, 0]) == pytest.approx(1.5 * (1 - (13.0 / 20.0) ** 2), rel=1e-5)
    assert math.isinf(float(cap[0, 1]))  # the leader has nobody ahead
    # the same car ahead standing still: IDM's closing term brakes hard
    s = make([[0.0, 0.0], [24.5, 0.0]], torch.tensor([[20.0, 0.0]]))
    s_star = 1.0 + 20 * 0.6 + 20 * 20 / (2 * math.sqrt(1.5 * 3.0))
    want = max(1.5 * (1 - (s_star / 20.0) ** 2), -20 / DT)
    assert float(guard_accel(s, p, DT)[0, 0]) == pytest.approx(want, rel=1e-5)
    assert float(guard_accel(s, p)[0, 0]) < -10


def test_leader_corridor_and_direction():
    # corridor half-width (1.8 + 1.8) / 2 + 0.5 = 2.3 m
    near = make([[0.0, 0.0], [30.0, 2.0]], 10.0)
    far = make([[0.0, 0.0], [30.0, 2.5]], 10.0)
    behind = make([[0.0, 0.0], [-10.0, 0.0]], 10.0)
    assert bool(find_leader(near).exists[0, 0])
    assert not bool(find_leader(far).exists[0, 0])
    assert not bool(find_leader(behind).exists[0, 0])
    assert bool(find_leader(behind).exists[0, 1])
    # the nearest of two candidates, ignoring an invalid one
    valid = torch.tensor([[True, True, True, False]])
    s = make([[0.0, 0.0], [50.0, 0.0], [25.0, 0.3], [10.0, 0.0]], 10.0, valid=valid)
    assert int(find_leader(s).index[0, 0]) == 2
    p = IDMParams(desired_speed=10.0)
    assert float(idm_accel(s, p)[0, 3]) == 0.0  # invalid agents get no control


def test_the_corridor_ends_where_the_path_leaves_it():
    # car 0 stands turned 30° left across its lane, its path going straight east; car 1
    # stands nose to nose with it 10 m up its heading, in the oncoming lane
    h = math.pi / 6
    st = make([[0.0, 0.0], [10 * math.cos(h), 10 * math.sin(h)]], 0.0, [h, h + math.pi])
    x = torch.linspace(0.0, 40.0, 41)
    east = torch.stack([x, torch.zeros_like(x)], -1)
    path = torch.stack([east, st.xy[0, 1] + 0 * east])[None]  # car 1's path: it stays
    reach = path_corridor_reach(st, path)
    # the first path point more than w + 0.5 = 2.3 m to the side: x = 5 m (x sin 30° > 2.3)
    assert reach[0, 0].item() == pytest.approx(5 * math.cos(h), abs=1e-5)
    assert int(find_leader(st).index[0, 0]) == 1
    assert not bool(find_leader(st, reach=reach).exists[0, 0])
    # a path along the heading never leaves the corridor: the leader stays
    ahead = torch.stack([x * math.cos(h), x * math.sin(h)], -1)
    reach = path_corridor_reach(st, torch.stack([ahead, ahead])[None])
    assert math.isinf(reach[0, 0].item())
    assert int(find_leader(st, reach=reach).index[0, 0]) == 1


def test_path_leader_follows_a_turning_path_and_sees_cars_that_entered_it():
    # agent 0 at the origin heading east plans a left quarter circle of radius 20 m
    ang = torch.linspace(-math.pi / 2, 0.0, 21)
    arc = torch.stack([20 * torch.cos(ang), 20 + 20 * torch.sin(ang)], -1)  # (0,0) -> (20,20)
    on_arc = [20 * math.cos(-math.pi / 4), 20 + 20 * math.sin(-math.pi / 4)]  # 45 deg round
    s = make([[0.0, 0.0], on_arc, [30.0, 0.0], [-8.0, 0.0]], [10.0, 4.0, 10.0, 10.0])
    n = 4
    paths = torch.zeros(1, n, 21, 2)
    paths[0, 0] = arc
    for j in range(1, n):  # the others drive straight east
        paths[0, j] = s.xy[0, j] + torch.stack([torch.linspace(0, 40, 21), torch.zeros(21)], -1)
    lead = find_path_leader(s, paths)
    # the car on the bend is agent 0's leader, 5 * pi m along the arc, bumper to bumper;
    # the car straight ahead is off the path; the straight corridor sees only it
    assert int(lead.index[0, 0]) == 1
    assert float(lead.gap[0, 0]) == pytest.approx(20 * math.pi / 4 - 4.5, abs=0.1)
    # agent 1 heads east where the path points north-east: its speed along the path
    # (the nearest of 20 segments: within 2.25 deg of 45 deg)
    assert float(lead.speed[0, 0]) == pytest.approx(4.0 * math.cos(math.pi / 4), abs=0.12)
    assert int(find_leader(s).index[0, 0]) == 2
    # agent 3, behind agent 0 on its straight path, has agent 0 as leader; 2 has none
    assert int(lead.index[0, 3]) == 0 and float(lead.gap[0, 3]) == pytest.approx(8.0 - 4.5)
    assert not bool(lead.exists[0, 2]) and float(lead.gap[0, 2]) == math.inf
    # a car that has entered the path from the side (a merge) is a leader once its box
    # is inside the corridor, not before: turned 0.3 rad towards the path, it reaches
    # sin(0.3) 4.5 / 2 + cos(0.3) 1.8 / 2 = 1.52 m across it, so its centre must be within
    # 1.8 / 2 + 1.52 + 0.5 = 2.92 m of the path
    straight_path = torch.stack([torch.linspace(0, 60, 21), torch.zeros(21)], -1)
    for dy, seen in ((2.8, True), (3.0, False)):
        m = make([[0.0, 0.0], [25.0, dy]], 10.0, heading=[0.0, -0.3])
        both = torch.stack([straight_path, straight_path + torch.tensor([25.0, dy])])[None]
        assert bool(find_path_leader(m, both).exists[0, 0]) == seen
    # past the path's end by more than the car's length: not on the path
    m = make([[0.0, 0.0], [66.0, 0.0]], 10.0)
    both = torch.stack([straight_path, straight_path + 66.0])[None]
    assert not bool(find_path_leader(m, both).exists[0, 0])


def test_a_car_across_the_corridor_is_a_leader_once_its_nose_is_in_it():
    # agent 1 stands across agent 0's lane 20 m ahead, its centre 3.3 m to the left: its
    # centre is outside the corridor ((1.8 + 1.8) / 2 + 0.5 = 2.3 m) but, 4.5 m long and
    # turned 90 deg, its nose reaches 2.25 m towards the lane: 1.05 m from its centreline
    for heading, seen in ((math.pi / 2, True), (0.0, False)):
        s = make([[0.0, 0.0], [20.0, 3.3]], [10.0, 0.0], heading=[0.0, heading])
        lead = find_leader(s)
        assert bool(lead.exists[0, 0]) == seen
        path = torch.stack([torch.linspace(0, 60, 21), torch.zeros(21)], -1)
        paths = torch.stack([path, path + torch.tensor([20.0, 3.3])])[None]
        assert bool(find_path_leader(s, paths).exists[0, 0]) == seen
    # the gap is to its side, not to its rear bumper: 20 - 4.5 / 2 - 1.8 / 2
    across = make([[0.0, 0.0], [20.0, 3.3]], [10.0, 0.0], heading=[0.0, math.pi / 2])
    assert float(find_leader(across).gap[0, 0]) == pytest.approx(16.85, abs=1e-4)


def test_conflict_leader_makes_the_later_car_yield_where_plans_cross():
    # agent 0 heads east from (-20, 0), agent 1 north from (0, -22), both at 10 m/s:
    # their plans (0.2 s points) cross the origin 0.2 s apart (0 first, at 2 s), where
    # they would collide
    t = torch.arange(1, 31, dtype=torch.float32) * 0.2 * 10.0  # 30 points, 6 s
    p0 = torch.stack([-20.0 + t, torch.zeros_like(t)], -1)
    p1 = torch.stack([torch.zeros_like(t), -22.0 + t], -1)
    s = make([[-20.0, 0.0], [0.0, -22.0]], 10.0, heading=[0.0, math.pi / 2])
    plans = torch.stack([p0, p1])[None]  # (1, 2, 30, 2)
    origin = s.xy[:, :, None]
    paths = torch.cat([origin, plans], 2)
    now = torch.zeros(1, dtype=torch.int64)
    lead = find_conflict_leader(s, paths, plans, now, horizon=30)
    assert not bool(lead.exists[0, 0])  # the first to get there goes
    assert bool(lead.exists[0, 1]) and int(lead.index[0, 1]) == 0
    # agent 1 stops short of the conflict: about 21 m along its path, less the lengths
    assert 14.0 < float(lead.gap[0, 1]) < 20.0 and float(lead.speed[0, 1]) == 0.0
    # a second later the plans pass 10 m apart: no conflict
    late = torch.stack([p0, torch.stack([torch.zeros_like(t), -32.0 + t], -1)])[None]
    s2 = make([[-20.0, 0.0], [0.0, -32.0]], 10.0, heading=[0.0, math.pi / 2])
    paths2 = torch.cat([s2.xy[:, :, None], late], 2)
    assert not find_conflict_leader(
        s2, paths2, late, torch.zeros(1, dtype=torch.int64), 30
    ).exists.any()
    # beyond the horizon the plans do not meet yet: no one yields
    assert not find_conflict_leader(s, paths, plans, now, horizon=5).exists.any()
    # the guard then caps agent 1's acceleration: it brakes
    cap = guard_accel(s, GUARD_PARAMS, 0.2, lead)
    assert float(cap[0, 1]) < 0 and float(cap[0, 0]) == math.inf
    # right of way: agent 0 gives way (it joins from a yielding lane), though it is first
    gw = torch.tensor([[[False, True], [False, False]]])  # [i, j]: 0 gives way to 1
    row = find_conflict_leader(s, paths, plans, now, horizon=30, gives_way=gw)
    assert bool(row.exists[0, 0]) and int(row.index[0, 0]) == 1
    assert not bool(row.exists[0, 1])
    # each giving way to the other (or neither): arrival decides, as without right of way
    both = torch.tensor([[[False, True], [True, False]]])
    assert find_conflict_leader(s, paths, plans, now, 30, gives_way=both).exists.tolist() == (
        lead.exists.tolist()
    )


def test_conflict_leader_sees_cars_that_cross_between_two_plan_points():
    # agent 0 heads east, agent 1 north, both at 10 m/s (2 m per 0.2 s point); at every
    # plan point their centres are at least 3.6 / sqrt(2) = 2.55 m apart, more than
    # (1.8 + 1.8) / 2 + 0.5 = 2.3 m, but a car is 4.5 m long: at the closest point the
    # boxes overlap (agent 0 at (-1.8, 0), agent 1 at (0, 1.8))
    from ctt_rl.geometry import collisions

    t = torch.arange(1, 31, dtype=torch.float32) * 0.2 * 10.0
    p0 = torch.stack([-20.0 + t, torch.zeros_like(t)], -1)
    p1 = torch.stack([torch.zeros_like(t), -16.4 + t], -1)
    assert float((p0 - p1).norm(dim=-1).min()) > 2.3
    s = make([[-20.0, 0.0], [0.0, -16.4]], 10.0, heading=[0.0, math.pi / 2])
    plans = torch.stack([p0, p1])[None]
    paths = torch.cat([s.xy[:, :, None], plans], 2)
    now = torch.zeros(1, dtype=torch.int64)
    mid = make([[-1.8, 0.0], [0.0, 1.8]], 10.0, heading=[0.0, math.pi / 2])
    hit = collisions(mid.xy[:, :, None], mid.heading[:, :, None], mid.length, mid.width, mid.valid)
    assert hit.all()
    lead = find_conflict_leader(s, paths, plans, now, horizon=30)
    # agent 1 is 16.4 m from the crossing, agent 0 20 m: agent 0 yields
    assert lead.exists.tolist() == [[True, False]] and int(lead.index[0, 0]) == 1
    # cars side by side (3.5 m apart), diagonally 3 m ahead in the next lane, or following
    # 8 m apart at one speed do not meet
    for other in ([0.0, 3.5], [3.0, 3.5], [8.0, 0.0]):
        s2 = make([[0.0, 0.0], other], 10.0)
        o = torch.tensor(other)
        plans2 = torch.stack(
            [
                torch.stack([t, torch.zeros_like(t)], -1),
                o + torch.stack([t, torch.zeros_like(t)], -1),
            ]
        )[None]
        paths2 = torch.cat([s2.xy[:, :, None], plans2], 2)
        assert not find_conflict_leader(s2, paths2, plans2, now, horizon=30).exists.any()


def test_the_lane_that_joins_at_an_angle_gives_way():
    from ctt_rl.envs.lane_topology import yielding_lanes

    x = torch.linspace(-40.0, 0.0, 10)
    main = torch.stack([x, torch.zeros_like(x)], -1)  # east, ends at the origin
    entry = torch.stack([x, x], -1)  # from the south-west at 45 degrees
    on = torch.stack([-x.flip(0), torch.zeros_like(x)], -1)  # east from the origin
    lanes = torch.stack([main, entry, on])[None]
    rel = torch.zeros(1, 3, 3, dtype=torch.int64)
    for i in (0, 1):
        rel[0, i, 2], rel[0, 2, i] = LaneRelation.NEXT, LaneRelation.PREVIOUS
    ok = torch.ones(1, 3, dtype=torch.bool)
    gives, joins = yielding_lanes(lanes, ok, rel)
    assert gives.tolist() == [[False, True, False]]
    # a car on the entry gives way to cars on the lane it joins and on the main lane
    assert joins[0, 1].tolist() == [True, True, True] and joins[0, 0].tolist() == [
        True,
        True,
        True,
    ]
    assert joins[0, 2].tolist() == [False, False, False]  # lane 2 leads nowhere here
    # a single lane into another yields to nobody
    rel1 = rel.clone()
    rel1[0, 1, 2] = rel1[0, 2, 1] = 0
    assert yielding_lanes(lanes, ok, rel1)[0].tolist() == [[False, False, False]]


def test_params_validated():
    with pytest.raises(ValueError):
        IDMParams(time_headway=0.0)
    with pytest.raises(ValueError):
        IDMParams(desired_speed=-1.0)
    with pytest.raises(ValueError):
        idm_equilibrium_gap(30.0, IDMParams(desired_speed=20.0))


# ---------------------------------------------------------------------------- closed loop
def test_free_road_reaches_desired_speed():
    policy = IDMPolicy(IDMParams(desired_speed=20.0), dt=DT)
    states = simulate(make([[0.0, 0.0]], 5.0), policy, 300)
    speeds = torch.tensor([float(st.speed[0, 0]) for st in states])
    assert abs(float(speeds[-1]) - 20.0) < 0.5
    assert (speeds[-50:] - 20.0).abs().max() < 0.5  # and stays there
    assert speeds.max() <= 20.0 + 1e-4  # IDM approaches v0 from below
    assert (speeds[1:] >= speeds[:-1] - 1e-5).all()
    assert abs(float(states[-1].xy[0, 0, 1])) < 1e-3  # lane kept


def test_car_following_converges_to_equilibrium_gap():
    v_lead = 10.0
    p = IDMParams(desired_speed=torch.tensor([[20.0, v_lead]]))
    s_eq = idm_equilibrium_gap(v_lead, IDMParams(desired_speed=20.0))
    assert s_eq == pytest.approx((2.0 + 10 * 1.5) / math.sqrt(1 - 0.5**4))
    start = make([[0.0, 0.0], [40.0, 0.0]], torch.tensor([[12.0, v_lead]]))
    states = simulate(start, IDMPolicy(p, dt=DT), 600)
    final = states[-1]
    assert abs(gap(final) - s_eq) < 0.1
    assert float(final.speed[0, 0]) == pytest.approx(v_lead, abs=0.05)
    assert float(final.speed[0, 1]) == pytest.approx(v_lead, abs=1e-4)  # leader unaffected
    assert not any(bool(st.crashed.any()) for st in states)


def test_stops_behind_stopped_car():
    p = IDMParams(desired_speed=torch.tensor([[15.0, 0.0]]))  # leader wants to stand still
    start = make([[0.0, 0.0], [60.0, 0.0]], torch.tensor([[15.0, 0.0]]))
    states = simulate(start, IDMPolicy(p, dt=DT), 400)
    speeds = torch.tensor([float(st.speed[0, 0]) for st in states])
    gaps = torch.tensor([gap(st) for st in states])
    assert not any(bool(st.crashed.any()) for st in states)
    assert (speeds >= 0).all()  # never reverses
    assert float(speeds[-1]) < 0.05
    assert float(gaps.min()) > 1.0 and float(gaps[-1]) < 2.5
    assert torch.equal(states[-1].xy[0, 1], start.xy[0, 1])  # the stopped car stays


def circle_lanes(radius: float = 50.0, segments: int = 8, points: int = 20) -> tuple:
    """A counterclockwise circular road cut into segments linked by NEXT."""
    lanes = []
    for k in range(segments):
        a = torch.linspace(k, k + 1, points) * (2 * math.pi / segments)
        lanes.append(torch.stack([radius * torch.cos(a), radius * torch.sin(a)], -1))
    rel = torch.zeros(segments, segments, dtype=torch.int64)
    for k in range(segments):
        rel[k, (k + 1) % segments] = LaneRelation.NEXT
        rel[(k + 1) % segments, k] = LaneRelation.PREVIOUS
    return torch.stack(lanes)[None], rel[None]


def test_lane_keeping_on_circle():
    lanes, rel = circle_lanes()
    start = make([[50.3, 0.0]], 10.0, heading=math.pi / 2, lanes=lanes, lane_relation=rel)
    states = simulate(start, IDMPolicy(IDMParams(desired_speed=10.0), dt=DT), 400)
    lateral = torch.tensor([float(st.xy[0, 0].norm()) - 50.0 for st in states])
    assert lateral.abs().max() < 0.5
    assert lateral[-100:].abs().max() < 0.1
    assert float(states[-1].progress[0, 0]) > 380.0  # more than a full lap (314 m)
    assert not any(bool(st.off_road.any()) for st in states)


def test_lane_keeping_picks_aligned_lane():
    # eastbound lane at y = 0, westbound lane at y = 2; the agent at y = 1.2 drives east
    lanes = straight(ys=(0.0, 2.0), reverse=(1,))
    start = make([[0.0, 1.2]], 10.0, lanes=lanes)
    states = simulate(start, IDMPolicy(IDMParams(desired_speed=10.0), dt=DT), 100)
    assert abs(float(states[-1].xy[0, 0, 1])) < 0.1
    # without any aligned lane the policy steers straight
    west = make([[0.0, 1.2]], 10.0, heading=math.pi, lanes=straight(ys=(0.0,)))
    assert float(IDMPolicy().act(west)[1][0, 0]) == 0.0


def test_policy_batched_and_invalid():
    lanes = straight(ys=(0.0, 3.5)).expand(2, -1, -1, -1)
    xy = torch.tensor([[[0.0, 0.3], [30.0, 3.5]], [[5.0, 3.0], [0.0, 0.0]]])
    valid = torch.tensor([[True, True], [True, False]])
    s = SimState.create(xy, torch.zeros(2, 2), torch.full((2, 2), 8.0), valid=valid, lane_xy=lanes)
    policy = IDMPolicy(IDMParams(desired_speed=12.0))
    a, w = policy.act(s)
    assert a.shape == (2, 2) and w.shape == (2, 2)
    assert float(a[1, 1]) == 0.0 and float(w[1, 1]) == 0.0
    for b in range(2):
        ab, wb = policy.act(s.index(b))
        assert torch.allclose(ab, a[b : b + 1], atol=1e-6)
        assert torch.allclose(wb, w[b : b + 1], atol=1e-6)
    assert float(w[0, 0]) < 0 and float(w[1, 0]) > 0  # towards y = 0 and y = 3.5


def fork_lanes(points: int = 20) -> tuple:
    """Lane 0 east to x = 0; lane 1 continues east, lane 2 bends up to (40, 20)."""
    x = torch.linspace(-60.0, 0.0, points)
    approach = torch.stack([x, torch.zeros_like(x)], -1)
    xs = torch.linspace(0.0, 40.0, points)
    straight_on = torch.stack([xs, torch.zeros_like(xs)], -1)
    bend = torch.stack([xs, 20.0 * (1 - torch.cos(math.pi * xs / 80.0))], -1)
    rel = torch.zeros(3, 3, dtype=torch.int64)
    for j in (1, 2):
        rel[0, j], rel[j, 0] = LaneRelation.NEXT, LaneRelation.PREVIOUS
    return torch.stack([approach, straight_on, bend])[None], rel[None]


@pytest.mark.parametrize(("route", "y_end"), [((0, 1), 0.0), ((0, 2), 20.0)])
def test_lane_keeping_takes_the_route_at_a_fork(route, y_end):
    lanes, rel = fork_lanes()
    start = make([[-30.0, 0.0]], 10.0, lanes=lanes, lane_relation=rel)
    prefer = torch.zeros(1, 1, 3, dtype=torch.bool)
    prefer[0, 0, list(route)] = True
    policy = IDMPolicy(IDMParams(desired_speed=10.0), dt=DT)
    st = start
    for _ in range(60):  # 6 s: past the fork and to the end of the branch
        accel, _ = policy.act(st)
        yaw = policy.lane_keep_yaw_rate(st, prefer=prefer)
        st = step(st, accel, yaw, DT)
    assert float(st.xy[0, 0, 0]) > 20.0
    x = float(st.xy[0, 0, 0])
    y_lane = 0.0 if y_end == 0.0 else 20.0 * (1 - math.cos(math.pi * x / 80.0))
    assert abs(float(st.xy[0, 0, 1]) - y_lane) < 0.6
    # without a route the lowest-index successor (straight on) is followed
    if route == (0, 2):
        st = start
        for _ in range(60):
            accel, yaw = policy.act(st)
            st = step(st, accel, yaw, DT)
        assert abs(float(st.xy[0, 0, 1])) < 0.3
