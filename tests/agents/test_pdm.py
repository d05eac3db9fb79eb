"""``pdm_closed`` (PDM-Closed): its score on hand-made inputs, its choices on hand-built
roads with known answers (an empty road: the top speed in its lane; a car standing in the
lane: no proposal that hits it, a lane change where the next lane is free, braking where
it is not; no lane to change to: the lateral proposals are off the road), batched scenes
planned as they are one by one, and the errors of the oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.agents.baselines import BASELINES, baseline
from ctt_rl.agents.pdm import (
    PDM_PROPOSALS,
    pdm_closed,
    pdm_metrics,
    pdm_rollout,
    pdm_score,
)
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore

torch.set_num_threads(1)

KEEP_TOP = 5  # PDM_PROPOSALS[5]: the top speed, keeping the lane
LEFT = PDM_PROPOSALS[:, 1] == 1.0
KEEP = PDM_PROPOSALS[:, 1] == 0.0


def _core(cars, lanes_y=(0.0, 3.5), traffic: str = "replay", **kw) -> DrivingCore:
    cfg = EnvConfig(action_type="trajectory", traffic=traffic, num_agents=len(cars), **kw)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars, lanes_y=lanes_y)])
    return core


def _scores(core: DrivingCore) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every proposal's metrics ``{name: (C,)}`` and score ``(C,)`` in scene 0."""
    cfg = core.cfg
    ro = pdm_rollout(core.state, 1.2 * cfg.spec.ref_speed, cfg.dt, 20)
    met = pdm_metrics(core.state, ro, dt=cfg.dt, window=5, drivable_tolerance=0.3)
    score = pdm_score(**{k: v.T for k, v in met.items()})[0].numpy()
    return {k: v[:, 0].numpy() for k, v in met.items()}, score


def test_the_score_gates_weights_and_normalises_progress() -> None:
    one = torch.ones(4)
    kw = {
        "no_collision": torch.tensor([True, False, True, True]),
        "drivable": one.bool(),
        "direction": torch.tensor([1.0, 1.0, 0.5, 1.0]),
        "progress": torch.tensor([40.0, 80.0, 40.0, 20.0]),
        "ttc_ok": torch.tensor([True, True, True, False]),
        "comfortable": torch.tensor([True, True, False, True]),
    }
    got = pdm_score(**kw)
    # the colliding proposal scores 0 and does not set the best progress (40 m)
    want = torch.tensor([1.0, 0.0, 0.5 * (5 + 5) / 12, (5 * 0.5 + 2) / 12])
    assert torch.allclose(got, want)
    # batched over leading dimensions; below the progress threshold nothing is ranked
    slow = {**kw, "progress": torch.tensor([0.5, 0.2, 0.1, 0.0])}
    both = pdm_score(**{k: torch.stack([kw[k], slow[k]]) for k in kw})
    assert torch.allclose(both[0], want)
    assert torch.allclose(both[1], torch.tensor([1.0, 0.0, 0.5 * 10 / 12, 7 / 12]))
    # nothing passes the gates: every score is 0
    assert pdm_score(**{**kw, "drivable": torch.zeros(4, dtype=torch.bool)}).eq(0).all()


def test_on_an_empty_road_it_takes_the_top_speed_in_its_lane() -> None:
    core = _core([(0.0, 0.0, 20.0)])  # right lane of two
    met, score = _scores(core)
    assert int(score.argmax()) == KEEP_TOP and score[KEEP_TOP] == pytest.approx(1.0)
    assert met["no_collision"].all() and met["ttc_ok"].all()
    assert not met["drivable"][PDM_PROPOSALS[:, 1] == -1].any()  # no lane on the right
    a = pdm_closed(core, np.random.default_rng(0))
    assert a.shape == (1, 1, 2) and a[0, 0, 1] == 0.0
    assert a[0, 0, 0] > 2 * 20.0 / 30.0 - 1  # speeding up from 20 m/s towards 30
    for _ in range(8):
        core.step(pdm_closed(core, np.random.default_rng(0)))
    assert core.state.speed[0, 0] > 26.0 and abs(float(core.state.xy[0, 0, 1])) < 0.1


def test_a_car_standing_in_the_lane_is_passed_in_the_free_lane_without_touching_it() -> None:
    core = _core([(0.0, 0.0, 10.0), (20.0, 0.0, 0.0)])
    met, score = _scores(core)
    assert not met["no_collision"][KEEP].any()  # 2 m/s² braking does not stop in time
    assert met["no_collision"][LEFT].all()
    best = int(score.argmax())
    assert PDM_PROPOSALS[best, 1] == 1.0 and met["no_collision"][best]
    for _ in range(6):
        a = pdm_closed(core, np.random.default_rng(0))
        core.step(a)
    m = core.metrics()
    assert not m["collision"][0, 0] and not m["off_road"][0, 0]
    assert m["progress_m"][0, 0] > 40.0  # past the standing car


def test_with_both_lanes_blocked_it_brakes_in_its_lane() -> None:
    core = _core([(0.0, 0.0, 10.0), (20.0, 0.0, 0.0), (24.0, 3.5, 0.0)])
    met, score = _scores(core)
    assert not met["no_collision"][KEEP | LEFT].any() and not met["drivable"][~(KEEP | LEFT)].any()
    assert (score == 0).all()
    a = pdm_closed(core, np.random.default_rng(0))
    # the tie is broken by the first proposal: keep the lane, stop at the ramp's 2 m/s²
    assert a[0, 0, 1] == 0.0 and a[0, 0, 0] == pytest.approx(2 * 8.0 / 30.0 - 1, abs=1e-4)


def test_batched_scenes_are_planned_as_one_by_one() -> None:
    cars = [[(0.0, 0.0, 20.0), (60.0, 0.0, 5.0)], [(0.0, 0.0, 10.0), (20.0, 0.0, 0.0)]]
    cfg = EnvConfig(action_type="trajectory", traffic="idm", num_agents=2)
    core = DrivingCore(cfg, 2)
    core.reset(
        [np.random.default_rng(i) for i in range(2)],
        starts=[straight_road_start(c) for c in cars],
    )
    a = pdm_closed(core, np.random.default_rng(0))
    for i in range(2):
        np.testing.assert_allclose(a[i], pdm_closed(core.fork([i]), None)[0], atol=1e-5)
    core.mark_done([0])  # a finished scene gets the default action
    b = pdm_closed(core, np.random.default_rng(0))
    np.testing.assert_array_equal(b[0, 0], [-1.0, 0.0])
    np.testing.assert_allclose(b[1], a[1], atol=1e-6)


def test_it_is_a_trajectory_baseline_for_one_ego() -> None:
    assert baseline("pdm_closed") == (pdm_closed, "trajectory") and "pdm_closed" in BASELINES
    cars = [(0.0, 0.0, 10.0), (20.0, 3.5, 10.0)]
    cfg = EnvConfig(action_type="control", traffic="idm", num_agents=2)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
    with pytest.raises(ValueError, match="trajectory"):
        pdm_closed(core, np.random.default_rng(0))
    two = _core(cars, traffic="idm", num_controlled=2)
    with pytest.raises(ValueError, match="one controlled agent"):
        pdm_closed(two, np.random.default_rng(0))
