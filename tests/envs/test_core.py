"""DrivingCore with known answers: re-plans of scenes out of step, plan tracking between
re-plans, per-episode mode metrics, long replay episodes, finished controlled agents."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.lane_plans import action_plan
from ctt_rl.envs.mode_actions import sample_mode
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.scene_input import crop_to_used
from ctt_rl.envs.traffic import replan_traffic, set_plan


def _control_core(b: int = 3) -> DrivingCore:
    cfg = EnvConfig(
        scenario="highway", action_type="control", traffic="ctt", num_agents=6, num_modes=2
    )
    core = DrivingCore(cfg, b, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(b)])
    return core


def _hold(core: DrivingCore) -> np.ndarray:
    return np.zeros((core.num_envs, core.k, 2), np.float32)


def test_traffic_replan_of_out_of_step_scenes_runs_only_those_and_matches_the_whole_batch(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    core = _control_core()
    core.step(_hold(core))  # every scene re-planned at its first step
    core.step(_hold(core))
    core.reset([np.random.default_rng(7)], [1])  # scene 1 is due now, 0 and 2 are not
    assert (core.episode.since_replan < core.cfg.replan_steps).tolist() == [True, False, True]

    # the plans a re-plan of the whole batch sets: the same CTT call, the same draws
    pred = core.model.predict(core.scene_batch(), num_modes=core.cfg.num_modes)
    gen = torch.Generator()
    gen.set_state(core._gen.get_state())  # the draws the step will make
    choice = sample_mode(pred.log_prob, core.cfg.mode_temperature, gen)
    whole = pred.xy[torch.arange(3), choice]
    before = core.episode.plan_xy.clone()

    sizes: list[int] = []
    propose = core.model.propose

    def spy(batch, **kw):
        sizes.append(batch.batch_size)
        return propose(batch, **kw)

    monkeypatch.setattr(core.model, "propose", spy)
    core.step(_hold(core))
    assert sizes == [1]  # only the due scene went through the CTT
    # a batch of one scene against the batch of three: the same scene, but the matmul
    # kernels (and so float rounding) depend on the batch shape on some CPUs
    torch.testing.assert_close(core.episode.plan_xy[1], whole[1], atol=1e-4, rtol=1e-5)
    assert torch.equal(core.episode.plan_xy[[0, 2]], before[[0, 2]])  # literally untouched


def test_ctt_car_follows_a_braking_plan_between_control_steps() -> None:
    """Analytic plan: brake at 3 m/s² from the car's pose; it is tracked until the re-plan."""
    core = _control_core(1)
    core.step(_hold(core))
    st = core.state
    speed = st.speed[0].clone()
    j = int(torch.where(st.valid[0, 1:] & (speed[1:] > 10), speed[1:], 0).argmax()) + 1
    v0, a, dt = float(speed[j]), 3.0, core.cfg.dt
    tau = dt * torch.arange(1, core.num_fut + 1, dtype=torch.float32)
    tau = tau.clamp(max=v0 / a)  # stopped, not reversing
    heading = st.heading[0, j]
    direction = torch.stack([heading.cos(), heading.sin()])
    xy, sp = core.episode.plan_xy.clone(), core.episode.plan_speed.clone()
    xy[0, j] = st.xy[0, j] + (v0 * tau - 0.5 * a * tau**2)[:, None] * direction
    sp[0, j] = v0 - a * tau
    core.episode = set_plan(core.episode, st, xy, sp, torch.tensor([True]))  # a re-plan now
    speeds = []
    for _ in range(core.cfg.replan_steps - 1):  # the steps before the next re-plan
        core.step(_hold(core))
        speeds.append(float(core.state.speed[0, j]))
    expected = [v0 - a * dt * (i + 1) for i in range(len(speeds))]
    assert np.allclose(speeds, expected, atol=0.6), (speeds, expected)


def test_mode_metrics_start_afresh_with_each_episode_and_observations_are_copies() -> None:
    cfg = EnvConfig(scenario="merge", action_type="mode", traffic="idm", num_agents=6)
    core = DrivingCore(cfg, 2, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(2)])
    assert (core.metrics()["chosen_mode"] == -1).all()
    a = core.action_masks().argmax(-1)  # (B, k): the first feasible mode
    core.step(a)
    m = core.metrics()
    assert (m["chosen_mode"] == a).all()
    obs = core.reset([np.random.default_rng(5)], [1])
    m = core.metrics()
    assert m["chosen_mode"][1, 0] == -1 and not m["mode_consistent"][1, 0]
    assert m["chosen_mode"][0, 0] == a[0, 0]  # the other scene keeps its episode's
    prior = core.decision.prior.clone()
    obs["mode_prior"][:] = 0
    assert torch.equal(core.decision.prior, prior)


