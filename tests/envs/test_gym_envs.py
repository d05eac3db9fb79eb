"""The Gymnasium, vector, SB3 and PettingZoo environments over the batched driving core,
with the shipped CTT as traffic: API checks, seeded determinism, reactivity on a
hand-built road, mode consistency and clear errors."""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from helpers import straight_road_start

import ctt_rl  # noqa: F401  (registers the ids)
from ctt_rl.envs import ENV_IDS, parallel_env
from ctt_rl.envs.config import ACTION_TYPES, REWARD_TERMS, EnvConfig, InvalidActionError
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.lane_plans import lane_path
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.mode_actions import decode_every_action
from ctt_rl.envs.models import shared_model

torch.set_num_threads(1)

# small but real: the shipped checkpoint, fewer agents and modes than the defaults
FAST = {"num_agents": 8, "num_modes": 2}
# warnings check_env may raise that are about its own heuristics, not our env
WHITELIST: tuple[str, ...] = ()


def _random_action(env, obs, rng: np.random.Generator):
    if env.unwrapped.cfg.action_type == "mode":
        mask = env.unwrapped.action_masks()
        return int(rng.choice(np.flatnonzero(mask)))
    if env.unwrapped.cfg.action_type == "meta":
        return int(rng.integers(5))
    return rng.uniform(-1, 1, size=2).astype(np.float32)


