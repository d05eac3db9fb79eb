"""The Gymnasium single and vector environments (``ctt_rl.envs.gym_env``): API checks of
every id and action type, seeded determinism, next-step autoreset, named reward terms,
clear errors; picklable mode action spaces whose samples are feasible, the vector env's
seeding, reset options and retry of a rejected step, frame rates, single-agent checks
and scenarios fixed by the id."""

from __future__ import annotations

import copy
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from helpers import straight_road_start

import ctt_rl  # noqa: F401  (registers the ids)
from ctt_rl.envs import ENV_IDS, parallel_env
from ctt_rl.envs.config import ACTION_TYPES, REWARD_TERMS, InvalidActionError
from ctt_rl.envs.gym_env import ModeActionSpace, ModeVectorActionSpace

torch.set_num_threads(1)

# small but real: the shipped checkpoint, fewer agents and modes than the defaults
FAST = {"num_agents": 8, "num_modes": 2}
# IDM traffic: the adapter, not the traffic, is tested
TINY = {"traffic": "idm", "num_agents": 6, "num_modes": 2}
# warnings check_env may raise that are about its own heuristics, not our env
WHITELIST: tuple[str, ...] = ()


def _random_action(env, obs, rng: np.random.Generator):
    if env.unwrapped.cfg.action_type == "mode":
        mask = env.unwrapped.action_masks()
        return int(rng.choice(np.flatnonzero(mask)))
    if env.unwrapped.cfg.action_type == "meta":
        return int(rng.integers(5))
    return rng.uniform(-1, 1, size=2).astype(np.float32)


def test_check_env_with_mode_paces() -> None:
    env = gym.make(
        "ctt_rl/Highway-v0", action_type="mode", traffic="idm", mode_paces=[1.0, 1.25], **FAST
    )
    check_env(env.unwrapped)
    assert env.action_space.n == 18 and env.observation_space["mode_prior"].shape == (18,)


@pytest.mark.parametrize("action_type", ACTION_TYPES)
@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_every_id_and_action_type(env_id: str, action_type: str) -> None:
    # check_env samples its step action before a reset, so a mode that is feasible in the
    # previous scene may be masked in the next: the default infeasible="replace" replaces
    # it (and counts it); no keyword is needed for check_env to pass
    kw: dict = {}
    # the API does not depend on the traffic: CTT traffic on merge, IDM elsewhere (mode
    # actions run the CTT for the decision either way)
    kw["traffic"] = "ctt" if env_id == "ctt_rl/Merge-v0" else "idm"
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
    env = gym.make("ctt_rl/Merge-v0", traffic="idm", infeasible="raise", **FAST)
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
    assert a.shape == (200, 2 * 15 + 2)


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
    assert obs["ego"][0, 7] == 0  # elapsed time of the new episode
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


def test_check_env_with_the_plan_prior() -> None:
    env = gym.make("ctt_rl/Roundabout-v0", action_type="trajectory", plan_prior=True, **FAST)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    bad = [str(w.message) for w in caught if not any(s in str(w.message) for s in WHITELIST)]
    assert not bad, bad
    obs, _ = env.reset(seed=0)
    assert "plan_prior" in obs and env.observation_space.contains(obs)


def _vec(num_envs: int = 2, scenario: str = "Merge", **kw) -> gym.vector.VectorEnv:
    return gym.make_vec(
        f"ctt_rl/{scenario}-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        **{**TINY, **kw},
    )


def test_mode_action_spaces_pickle_and_unpickled_ones_sample_uniformly() -> None:
    env = gym.make("ctt_rl/Merge-v0", action_type="mode", **TINY)
    env.reset(seed=0)
    space = env.action_space
    loaded = pickle.loads(pickle.dumps(space))
    assert isinstance(loaded, ModeActionSpace) and loaded == space and loaded.n == space.n
    assert loaded._core is None and all(loaded.contains(loaded.sample()) for _ in range(20))
    # a deep copy (same process) keeps sampling feasible modes
    clone = copy.deepcopy(space)
    mask = env.unwrapped.action_masks()
    assert all(mask[clone.sample()] for _ in range(20))

    vec = _vec(action_type="mode")
    vec.reset(seed=0)
    loaded = pickle.loads(pickle.dumps(vec.action_space))
    assert isinstance(loaded, ModeVectorActionSpace) and loaded == vec.action_space
    assert loaded.contains(loaded.sample())


