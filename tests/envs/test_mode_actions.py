"""``mode`` actions (``ctt_rl.envs.mode_actions``): the relevant agent is the nearest
valid one within the radius (-1 when none), the decision's mask and prior shapes and
values, CTT conditions of chosen actions, masked actions refused or replaced, the mode
draw, and decoding only the feasible actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import HOMOTOPY_OPTIONS, EnvConfig, InvalidActionError
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.mode_actions import (
    ModeDecision,
    carried_out,
    choose_modes,
    conditions,
    decode_every_action,
    relevant_agent,
    sample_mode,
)
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.realisability import action_features
from ctt_rl.envs.state import SimState

torch.set_num_threads(1)


def _state(xy, valid=None) -> SimState:
    xy = torch.tensor(xy, dtype=torch.float32)[None]
    n = xy.shape[1]
    v = None if valid is None else torch.tensor(valid)[None]
    return SimState.create(xy, torch.zeros(1, n), torch.full((1, n), 10.0), valid=v)


def test_the_relevant_agent_is_the_nearest_valid_one_within_the_radius() -> None:
    # the ego at the origin; cars 30 m ahead, 12 m behind (invalid), 20 m to the left
    st = _state([[0, 0], [30, 0], [-12, 0], [0, 20]], valid=[True, True, False, True])
    assert relevant_agent(st, 1, 40.0).tolist() == [[3]]
    assert relevant_agent(st, 1, 25.0).tolist() == [[3]]
    assert relevant_agent(st, 1, 15.0).tolist() == [[-1]]  # nobody within 15 m
    # two controlled agents: neither is its own relevant agent
    assert relevant_agent(st, 2, 40.0).tolist() == [[3, 0]]
    alone = _state([[0, 0], [100, 0]])
    assert relevant_agent(alone, 1, 40.0).tolist() == [[-1]]


def test_sample_mode_takes_the_argmax_at_zero_temperature_and_repeats() -> None:
    logp = torch.log(torch.tensor([[0.2, 0.5, 0.3], [0.7, 0.2, 0.1]]))
    gen = torch.Generator().manual_seed(0)
    assert sample_mode(logp, 0.0, gen).tolist() == [1, 0]
    only = torch.tensor([[-torch.inf, 0.0, -torch.inf]])
    assert sample_mode(only, 1.0, gen).tolist() == [1]  # the one possible mode
    a = sample_mode(logp.repeat(50, 1), 1.0, torch.Generator().manual_seed(3))
    b = sample_mode(logp.repeat(50, 1), 1.0, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and len(set(a.tolist())) > 1


def test_conditions_clamp_the_chosen_lane_and_the_homotopy_with_the_relevant_agent() -> None:
    lane_idx = torch.tensor([[[4, 7, 2]]])  # (B=1, k=1, 3 lane options)
    relevant = torch.tensor([[2]])
    final, a2a, hom = conditions(
        lane_idx, relevant, 4, torch.tensor([[1]]), torch.tensor([[2]]), torch.tensor([[True]])
    )
    assert final.tolist() == [[7, -1, -1, -1]]  # lane option 1, the others free
    ccw = int(HOMOTOPY_OPTIONS[2])
    want = torch.full((1, 4, 4), -1)
    want[0, 0, 2] = want[0, 2, 0] = ccw  # symmetric
    assert torch.equal(a2a, want) and hom.tolist() == [[ccw]]
    # an agent not clamped (done) leaves everything free
    final, a2a, _ = conditions(
        lane_idx, relevant, 4, torch.tensor([[1]]), torch.tensor([[2]]), torch.tensor([[False]])
    )
    assert (final == -1).all() and (a2a == -1).all()


def _mode_core(cars, mode_mask: str = "prior") -> DrivingCore:
    cfg = EnvConfig(
        scenario="highway",
        action_type="mode",
        traffic="idm",
        num_agents=len(cars),
        num_modes=2,
        mode_mask=mode_mask,
    )
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
    return core


def test_a_decision_has_a_mask_and_prior_per_action_and_its_relevant_agent() -> None:
    # a car 15 m ahead in the left lane and one 35 m behind: the first is relevant
    core = _mode_core([(0.0, 0.0, 10.0), (15.0, 3.5, 10.0), (-35.0, 0.0, 10.0)])
    dec = core.decision
    a = core.cfg.num_mode_actions
    assert dec.mask.shape == dec.prior.shape == (1, 1, a) and dec.mask.dtype == torch.bool
    assert dec.lane_idx.shape == (1, 1, core.cfg.lane_options)
    assert dec.relevant.tolist() == [[1]]
    assert dec.mask[0, 0, 0]  # the most likely lane, straight: always offered
    assert float(dec.prior.sum()) == pytest.approx(1.0, abs=1e-5)
    assert (dec.prior[~dec.mask] == 0).all() and (dec.prior[dec.mask] >= 0).all()
    np.testing.assert_array_equal(core.action_masks(), dec.mask.numpy())
    np.testing.assert_allclose(core.observe()["mode_prior"], dec.prior.numpy())


def test_without_a_relevant_agent_only_straight_modes_are_feasible() -> None:
    # the only other car is 100 m ahead, beyond the 40 m radius: no CW / CCW
    core = _mode_core([(0.0, 0.0, 10.0), (100.0, 0.0, 10.0)])
    dec = core.decision
    assert dec.relevant.tolist() == [[-1]]
    h = dec.mask.view(1, 1, -1, len(HOMOTOPY_OPTIONS))
    assert h[..., 0].any() and not h[..., 1:].any()
    assert float(dec.prior.sum()) == pytest.approx(1.0, abs=1e-5)


def test_masked_actions_are_refused_or_replaced_by_the_best_feasible_one() -> None:
    core = _mode_core([(0.0, 0.0, 10.0), (100.0, 0.0, 10.0)])
    dec = core.decision
    done = torch.zeros(1, 1, dtype=torch.bool)
    with pytest.raises(InvalidActionError, match="masked"):
        choose_modes(dec, np.array([[1]]), done, "raise")  # CW with nobody to pass
    choice = choose_modes(dec, np.array([[1]]), done, "replace")
    best = int(torch.where(dec.mask, dec.prior, -1.0).argmax())
    assert choice.replaced.tolist() == [[True]] and choice.actions.tolist() == [[best]]
    ok = choose_modes(dec, np.array([[0]]), done, "raise")
    assert ok.replaced.tolist() == [[False]] and ok.lane_slot.tolist() == [[0]]
    assert int(ok.final[0, 0]) == int(dec.lane_idx[0, 0, 0])


def test_a_mode_decision_checks_its_shapes() -> None:
    dec = _mode_core([(0.0, 0.0, 10.0), (15.0, 3.5, 10.0)]).decision
    with pytest.raises(ValueError, match="prior and mask must be"):
        ModeDecision(
            dec.batch,
            dec.enc,
            dec.lane_idx,
            dec.relevant,
            dec.prior[..., :3],
            dec.mask,
            dec.scene_lanes,
        )
    with pytest.raises(ValueError, match="relevant must be"):
        ModeDecision(
            dec.batch,
            dec.enc,
            dec.lane_idx,
            dec.relevant[:, :0],
            dec.prior,
            dec.mask,
            dec.scene_lanes,
        )


def test_decoding_only_feasible_actions_changes_nothing_for_them() -> None:
    """The decision decodes only the actions its prior mask allows. Against decoding
    every action (an all-true mask) from the same generator state, the feasible ones
    get the same realised flags and bit-equal plans, and the skipped ones none."""
    core = DrivingCore(
        EnvConfig(scenario="intersection", action_type="mode", num_modes=2),
        3,
        model=shared_model(None),
    )
    core.reset([np.random.default_rng(s) for s in range(3)])
    prior = torch.where(core.decision.mask, core.decision.prior, -1.0)
    core.step(prior.argmax(-1).numpy())  # a decision further in: relevant agents nearby
    dec = core.decision
    k, na = core.k, core.cfg.num_mode_actions
    some = torch.zeros(3, k, na, dtype=torch.bool)
    some[:, :, ::2] = True  # the skipped actions include realisable ones
    some[2] = False  # a scene with no allowed action decodes all of its actions
    out = {}
    for name, mask in (("all", torch.ones_like(some)), ("some", some)):
        gen = torch.Generator().manual_seed(7)
        args = (dec.batch, dec.enc, mask, dec.lane_idx, dec.relevant, core.cfg, gen)
        realised, plans = decode_every_action(core.model, *args)
        out[name] = (realised, plans[0])
    (r_all, p_all), (r_some, p_some) = out["all"], out["some"]
    todo = some.clone()
    todo[2] = True
    assert r_all[~todo].any()  # skipping them was not trivial
    assert torch.equal(r_some[todo], r_all[todo])
    assert not r_some[~todo].any()
    decoded = todo[:, 0]  # (B, A) with k = 1
    assert torch.equal(p_some[decoded], p_all[decoded])
    assert p_some[~decoded].isnan().all()


def test_the_executed_decode_carries_the_chosen_mode_whenever_a_proposed_one_does() -> None:
    """``replan_mode`` tries the ``K`` proposed modes until one carries the clamped
    factors. Known answer from decoding all ``K`` of each scene (without the road pull,
    ``plan_on_road=False``): where some carries them, the executed plan does."""
    cfg = EnvConfig(
        scenario="roundabout", action_type="mode", mode_mask="prior", plan_on_road=False
    )
    core = DrivingCore(cfg, 4, model=shared_model(None))
    core.reset([np.random.default_rng([5, s]) for s in range(4)])
    rng = np.random.default_rng(1)
    some_retry = False
    for _ in range(3):
        dec = core.decision
        m = core.action_masks()[:, 0]
        a = np.array([[rng.choice(np.flatnonzero(m[i]))] for i in range(4)])
        choice = choose_modes(dec, a, core.episode.done, "raise")
        prop = core.model.propose(dec.batch, cfg.num_modes, choice.condition, dec.enc)
        out = core.model.decode(dec.batch, dec.enc, prop.final_lane, prop.a2a)
        can = torch.zeros(4, dtype=torch.bool)  # some proposed mode carries it
        every = torch.ones(4, dtype=torch.bool)  # every valid one does
        for j in range(prop.final_lane.shape[1]):
            plan = (out[f][:, j] for f in ("xy", "heading", "speed"))
            lane_ok, h_ok = carried_out(dec.batch, dec.relevant, choice.condition, *plan)
            ok = (lane_ok & h_ok)[:, 0]
            can |= ok & prop.mode_valid[:, j]
            every &= ok | ~prop.mode_valid[:, j]
        core.step(a)
        carried = core.last_consistency["lane"][:, 0] & core.last_consistency["homotopy"][:, 0]
        live = ~core.episode.done[:, 0]
        assert bool((carried | ~can | ~live).all())
        some_retry |= bool((can & ~every & live).any())
    assert some_retry  # a draw could miss somewhere: the test is not trivial


def test_the_learned_mask_keeps_only_verified_actions_where_the_head_is_unsure() -> None:
    """With ``verify_top``, an ego whose head keeps none of its actions gets the realised
    ones among its best-rated (each decoded, its plan kept), or the head's best."""
    out = {}
    for top in (0, 4):
        cfg = EnvConfig(scenario="intersection", action_type="mode", verify_top=top)
        core = DrivingCore(cfg, 6, model=shared_model(None))
        core.reset([np.random.default_rng([9, s]) for s in range(6)])
        out[top] = core.decision
    plain, verified = out[0], out[4]
    assert verified.plans is not None and plain.plans is None
    decoded = ~verified.plans[0].flatten(2).isnan().any(-1)  # (B, A) verified actions
    feats = action_features(plain.batch, plain.enc, plain.lane_idx, plain.relevant)
    with torch.no_grad():
        sure = (core.head(feats) >= core.head.logit_threshold) & plain.mask
    unsure = ~sure[:, 0].any(-1)  # the head kept none of the ego's actions
    assert bool(unsure.any()) and not bool(decoded[~unsure].any())
    # where unsure: the kept ones were decoded (several where more than one is realised)
    assert bool((~verified.mask[:, 0] | decoded)[unsure].all())
    assert torch.equal(verified.mask[~unsure], plain.mask[~unsure])