@pytest.mark.parametrize("action_type", ACTION_TYPES)
@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_every_id_and_action_type(env_id: str, action_type: str) -> None:
    # check_env samples its step action before a reset, so a mode that is feasible in the
    # previous scene may be masked in the next: mode envs replace it (and count it)
    kw = {"infeasible": "replace"} if action_type == "mode" else {}
    env = gym.make(env_id, action_type=action_type, render_mode="rgb_array", **FAST, **kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    bad = [str(w.message) for w in caught if not any(s in str(w.message) for s in WHITELIST)]
    assert not bad, bad
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[-1] == 3
    env.close()


def test_unknown_keyword_lists_the_valid_ones() -> None:
    with pytest.raises(TypeError, match=r"unknown keyword argument\(s\) trafic.*valid:.*traffic"):
        gym.make("ctt_rl/Highway-v0", trafic="idm")
    with pytest.raises(ValueError, match="unknown traffic 'rule'"):
        gym.make("ctt_rl/Highway-v0", traffic="rule")
    with pytest.raises(ValueError, match="unknown action_type"):
        gym.make("ctt_rl/Highway-v0", action_type="steer")


def test_masked_mode_action_is_rejected_with_a_clear_error() -> None:
    env = gym.make("ctt_rl/Merge-v0", traffic="idm", **FAST)
    env.reset(seed=0)
    mask = env.unwrapped.action_masks()
    assert mask.any() and not mask.all()  # some modes are infeasible
    with pytest.raises(InvalidActionError, match="masked"):
        env.step(int(np.flatnonzero(~mask)[0]))
    with pytest.raises(InvalidActionError, match=r"\[0, 9\)"):
        env.step(9)


def _rollout_single(env_id: str, seed: int, steps: int, **kw) -> list[np.ndarray]:
    env = gym.make(env_id, **kw)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(_random_action(env, obs, rng))
        out.append(np.concatenate([obs["ego"], obs["agents"].ravel(), [r]]))
        if term or trunc:
            obs, _ = env.reset()
    return out


def test_single_rollouts_repeat_exactly_from_the_same_seed() -> None:
    kw = {"action_type": "control", "traffic": "ctt", **FAST}
    a = _rollout_single("ctt_rl/Highway-v0", 7, 200, **kw)
    b = _rollout_single("ctt_rl/Highway-v0", 7, 200, **kw)
    c = _rollout_single("ctt_rl/Highway-v0", 8, 20, **kw)
    assert len(a) == 200
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert not np.array_equal(np.stack(a[:20]), np.stack(c))


def _rollout_vec(seed: int, steps: int) -> np.ndarray:
    env = gym.make_vec(
        "ctt_rl/Merge-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        action_type="control",
        **FAST,
    )
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        a = rng.uniform(-1, 1, size=(2, 2)).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        out.append(np.concatenate([obs["ego"].ravel(), r]))
    return np.stack(out)


def test_batched_rollouts_repeat_exactly_from_the_same_seed() -> None:
    a, b = _rollout_vec(3, 200), _rollout_vec(3, 200)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (200, 2 * 8 + 2)


def _highway_vec(**kw) -> gym.vector.VectorEnv:
    """Two batched highway scenes with IDM traffic."""
    vec = {"num_envs": 2, "vectorization_mode": "vector_entry_point"}
    return gym.make_vec("ctt_rl/Highway-v0", **vec, traffic="idm", **kw)


def test_vector_env_autoresets_on_the_next_step() -> None:
    env = _highway_vec(action_type="meta", episode_sec=2.0)
    env.reset(seed=0)
    ends = []
    rewards = []
    for _ in range(5):
        _, r, term, trunc, info = env.step(np.array([1, 1]))
        ends.append(term | trunc)
        rewards.append(r)
    # 2 s episodes of 1 s decisions: end at step 2, reset at step 3 (reward 0), end at 5
    assert ends[1].all() and not ends[2].any() and not ends[3].any() and ends[4].all()
    assert (rewards[2] == 0).all() and (rewards[3] != 0).all()
    assert set(info["reward_terms"]) == set(REWARD_TERMS)


def test_vector_env_autoreset_of_one_scene_does_not_step_its_new_episode() -> None:
    """Scene 0 steers off the road while scene 1 drives on: the step after scene 0 ends
    returns its new episode's first observation (nothing stepped, reward 0), and scene 1
    goes on being stepped."""
    env = _highway_vec(action_type="control", num_agents=6)
    env.reset(seed=0)
    core = env.unwrapped.core
    a = np.array([[0.0, 1.0], [0.0, 0.0]], dtype=np.float32)  # full left yaw / straight
    for _ in range(60):
        _, _, term, trunc, _ = env.step(a)
        if term[0] or trunc[0]:
            break
    assert term[0] and not (term[1] or trunc[1])
    t1 = int(core.ep_t[1])
    obs, r, term, trunc, _ = env.step(a)
    assert int(core.ep_t[0]) == 0 and int(core.ep_t[1]) == t1 + 1
    assert r[0] == 0 and not (term[0] or trunc[0])
    assert obs["ego"][0, -1] == 0  # elapsed time of the new episode
    env.step(a)
    assert int(core.ep_t[0]) == 1


def test_info_holds_named_reward_terms_and_metrics() -> None:
    env = gym.make("ctt_rl/Roundabout-v0", action_type="mode", **FAST)
    obs, _ = env.reset(seed=1)
    action = int(np.argmax(obs["mode_prior"]))
    obs, r, term, trunc, info = env.step(action)
    assert set(info["reward_terms"]) == set(REWARD_TERMS)
    weights = env.unwrapped.cfg.reward.as_dict()
    assert r == pytest.approx(sum(weights[k] * v for k, v in info["reward_terms"].items()), 1e-5)
    m = info["metrics"]
    for key in ("collision", "off_road", "success", "progress_m", "jerk", "min_ttc"):
        assert key in m
    assert m["progress_m"] > 0 and m["chosen_mode"] == action and m["decisions"] == 1
    assert m["mode_consistent"] in (True, False)


def test_ctt_traffic_reacts_to_a_braking_ego_and_replay_does_not() -> None:
    """The ego brakes hard in front of a follower on a straight one-lane road.

    Under ``replay`` the follower keeps its logged 15 m/s and runs into the ego. The
    CTT-driven follower re-plans from the history (ego included), sees the ego
    decelerate, slows down and stops behind it. With the shipped checkpoint this needs
    a re-plan every step (``replan_sec=0.2``): at the default 1 s the decoded braking
    comes too late in each plan to be tracked (measured; noted on the issue).
    """
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0)], lanes_y=(0.0,))
    result = {}
    for traffic in ("ctt", "replay"):
        cfg = EnvConfig(
            action_type="control",
            traffic=traffic,
            num_agents=2,
            mode_temperature=0,
            replan_sec=0.2,
        )
        core = DrivingCore(cfg, 1, model=shared_model(None))
        core.reset([np.random.default_rng(0)], starts=[start])
        speed = []
        for _ in range(30):  # 6 s: the ego stops after 2.5 s, replay hits it at 4.6 s
            core.step(np.array([[[-0.6, 0.0]]], dtype=np.float32))
            speed.append(float(core.state.speed[0, 1]))
        result[traffic] = (bool(core.state.crashed[0, 0]), np.array(speed))
    crashed_replay, v_replay = result["replay"]
    crashed_ctt, v_ctt = result["ctt"]
    assert crashed_replay and np.allclose(v_replay[:20], 15.0)
    assert not crashed_ctt
    assert v_ctt[19] < 5.0  # 4 s in, the CTT follower has slowed from 15 m/s to a crawl


