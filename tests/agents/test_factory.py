"""``ctt_rl.agents.factory``: ``make_model`` builds a MaskablePPO that learns on masked
modes and refuses prior logits without mode actions and PPO."""

from __future__ import annotations

import pytest
from helpers import FAST_ENV

from ctt_rl.agents.factory import make_model
from ctt_rl.envs.sb3 import CTTVecEnv


def test_maskable_ppo_learns_on_masked_modes() -> None:
    venv = CTTVecEnv(num_envs=2, seed=0, scenario="merge", action_type="mode", **FAST_ENV)
    model = make_model("MaskablePPO", venv, "mode", n_steps=8, batch_size=8, n_epochs=1)
    model.learn(16)
    assert model.num_timesteps == 16


def test_prior_logits_need_mode_actions_and_ppo() -> None:
    venv = CTTVecEnv(num_envs=1, seed=0, scenario="merge", action_type="meta", traffic="idm")
    with pytest.raises(ValueError, match="prior_logits needs mode actions"):
        make_model("DQN", venv, "meta", prior_logits=True)