def test_mode_paces_drive_a_scene_mode_sooner() -> None:
    """With ``mode_paces=(1.0, 1.5)`` the space doubles, a scene mode's mask and prior hold
    for both of its paces, and its faster copy takes the ego further in a decision."""
    cfg = EnvConfig(action_type="mode", traffic="replay", num_agents=2, mode_paces=(1.0, 1.5))
    assert cfg.num_mode_actions == 2 * cfg.num_scene_modes == 18
    start = straight_road_start([(0.0, 0.0, 15.0), (80.0, 3.5, 15.0)])
    far = {}
    for pace in (0, 1):
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[start])
        m = core.action_masks()[0, 0]
        assert m.shape == (18,) and np.array_equal(m[:9], m[9:])
        prior = core.observe()["mode_prior"][0, 0]
        np.testing.assert_allclose(prior[:9], prior[9:])
        a = int(np.flatnonzero(m[:9])[0]) + 9 * pace
        core.step(np.array([[a]]))
        far[pace] = float(core.state.xy[0, 0, 0])
    assert far[1] > far[0] + 2.0  # about 15 m/s x 0.5 more in the decision's second


@pytest.mark.parametrize("paces", [(), (1.0, 1.0), (0.2,), (1.0, 3.0)])
def test_mode_paces_are_checked(paces: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="mode_paces must be distinct factors"):
        EnvConfig(mode_paces=paces)