def test_follow_guard_makes_ctt_traffic_stop_behind_a_braking_ego() -> None:
    """At the default re-plan period (1 s) the CTT follower's plans slow too little
    behind an ego that brakes hard (15 to 13-14 m/s in 4 s), and it runs into the ego;
    with ``follow_guard`` its tracking controller brakes behind the ego instead
    (``"traffic"``; ``"all"`` would not touch the ego's ``control`` actions either)."""
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0)], lanes_y=(0.0,))
    result = {}
    for guard in ("off", "traffic"):
        cfg = EnvConfig(
            action_type="control",
            traffic="ctt",
            num_agents=2,
            mode_temperature=0,
            follow_guard=guard,
        )
        assert cfg.replan_sec == 1.0
        core = DrivingCore(cfg, 1, model=shared_model(None))
        core.reset([np.random.default_rng(0)], starts=[start])
        speed, gap = [], []
        for _ in range(30):  # 6 s: the ego stops after 2.5 s
            core.step(np.array([[[-0.6, 0.0]]], dtype=np.float32))
            st = core.state
            speed.append(float(st.speed[0, 1]))
            gap.append(float(st.xy[0, 0, 0] - st.xy[0, 1, 0]) - 4.5)  # bumper to bumper
        result[guard] = (bool(core.state.crashed[0, 0]), np.array(speed), np.array(gap))
    crashed, v_free, _ = result["off"]
    assert crashed and v_free[20] > 12.0  # barely slower 4 s in
    crashed, v_guard, gap = result["traffic"]
    assert not crashed and gap.min() > 1.0
    assert v_guard[-1] < 0.3 * v_guard[0]


def test_follow_guard_all_brakes_the_ego_before_a_stopped_car() -> None:
    """``"all"`` guards the controlled agent's plan too: asked to keep 15 m/s towards a
    car standing in its lane, the ego crashes unguarded (and with ``"traffic"``, which
    leaves it alone) and stops behind the car with ``"all"``."""
    start = straight_road_start([(0.0, 0.0, 15.0), (60.0, 0.0, 0.0)], lanes_y=(0.0,))
    crashed = {}
    for guard in ("off", "traffic", "all"):
        cfg = EnvConfig(action_type="trajectory", traffic="replay", num_agents=2)
        cfg = dataclasses.replace(cfg, follow_guard=guard)
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[start])
        for _ in range(8):
            if core.scene_done.all():
                break
            core.step(np.array([[[0.0, 0.0]]], dtype=np.float32))  # mid speed range, keep lane
        crashed[guard] = bool(core.metrics()["collision"][0, 0])
    assert crashed == {"off": True, "traffic": True, "all": False}


def test_mode_actions_are_executed_consistently() -> None:
    """A chosen (feasible) mode gives an ego trajectory with its factors in >= 95 % of
    decisions, on a fixed seed set with the shipped checkpoint."""
    rng = np.random.default_rng(0)
    total = consistent = 0
    for scenario in ("highway", "merge", "roundabout", "intersection"):
        core = DrivingCore(
            EnvConfig(scenario=scenario, action_type="mode", num_modes=2),
            3,
            model=shared_model(None),
        )
        core.reset([np.random.default_rng(s) for s in range(3)])
        for _ in range(4):
            masks = core.action_masks()[:, 0]
            a = np.array([rng.choice(np.flatnonzero(m)) for m in masks])[:, None]
            live = ~core.scene_done.numpy()
            core.step(a)
            ok = core.metrics()["mode_consistent"][:, 0]
            total += int(live.sum())
            consistent += int((ok & live).sum())
    assert total >= 40
    assert consistent / total >= 0.95, (consistent, total)


