"""Settings of the environments (``ctt_rl.envs.config``): derived step counts, the
action check, revisions, reward weights, parameter groups given as dicts, and the
settings that are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctt_rl.envs.config import (
    ENV_REVISIONS,
    REWARD_TERMS,
    EnvConfig,
    InvalidActionError,
    RewardWeights,
    check_actions,
    revision_record,
    revision_tag,
)
from ctt_rl.envs.scenarios import SCENARIO_REVISIONS


def test_step_counts_follow_dt_and_the_periods() -> None:
    cfg = EnvConfig(scenario="highway", dt=0.2, decision_sec=1.0, replan_sec=0.4)
    assert (cfg.decision_steps, cfg.replan_steps) == (5, 2)
    assert cfg.max_steps == 100  # highway's longest time limit, 20 s
    assert EnvConfig(episode_sec=2.0).max_steps == 10
    assert EnvConfig(action_type="control").decision_steps == 1  # one dt per decision
    assert EnvConfig(decision_sec=0.05).decision_steps == 1  # never 0
    assert EnvConfig(lane_options=4).num_mode_actions == 12  # 4 lanes x S / CW / CCW
    assert EnvConfig(traffic="idm", action_type="meta").needs_model is False
    assert EnvConfig(traffic="idm", action_type="mode").needs_model is True
    assert EnvConfig(traffic="ctt", action_type="control").needs_model is True


def test_check_actions_shapes_and_rejects() -> None:
    traj = EnvConfig(action_type="trajectory")
    out = check_actions(traj, 2, np.zeros(4, np.float32))
    assert out.shape == (2, 1, 2)
    meta = EnvConfig(action_type="meta")
    out = check_actions(meta, 2, [3.0, 1.0])
    assert out.dtype == np.int64 and out.tolist() == [[3], [1]]
    with pytest.raises(InvalidActionError, match=r"expected 2 values \(2, 1\)"):
        check_actions(meta, 2, [1, 2, 3])
    with pytest.raises(InvalidActionError, match=r"integers in \[0, 9\)"):
        check_actions(EnvConfig(), 1, [9])
    with pytest.raises(InvalidActionError, match="finite"):
        check_actions(traj, 1, [math.inf, 0.0])
    assert issubclass(InvalidActionError, ValueError)


def test_revisions_and_reward_weights() -> None:
    assert revision_record("merge", "mode") == {
        "env_revision": ENV_REVISIONS["mode"],
        "scenario_revision": SCENARIO_REVISIONS["merge"],
    }
    for scenario, rev in SCENARIO_REVISIONS.items():
        tag = revision_tag(scenario, "trajectory")
        assert tag == (f"r{ENV_REVISIONS['trajectory']}" + ("" if rev == 1 else f"_s{rev}"))
    weights = RewardWeights(collision=-3.0).as_dict()
    assert tuple(weights) == REWARD_TERMS and weights["collision"] == -3.0
    assert EnvConfig(reward={"speed": 0.5}).reward == RewardWeights(speed=0.5)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"scenario": "moon"}, "unknown scenario 'moon'"),
        ({"action_type": "steer"}, "unknown action_type"),
        ({"traffic": "rule"}, "unknown traffic 'rule'"),
        ({"num_controlled": 13}, "1 <= num_controlled <= num_agents"),
        ({"dt": 0.0}, "EnvConfig.dt must be positive"),
        ({"obs_agents": 0}, "EnvConfig.obs_agents must be >= 1"),
        ({"episode_sec": -1.0}, "episode_sec must be positive"),
        ({"gridlock_sec": 0.0}, "gridlock_sec must be a positive number"),
        ({"gridlock_sec": "none"}, r"or None \(null in --env\), got 'none'"),
        ({"infeasible": "skip"}, "choose 'raise' or 'replace'"),
        ({"follow_guard": "ego"}, "follow_guard 'ego'"),
        ({"mode_mask": "all"}, "mode_mask 'all'"),
        ({"obs_lane_points": 1}, "obs_lane_points >= 2"),
    ],
)
def test_bad_settings_are_refused(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        EnvConfig(**kw)


def test_plan_prior_needs_ctt_traffic_trajectory_actions_and_one_replan_per_decision() -> None:
    with pytest.raises(ValueError, match="plan_prior needs action_type='trajectory'"):
        EnvConfig(action_type="mode", plan_prior=True)
    with pytest.raises(ValueError, match="and traffic='ctt'"):
        EnvConfig(action_type="trajectory", traffic="idm", plan_prior=True)
    with pytest.raises(ValueError, match="replan_sec == decision_sec"):
        EnvConfig(action_type="trajectory", plan_prior=True, replan_sec=0.4)


def test_idm_params_may_be_a_dict_like_the_other_parameter_groups() -> None:
    from ctt_rl.envs.idm import IDMParams

    cfg = EnvConfig(traffic="idm", idm_params={"time_headway": 2.0}, guard_params={"delta": 3.0})
    assert cfg.idm_params == IDMParams(time_headway=2.0)
    assert cfg.guard_params == IDMParams(delta=3.0)
