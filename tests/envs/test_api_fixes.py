"""Fixes of the environment API layer: picklable mode action spaces, the vector env's
seeding, reset options, feasible samples and retry of a rejected step, rendering that
leaves matplotlib's backend alone, frame rates and single-agent checks; scenarios fixed by
the id, the vector env's reset metrics and stable reward-term keys, the parallel env's
space dicts, state and render mode, and the SB3 adapter's indices, seeds and frames."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import straight_road_start

import ctt_rl  # noqa: F401  (registers the ids)
from ctt_rl.envs import parallel_env
from ctt_rl.envs.config import InvalidActionError
from ctt_rl.envs.gym_env import ModeActionSpace, ModeVectorActionSpace

torch.set_num_threads(1)

TINY = {"traffic": "idm", "num_agents": 6, "num_modes": 2}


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

    pz = parallel_env(scenario="merge", num_controlled=2, action_type="mode", **TINY)
    pz.reset(seed=0)
    for agent in pz.possible_agents:
        loaded = pickle.loads(pickle.dumps(pz.action_space(agent)))
        assert loaded == pz.action_space(agent) and loaded.contains(loaded.sample())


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


def test_render_leaves_the_matplotlib_backend_alone() -> None:
    import matplotlib

    old = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        env = gym.make("ctt_rl/Highway-v0", action_type="meta", render_mode="rgb_array", **TINY)
        env.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == (480, 480, 3)
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(old)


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


def _sb3(**kw):
    from ctt_rl.envs.sb3 import CTTVecEnv

    return CTTVecEnv(num_envs=2, scenario="highway", action_type="meta", **{**TINY, **kw})


def test_sb3_set_attr_and_env_method_refuse_a_subset_of_the_shared_scenes() -> None:
    venv = _sb3(seed=0)
    venv.set_attr("tag", 1)
    venv.set_attr("tag", 2, indices=[1, 0])
    assert venv.get_attr("tag") == [2, 2] and venv.get_attr("tag", indices=1) == [2]
    with pytest.raises(ValueError, match=r"set_attr\('tag'\): the 2 scenes share one adapter"):
        venv.set_attr("tag", 3, indices=[0])
    assert venv.get_attr("tag") == [2, 2]  # nothing was set
    with pytest.raises(IndexError, match=r"env indices \[2\] outside \[0, 2\)"):
        venv.set_attr("tag", 3, indices=[0, 1, 2])
    with pytest.raises(ValueError, match=r"env_method\('seed'\): the 2 scenes share"):
        venv.env_method("seed", 0, indices=0)
    venv.reset()
    masks = venv.env_method("action_masks", indices=np.int64(1))  # per scene: any subset
    assert len(masks) == 1 and masks[0].shape == (5,)


def test_sb3_seed_returns_the_seed_used_and_none_draws_a_repeatable_one() -> None:
    venv = _sb3(seed=3)
    first = venv.reset()
    assert venv.seed(3) == [3, 3]
    np.testing.assert_array_equal(venv.reset()["ego"], first["ego"])  # the constructor's seed
    drawn = venv.seed()
    assert len(drawn) == 2 and drawn[0] == drawn[1] and isinstance(drawn[0], int)
    a = venv.reset()
    venv.seed(drawn[0])
    np.testing.assert_array_equal(venv.reset()["ego"], a["ego"])


def test_sb3_rgb_array_renders_every_scene() -> None:
    with pytest.raises(ValueError, match=r"CTTVecEnv: render_mode 'human'"):
        _sb3(render_mode="human")
    venv = _sb3(seed=0, render_mode="rgb_array")
    assert venv.render_mode == "rgb_array" and venv.get_attr("render_mode") == ["rgb_array"] * 2
    assert "rgb_array" in venv.metadata["render_modes"] and venv.metadata["render_fps"] == 1
    venv.reset()
    frames = venv.get_images()
    assert len(frames) == 2
    assert all(f.dtype == np.uint8 and f.shape == (480, 480, 3) for f in frames)
    tiled = venv.render()
    assert tiled.dtype == np.uint8 and tiled.ndim == 3 and tiled.size >= 2 * frames[0].size
    quiet = _sb3(seed=0)
    assert quiet.render_mode is None
    quiet.reset()
    with pytest.warns(UserWarning, match="get_images\\(\\) needs render_mode='rgb_array'"):
        assert quiet.get_images() == [None, None]