def test_decoding_only_feasible_actions_changes_nothing_for_them() -> None:
    """The decision decodes only the actions its prior mask allows. Against decoding
    every action (an all-true mask) from the same generator state, the feasible ones
    get the same realised flags and bit-equal plans, and the skipped ones none."""
    core = DrivingCore(
        EnvConfig(scenario="intersection", action_type="mode", num_modes=2),
        3,
        model=shared_model(None),
    )
    core.reset([np.random.default_rng(s) for s in range(3)])
    prior = torch.where(core.decision.mask, core.decision.prior, -1.0)
    core.step(prior.argmax(-1).numpy())  # a decision further in: relevant agents nearby
    dec = core.decision
    k, na = core.k, core.cfg.num_mode_actions
    some = torch.zeros(3, k, na, dtype=torch.bool)
    some[:, :, ::2] = True  # the skipped actions include realisable ones
    some[2] = False  # a scene with no allowed action decodes all of its actions
    out = {}
    for name, mask in (("all", torch.ones_like(some)), ("some", some)):
        gen = torch.Generator().manual_seed(7)
        args = (dec.batch, dec.enc, mask, dec.lane_idx, dec.relevant, core.cfg, gen)
        realised, plans = decode_every_action(core.model, *args)
        out[name] = (realised, plans[0])
    (r_all, p_all), (r_some, p_some) = out["all"], out["some"]
    todo = some.clone()
    todo[2] = True
    assert r_all[~todo].any()  # skipping them was not trivial
    assert torch.equal(r_some[todo], r_all[todo])
    assert not r_some[~todo].any()
    decoded = todo[:, 0]  # (B, A) with k = 1
    assert torch.equal(p_some[decoded], p_all[decoded])
    assert p_some[~decoded].isnan().all()


def test_executed_mode_plans_stay_on_the_road() -> None:
    """With ``plan_on_road`` (the default) the ego's executed plan is a fixed point of
    ``onto_road``: no waypoint off the road beside a lane (the roundabout's entries are
    where the decoder cuts corners)."""
    from ctt_rl.envs.lanes import onto_road

    worst = {}
    for on_road in (True, False):
        core = DrivingCore(
            EnvConfig(scenario="roundabout", action_type="mode", num_modes=2, plan_on_road=on_road),
            4,
            model=shared_model(None),
        )
        core.reset([np.random.default_rng(s) for s in range(4)])
        worst[on_road] = 0.0
        for _ in range(3):
            prior = torch.where(core.decision.mask, core.decision.prior, -1.0)
            core.step(prior.argmax(-1).numpy())
            st, plan = core.state, core.episode.plan_xy[:, 0]
            again = onto_road(plan, st.lane_xy, st.lane_width, st.lane_valid)
            worst[on_road] = max(worst[on_road], float((again - plan).norm(dim=-1).max()))
    assert worst[True] < 1e-4
    assert worst[False] > 0.5  # the raw decodes do leave the road on these seeds


@pytest.mark.parametrize("action_type", ["mode", "meta"])
def test_pettingzoo_parallel_api(action_type: str) -> None:
    from pettingzoo.test import parallel_api_test

    env = parallel_env(scenario="merge", num_controlled=2, action_type=action_type, **FAST)
    parallel_api_test(env, num_cycles=6)  # samples mode actions with info["action_mask"]


@pytest.mark.parametrize("action_type", ["mode", "meta"])
def test_pettingzoo_parallel_seed_test(action_type: str) -> None:
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(
        lambda: parallel_env(scenario="merge", num_controlled=2, action_type=action_type, **FAST),
        num_cycles=4,
    )


