"""``ctt_rl.agents.baselines``: the rule baselines act within their action spaces on the
real environments; unknown names and wrong action types are errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import FAST_ENV

from ctt_rl.agents.baselines import BASELINE_ENV, BASELINES, baseline
from ctt_rl.agents.factory import make_model
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.sb3 import CTTVecEnv


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_act_within_their_action_space(name: str) -> None:
    policy, action_type = baseline(name)
    cfg = EnvConfig(
        scenario="highway", action_type=action_type, **FAST_ENV, **BASELINE_ENV.get(name, {})
    )
    core = DrivingCore(cfg, 2, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(2)])
    rng = np.random.default_rng(0)
    v0 = core.state.speed[:, 0].clone()
    for _ in range(3 * (5 if action_type == "control" else 1)):  # 3 s
        a = policy(core, rng)
        if action_type == "mode":
            assert core.action_masks()[np.arange(2), 0, a[:, 0]].all()
        else:
            assert a.shape == (2, 1, 2) and np.all(np.abs(a) <= 1)
        core.step(a)
    if name == "brake":  # slowing on the trajectory actions' 2 m/s² ramp
        assert torch.all(core.state.speed[:, 0] <= (v0 - 5.0).clamp_min(0.5))
    else:
        assert core.metrics()["progress_m"].min() > 15.0  # everyone drove on


def test_unknown_baseline_and_wrong_action_type_are_errors() -> None:
    with pytest.raises(ValueError, match="valid: ctt_greedy"):
        baseline("greedy")
    venv = CTTVecEnv(num_envs=1, seed=0, scenario="merge", action_type="meta", traffic="idm")
    with pytest.raises(ValueError, match="SAC cannot act in action_type='meta'"):
        make_model("SAC", venv, "meta")
    cfg = EnvConfig(scenario="merge", action_type="trajectory", **FAST_ENV)
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset([np.random.default_rng(0)])
    with pytest.raises(ValueError, match="ctt_plan needs .*plan_prior=True"):
        baseline("ctt_plan")[0](core, np.random.default_rng(0))
