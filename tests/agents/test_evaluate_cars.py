"""``evaluate_cars``: every controlled car of every scene is scored, and planners evaluated
with one seed meet the same starts; ``shared_policy`` acts for every car with one model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import FAST_ENV

from ctt_rl.agents.baselines import BASELINES
from ctt_rl.agents.evaluate_cars import evaluate_cars, shared_policy
from ctt_rl.agents.factory import make_model
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.sb3_shared import SharedPolicyVecEnv

torch.set_num_threads(1)
ENV = {"scenario": "merge", "traffic": "idm", "num_controlled": 2, "episode_sec": 10.0, **FAST_ENV}


def test_every_car_is_scored_and_the_starts_are_shared() -> None:
    idm, action_type = BASELINES["idm"]
    cfg = EnvConfig(action_type=action_type, **ENV)
    a = evaluate_cars(idm, cfg, episodes=3, num_envs=2)
    b = evaluate_cars(idm, cfg, episodes=3, num_envs=2)
    assert a["cars"] == 6 and a == b  # seeded: the same starts and episodes
    for key in ("success_rate", "collision_rate", "at_fault_collision_rate"):
        assert 0.0 <= a[key] <= 1.0 and a[f"{key}_ci95"][0] <= a[key] <= a[f"{key}_ci95"][1]
    assert a["throughput_per_min"] == pytest.approx(a["success_rate"] * 6 / a["sim_minutes"])


def test_a_shared_model_acts_for_every_car() -> None:
    env = SharedPolicyVecEnv(
        1, 2, seed=0, action_type="mode", **{k: v for k, v in ENV.items() if k != "num_controlled"}
    )
    model = make_model("MaskablePPO", env, "mode", n_steps=4, batch_size=4, n_epochs=1)
    res = evaluate_cars(
        shared_policy(model), EnvConfig(action_type="mode", **ENV), episodes=2, num_envs=2
    )
    assert res["cars"] == 4 and np.isfinite(res["throughput_per_min"])
