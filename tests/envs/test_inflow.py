"""Inflow (``ctt_rl.envs.inflow``) on a hand-built two-lane road from x = -100 m.

Known answers: cars enter only at the road's start, on a lane centre, heading along it,
at the scenario's entry speeds, into free slots, without touching anyone; the same seed
gives the same arrivals; a car beyond the leave radius leaves; ``inflow=False`` keeps the
start's cars only.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.inflow import ENTRY_SPEED, LEAVE_RADIUS_M, remove_gridlocked

_BRAKE = np.array([[[-1.0, 0.0]]], dtype=np.float32)


def _run(inflow: bool, seed: int = 3, decisions: int = 12) -> tuple[DrivingCore, list]:
    cfg = EnvConfig(
        scenario="highway",
        action_type="trajectory",
        traffic="idm",
        num_agents=10,
        inflow=inflow,
        episode_sec=20.0,
    )
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(seed)], starts=[straight_road_start([(0.0, 0.0, 0.0)])])
    seen: list = []  # (decision, slot, x, y, heading, speed) of every car when first seen
    known = core.state.valid[0].clone()
    for d in range(decisions):
        core.step(_BRAKE)
        st = core.state
        new = st.valid[0] & ~known
        for j in torch.nonzero(new).flatten().tolist():
            seen.append(
                (d, j, *st.xy[0, j].tolist(), float(st.heading[0, j]), float(st.speed[0, j]))
            )
        known = st.valid[0].clone()
        if bool(core.scene_done[0]):
            break
    return core, seen


def test_cars_enter_at_the_road_start_and_repeat_with_the_seed() -> None:
    core, seen = _run(True)
    assert len(seen) >= 3  # 2 entry lanes at 0.25 cars/s for 12 s: about 6
    assert seen == _run(True)[1]  # seeded
    top = ENTRY_SPEED[1] * core.spec.ref_speed
    for _, slot, x, y, heading, speed in seen:
        assert slot >= 1  # never the ego's slot
        # a decision of 1 s has 5 steps: a car is first seen up to 1 s after it entered
        assert -100.0 <= x <= -100.0 + top * 1.0 + 1e-3
        assert min(abs(y - 0.0), abs(y - 3.5)) < 0.5 and abs(heading) < 0.2
        assert 0.0 <= speed <= top + 1e-3
    m = core.metrics()
    assert m["traffic_collisions"][0, 0] == 0 and not m["collision"][0, 0]


def test_without_inflow_only_the_start_cars_drive() -> None:
    _, seen = _run(False)
    assert seen == []


def test_a_car_beyond_the_leave_radius_leaves() -> None:
    far = LEAVE_RADIUS_M + 20.0
    cfg = EnvConfig(scenario="highway", action_type="trajectory", traffic="idm", num_agents=4)
    start = straight_road_start([(0.0, 0.0, 0.0), (far, 3.5, 20.0), (30.0, 3.5, 5.0)], length=900)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[start])
    assert core.state.valid[0, :3].all()
    core.step(_BRAKE)
    st = core.state
    assert not bool((st.valid[0] & (st.xy[0, :, 0] > LEAVE_RADIUS_M)).any())  # it left
    assert bool(st.valid[0, 2])  # the near one stays
    # slot 1 is free again, or holds a car that entered at the road's start since
    assert not bool(st.valid[0, 1]) or float(st.xy[0, 1, 0]) < 0.0


@pytest.mark.parametrize("traffic", ["replay"])
def test_replay_traffic_gets_no_inflow(traffic: str) -> None:
    cfg = EnvConfig(scenario="highway", action_type="trajectory", traffic=traffic, num_agents=6)
    core = DrivingCore(cfg, 1)
    assert core._inflow_rate == 0.0


def test_a_gridlocked_traffic_car_leaves_after_gridlock_sec_and_the_ego_never() -> None:
    cfg = EnvConfig(scenario="highway", action_type="trajectory", traffic="idm", num_agents=4)
    start = straight_road_start([(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (20.0, 3.5, 0.0)])
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[start])
    st, ep = core.state, core.episode
    live = torch.tensor([True])
    locked = torch.tensor([[True, True, True, False]])
    steps = round(1.0 / cfg.dt)  # 1 s of gridlock, then a step free of it: the clock restarts
    for _ in range(steps):
        st, ep = remove_gridlocked(st, ep, locked, live, cfg.dt, 1.5)
    st, ep = remove_gridlocked(st, ep, torch.zeros_like(locked), live, cfg.dt, 1.5)
    assert st.valid[0, :3].all() and float(ep.stuck_sec.abs().max()) == 0.0
    for i in range(round(1.5 / cfg.dt)):
        assert st.valid[0, 1], f"left after {i} steps"
        st, ep = remove_gridlocked(st, ep, locked, live, cfg.dt, 1.5)
    assert st.valid[0].tolist()[:3] == [True, False, False]  # the ego stays
    assert float(ep.removed[0]) == 2.0
    assert not ep.hist_valid[0, 1:3].any()  # the CTT no longer sees them
    assert float(st.speed[0, 1]) == 0.0 and st.xy[0, 1].abs().sum() == 0.0