def test_pettingzoo_mode_rollouts_repeat() -> None:
    runs = []
    for _ in range(2):
        env = parallel_env(scenario="merge", num_controlled=2, action_type="mode", **FAST)
        obs, infos = env.reset(seed=5)
        rng = np.random.default_rng(5)
        trace = []
        for _ in range(4):
            if not env.agents:
                break
            acts = {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents}
            obs, rew, term, trunc, infos = env.step(acts)
            trace.append(np.concatenate([np.r_[rew[a]] for a in sorted(rew)]))
            trace.append(np.concatenate([obs[a]["ego"] for a in sorted(obs)]))
        runs.append(np.concatenate(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_sb3_vec_env_runs_ppo() -> None:
    from stable_baselines3 import PPO

    from ctt_rl.envs.sb3 import CTTVecEnv

    venv = CTTVecEnv(num_envs=2, seed=0, scenario="highway", action_type="meta", traffic="idm")
    model = PPO("MultiInputPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, seed=0)
    model.learn(16)
    obs = venv.reset()
    assert obs["ego"].shape == (2, 8)
    masks = venv.env_method("action_masks")
    assert len(masks) == 2 and masks[0].shape == (5,)


def _plan_prior_core(b: int = 2) -> DrivingCore:
    cfg = EnvConfig(scenario="merge", action_type="trajectory", plan_prior=True, **FAST)
    core = DrivingCore(cfg, b, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(b)])
    return core


def test_plan_action_recovers_the_action_of_an_expressible_path() -> None:
    core = _plan_prior_core()
    st = core.state
    rows = torch.arange(2)[:, None]
    lane, _ = aligned_lane(st, core.k)
    width = st.lane_width[rows, lane]
    top = 1.2 * core.spec.ref_speed
    # a target speed the 2 m/s² ramp reaches within the decision period, lateral on the grid
    v_target = st.speed[:, :1] + torch.tensor([[1.5], [-1.0]])
    lateral = torch.tensor([[0.3], [-0.2]])
    xy, sp = lane_path(st, lane, lateral * width, v_target, num_fut=core.num_fut, dt=core.cfg.dt)
    act = core.plan_action(xy, sp)
    torch.testing.assert_close(act[..., 0], 2 * v_target / top - 1, atol=1e-5, rtol=0)
    torch.testing.assert_close(act[..., 1], lateral, atol=1e-6, rtol=0)


def test_plan_prior_observation_is_the_ctt_plan_and_driving_it_repeats() -> None:
    core = _plan_prior_core()
    obs = core.reset([np.random.default_rng(i) for i in range(2)])
    prior = obs["plan_prior"]
    assert prior.shape == (2, 1, 2) and np.all(np.abs(prior) <= 1)
    # the prior is the action of the ego's plan in the CTT's most likely scene mode
    ml = core.plan_action(core.episode.ml_plan_xy, core.episode.ml_plan_speed).numpy()
    np.testing.assert_array_equal(prior, ml)
    runs = []
    for _ in range(2):
        obs = core.reset([np.random.default_rng(i) for i in range(2)])
        seen = []
        for _ in range(4):
            obs, *_ = core.step(obs["plan_prior"])
            seen.append(obs["plan_prior"].copy())
        runs.append(np.stack(seen))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert core.metrics()["progress_m"].min() > 20.0  # the CTT's plans drive on


def test_plan_prior_needs_ctt_traffic_trajectory_actions_and_one_replan_per_decision() -> None:
    with pytest.raises(ValueError, match="plan_prior needs action_type='trajectory'"):
        EnvConfig(action_type="mode", plan_prior=True)
    with pytest.raises(ValueError, match="and traffic='ctt'"):
        EnvConfig(action_type="trajectory", traffic="idm", plan_prior=True)
    with pytest.raises(ValueError, match="replan_sec == decision_sec"):
        EnvConfig(action_type="trajectory", plan_prior=True, replan_sec=0.4)


def test_check_env_with_the_plan_prior() -> None:
    env = gym.make("ctt_rl/Roundabout-v0", action_type="trajectory", plan_prior=True, **FAST)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    bad = [str(w.message) for w in caught if not any(s in str(w.message) for s in WHITELIST)]
    assert not bad, bad
    obs, _ = env.reset(seed=0)
    assert "plan_prior" in obs and env.observation_space.contains(obs)
