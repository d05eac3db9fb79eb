"""Argument validation of :meth:`CTT.predict` and :meth:`CTT.propose`: bad arguments are
one clear ``TypeError`` / ``ValueError``, never a silent default or a torch error, and a
prediction's own modes are valid conditions."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import DT, NUM_FUT, NUM_HIST, make_scene, straight_lanes, tiny_ctt_config, track

from ctt_rl.model.config import CTTConfig
from ctt_rl.model.ctt import CTT
from ctt_rl.modes import Homotopy
from ctt_rl.scene import SceneBatch, collate

torch.set_num_threads(1)

TINY = dataclasses.replace(tiny_ctt_config(), scorer_rounds=2)


def build(cfg: CTTConfig = TINY) -> CTT:
    torch.manual_seed(0)
    return CTT(cfg, lane_points=20, num_hist=NUM_HIST, num_fut=NUM_FUT, dt=DT).eval()


@pytest.fixture(scope="module")
def model() -> CTT:
    return build()


@pytest.fixture(scope="module")
def baseline() -> CTT:
    return build(dataclasses.replace(TINY, mode_supervision=False))


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    """Scene 0: three agents on three lanes; scene 1: two agents on two lanes (agent 2
    and lane 2 are padding once collated)."""
    three = make_scene(torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(-9, 7, 24)]))
    two = make_scene(
        torch.stack([track(2, 0.2, 21), track(10, 3.3, 19)]), lanes=straight_lanes((0.0, 3.5))
    )
    return collate([three, two])


def same(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert torch.equal(x, y), f.name


# ---------------------------------------------------------------------------- num_modes
@pytest.mark.parametrize("k", [0, -1, -4])
@pytest.mark.parametrize("method", ["predict", "propose"])
def test_num_modes_below_one_is_a_value_error(model, batch, k, method) -> None:
    with pytest.raises(ValueError, match=rf"num_modes must be >= 1 .*got {k}"):
        getattr(model, method)(batch, num_modes=k)


def test_num_modes_zero_is_refused_by_the_no_mode_baseline_too(baseline, batch) -> None:
    for k in (0, -1):
        with pytest.raises(ValueError, match="num_modes must be >= 1"):
            baseline.predict(batch, num_modes=k)


@pytest.mark.parametrize("k", [2.0, "3", True])
def test_num_modes_not_an_int_is_a_type_error(model, batch, k) -> None:
    with pytest.raises(TypeError, match="num_modes must be an int"):
        model.predict(batch, num_modes=k)


def test_num_modes_none_is_the_default(model, batch) -> None:
    p = model.predict(batch)
    assert p.num_modes == TINY.num_modes
    same(p, model.predict(batch, num_modes=None))
    same(p, model.predict(batch, num_modes=TINY.num_modes))


# ---------------------------------------------------------------------------- chunk
@pytest.mark.parametrize("chunk", [0, -2])
def test_chunk_below_one_is_a_value_error(model, baseline, batch, chunk) -> None:
    for m in (model, baseline):
        with pytest.raises(ValueError, match=rf"chunk must be >= 1, got {chunk}"):
            m.predict(batch, chunk=chunk)
    with pytest.raises(TypeError, match="chunk must be an int"):
        model.predict(batch, chunk=1.5)


def test_chunk_does_not_change_the_prediction(model, batch) -> None:
    same(model.predict(batch, chunk=1), model.predict(batch, chunk=10))


# ---------------------------------------------------------------------------- batch
@pytest.mark.parametrize("method", ["predict", "propose"])
def test_an_unbatched_scene_is_a_type_error_saying_how_to_batch_it(model, batch, method) -> None:
    with pytest.raises(TypeError, match=r"SceneBatch, got Scene; .*collate\(\[scene\]\)"):
        getattr(model, method)(batch[0])
    with pytest.raises(TypeError, match="SceneBatch, got dict"):
        getattr(model, method)({"agent_xy": None})
    with pytest.raises(TypeError, match="encoded must be an Encoded"):
        getattr(model, method)(batch, encoded=object())


# ---------------------------------------------------------------------------- condition
def free(b: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full((b, n), -1, dtype=torch.long), torch.full((b, n, n), -1, dtype=torch.long)


def test_none_pair_condition_means_no_condition(model, baseline, batch) -> None:
    p = model.predict(batch)
    same(p, model.predict(batch, condition=(None, None)))
    same(p, model.predict(batch, condition=[None, None]))
    same(p, model.predict(batch, condition=free(batch.batch_size, batch.num_agents)))
    same(baseline.predict(batch), baseline.predict(batch, condition=(None, None)))
    prop = model.propose(batch, condition=(None, None))
    assert torch.equal(prop.final_lane, p.final_lane)


def test_one_none_element_leaves_its_factors_free(model, batch) -> None:
    b, n = batch.batch_size, batch.num_agents
    fl, hh = free(b, n)
    fl[:, 0] = 1
    with_free = model.predict(batch, condition=(fl, hh))
    same(with_free, model.predict(batch, condition=(fl, None)))
    fl, hh = free(b, n)
    hh[:, 0, 1] = hh[:, 1, 0] = Homotopy.CW
    same(model.predict(batch, condition=(fl, hh)), model.predict(batch, condition=(None, hh)))


def test_a_predicted_mode_fed_back_is_a_valid_condition(model, batch) -> None:
    """Absent agents carry the null lane and S in a Prediction: accepted as free."""
    p = model.predict(batch)
    m = batch.num_lanes
    absent = ~batch.agent_valid[..., batch.current]
    assert absent[1, 2] and (p.final_lane[1, :, 2] == m).all()  # padding: null, S
    assert (p.a2a[1, :, 2] == Homotopy.S).all()
    for k in range(p.num_modes):
        if not p.mode_valid[:, k].all():
            continue
        cond = (p.final_lane[:, k], p.a2a[:, k])
        q = model.predict(batch, condition=cond)
        v = q.mode_valid
        assert (q.final_lane[v] == p.final_lane[:, k][:, None].expand_as(q.final_lane)[v]).all()
        assert (q.a2a[v] == p.a2a[:, k][:, None].expand_as(q.a2a)[v]).all()
        # the absent agents' null / S change nothing: the same as -1 for them
        fl, hh = cond[0].clone(), cond[1].clone()
        fl[absent] = -1
        hh[absent[:, :, None] | absent[:, None, :]] = -1
        same(q, model.predict(batch, condition=(fl, hh)))


def test_a_real_factor_of_an_absent_agent_is_still_refused_saying_what_to_pass(
    model, batch
) -> None:
    b, n = batch.batch_size, batch.num_agents
    fl, hh = free(b, n)
    fl[1, 2] = 0  # agent 2 of scene 1 is padding
    with pytest.raises(ValueError, match=r"agent 2 of scene 1, which is not present.*pass -1"):
        model.predict(batch, condition=(fl, hh))
    fl, hh = free(b, n)
    hh[1, 0, 2] = hh[1, 2, 0] = Homotopy.CCW
    with pytest.raises(ValueError, match=r"not present.*null lane 3"):
        model.propose(batch, condition=(fl, hh))


def test_a_condition_for_the_no_mode_baseline_is_still_refused(baseline, batch) -> None:
    fl, hh = free(batch.batch_size, batch.num_agents)
    with pytest.raises(ValueError, match="no-mode baseline cannot be conditioned"):
        baseline.predict(batch, condition=(fl, None))
