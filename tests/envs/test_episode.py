"""Episode buffers (``ctt_rl.envs.episode``): a fresh episode's known values, validation
that rejects wrong shapes and dtypes, ``replace`` and ``where``, and the history window."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import NUM_HIST, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import EpisodeState, push_history

torch.set_num_threads(1)

CARS = [(0.0, 0.0, 10.0), (30.0, 3.5, 12.0)]


def _core(num_envs: int = 2) -> DrivingCore:
    cfg = EnvConfig(scenario="highway", action_type="meta", traffic="idm", num_agents=3)
    core = DrivingCore(cfg, num_envs)
    start = straight_road_start(CARS)
    core.reset([np.random.default_rng(i) for i in range(num_envs)], starts=[start] * num_envs)
    return core


def test_a_fresh_episode_holds_the_start() -> None:
    core = _core()
    ep, st = core.episode, core.state
    assert ep.batch_size == 2 and ep.hist_xy.shape == (2, 3, NUM_HIST, 2)
    # the history of the start: 1 s at constant speed, the current frame last
    np.testing.assert_allclose(ep.hist_xy[0, 0, :, 0], 10.0 * 0.2 * np.arange(-5, 1), atol=1e-5)
    assert ep.hist_valid[:, :2].all() and not ep.hist_valid[:, 2].any()  # slot 2 is padding
    assert torch.equal(ep.plan_xy[:, :, 0], st.xy) and torch.equal(ep.plan_origin_xy, st.xy)
    assert (ep.since_replan == core.cfg.replan_steps).all()  # re-plan at the first step
    assert (ep.ep_t == 0).all() and not ep.done.any() and not ep.scene_done.any()
    assert (ep.goal == 1000.0).all() and (ep.min_ttc == math.inf).all()
    assert (ep.last_mode == -1).all() and ep.plan_fit_error.isnan().all()
    assert (ep.idm_speed[:, :2] == torch.tensor([10.0, 12.0])).all()
    assert (ep.idm_speed[:, 2] == 5.0).all()  # at least 5 m/s


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("done", torch.zeros(2, 1), "EpisodeState.done must be torch.bool"),
        ("ep_t", torch.zeros(2), "EpisodeState.ep_t must be torch.int64"),
        ("goal", torch.zeros(2, dtype=torch.int64), "EpisodeState.goal must be float"),
        ("hist_xy", torch.zeros(2, 2, NUM_HIST, 2), r"hist_xy \(2, 2, 6, 2\): dim 1 must be 3"),
        ("jerk_sum", torch.zeros(2, 3), r"jerk_sum \(2, 3\): dim 1 must be 1 agents"),
        ("scene_done", torch.zeros(3, dtype=torch.bool), "tensor of 3 scenes"),
        ("goal", torch.zeros(3), "EpisodeState.goal must be a tensor of 2 scenes"),
        ("goal", [0.0, 0.0], "must be a tensor"),
    ],
)
def test_validation_rejects_wrong_shapes_and_dtypes(field: str, value, match: str) -> None:
    ep = _core().episode
    with pytest.raises(ValueError, match=match):
        ep.replace(**{field: value})


def test_replace_makes_a_new_state_and_leaves_the_old_one() -> None:
    ep = _core().episode
    new = ep.replace(ep_t=ep.ep_t + 3)
    assert new is not ep and new.ep_t.tolist() == [3, 3] and ep.ep_t.tolist() == [0, 0]
    assert new.hist_xy is ep.hist_xy  # unchanged fields are shared, not copied
    with pytest.raises(dataclasses.FrozenInstanceError):
        ep.ep_t = ep.ep_t + 1  # type: ignore[misc]
    with pytest.raises(TypeError, match="no field"):
        ep.replace(ep_time=ep.ep_t)


def test_where_takes_each_scene_from_one_of_the_two() -> None:
    ep = _core().episode
    other = ep.replace(
        ep_t=torch.tensor([7, 8]),
        done=torch.ones_like(ep.done),
        hist_xy=ep.hist_xy + 100.0,
    )
    mixed = ep.where(torch.tensor([True, False]), other)
    assert mixed.ep_t.tolist() == [0, 8] and mixed.done.tolist() == [[False], [True]]
    assert torch.equal(mixed.hist_xy[0], ep.hist_xy[0])
    assert torch.equal(mixed.hist_xy[1], other.hist_xy[1])


def test_push_history_rolls_the_window_of_the_live_scenes() -> None:
    core = _core()
    ep, st = core.episode, core.state
    moved = st.replace(xy=st.xy + torch.tensor([2.0, 0.0]))
    new = push_history(ep, moved, torch.tensor([True, False]))
    assert torch.equal(new.hist_xy[0, :, -1], moved.xy[0])  # newest last
    assert torch.equal(new.hist_xy[0, :, :-1], ep.hist_xy[0, :, 1:])  # oldest dropped
    assert torch.equal(new.hist_xy[1], ep.hist_xy[1])  # the frozen scene keeps its own
    assert isinstance(new, EpisodeState)
