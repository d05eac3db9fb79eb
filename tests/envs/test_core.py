"""DrivingCore with known answers: re-plans of scenes out of step, plan tracking between
re-plans, per-episode mode metrics, long replay episodes, finished controlled agents,
CTT traffic that reacts to the ego, the follow guard, mode decisions executed
consistently and on the road, the plan prior, the generator state and scenes held done."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.lane_plans import action_plan
from ctt_rl.envs.mode_actions import sample_mode
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.scene_input import crop_to_used
from ctt_rl.envs.traffic import replan_traffic, set_plan

torch.set_num_threads(1)

# small but real: the shipped checkpoint, fewer agents and modes than the defaults
FAST = {"num_agents": 8, "num_modes": 2}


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
    gen.set_state(core.rng_state)  # the draws the step will make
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
    assert core.episode.fut_valid.shape[2] >= cfg.max_steps > 15 / cfg.dt
    # the episode lasts the ego's route time limit (at most episode_sec)
    assert int(core.ep_t[0]) <= int(core.episode.limit_steps[0, 0]) <= cfg.max_steps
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
    # merge starts use fewer than 16 slots: the cropped CTT input is smaller, and its
    # plans equal the full batch's up to float rounding for the first decisions. The
    # states are compared at 0.1 m: the plan tracker's reference-speed slope is constant
    # per plan segment, so a rounding-level change of a plan point can move a car that
    # is at a segment's end onto the next one's slope (a 0.36 m/s² step, 3 cm in 1 s).
    def run(crop: bool) -> tuple[DrivingCore, list[torch.Tensor], list[np.ndarray]]:
        cfg = EnvConfig(
            scenario="merge",
            action_type=action_type,
            traffic="ctt",
            num_agents=16,
            num_controlled=k,
            crop_agents=crop,
            inflow=False,  # cropping is the subject: the start's slots stay the used ones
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
            xs.append((core.state.xy.clone(), core.episode.plan_xy[:, :4].clone()))
        return core, xs, masks

    full, xs_full, m_full = run(False)
    crop, xs_crop, m_crop = run(True)
    n_used = crop_to_used(crop.scene_batch(), k).num_agents
    assert k <= n_used < full.scene_batch().num_agents == 16
    if action_type == "mode":  # the 3 cm feed back through the next mode decisions
        xs_full, xs_crop = xs_full[:1], xs_crop[:1]
    for (a, pa), (b, pb) in zip(xs_full, xs_crop, strict=True):
        assert torch.allclose(a, b, atol=0.1), (a - b).abs().max()
        assert torch.allclose(pa, pb, atol=1e-3), (pa - pb).abs().max()  # the used slots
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
    gen.set_state(core.rng_state)
    again.set_state(core.rng_state)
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
        runs.append((obs, reward, core.state.xy.clone(), core.rng_state))
    (o1, r1, x1, g1), (o2, r2, x2, g2) = runs
    assert all(np.array_equal(o1[k], o2[k]) for k in o1) and np.array_equal(r1, r2)
    assert torch.equal(x1, x2) and torch.equal(g1, g2)


def test_ctt_traffic_reacts_to_a_braking_ego_and_replay_does_not() -> None:
    """The ego brakes hard in front of a follower on a straight one-lane road.

    Under ``replay`` the follower keeps its logged 15 m/s and runs into the ego. The
    CTT-driven follower re-plans from the history (ego included), sees the ego
    decelerate, slows down and stops behind it. With the shipped checkpoint this needs
    a re-plan every step (``replan_sec=0.2``): at the default 1 s the decoded braking
    comes too late in each plan to be tracked (measured; noted on the issue).
    """
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0)], lanes_y=(0.0,))
    result = {}
    for traffic in ("ctt", "replay"):
        cfg = EnvConfig(
            action_type="control",
            traffic=traffic,
            num_agents=2,
            mode_temperature=0,
            replan_sec=0.2,
        )
        core = DrivingCore(cfg, 1, model=shared_model(None))
        core.reset([np.random.default_rng(0)], starts=[start])
        speed = []
        for _ in range(30):  # 6 s: the ego stops after 2.5 s, replay hits it at 4.6 s
            core.step(np.array([[[-0.6, 0.0]]], dtype=np.float32))
            speed.append(float(core.state.speed[0, 1]))
        result[traffic] = (bool(core.state.crashed[0, 0]), np.array(speed))
    crashed_replay, v_replay = result["replay"]
    crashed_ctt, v_ctt = result["ctt"]
    assert crashed_replay and np.allclose(v_replay[:20], 15.0)
    assert not crashed_ctt
    assert v_ctt[19] < 5.0  # 4 s in, the CTT follower has slowed from 15 m/s to a crawl


def test_follow_guard_makes_ctt_traffic_stop_behind_a_braking_ego() -> None:
    """At the default re-plan period (1 s) the CTT follower's plans slow too little
    behind an ego that brakes hard (15 to 11-14 m/s in 4 s, by checkpoint), and it runs
    into the ego;
    with ``follow_guard`` its tracking controller brakes behind the ego instead
    (``"traffic"``; ``"all"`` would not touch the ego's ``control`` actions either)."""
    start = straight_road_start([(45.0, 0.0, 15.0), (5.0, 0.0, 15.0)], lanes_y=(0.0,))
    result = {}
    for guard in ("off", "traffic"):
        cfg = EnvConfig(
            action_type="control",
            traffic="ctt",
            num_agents=2,
            mode_temperature=0,
            follow_guard=guard,
        )
        assert cfg.replan_sec == 1.0
        core = DrivingCore(cfg, 1, model=shared_model(None))
        core.reset([np.random.default_rng(0)], starts=[start])
        speed, gap = [], []
        for _ in range(30):  # 6 s: the ego stops after 2.5 s
            core.step(np.array([[[-0.6, 0.0]]], dtype=np.float32))
            st = core.state
            speed.append(float(st.speed[0, 1]))
            gap.append(float(st.xy[0, 0, 0] - st.xy[0, 1, 0]) - 4.5)  # bumper to bumper
        result[guard] = (bool(core.state.crashed[0, 0]), np.array(speed), np.array(gap))
    crashed, v_free, _ = result["off"]
    assert crashed and v_free[20] > 10.0  # less than a third slower 4 s in
    crashed, v_guard, gap = result["traffic"]
    assert not crashed and gap.min() > 1.0
    assert v_guard[-1] < 0.3 * v_guard[0]


def test_follow_guard_all_brakes_the_ego_before_a_stopped_car() -> None:
    """``"all"`` guards the controlled agent's plan too: asked to keep 15 m/s towards a
    car standing in its lane, the ego crashes unguarded (and with ``"traffic"``, which
    leaves it alone) and stops behind the car with ``"all"``."""
    start = straight_road_start([(0.0, 0.0, 15.0), (60.0, 0.0, 0.0)], lanes_y=(0.0,))
    crashed = {}
    for guard in ("off", "traffic", "all"):
        cfg = EnvConfig(action_type="trajectory", traffic="replay", num_agents=2)
        cfg = dataclasses.replace(cfg, follow_guard=guard)
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[start])
        for _ in range(8):
            if core.scene_done.all():
                break
            core.step(np.array([[[0.0, 0.0]]], dtype=np.float32))  # mid speed range, keep lane
        crashed[guard] = bool(core.metrics()["collision"][0, 0])
    assert crashed == {"off": True, "traffic": True, "all": False}