def test_a_controlled_car_absent_now_keeps_its_factors_free() -> None:
    """A controlled car that is not on the road at the decision (not yet entered, or gone)
    has nothing to clamp: its final lane and homotopies stay free (-1), the others'
    are clamped."""
    cfg = EnvConfig(
        scenario="highway",
        action_type="mode",
        traffic="idm",
        num_agents=3,
        num_controlled=2,
        num_modes=2,
        mode_mask="prior",
    )
    core = DrivingCore(cfg, 1, model=shared_model(None))
    core.reset(
        [np.random.default_rng(0)],
        starts=[straight_road_start([(0.0, 0.0, 10.0), (20.0, 3.5, 10.0), (40.0, 0.0, 10.0)])],
    )
    dec = core.decision
    dec.enc.valid_now[0, 1] = False  # car 1 gone at this frame
    a = np.array([[int(np.flatnonzero(m)[0]) for m in core.action_masks()[0]]])
    choice = choose_modes(dec, a, torch.zeros(1, 2, dtype=torch.bool), "raise")
    assert int(choice.final[0, 1]) == -1 and int(choice.final[0, 0]) >= 0
    rel = int(dec.relevant[0, 1])  # car 1's own homotopy choice is not clamped either
    assert int(choice.a2a[0, 1, rel]) == -1 or int(dec.relevant[0, 0]) == 1
