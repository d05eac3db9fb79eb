"""The SB3 adapter (``ctt_rl.envs.sb3.CTTVecEnv``): PPO runs on it; ``set_attr`` /
``env_method`` refuse a subset of the scenes that share one adapter; ``seed`` returns the
seed used; ``rgb_array`` renders every scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ctt_rl  # noqa: F401  (registers the ids)

torch.set_num_threads(1)

TINY = {"traffic": "idm", "num_agents": 6, "num_modes": 2}


def test_sb3_vec_env_runs_ppo() -> None:
    from stable_baselines3 import PPO

    from ctt_rl.envs.sb3 import CTTVecEnv

    venv = CTTVecEnv(num_envs=2, seed=0, scenario="highway", action_type="meta", traffic="idm")
    model = PPO("MultiInputPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, seed=0)
    model.learn(16)
    obs = venv.reset()
    assert obs["ego"].shape == (2, 15)
    masks = venv.env_method("action_masks")
    assert len(masks) == 2 and masks[0].shape == (5,)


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