def test_mode_actions_are_executed_consistently() -> None:
    """Under the exact reference mask (``mode_mask="decoded"``) a chosen (feasible) mode
    gives an ego trajectory with its factors in >= 95 % of decisions, on a fixed seed
    set with the shipped checkpoint."""
    rng = np.random.default_rng(0)
    total = consistent = 0
    for scenario in ("highway", "merge", "roundabout", "intersection"):
        core = DrivingCore(
            EnvConfig(scenario=scenario, action_type="mode", num_modes=2, mode_mask="decoded"),
            3,
            model=shared_model(None),
        )
        core.reset([np.random.default_rng(s) for s in range(3)])
        for _ in range(4):
            masks = core.action_masks()[:, 0]
            a = np.array([rng.choice(np.flatnonzero(m)) for m in masks])[:, None]
            live = ~core.scene_done.numpy()
            core.step(a)
            ok = core.metrics()["mode_consistent"][:, 0]
            total += int(live.sum())
            consistent += int((ok & live).sum())
    assert total >= 40
    assert consistent / total >= 0.95, (consistent, total)


def test_executed_mode_plans_stay_on_the_road() -> None:
    """With ``plan_on_road`` (the default) the ego's executed plan is a fixed point of
    ``onto_road``: no waypoint off the road beside a lane (the roundabout's entries are
    where the decoder cuts corners)."""
    from ctt_rl.envs.lanes import onto_road

    worst = {}
    for on_road in (True, False):
        core = DrivingCore(
            EnvConfig(scenario="roundabout", action_type="mode", num_modes=2, plan_on_road=on_road),
            4,
            model=shared_model(None),
        )
        core.reset([np.random.default_rng(s) for s in range(4)])
        worst[on_road] = 0.0
        for _ in range(3):
            prior = torch.where(core.decision.mask, core.decision.prior, -1.0)
            core.step(prior.argmax(-1).numpy())
            st, plan = core.state, core.episode.plan_xy[:, 0]
            again = onto_road(plan, st.lane_xy, st.lane_width, st.lane_valid)
            worst[on_road] = max(worst[on_road], float((again - plan).norm(dim=-1).max()))
    assert worst[True] < 1e-4
    assert worst[False] > 0.5  # the raw decodes do leave the road on these seeds


