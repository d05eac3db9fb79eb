"""Fixes of the environment API layer: picklable mode action spaces, the vector env's
seeding, reset options, feasible samples and retry of a rejected step, rendering that
leaves matplotlib's backend alone, frame rates and single-agent checks."""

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
from ctt_rl.envs.core import InvalidActionError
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
