"""``ctt_rl.agents.extractor``: the SceneEncoder features extractor on real observations."""

from __future__ import annotations

import numpy as np
import torch
from helpers import FAST_ENV

from ctt_rl.agents.extractor import SceneEncoder
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.gym_env import observation_space
from ctt_rl.envs.models import shared_model


def _obs(action_type: str, b: int = 3) -> tuple[dict, object]:
    cfg = EnvConfig(scenario="merge", action_type=action_type, **FAST_ENV)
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