def _plan_prior_core(b: int = 2) -> DrivingCore:
    cfg = EnvConfig(scenario="merge", action_type="trajectory", plan_prior=True, **FAST)
    core = DrivingCore(cfg, b, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(b)])
    return core


def test_plan_prior_observation_is_the_ctt_plan_and_driving_it_repeats() -> None:
    core = _plan_prior_core()
    obs = core.reset([np.random.default_rng(i) for i in range(2)])
    prior = obs["plan_prior"]
    assert prior.shape == (2, 1, 2) and np.all(np.abs(prior) <= 1)
    # the prior is the action of the ego's plan in the CTT's most likely scene mode
    ml = core.plan_action(core.episode.ml_plan_xy, core.episode.ml_plan_speed).numpy()
    np.testing.assert_array_equal(prior, ml)
    runs = []
    for _ in range(2):
        obs = core.reset([np.random.default_rng(i) for i in range(2)])
        seen = []
        for _ in range(4):
            obs, *_ = core.step(obs["plan_prior"])
            seen.append(obs["plan_prior"].copy())
        runs.append(np.stack(seen))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert core.metrics()["progress_m"].min() > 20.0  # the CTT's plans drive on


def test_rng_state_is_a_copy_and_set_rng_state_repeats_the_draws() -> None:
    core = _control_core(2)
    saved = core.rng_state
    for _ in range(core.cfg.replan_steps):  # a traffic re-plan: draws from the generator
        core.step(_hold(core))
    assert not torch.equal(core.rng_state, saved)  # it advanced; the copy did not
    core.set_rng_state(saved)
    assert torch.equal(core.rng_state, saved)
    gen = torch.Generator()
    gen.set_state(saved)
    probe = torch.Generator()
    probe.set_state(core.rng_state)
    assert torch.equal(torch.rand(4, generator=gen), torch.rand(4, generator=probe))


