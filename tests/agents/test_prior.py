"""``ctt_rl.agents.prior``: the mode-prior and plan-prior policies start from the CTT's
prior / plan, train, save and load, and, untrained, drive like ctt_greedy / ctt_plan."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import FAST_ENV

from ctt_rl.agents.baselines import baseline
from ctt_rl.agents.factory import make_model
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.sb3 import CTTVecEnv


def _prior_model(algo: str = "MaskablePPO") -> tuple[object, CTTVecEnv]:
    venv = CTTVecEnv(num_envs=2, seed=0, scenario="merge", action_type="mode", **FAST_ENV)
    model = make_model(
        algo, venv, "mode", prior_logits=True, n_steps=8, batch_size=8, n_epochs=1, seed=3
    )
    return model, venv


@pytest.mark.parametrize("algo", ["MaskablePPO", "PPO"])
def test_prior_policy_starts_from_the_ctt_prior(algo: str) -> None:
    model, venv = _prior_model(algo)
    space = venv.observation_space
    space.seed(0)
    obs = {k: np.stack([space.sample()[k] for _ in range(6)]) for k in space.spaces}
    rng = np.random.default_rng(0)
    # distinct priors (each one a clear most likely mode), zero on infeasible modes
    prior = rng.dirichlet(np.full(9, 0.3), size=6).astype(np.float32)
    masks = rng.random((6, 9)) < 0.7
    masks[np.arange(6), prior.argmax(1)] = True
    prior = np.where(masks, prior, 0.0)
    prior /= prior.sum(1, keepdims=True)
    obs["mode_prior"] = prior
    ot, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        if algo == "MaskablePPO":
            probs = model.policy.get_distribution(ot, masks).distribution.probs.numpy()
        else:
            probs = model.policy.get_distribution(ot).distribution.probs.numpy()
    # an untrained correction is small: the policy samples (close to) the prior, floored
    target = np.maximum(prior, 1e-3) * (masks if algo == "MaskablePPO" else 1)
    target /= target.sum(1, keepdims=True)
    np.testing.assert_allclose(probs, target, atol=0.03)
    kw = {"action_masks": masks} if algo == "MaskablePPO" else {}
    act, _ = model.predict(obs, deterministic=True, **kw)
    np.testing.assert_array_equal(act, prior.argmax(1))  # = CTT-greedy


def test_prior_policy_trains_saves_and_loads(tmp_path) -> None:
    from sb3_contrib import MaskablePPO

    from ctt_rl.agents.prior import MaskablePriorPolicy

    model, venv = _prior_model()
    model.learn(16)
    assert model.num_timesteps == 16
    obs = venv.reset()
    masks = venv.action_masks()
    ot, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        probs = model.policy.get_distribution(ot, masks).distribution.probs
    model.save(tmp_path / "m.zip")
    loaded = MaskablePPO.load(tmp_path / "m.zip", device="cpu")
    assert isinstance(loaded.policy, MaskablePriorPolicy)
    with torch.no_grad():
        again = loaded.policy.get_distribution(ot, masks).distribution.probs
    torch.testing.assert_close(again, probs)


def test_untrained_prior_policy_drives_like_ctt_greedy() -> None:
    from ctt_rl.agents.evaluate import evaluate, sb3_policy

    model, _ = _prior_model()
    cfg = EnvConfig(scenario="merge", action_type="mode", episode_sec=4.0, **FAST_ENV)
    kw = {"episodes": 2, "num_envs": 2, "model": shared_model(None)}
    greedy = evaluate(baseline("ctt_greedy")[0], cfg, **kw)
    prior = evaluate(sb3_policy(model), cfg, **kw)
    assert prior == greedy


def _plan_prior_model(**env) -> tuple[object, CTTVecEnv]:
    venv = CTTVecEnv(
        num_envs=2, seed=0, scenario="merge", action_type="trajectory", **FAST_ENV, **env
    )
    model = make_model(
        "PPO", venv, "trajectory", prior_logits=True, n_steps=8, batch_size=8, n_epochs=1, seed=3
    )
    return model, venv


def test_plan_prior_policy_starts_from_the_ctt_plan() -> None:
    from ctt_rl.agents.prior import PLAN_PRIOR_STD

    model, venv = _plan_prior_model(plan_prior=True)
    space = venv.observation_space
    space.seed(0)
    obs = {k: np.stack([space.sample()[k] for _ in range(6)]) for k in space.spaces}
    obs["plan_prior"] = np.random.default_rng(0).uniform(-0.9, 0.9, (6, 2)).astype(np.float32)
    ot, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        dist = model.policy.get_distribution(ot).distribution
    # an untrained correction is small: the mean is the CTT's plan, the noise PLAN_PRIOR_STD
    np.testing.assert_allclose(dist.mean.numpy(), obs["plan_prior"], atol=0.05)
    np.testing.assert_allclose(dist.stddev.numpy(), PLAN_PRIOR_STD, rtol=1e-5)
    act, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(act, obs["plan_prior"], atol=0.05)


def test_plan_prior_policy_trains_saves_and_loads(tmp_path) -> None:
    from stable_baselines3 import PPO

    from ctt_rl.agents.prior import PlanPriorPolicy, is_prior_policy

    model, venv = _plan_prior_model(plan_prior=True)
    model.learn(16)
    assert model.num_timesteps == 16 and is_prior_policy(model.policy)
    ot, _ = model.policy.obs_to_tensor(venv.reset())
    with torch.no_grad():
        mean = model.policy.get_distribution(ot).distribution.mean
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    assert isinstance(loaded.policy, PlanPriorPolicy)
    with torch.no_grad():
        again = loaded.policy.get_distribution(ot).distribution.mean
    torch.testing.assert_close(again, mean)


def test_plan_prior_policy_needs_the_plan_prior_and_ppo() -> None:
    with pytest.raises(ValueError, match="plan_prior=True"):
        _plan_prior_model()
    venv = CTTVecEnv(
        num_envs=1, seed=0, scenario="merge", action_type="trajectory", plan_prior=True, **FAST_ENV
    )
    with pytest.raises(ValueError, match="trajectory actions with PPO; got SAC"):
        make_model("SAC", venv, "trajectory", prior_logits=True)


def test_plan_prior_policy_without_its_correction_drives_like_ctt_plan() -> None:
    from ctt_rl.agents.evaluate import evaluate, sb3_policy

    model, _ = _plan_prior_model(plan_prior=True)
    with torch.no_grad():  # g_theta = 0: the mean is exactly the CTT's plan
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.zero_()
    cfg = EnvConfig(
        scenario="merge", action_type="trajectory", plan_prior=True, episode_sec=4.0, **FAST_ENV
    )
    kw = {"episodes": 2, "num_envs": 2, "model": shared_model(None)}
    plan = evaluate(baseline("ctt_plan")[0], cfg, **kw)
    prior = evaluate(sb3_policy(model), cfg, **kw)
    assert plan["progress_m"] > 10.0
    np.testing.assert_equal(prior, plan)  # every metric (mode consistency: NaN in both)