def test_replay_traffic_lasts_a_time_limit_longer_than_the_scenarios() -> None:
    """The logged future covers ``episode_sec``; it used to stop at the scenario's own
    limit and every replayed car vanished for the rest of a longer episode."""
    cfg = EnvConfig(scenario="highway", action_type="control", traffic="replay", episode_sec=17)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)])
    before = int(core.state.valid[0, 1:].sum())
    while not bool(core.scene_done[0]):
        core.step(_hold(core))
    assert int(core.ep_t[0]) == cfg.max_steps > 15 / cfg.dt  # this seed's ego lasts 17 s
    assert int(core.state.valid[0, 1:].sum()) >= before - 2  # a few may leave the map


def test_a_finished_controlled_agent_keeps_its_traffic_plan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Two controlled agents, the first one done: the traffic re-plan's plan stays its
    plan (it is driven like traffic), the other agent's plan is its action's."""
    cfg = EnvConfig(
        scenario="highway",
        action_type="trajectory",
        traffic="ctt",
        num_agents=6,
        num_modes=2,
        num_controlled=2,
    )
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset([np.random.default_rng(0)])
    done = core.episode.done.clone()
    done[0, 0] = True
    core.episode = core.episode.replace(done=done)
    actions = np.full((1, 2, 2), -1.0, np.float32)  # both asked to stop in their lane
    paths, _, _ = action_plan(core.state, core.episode, actions, core.cfg, core.num_fut)
    core.step(actions)
    plan = core.episode.plan_xy[0]
    assert torch.equal(plan[1], paths[0, 1])  # the live agent executes its action
    assert not torch.allclose(plan[0], paths[0, 0], atol=0.5)  # the done one its re-plan


@pytest.mark.parametrize(
    "action_type, k", [("trajectory", 1), ("mode", 1), ("mode", 2), ("control", 1)]
)
def test_crop_agents_runs_the_ctt_on_the_used_slots_and_matches_the_full_batch(
    action_type: str, k: int
) -> None:
    # merge starts use fewer than 16 slots: the cropped CTT input is smaller, and the
    # episodes equal the full batch's up to float rounding for the first decisions
    def run(crop: bool) -> tuple[DrivingCore, list[torch.Tensor], list[np.ndarray]]:
        cfg = EnvConfig(
            scenario="merge",
            action_type=action_type,
            traffic="ctt",
            num_agents=16,
            num_controlled=k,
            crop_agents=crop,
        )
        core = DrivingCore(cfg, 2, model=shared_model(None))
        core.reset([np.random.default_rng(i) for i in range(2)])
        rng = np.random.default_rng(0)
        xs, masks = [], []
        for _ in range(3 if action_type != "control" else 8):
            if action_type == "mode":
                m = core.action_masks()
                masks.append(m)
                a = np.array([[np.flatnonzero(m[i, j])[0] for j in range(k)] for i in range(2)])
            else:
                a = rng.uniform(-1, 1, (2, k, 2)).astype(np.float32)
            core.step(a)
            xs.append(core.state.xy.clone())
        return core, xs, masks

    full, xs_full, m_full = run(False)
    crop, xs_crop, m_crop = run(True)
    n_used = crop_to_used(crop.scene_batch(), k).num_agents
    assert k <= n_used < full.scene_batch().num_agents == 16
    for a, b in zip(xs_full, xs_crop, strict=True):
        assert torch.allclose(a, b, atol=1e-3), (a - b).abs().max()
    for a, b in zip(m_full, m_crop, strict=True):
        assert np.array_equal(a, b)
    # the slots the CTT does not see keep their plans
    before = crop.episode.plan_xy.clone()
    if action_type == "mode":
        m = crop.action_masks()
        a = np.array([[np.flatnonzero(m[i, j])[0] for j in range(k)] for i in range(2)])
    else:
        a = np.zeros((2, k, 2), np.float32)
    for _ in range(crop.cfg.replan_steps if action_type == "control" else 1):  # a re-plan
        crop.step(a)
    assert not torch.equal(crop.episode.plan_xy[:, :n_used], before[:, :n_used])
    assert torch.equal(crop.episode.plan_xy[:, n_used:], before[:, n_used:])


@pytest.mark.parametrize("plan_prior", [False, True])
def test_no_mode_baseline_drives_the_traffic(plan_prior: bool) -> None:
    # a checkpoint trained without mode supervision has no factors to propose: the
    # traffic decodes its K latent codes and draws among them
    from ctt_rl.model.config import CTTConfig
    from ctt_rl.model.ctt import build_model

    ref = shared_model(None)
    torch.manual_seed(0)
    cfg = CTTConfig(d_model=16, d_edge=8, heads=2, enc_blocks=1, mode_supervision=False)
    baseline = build_model(cfg, ref.lane_points, ref.num_hist, ref.num_fut, ref.dt).eval()
    env_cfg = EnvConfig(
        scenario="merge",
        action_type="trajectory",
        traffic="ctt",
        num_agents=6,
        plan_prior=plan_prior,
    )
    core = DrivingCore(env_cfg, 2, model=baseline)
    core.reset([np.random.default_rng(i) for i in range(2)])
    batch = core.scene_batch()
    with torch.no_grad():
        pred = baseline.predict(batch, num_modes=env_cfg.num_modes)
    gen, again = torch.Generator(), torch.Generator()
    gen.set_state(core._gen.get_state())
    again.set_state(core._gen.get_state())
    choice = sample_mode(pred.log_prob, env_cfg.mode_temperature, gen)
    out = replan_traffic(baseline, batch, torch.ones(2, dtype=torch.bool), env_cfg, again)
    assert out is not None
    rows = torch.arange(2)
    assert torch.equal(out[0][:, 0], pred.xy[rows, choice])
    if plan_prior:
        assert torch.equal(out[0][:, 1, : core.k], pred.xy[rows, pred.ml_index, : core.k])
    obs, reward, *_ = core.step(np.zeros((2, 1, 2), np.float32))
    assert all(np.isfinite(v).all() for v in obs.values()) and np.isfinite(reward).all()
    # mode actions condition the CTT on scene modes, which this model has not: refused
    # when the env is built, not at its first reset
    mode_cfg = dataclasses.replace(env_cfg, action_type="mode", plan_prior=False)
    with pytest.raises(ValueError, match="needs a CTT trained with mode supervision"):
        DrivingCore(mode_cfg, 1, model=baseline)


def test_idm_params_may_be_a_dict_like_the_other_parameter_groups() -> None:
    from ctt_rl.envs.idm import IDMParams

    cfg = EnvConfig(traffic="idm", idm_params={"time_headway": 2.0}, guard_params={"delta": 3.0})
    assert cfg.idm_params == IDMParams(time_headway=2.0)
    assert cfg.guard_params == IDMParams(delta=3.0)


@pytest.mark.parametrize(
    ("action_type", "bad", "match"),
    [
        ("trajectory", np.full((2, 1, 2), np.nan, np.float32), "finite"),
        ("trajectory", np.zeros((2, 1, 3), np.float32), "expected 4 values"),
        ("control", np.array([[[0.0, np.inf]], [[0.0, 0.0]]]), "finite"),
        ("meta", np.array([[0.9], [1.0]]), r"integers in \[0, 5\)"),
        ("meta", np.array([[5], [1]]), r"integers in \[0, 5\)"),
        ("mode", np.array([[np.nan], [0.0]]), "finite"),
        ("trajectory", np.array([["a", "b"], ["c", "d"]]), "numbers"),
    ],
)
def test_a_rejected_step_changes_nothing(action_type: str, bad: np.ndarray, match: str) -> None:
    # every action check runs before the step touches the state or draws from the
    # generator (CTT traffic re-plans first): the retried step is the one never rejected
    from ctt_rl.envs.config import InvalidActionError

    cfg = EnvConfig(
        scenario="merge", action_type=action_type, traffic="ctt", num_agents=6, num_modes=2
    )
    good = (
        np.zeros((2, 1), np.int64)
        if action_type in ("mode", "meta")
        else np.full((2, 1, 2), 0.3, np.float32)
    )
    runs = []
    for reject_first in (False, True):
        core = DrivingCore(cfg, 2, model=shared_model(None))
        core.reset([np.random.default_rng(i) for i in range(2)])
        if reject_first:
            with pytest.raises(InvalidActionError, match=match):
                core.step(bad)
        obs, reward, *_ = core.step(good)
        runs.append((obs, reward, core.state.xy.clone(), core._gen.get_state()))
    (o1, r1, x1, g1), (o2, r2, x2, g2) = runs
    assert all(np.array_equal(o1[k], o2[k]) for k in o1) and np.array_equal(r1, r2)
    assert torch.equal(x1, x2) and torch.equal(g1, g2)