def test_a_scene_marked_done_is_not_stepped_until_unmarked() -> None:
    start = straight_road_start([(0.0, 0.0, 10.0), (30.0, 0.0, 10.0)])
    cfg = EnvConfig(scenario="highway", action_type="meta", traffic="idm", num_agents=2)
    core = DrivingCore(cfg, 2)
    core.reset([np.random.default_rng(i) for i in range(2)], starts=[start, start])
    core.mark_done(np.array([1]))
    assert core.scene_done.tolist() == [False, True]
    before = core.state.xy[1].clone()
    idle = np.ones((2, 1), np.int64)
    core.step(idle)
    assert core.ep_t.tolist() == [cfg.decision_steps, 0]
    assert torch.equal(core.state.xy[1], before)  # frozen
    first = core.state.xy[0].clone()
    core.mark_done([1], False)
    core.mark_done([])  # nothing to mark
    assert core.scene_done.tolist() == [False, False]
    core.step(idle)
    assert core.ep_t.tolist() == [2 * cfg.decision_steps, cfg.decision_steps]
    # scene 1 runs scene 0's first decision one decision late: the same arithmetic in
    # another row of the batch (tolerance for row-dependent float rounding of reductions)
    torch.testing.assert_close(core.state.xy[1], first, atol=1e-5, rtol=0)


def test_mark_done_takes_a_mask_as_well_as_indices() -> None:
    cfg = EnvConfig(scenario="highway", action_type="meta", traffic="idm", num_agents=2)
    start = straight_road_start([(0.0, 0.0, 10.0), (30.0, 0.0, 10.0)])
    core = DrivingCore(cfg, 3)
    core.reset([np.random.default_rng(i) for i in range(3)], starts=[start] * 3)
    core.mark_done(np.array([False, False, True]))  # a mask, not the indices 0, 0, 1
    assert core.scene_done.tolist() == [False, False, True]
    core.mark_done(np.array([True, True, True]), False)
    assert core.scene_done.tolist() == [False, False, False]


def test_standing_traffic_with_a_standing_plan_is_restarted_and_held_by_the_guard() -> None:
    """A re-plan that keeps standing cars standing: with ``restart_stalled`` the free one
    (car 2, an empty lane ahead) drives off along its lane, the one 2.5 m behind it
    (car 1) is restarted too but the follow guard keeps it behind; without it neither
    moves (the tracker keeps a standing plan standing)."""
    start = straight_road_start(
        [(-80.0, 3.5, 0.0), (53.0, 0.0, 0.0), (60.0, 0.0, 0.0)], lanes_y=(0.0, 3.5)
    )
    moved = {}
    for restart in (False, True):
        cfg = EnvConfig(action_type="control", traffic="ctt", num_agents=3, restart_stalled=restart)
        core = DrivingCore(cfg, 1, model=shared_model(None))
        core.reset([np.random.default_rng(0)], starts=[start])
        core.step(np.zeros((1, 1, 2), np.float32))  # the first re-plan
        st = core.state.replace(speed=torch.zeros_like(core.state.speed))
        core.state = st
        xy = st.xy[:, :, None].expand(-1, -1, core.num_fut, -1).clone()
        sp = torch.zeros(1, 3, core.num_fut)
        before = core.episode.restarts.clone()
        core.episode = set_plan(core.episode, st, xy, sp, torch.tensor([True]), cfg)
        assert int(core.episode.restarts - before) == (2 if restart else 0)
        x0 = st.xy[0, :, 0].clone()
        for _ in range(cfg.replan_steps - 1):
            core.step(np.zeros((1, 1, 2), np.float32))
        moved[restart] = (core.state.xy[0, :, 0] - x0).tolist()
        assert not core.metrics()["collision"].any()
    assert max(abs(m) for m in moved[False][1:]) < 1e-3
    assert moved[True][2] > 0.3  # 0.8 s from standstill at up to 2 m/s²
    assert moved[True][1] < moved[True][2]  # the guard holds the car behind
    gap = 60.0 + moved[True][2] - (53.0 + moved[True][1]) - 4.5
    assert gap > 1.0


