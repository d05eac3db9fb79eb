"""Features extractor, algorithm factory and rule baselines on the real environments."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctt_rl.agents.baselines import BASELINE_ENV, BASELINES, baseline
from ctt_rl.agents.extractor import SceneEncoder
from ctt_rl.agents.factory import make_model
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.gym_env import observation_space
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.sb3 import CTTVecEnv

torch.set_num_threads(1)
FAST = {"num_agents": 8, "num_modes": 2}


def _obs(action_type: str, b: int = 3) -> tuple[dict, object]:
    cfg = EnvConfig(scenario="merge", action_type=action_type, **FAST)
    core = DrivingCore(cfg, b, model=shared_model(None))
    obs = core.reset([np.random.default_rng(i) for i in range(b)])
    return {k: torch.as_tensor(v[:, 0]) for k, v in obs.items()}, cfg


def test_scene_encoder_is_permutation_invariant() -> None:
    obs, cfg = _obs("mode")
    enc = SceneEncoder(observation_space(cfg), d_model=16, heads=2).eval()
    out = enc(obs)
    assert out.shape == (3, 3 * 16 + 9) and torch.isfinite(out).all()
    perm = dict(obs)
    perm["agents"] = obs["agents"][:, torch.randperm(obs["agents"].shape[1])]
    perm["lanes"] = obs["lanes"][:, torch.randperm(obs["lanes"].shape[1])]
    torch.testing.assert_close(enc(perm), out, atol=1e-5, rtol=1e-5)
    # a scene with no other agent and no lane gives finite features
    empty = {
        **obs,
        "agents": torch.zeros_like(obs["agents"]),
        "lanes": torch.zeros_like(obs["lanes"]),
    }
    assert torch.isfinite(enc(empty)).all()


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_act_within_their_action_space(name: str) -> None:
    policy, action_type = baseline(name)
    cfg = EnvConfig(
        scenario="highway", action_type=action_type, **FAST, **BASELINE_ENV.get(name, {})
    )
    core = DrivingCore(cfg, 2, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(2)])
    rng = np.random.default_rng(0)
    for _ in range(3 * (5 if action_type == "control" else 1)):  # 3 s
        a = policy(core, rng)
        if action_type == "mode":
            assert core.action_masks()[np.arange(2), 0, a[:, 0]].all()
        else:
            assert a.shape == (2, 1, 2) and np.all(np.abs(a) <= 1)
        core.step(a)
    assert core.metrics()["progress_m"].min() > 15.0  # everyone drove on


def test_unknown_baseline_and_wrong_action_type_are_errors() -> None:
    with pytest.raises(ValueError, match="valid: ctt_greedy"):
        baseline("greedy")
    venv = CTTVecEnv(num_envs=1, seed=0, scenario="merge", action_type="meta", traffic="idm")
    with pytest.raises(ValueError, match="SAC cannot act in action_type='meta'"):
        make_model("SAC", venv, "meta")
    cfg = EnvConfig(scenario="merge", action_type="trajectory", **FAST)
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset([np.random.default_rng(0)])
    with pytest.raises(ValueError, match="ctt_plan needs .*plan_prior=True"):
        baseline("ctt_plan")[0](core, np.random.default_rng(0))


def test_maskable_ppo_learns_on_masked_modes() -> None:
    venv = CTTVecEnv(num_envs=2, seed=0, scenario="merge", action_type="mode", **FAST)
    model = make_model("MaskablePPO", venv, "mode", n_steps=8, batch_size=8, n_epochs=1)
    model.learn(16)
    assert model.num_timesteps == 16


def test_language_planner_follows_an_instruction() -> None:
    from ctt_rl.agents.language_planner import LanguagePlanner
    from ctt_rl.language import LanguageError

    cfg = EnvConfig(scenario="merge", action_type="mode", **FAST)
    core = DrivingCore(cfg, 2, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(2)])
    planner = LanguagePlanner("Ego does not pass agent 1")
    a = planner(core, np.random.default_rng(0))
    assert core.action_masks()[np.arange(2), 0, a[:, 0]].all()
    assert (planner.last["a2a"][:, 0, 1] == 0).all()  # S clamped in the CTT condition
    # the CTT's most likely mode under the condition honours it
    core.step(a)
    with pytest.raises(LanguageError, match="flies"):
        LanguagePlanner("Ego flies to the moon")(core, np.random.default_rng(0))


def test_language_planner_with_cropped_ctt_input() -> None:
    # crop_agents hands the CTT only the slots in use: an instruction naming an empty
    # slot is refused as on the full input (the agent is not on the road), and one
    # naming a present agent gives the same choice as without the crop
    from ctt_rl.agents.language_planner import LanguagePlanner

    choices = {}
    for crop in (False, True):
        cfg = EnvConfig(scenario="merge", action_type="mode", crop_agents=crop, **FAST)
        core = DrivingCore(cfg, 2, model=shared_model(None))
        core.reset([np.random.default_rng(i) for i in range(2)])
        n_used = core.decision.batch.num_agents
        assert n_used < core.state.num_agents if crop else n_used == core.state.num_agents
        choices[crop] = LanguagePlanner("Ego does not pass agent 1")(core, np.random.default_rng(0))
        empty = core.state.num_agents - 1  # the last slot: no car in either scene
        assert not core.state.valid[:, empty].any()
        with pytest.raises(ValueError, match="not on the road"):
            LanguagePlanner(f"Ego does not pass agent {empty}")(core, np.random.default_rng(0))
    assert np.array_equal(choices[False], choices[True])


def _prior_model(algo: str = "MaskablePPO") -> tuple[object, CTTVecEnv]:
    venv = CTTVecEnv(num_envs=2, seed=0, scenario="merge", action_type="mode", **FAST)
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


def test_prior_logits_need_mode_actions_and_ppo() -> None:
    venv = CTTVecEnv(num_envs=1, seed=0, scenario="merge", action_type="meta", traffic="idm")
    with pytest.raises(ValueError, match="prior_logits needs mode actions"):
        make_model("DQN", venv, "meta", prior_logits=True)


def test_untrained_prior_policy_drives_like_ctt_greedy() -> None:
    from ctt_rl.agents.evaluate import evaluate, sb3_policy

    model, _ = _prior_model()
    cfg = EnvConfig(scenario="merge", action_type="mode", episode_sec=4.0, **FAST)
    kw = {"episodes": 2, "num_envs": 2, "model": shared_model(None)}
    greedy = evaluate(baseline("ctt_greedy")[0], cfg, **kw)
    prior = evaluate(sb3_policy(model), cfg, **kw)
    assert prior == greedy


def _plan_prior_model(**env) -> tuple[object, CTTVecEnv]:
    venv = CTTVecEnv(num_envs=2, seed=0, scenario="merge", action_type="trajectory", **FAST, **env)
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
        num_envs=1, seed=0, scenario="merge", action_type="trajectory", plan_prior=True, **FAST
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
        scenario="merge", action_type="trajectory", plan_prior=True, episode_sec=4.0, **FAST
    )
    kw = {"episodes": 2, "num_envs": 2, "model": shared_model(None)}
    plan = evaluate(baseline("ctt_plan")[0], cfg, **kw)
    prior = evaluate(sb3_policy(model), cfg, **kw)
    assert plan["progress_m"] > 10.0
    np.testing.assert_equal(prior, plan)  # every metric (mode consistency: NaN in both)


def test_evaluation_scores_the_same_episodes_whatever_the_batch() -> None:
    """A deterministic ego under IDM traffic: episode ``i`` is the same in any batch, so
    one scene at a time and four at once must score the same ``episodes`` episodes (the
    batched loop once started extra episodes when several scenes ended together and
    kept the first to finish)."""
    from ctt_rl.agents.evaluate import evaluate

    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=4
    )
    policy = baseline("constant_speed")[0]
    one = evaluate(policy, cfg, episodes=6, num_envs=1)
    four = evaluate(policy, cfg, episodes=6, num_envs=4)
    assert one["episodes"] == four["episodes"] == 6
    np.testing.assert_equal(one, four)  # NaN mode consistency compares equal


def test_evaluate_progress_bar_goes_to_stderr_and_changes_nothing(capsys) -> None:
    from ctt_rl.agents.evaluate import evaluate

    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=2
    )
    policy = baseline("constant_speed")[0]
    quiet = evaluate(policy, cfg, episodes=3, num_envs=2)
    assert capsys.readouterr().err == ""
    shown = evaluate(policy, cfg, episodes=3, num_envs=2, progress="held-out")
    out = capsys.readouterr()
    assert "held-out" in out.err and "/3 [" in out.err and out.out == ""
    np.testing.assert_equal(quiet, shown)
