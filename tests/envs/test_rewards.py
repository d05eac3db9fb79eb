"""Reward terms and episode metrics (``ctt_rl.envs.rewards``) of one step between
hand-built states on a straight road: progress, speed, comfort, collision, off road,
lane change and success, each against its formula; finished agents and frozen scenes
earn nothing; events count once."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import REWARD_TERMS, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.rewards import account, metrics, traffic_collisions

torch.set_num_threads(1)

CARS = [(0.0, 0.0, 10.0), (40.0, 0.0, 10.0)]  # the ego and a car 40 m ahead, right lane


def _start(num_envs: int = 1, **kw):
    cfg = EnvConfig(scenario="highway", action_type="control", traffic="idm", num_agents=2, **kw)
    core = DrivingCore(cfg, num_envs)
    core.reset(
        [np.random.default_rng(i) for i in range(num_envs)],
        starts=[straight_road_start(CARS)] * num_envs,
    )
    ep = core.episode
    return core.state, ep.replace(ep_t=ep.ep_t + 1), cfg  # account runs after ep_t advances


def _after(prev, **ego):
    """``prev`` with the ego's (agent 0's) fields set to ``ego``."""
    changes = {}
    for name, value in ego.items():
        t = getattr(prev, name).clone()
        t[:, 0] = torch.as_tensor(value, dtype=t.dtype)
        changes[name] = t
    return prev.replace(**changes)


def test_progress_speed_and_comfort_follow_their_formulas() -> None:
    prev, ep, cfg = _start()
    ref, frac = cfg.spec.ref_speed, cfg.dt / cfg.decision_sec  # 25 m/s, 0.2
    st = _after(prev, progress=2.0, speed=12.5, accel=1.5, xy=[2.0, 0.0])
    ep, terms = account(prev, st, ep, torch.tensor([True]), cfg)
    assert set(terms) == set(REWARD_TERMS)
    assert float(terms["progress"][0, 0]) == pytest.approx(2.0 / (ref * cfg.decision_sec))
    assert float(terms["speed"][0, 0]) == pytest.approx(12.5 / ref * frac)
    jerk = abs(1.5 - float(prev.accel[0, 0])) / cfg.dt
    assert float(terms["comfort"][0, 0]) == pytest.approx(jerk / 10.0 * frac)
    for t in ("collision", "off_road", "lane_change", "success"):
        assert float(terms[t][0, 0]) == 0.0, t
    assert float(ep.jerk_sum[0, 0]) == pytest.approx(jerk)
    assert float(ep.prev_accel[0, 0]) == 1.5 and not ep.done.any()
    m = metrics(ep, st, cfg)
    assert m["progress_m"][0, 0] == pytest.approx(2.0) and m["jerk"][0, 0] == pytest.approx(jerk)
    # faster than the reference speed earns no more than the reference speed
    _, terms = account(prev, _after(prev, speed=40.0), _start()[1], torch.tensor([True]), cfg)
    assert float(terms["speed"][0, 0]) == pytest.approx(frac)


def test_a_collision_counts_once_and_ends_the_agents_episode() -> None:
    prev, ep, cfg = _start()
    st = _after(prev, crashed=True)
    ep, terms = account(prev, st, ep, torch.tensor([True]), cfg)
    assert float(terms["collision"][0, 0]) == 1.0
    assert ep.collided[0, 0] and ep.done[0, 0] and ep.scene_done[0]  # the only agent
    ep = ep.replace(ep_t=ep.ep_t + 1)
    st2 = _after(st, progress=5.0)
    ep2, terms = account(st, st2, ep, torch.tensor([True]), cfg)
    assert all(float(v.abs().sum()) == 0.0 for v in terms.values())  # done: nothing more
    assert metrics(ep2, st2, cfg)["collision"][0, 0]


def test_running_into_the_car_ahead_is_an_at_fault_collision() -> None:
    from ctt_rl.envs.fault import COLLISION_CLASSES

    prev, ep, cfg = _start()
    # the ego's front (36 + 2.25 m) is past the rear of the car at 40 m (37.75 m)
    crashed = torch.ones_like(prev.crashed)
    st = _after(prev, xy=[36.0, 0.0]).replace(crashed=crashed)
    ep, _ = account(prev, st, ep, torch.tensor([True]), cfg)
    m = metrics(ep, st, cfg)
    assert m["collision"][0, 0] and m["at_fault_collision"][0, 0]
    assert COLLISION_CLASSES[m["collision_class"][0, 0]] == "active_front"


def test_leaving_the_road_counts_unless_the_agent_started_off_it() -> None:
    prev, ep, cfg = _start()
    # lanes at y = 0 and 3.5 m, 3.5 m wide: at y = -3 every corner is off the road
    st = _after(prev, xy=[5.0, -3.0])
    new, terms = account(prev, st, ep, torch.tensor([True]), cfg)
    assert float(terms["off_road"][0, 0]) == 1.0 and new.left_road[0, 0] and new.done[0, 0]
    started_off = ep.replace(start_off_road=torch.ones_like(ep.start_off_road))
    new, terms = account(prev, st, started_off, torch.tensor([True]), cfg)
    assert float(terms["off_road"][0, 0]) == 0.0 and not new.done[0, 0]


def test_a_move_to_the_left_lane_is_a_lane_change() -> None:
    prev, ep, cfg = _start()
    st = _after(prev, xy=[5.0, 3.5])  # onto the left lane's centre
    new, terms = account(prev, st, ep, torch.tensor([True]), cfg)
    assert float(terms["lane_change"][0, 0]) == 1.0
    assert float(new.lane_changes[0, 0]) == 1.0 and int(new.cur_lane[0, 0]) != int(
        ep.cur_lane[0, 0]
    )
    _, terms = account(st, _after(st, xy=[6.0, 3.5]), new, torch.tensor([True]), cfg)
    assert float(terms["lane_change"][0, 0]) == 0.0  # staying in it is not another


def test_reaching_the_goal_in_time_is_a_success() -> None:
    prev, ep, cfg = _start()
    goal = float(ep.goal[0])  # the start's 1000 m
    st = _after(prev, progress=goal)
    new, terms = account(prev, st, ep, torch.tensor([True]), cfg)
    assert float(terms["success"][0, 0]) == 1.0 and new.success[0, 0] and new.done[0, 0]
    late = ep.replace(ep_t=torch.tensor([cfg.max_steps + 1]))
    new, terms = account(prev, st, late, torch.tensor([True]), cfg)
    assert float(terms["success"][0, 0]) == 0.0 and not new.success[0, 0]
    crashed = _after(st, crashed=True)
    new, terms = account(prev, crashed, ep, torch.tensor([True]), cfg)
    assert float(terms["success"][0, 0]) == 0.0 and new.collided[0, 0]


def test_a_frozen_scene_earns_nothing_and_keeps_its_episode() -> None:
    prev, ep, cfg = _start(num_envs=2)
    st = _after(prev, progress=3.0, speed=12.0, crashed=True)
    new, terms = account(prev, st, ep, torch.tensor([True, False]), cfg)
    for t, v in terms.items():
        assert float(v[1].abs().sum()) == 0.0, t
    assert float(terms["collision"][0, 0]) == 1.0
    assert new.collided.tolist() == [[True], [False]] and new.done.tolist() == [[True], [False]]


def test_traffic_collisions_count_traffic_hitting_traffic_not_the_ego() -> None:
    from ctt_rl.envs.state import SimState

    def state(xy, crashed):
        xy = torch.tensor([xy], dtype=torch.float32)
        n = xy.shape[1]
        st = SimState.create(xy, torch.zeros(1, n), torch.full((1, n), 10.0))
        return st.replace(crashed=torch.tensor([crashed]))

    # ego (0) hits car 1; cars 2 and 3 hit each other; car 4 is clear
    xy = [[0.0, 0.0], [4.0, 0.0], [50.0, 0.0], [53.0, 0.5], [90.0, 0.0]]
    prev = state(xy, [False] * 5)
    now = state(xy, [True, True, True, True, False])
    crashes, car_steps = traffic_collisions(prev, now, k=1)
    assert float(crashes[0]) == 2.0 and float(car_steps[0]) == 4.0
    # already crashed before the step: not counted again
    assert float(traffic_collisions(now, now, k=1)[0][0]) == 0.0
    # a car hit by a controlled agent only is the controlled agent's collision
    apart = xy[:2] + [[50.0, 9.0], [53.0, 20.0], [90.0, 0.0]]
    crashes, _ = traffic_collisions(prev, state(apart, [True, True, False, False, False]), 1)
    assert float(crashes[0]) == 0.0


def test_driving_against_the_lane_counts_the_wrong_way_distance() -> None:
    from ctt_rl.envs.rewards import against_lane

    prev, ep, cfg = _start()
    assert not against_lane(prev, 1)[0, 0]
    st = _after(prev, heading=3.0, progress=4.0, xy=[-4.0, 0.0])  # turned round, 4 m
    assert against_lane(st, 1)[0, 0]
    ep, _ = account(prev, st, ep, torch.tensor([True]), cfg)
    m = metrics(ep, st, cfg)
    assert m["wrong_way_m"][0, 0] == pytest.approx(4.0)
    assert 0.0 <= m["progress_ratio"][0, 0] <= 1.0
