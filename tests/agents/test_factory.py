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


@pytest.mark.parametrize(
    ("algo", "action_type", "per_transition"), [("SAC", "trajectory", 1.0), ("DQN", "meta", 0.25)]
)
@pytest.mark.parametrize("num_envs", [1, 3])
def test_off_policy_updates_per_transition_do_not_depend_on_num_envs(
    algo: str, action_type: str, per_transition: float, num_envs: int
) -> None:
    """SB3 counts gradient steps per vector step: the factory scales them with the scenes."""
    venv = CTTVecEnv(
        num_envs=num_envs, seed=0, scenario="merge", action_type=action_type, traffic="idm"
    )
    model = make_model(algo, venv, action_type)
    transitions_per_train = model.train_freq.frequency * num_envs
    assert model.gradient_steps / transitions_per_train == per_transition
