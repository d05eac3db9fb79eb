"""``SharedPolicyVecEnv``: ``k`` cars of ``B`` scenes as ``B * k`` slots of one policy; a car
that ends sits out (zero observation and reward) until its scene's next episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import FAST_ENV

from ctt_rl.agents.factory import make_model
from ctt_rl.envs.sb3_shared import SharedPolicyVecEnv

torch.set_num_threads(1)


def test_cars_that_end_sit_out_until_their_scene_restarts() -> None:
    env = SharedPolicyVecEnv(
        2,
        3,
        seed=0,
        scenario="merge",
        action_type="mode",
        traffic="idm",
        episode_sec=12.0,
        **FAST_ENV,
    )
    obs = env.reset()
    assert env.num_envs == 6 and obs["ego"].shape[0] == 6
    rng = np.random.default_rng(0)
    out = np.zeros(6, dtype=bool)  # slots whose car ended while its scene went on
    seen_out = scene_ends = 0
    for _ in range(14):
        masks = env.action_masks()
        a = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        obs, reward, done, infos = env.step(a)
        scene = done.reshape(2, 3).all(-1)
        for s in range(6):
            if out[s] and not scene[s // 3]:  # sitting out: nothing happens to it
                assert not done[s] and reward[s] == 0.0
                assert all(not np.any(v[s]) for v in obs.values())
                seen_out += 1
            if done[s]:
                assert "terminal_observation" in infos[s]
        ended = done & ~out
        out = (out | ended) & ~np.repeat(scene, 3)
        scene_ends += int(scene.sum())
    assert scene_ends >= 1 and seen_out >= 1  # both cases met in these 14 decisions


def test_maskable_ppo_trains_one_shared_policy_on_the_cars() -> None:
    env = SharedPolicyVecEnv(
        1, 2, seed=0, scenario="merge", action_type="mode", traffic="idm", **FAST_ENV
    )
    model = make_model("MaskablePPO", env, "mode", n_steps=4, batch_size=8, n_epochs=1)
    model.learn(8)
    assert model.num_timesteps == 8


def test_one_car_is_the_single_agent_env() -> None:
    with pytest.raises(ValueError, match="use CTTVecEnv"):
        SharedPolicyVecEnv(2, 1, scenario="merge", action_type="mode")
