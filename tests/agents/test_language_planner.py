"""``ctt_rl.agents.language_planner``: the planner follows an instruction, refuses
nonsense and empty slots, and chooses the same with a cropped CTT input."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import FAST_ENV

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model


def test_language_planner_follows_an_instruction() -> None:
    from ctt_rl.agents.language_planner import LanguagePlanner
    from ctt_rl.language import LanguageError

    cfg = EnvConfig(scenario="merge", action_type="mode", **FAST_ENV)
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
        cfg = EnvConfig(scenario="merge", action_type="mode", crop_agents=crop, **FAST_ENV)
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
