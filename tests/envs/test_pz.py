"""The PettingZoo adapter (``ctt_rl.envs.pz``): PettingZoo's own API and seed tests on
tiny settings, ``k`` agents with ``k`` observations and rewards, agents that leave
``env.agents`` when they are done, seeded resets, the space dicts, the global state and
the render mode."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import straight_road_start

import ctt_rl  # noqa: F401  (registers the ids)
from ctt_rl.envs import parallel_env

torch.set_num_threads(1)

# IDM traffic, few agents and modes, short episodes: the adapter, not the traffic, is tested
TINY = {"traffic": "idm", "num_agents": 6, "num_modes": 2}
SHORT = {**TINY, "episode_sec": 3.0}


@pytest.mark.parametrize("action_type", ["mode", "meta", "trajectory", "control"])
def test_parallel_api_test_on_a_tiny_config(action_type: str) -> None:
    from pettingzoo.test import parallel_api_test

    kw = {**SHORT, "episode_sec": 1.0} if action_type == "control" else SHORT
    env = parallel_env(scenario="merge", num_controlled=2, action_type=action_type, **kw)
    # mode actions are sampled with info["action_mask"]; the episodes end within the cycles
    parallel_api_test(env, num_cycles=6)


@pytest.mark.parametrize("action_type", ["mode", "meta"])
def test_pettingzoo_parallel_seed_test(action_type: str) -> None:
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(
        lambda: parallel_env(scenario="merge", num_controlled=2, action_type=action_type, **SHORT),
        num_cycles=4,
    )


def test_k_agents_get_k_observations_rewards_and_infos() -> None:
    # three controlled cars on a straight two-lane road and one traffic car
    cars = [(0.0, 0.0, 10.0), (20.0, 3.5, 12.0), (-15.0, 0.0, 8.0), (40.0, 0.0, 10.0)]
    env = parallel_env(scenario="highway", num_controlled=3, action_type="meta", **TINY)
    obs, infos = env.reset(seed=0, options={"start": straight_road_start(cars)})
    names = ["agent_0", "agent_1", "agent_2"]
    assert env.possible_agents == names and env.agents == names
    assert set(obs) == set(infos) == set(names)
    ref = env.cfg.spec.ref_speed
    for i, a in enumerate(names):  # every agent sees the scene from its own car
        assert env.observation_space(a).contains(obs[a])
        assert obs[a]["ego"][0] == pytest.approx(cars[i][2] / ref)
    # agent_0's nearest car is agent_2, 15 m behind it, in the same lane
    assert obs["agent_0"]["agents"][0, :3] == pytest.approx([1.0, -15.0 / 50.0, 0.0])
    obs, rewards, terms, truncs, infos = env.step(dict.fromkeys(names, 1))  # IDLE
    for out in (obs, rewards, terms, truncs, infos):
        assert set(out) == set(names)
    assert all(isinstance(r, float) for r in rewards.values())
    assert len({rewards[a] for a in names}) == 3  # different speeds, different rewards
    assert all(set(infos[a]) == {"reward_terms", "metrics"} for a in names)
    core = env.core.observe()
    for i, a in enumerate(names):
        for key, v in obs[a].items():
            np.testing.assert_array_equal(v, core[key][0, i])
    with pytest.raises(ValueError, match=r"actions missing for \['agent_2'\]"):
        env.step({"agent_0": 1, "agent_1": 1})


def test_an_agent_that_is_done_leaves_agents_and_the_others_go_on() -> None:
    # one lane: agent_0 steers hard left off the road, agent_1 drives straight on
    cars = [(0.0, 0.0, 15.0), (-30.0, 0.0, 15.0)]
    start = straight_road_start(cars, lanes_y=(0.0,))
    env = parallel_env(scenario="highway", num_controlled=2, action_type="control", **TINY)
    env.reset(seed=0, options={"start": start})
    left, straight = np.array([0.0, 1.0], np.float32), np.zeros(2, np.float32)
    for _ in range(30):
        obs, rewards, terms, truncs, _ = env.step({"agent_0": left, "agent_1": straight})
        if terms["agent_0"]:
            break
    assert terms["agent_0"] and not terms["agent_1"] and not truncs["agent_1"]
    assert set(obs) == set(rewards) == {"agent_0", "agent_1"}  # the last step of agent_0
    assert env.agents == ["agent_1"]
    obs, rewards, terms, truncs, infos = env.step({"agent_1": straight})  # agent_0 not asked
    assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos) == {"agent_1"}
    assert env.agents == ["agent_1"]


def test_every_agent_is_truncated_at_the_time_limit() -> None:
    env = parallel_env(
        scenario="merge", num_controlled=2, action_type="meta", **{**TINY, "episode_sec": 2.0}
    )
    env.reset(seed=0)
    _, _, _, truncs, _ = env.step(dict.fromkeys(env.agents, 1))
    assert not any(truncs.values()) and len(env.agents) == 2
    _, _, terms, truncs, _ = env.step(dict.fromkeys(env.agents, 1))
    assert all(truncs.values()) and not any(terms.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="no live agents"):
        env.step({})


def test_seeded_resets_repeat_and_other_seeds_differ() -> None:
    def episode(seed: int) -> np.ndarray:
        env = parallel_env(scenario="merge", num_controlled=2, action_type="meta", **TINY)
        obs, _ = env.reset(seed=seed)
        trace = [obs[a]["ego"] for a in env.possible_agents]
        for _ in range(2):
            obs, rew, *_ = env.step(dict.fromkeys(env.agents, 3))  # FASTER
            trace += [obs[a]["ego"] for a in sorted(obs)] + [np.r_[rew[a]] for a in sorted(rew)]
        return np.concatenate(trace)

    a, b, c = episode(3), episode(3), episode(4)
    np.testing.assert_array_equal(a, b)  # the same computation: bit for bit
    assert not np.array_equal(a, c)
    env = parallel_env(scenario="merge", num_controlled=2, action_type="meta", **TINY)
    first, _ = env.reset(seed=3)
    env.reset()  # no seed: the episode starts go on from the seeded generator
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again["agent_0"]["ego"], first["agent_0"]["ego"])


def test_pettingzoo_mode_rollouts_repeat() -> None:
    # mode actions with CTT traffic: the agents' choices are decoded jointly with the rest
    runs = []
    for _ in range(2):
        env = parallel_env(
            scenario="merge", num_controlled=2, action_type="mode", num_agents=6, num_modes=2
        )
        obs, infos = env.reset(seed=5)
        rng = np.random.default_rng(5)
        trace = []
        for _ in range(3):
            if not env.agents:
                break
            acts = {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents}
            obs, rew, term, trunc, infos = env.step(acts)
            trace.append(np.concatenate([np.r_[rew[a]] for a in sorted(rew)]))
            trace.append(np.concatenate([obs[a]["ego"] for a in sorted(obs)]))
        runs.append(np.concatenate(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_mode_action_spaces_of_every_agent_pickle() -> None:
    pz = parallel_env(scenario="merge", num_controlled=2, action_type="mode", **TINY)
    pz.reset(seed=0)
    for agent in pz.possible_agents:
        loaded = pickle.loads(pickle.dumps(pz.action_space(agent)))
        assert loaded == pz.action_space(agent) and loaded.contains(loaded.sample())


def test_parallel_env_reset_options_like_the_single_env() -> None:
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0), (80.0, 3.5, 12.0)])
    pz = parallel_env(scenario="highway", num_controlled=2, action_type="meta", **TINY)
    obs, _ = pz.reset(seed=0, options={"start": start})
    single = gym.make("ctt_rl/Highway-v0", action_type="meta", **TINY)
    one, _ = single.reset(seed=0, options={"start": start})
    for k in one:  # the same scene from the first agent: the same observation
        np.testing.assert_array_equal(obs["agent_0"][k], one[k])
    again, _ = pz.reset(seed=0, options={"start": start, "other": 1})  # PettingZoo's test does
    np.testing.assert_array_equal(again["agent_0"]["ego"], obs["agent_0"]["ego"])


def test_parallel_env_space_dicts_state_and_render_mode() -> None:
    from gymnasium import spaces

    with pytest.raises(ValueError, match=r"render_mode 'human': choose None or \['rgb_array'\]"):
        parallel_env(scenario="merge", num_controlled=2, render_mode="human", **TINY)
    pz = parallel_env(
        scenario="merge", num_controlled=2, action_type="meta", render_mode="rgb_array", **TINY
    )
    assert set(pz.observation_spaces) == set(pz.action_spaces) == set(pz.possible_agents)
    for a in pz.possible_agents:
        assert pz.observation_spaces[a] is pz.observation_space(a)
        assert pz.action_spaces[a] is pz.action_space(a)
    with pytest.raises(RuntimeError, match=r"reset\(\) before state\(\)"):
        pz.state()
    obs, _ = pz.reset(seed=0)
    space = pz.observation_space("agent_0")
    expect = np.concatenate([spaces.flatten(space, obs[a]) for a in pz.possible_agents])
    state = pz.state()
    assert isinstance(pz.state_space, spaces.Box) and state.shape == pz.state_space.shape
    assert state.dtype == np.float32 and pz.state_space.contains(state)
    np.testing.assert_array_equal(state, expect)
    obs, *_ = pz.step(dict.fromkeys(pz.agents, 1))
    after = pz.state()
    assert pz.state_space.contains(after) and not np.array_equal(after, state)
    np.testing.assert_array_equal(after[: expect.size // 2], spaces.flatten(space, obs["agent_0"]))
    frame = pz.render()
    assert frame.dtype == np.uint8 and frame.shape == (480, 480, 3)
    quiet = parallel_env(scenario="merge", num_controlled=2, action_type="meta", **TINY)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None