def test_a_gridlocked_pair_squeezes_past_and_the_waiting_car_stays() -> None:
    """Two standing cars, each the other's leader under the guard's 0.5 m margin: car 1 on
    its lane with a plan straight on, car 2 turned towards it 8 m ahead, 0.26 m beside
    car 1's path (car 1 is in car 2's corridor, car 2 within the margin of car 1's path).
    Found again with no margin, car 1's way is clear: it drives past, car 2 waits."""
    from ctt_rl.envs.idm import find_leader, find_path_leader

    start = straight_road_start(
        [(-80.0, 3.5, 0.0), (50.0, 0.0, 0.0), (58.0, 2.9, 0.0)], lanes_y=(0.0, 3.5)
    )
    cfg = EnvConfig(action_type="control", traffic="ctt", num_agents=3)
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset([np.random.default_rng(0)], starts=[start])
    core.step(np.zeros((1, 1, 2), np.float32))  # the first re-plan
    xy0 = torch.tensor([[[-80.0, 3.5], [50.0, 0.0], [58.0, 2.9]]])
    heading = torch.tensor([[0.0, 0.0, math.radians(200.0)]])
    st = core.state.replace(xy=xy0, heading=heading, speed=torch.zeros(1, 3))
    core.state = st
    tf = core.num_fut
    xy = st.xy[:, :, None].expand(-1, -1, tf, -1).clone()
    sp = torch.zeros(1, 3, tf)
    t = torch.arange(1, tf + 1) * cfg.dt
    xy[0, 1, :, 0] += 0.5 * 2.0 * t**2  # car 1: from standstill at 2 m/s² along y = 0
    sp[0, 1] = 2.0 * t
    core.episode = set_plan(core.episode, st, xy, sp, torch.tensor([True]))
    path = torch.cat([core.episode.plan_origin_xy[:, :, None], core.episode.plan_xy], 2)
    # the deadlock the margin makes: each is the other's leader
    assert int(find_path_leader(st, path).index[0, 1]) == 2
    assert int(find_leader(st).index[0, 2]) == 1
    assert not bool(find_path_leader(st, path, 0.0).exists[0, 1])
    for _ in range(cfg.replan_steps - 1):
        core.step(np.zeros((1, 1, 2), np.float32))
    moved = (core.state.xy[0] - xy0[0]).norm(dim=-1)
    assert moved[1] > 0.6  # along its plan (0.94 m); held by the margin: 0.21 m
    assert moved[2] < 1e-3
    assert not core.metrics()["collision"].any() and not core.state.crashed.any()


def test_gridlock_edges_are_the_cycles_of_leaders_through_standing_cars() -> None:
    from ctt_rl.envs.traffic import _gridlock_edges

    blocks = torch.zeros(1, 5, 5, dtype=torch.bool)
    for i, j in [(0, 1), (1, 2), (2, 0), (3, 0), (4, 3)]:  # a 3-cycle, a queue behind it
        blocks[0, i, j] = True
    standing = torch.ones(1, 5, dtype=torch.bool)
    cycle = _gridlock_edges(blocks, standing)
    assert sorted(map(tuple, cycle[0].nonzero().tolist())) == [(0, 1), (1, 2), (2, 0)]
    # the car squeezing past (0) may move: it keeps squeezing until it is past (the
    # others, whose leader now drives, wait at the usual margin)
    moving = standing.clone()
    moving[0, 0] = False
    assert _gridlock_edges(blocks, moving)[0].nonzero().tolist() == [[0, 1]]
    # two cars of the cycle that drive break it; a queue alone is no gridlock
    moving[0, 1] = False
    assert not _gridlock_edges(blocks, moving).any()
    blocks[0, 2, 0] = False
    assert not _gridlock_edges(blocks, standing).any()