def test_maskable_ppo_saves_and_loads_on_a_mode_env(tmp_path) -> None:
    from sb3_contrib import MaskablePPO

    env = gym.make("ctt_rl/Merge-v0", action_type="mode", **TINY)
    kw = {"n_steps": 4, "batch_size": 4, "n_epochs": 1, "seed": 0}
    model = MaskablePPO("MultiInputPolicy", env, policy_kwargs={"net_arch": [8]}, **kw)
    model.learn(4)
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = MaskablePPO.load(path, env=env)
    obs, _ = env.reset(seed=1)
    mask = env.unwrapped.action_masks()
    action, _ = loaded.predict(obs, action_masks=mask, deterministic=True)
    assert mask[int(action)]


def test_vector_reset_without_a_seed_goes_on_with_the_seeded_generators() -> None:
    runs = []
    for _ in range(2):
        env = _vec(action_type="meta")
        first, _ = env.reset(seed=0)
        second, _ = env.reset()
        runs.append(second["ego"])
        assert not np.array_equal(first["ego"], second["ego"])  # the stream went on
    np.testing.assert_array_equal(runs[0], runs[1])
    fresh = _vec(action_type="meta")
    fresh.reset()  # the first reset without a seed draws fresh entropy
    assert len(fresh.unwrapped._rngs) == 2


def test_vector_reset_accepts_numpy_integer_seeds() -> None:
    env = _vec(action_type="meta")
    a, _ = env.reset(seed=np.int64(3))
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a["ego"], b["ego"])
    c, _ = env.reset(seed=[np.int64(3), np.int32(4)])
    d, _ = env.reset(seed=[3, 4])
    np.testing.assert_array_equal(c["ego"], d["ego"])


def test_vector_reset_validates_its_options_and_starts_given_scenes() -> None:
    env = _vec(scenario="Highway", action_type="meta")
    with pytest.raises(ValueError, match=r"unknown reset options \['bogus'\]; valid: start"):
        env.reset(seed=0, options={"bogus": 1})
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0)], lanes_y=(0.0,))
    with pytest.raises(ValueError, match="give a Start or a sequence of 2 Starts"):
        env.reset(seed=0, options={"start": [start]})
    obs, _ = env.reset(seed=0, options={"start": start})
    single = gym.make("ctt_rl/Highway-v0", action_type="meta", **TINY)
    one, _ = single.reset(seed=0, options={"start": start})
    for k in obs:
        np.testing.assert_array_equal(obs[k][0], one[k])
        np.testing.assert_array_equal(obs[k][1], one[k])
    both, _ = env.reset(seed=0, options={"start": [start, start]})
    np.testing.assert_array_equal(both["ego"], obs["ego"])


def test_vector_mode_samples_are_feasible_in_every_scene() -> None:
    env = _vec(action_type="mode")
    env.reset(seed=1)
    for _ in range(6):
        action = env.action_space.sample()
        masks = env.unwrapped.action_masks()
        assert masks[np.arange(2), action].all()
        env.step(action)  # never InvalidActionError


def _off_road_in_scene_0(env: gym.vector.VectorEnv, a: np.ndarray) -> None:
    """Step until scene 0 (full left yaw) has left the road and scene 1 drives on."""
    env.reset(seed=0)
    for _ in range(60):
        _, _, term, trunc, _ = env.step(a)
        if term[0] or trunc[0]:
            break
    assert term[0] and not (term[1] or trunc[1])


def test_a_rejected_vector_step_can_be_retried_without_losing_an_episode() -> None:
    a = np.array([[0.0, 1.0], [0.0, 0.0]], dtype=np.float32)
    bad = np.array([[0.0, 1.0], [np.nan, 0.0]], dtype=np.float32)
    runs = []
    for reject in (False, True):
        env = _vec(scenario="Highway", action_type="control")
        _off_road_in_scene_0(env, a)
        if reject:
            with pytest.raises(InvalidActionError, match="finite"):
                env.step(bad)
        trace = []
        for _ in range(3):
            obs, r, term, trunc, _ = env.step(a)
            trace.append(np.concatenate([obs["ego"].ravel(), r, term, trunc]))
        runs.append(np.stack(trace))
        assert int(env.unwrapped.core.ep_t[0]) == 2  # reset once, then stepped twice
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize(
    ("action_type", "kw", "fps"),
    [
        ("mode", {}, 1),
        ("meta", {}, 1),
        ("trajectory", {"decision_sec": 0.5}, 2),
        ("control", {}, 5),
    ],
)
def test_render_fps_is_one_frame_per_step_of_simulated_time(
    action_type: str, kw: dict, fps: int
) -> None:
    kw = {"action_type": action_type, **TINY, **kw}
    assert gym.make("ctt_rl/Merge-v0", **kw).metadata["render_fps"] == fps
    assert _vec(**kw).metadata["render_fps"] == fps
    pz = parallel_env(scenario="merge", num_controlled=2, **kw)
    assert pz.metadata["render_fps"] == fps


