"""The look-ahead ``oracle`` and the core's ``fork`` it plans in: a fork continues its
scenes exactly as the original does and leaves the original alone; on a hand-built road
with a stopped car ahead, where keeping the lane at speed crashes, the oracle does not
crash and keeps going."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.agents.baselines import constant_speed, ctt_greedy
from ctt_rl.agents.oracle import ORACLE_ACTIONS, mode_oracle, oracle
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore

torch.set_num_threads(1)

# the ego at 20 m/s in the right lane, a car standing in it 70 m ahead, the left lane free
STOPPED_AHEAD = [(0.0, 0.0, 20.0), (70.0, 0.0, 0.0)]


def _core(traffic: str = "replay", b: int = 1) -> DrivingCore:
    cfg = EnvConfig(action_type="trajectory", traffic=traffic, num_agents=2)
    core = DrivingCore(cfg, b)
    core.reset(
        [np.random.default_rng(i) for i in range(b)],
        starts=[straight_road_start(STOPPED_AHEAD)] * b,
    )
    return core


def test_a_fork_continues_its_scenes_and_leaves_the_original_alone() -> None:
    core = _core("idm", b=3)
    core.step(np.zeros((3, 1, 2), dtype=np.float32))
    before = {k: v.clone() for k, v in core.state.tensors().items()}
    fork = core.fork([2, 0, 2])
    assert fork.num_envs == 3 and torch.equal(fork.state.xy[1], core.state.xy[0])
    a = np.array([[[0.5, 0.0]], [[-0.5, 0.0]], [[0.5, 0.0]]], dtype=np.float32)
    for _ in range(3):
        fork.step(a)
    for k, v in core.state.tensors().items():  # the original did not move
        assert torch.equal(v, before[k]), k
    # the original stepping the same actions reaches the fork's states (other batch
    # shapes: a float tolerance)
    for _ in range(3):
        core.step(a[[1, 1, 0]])
    assert torch.allclose(fork.state.xy[1], core.state.xy[0], atol=1e-4)
    assert torch.allclose(fork.state.xy[0], fork.state.xy[2])
    with pytest.raises(ValueError, match="at least one"):
        core.fork([])


def test_the_oracle_avoids_the_stopped_car_that_constant_speed_hits() -> None:
    out = {}
    for name, policy in (("constant_speed", constant_speed), ("oracle", oracle)):
        core = _core()
        rng = np.random.default_rng(0)
        for _ in range(6):  # 6 s: constant speed reaches the car after about 3 s
            a = policy(core, rng)
            if name == "oracle":
                assert any(np.allclose(a[0, 0], c) for c in ORACLE_ACTIONS)
            core.step(a)
        out[name] = core.metrics()
    assert out["constant_speed"]["collision"][0, 0]
    assert not out["oracle"]["collision"][0, 0] and not out["oracle"]["off_road"][0, 0]
    assert out["oracle"]["progress_m"][0, 0] > 80.0  # past the stopped car's position


def test_the_oracle_needs_trajectory_actions_and_one_ego() -> None:
    cfg = EnvConfig(action_type="control", traffic="idm", num_agents=2)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(STOPPED_AHEAD)])
    with pytest.raises(ValueError, match="trajectory"):
        oracle(core, np.random.default_rng(0))


def test_the_mode_oracle_takes_feasible_modes_and_gets_at_least_as_far_as_greedy() -> None:
    """Each of its choices is a feasible mode; in the seeded scene it passes the stopped
    car as the most likely mode does, and further (its choices are greedy's or better
    in copies that replay the real draws)."""
    out = {}
    for name, policy in (("greedy", ctt_greedy), ("mode_oracle", mode_oracle)):
        cfg = EnvConfig(action_type="mode", traffic="replay", num_agents=2)
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[straight_road_start(STOPPED_AHEAD)])
        rng = np.random.default_rng(0)
        for _ in range(6):
            a = policy(core, rng)
            assert core.action_masks()[0, 0, a[0, 0]]
            core.step(a)
        out[name] = core.metrics()
    assert not out["mode_oracle"]["collision"][0, 0] and not out["mode_oracle"]["off_road"][0, 0]
    assert out["mode_oracle"]["progress_m"][0, 0] >= out["greedy"]["progress_m"][0, 0] > 80.0


def test_the_mode_oracle_needs_mode_actions() -> None:
    core = _core()
    with pytest.raises(ValueError, match="mode_oracle needs action_type='mode'"):
        mode_oracle(core, np.random.default_rng(0))