def test_vector_and_sb3_envs_reject_several_controlled_agents_at_construction() -> None:
    from ctt_rl.envs.sb3 import CTTVecEnv

    msg = "controls one agent per scene, got num_controlled=2; use parallel_env"
    with pytest.raises(ValueError, match=msg):
        _vec(action_type="meta", num_controlled=2)
    with pytest.raises(ValueError, match=msg):
        CTTVecEnv(num_envs=2, scenario="merge", action_type="meta", num_controlled=2, **TINY)
    with pytest.raises(ValueError, match=msg):
        gym.make("ctt_rl/Merge-v0", action_type="meta", num_controlled=2, **TINY)


def test_a_scenario_contradicting_the_id_is_an_error() -> None:
    from ctt_rl.envs.gym_env import DrivingEnv, make_config

    msg = r"ctt_rl/Highway-v0 fixes scenario='highway', got scenario='merge'; use ctt_rl/Merge-v0"
    with pytest.raises(ValueError, match=msg):
        gym.make("ctt_rl/Highway-v0", scenario="merge", **TINY)
    for mode in ("vector_entry_point", "sync"):  # DrivingVectorEnv, and Gymnasium's own
        with pytest.raises(ValueError, match=msg):
            gym.make_vec("ctt_rl/Highway-v0", 2, vectorization_mode=mode, scenario="merge")
    with pytest.raises(ValueError, match="got scenario='nowhere'; ids: ctt_rl/Highway-v0"):
        gym.make("ctt_rl/Highway-v0", scenario="nowhere", **TINY)
    with pytest.raises(ValueError, match="unknown env_id 'ctt_rl/Nowhere-v0'; valid:"):
        make_config("ctt_rl/Nowhere-v0")
    # the id's own scenario may be repeated; the spec re-makes the env; no id, no constraint
    env = gym.make("ctt_rl/Highway-v0", scenario="highway", action_type="meta", **TINY)
    assert env.unwrapped.cfg.scenario == "highway"
    assert gym.make(env.spec).unwrapped.cfg.scenario == "highway"
    assert _vec(scenario="Roundabout", action_type="meta").unwrapped.cfg.scenario == "roundabout"
    assert DrivingEnv(scenario="merge", action_type="meta", **TINY).cfg.scenario == "merge"


def test_vector_reset_info_holds_the_metrics_and_step_info_keys_are_stable() -> None:
    from ctt_rl.envs.config import REWARD_TERMS

    env = _vec(scenario="Highway", action_type="meta", episode_sec=2.0)
    _, info = env.reset(seed=0)
    single = gym.make("ctt_rl/Highway-v0", action_type="meta", episode_sec=2.0, **TINY)
    _, one = single.reset(seed=0)
    assert set(info) == {"metrics"} and set(info["metrics"]) == set(one["metrics"])
    for k, v in info["metrics"].items():
        assert v.shape == (2,)
        np.testing.assert_array_equal(v, env.unwrapped.core.metrics()[k][:, 0])
    assert (info["metrics"]["decisions"] == 0).all()
    infos = []
    for _ in range(3):  # both scenes end at step 2: step 3 only resets them
        _, r, term, trunc, step_info = env.step(np.array([1, 1]))
        infos.append(step_info)
    assert not (r.any() or term.any() or trunc.any())
    for step_info in infos:
        assert set(step_info["metrics"]) == set(info["metrics"])
        assert tuple(step_info["reward_terms"]) == REWARD_TERMS
    for v in infos[2]["reward_terms"].values():
        assert v.shape == (2,) and v.dtype == np.float32 and not v.any()
    assert infos[1]["reward_terms"]["progress"].dtype == np.float32
