"""``ctt_rl.envs.state``: SimState from a scene, its validation and generic ops, the
lane candidates it keeps (and ``where`` / ``replace`` carry), off road per step."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import NUM_HIST, SIM_DT, make_scene, run_steps, sim_state, track, zero_controls

from ctt_rl.envs.lanes import near_lane_projection
from ctt_rl.envs.sim import step
from ctt_rl.envs.state import SimConfig, SimState, SimStateValidationError, lane_candidates
from ctt_rl.scene import collate

DT = SIM_DT


def test_from_scene_takes_current_frame():
    a = make_scene(torch.stack([track(0, 0, 10), track(20, 3.5, 8)]))
    valid = torch.ones(1, 26, dtype=torch.bool)
    valid[0, NUM_HIST - 1] = False
    b = make_scene(track(5, 7, 12)[None], valid=valid)
    batch = collate([a, b])
    s = SimState.from_scene(batch)
    c = NUM_HIST - 1
    assert s.xy.shape == (2, 2, 2) and s.lane_xy.shape == (2, 3, 20, 2)
    assert torch.equal(s.valid, torch.tensor([[True, True], [False, False]]))
    assert torch.allclose(s.xy[0], batch.agent_xy[0, :, c])
    assert torch.allclose(s.speed[0], torch.tensor([10.0, 8.0]), atol=1e-4)
    assert torch.equal(s.xy[1], torch.zeros(2, 2))
    assert torch.allclose(s.accel[0], torch.zeros(2), atol=1e-3)
    assert torch.equal(s.t, torch.zeros(2, dtype=torch.int64))
    assert not s.crashed.any() and not s.off_road.any()
    assert torch.equal(s.lane_relation, batch.lane_relation)
    single = SimState.from_scene(a)
    assert torch.equal(single.xy, s.xy[:1])


def test_validation_rejects_bad_tensors():
    s = sim_state([[0.0, 0.0], [10.0, 0.0]], 0.0, 5.0)
    with pytest.raises(SimStateValidationError, match="non-finite"):
        s.replace(speed=torch.tensor([[1.0, math.nan]]))
    with pytest.raises(SimStateValidationError, match="dtype"):
        s.replace(speed=s.speed.double())
    with pytest.raises(SimStateValidationError, match="disagrees"):
        s.replace(heading=torch.zeros(1, 3))
    with pytest.raises(SimStateValidationError, match="shape"):
        s.replace(xy=torch.zeros(1, 2, 3))
    with pytest.raises(TypeError):
        s.to(torch.float64)
    # a kept field is not scanned again, unless it was modified in place since
    kept = s.replace(t=s.t + 1)
    s.heading[0, 0] = math.inf
    with pytest.raises(SimStateValidationError, match="heading: .* non-finite"):
        kept.replace(t=s.t)


def test_generic_ops():
    s = SimState.cat([sim_state([[float(b), 0.0]], 0.0, 1.0) for b in range(3)])
    assert s.batch_size == 3 and s.num_agents == 1 and s.num_lanes == 3
    one = s.index(1)
    assert one.batch_size == 1 and float(one.xy[0, 0, 0]) == 1.0
    assert float(s.index(-1).xy[0, 0, 0]) == 2.0
    assert s.index(torch.tensor([True, False, True])).batch_size == 2
    assert s.to("cpu").xy.device.type == "cpu"
    moved = step(s, zero_controls(s) + 1, zero_controls(s), DT)
    mixed = s.where(torch.tensor([True, False, False]), moved)
    assert torch.equal(mixed.t, torch.tensor([1, 0, 0]))
    assert torch.equal(mixed.xy[1:], s.xy[1:]) and torch.equal(mixed.xy[0], moved.xy[0])
    with pytest.raises(IndexError):
        s.index(3)


def test_lane_candidates_are_computed_once_per_state_and_stay_right():
    s = sim_state([[0.0, 0.2], [30.0, 6.0]], 0.0, 5.0)
    first = lane_candidates(s)
    assert lane_candidates(s) is first  # kept on the state
    nxt = step(s, zero_controls(s), zero_controls(s), DT)
    kept = lane_candidates(nxt)  # the step's off-road test computed it already
    fresh = near_lane_projection(nxt.xy, nxt.lane_xy, nxt.lane_valid)
    for got, want in zip((*kept[0], *kept[1:]), (*fresh[0], *fresh[1:]), strict=True):
        assert torch.equal(got, want)
    assert torch.equal(kept[1][0, :, 0], torch.tensor([0, 2]))  # nearest: y = 0 and y = 7
    # an in-place move is seen: the candidates are computed again
    nxt.xy[0, 0, 1] = 7.0
    moved = lane_candidates(nxt)
    assert moved is not kept and int(moved[1][0, 0, 0]) == 2
    # where() with an all-true or all-false mask returns a state that keeps its candidates
    assert s.where(torch.tensor([False]), nxt) is s
    assert s.where(torch.tensor([True]), nxt) is nxt


def test_where_mixes_the_lane_candidates_of_both_states():
    xy = torch.tensor(
        [[[0.0, 0.2], [30.0, 6.0]], [[5.0, 3.0], [50.0, 0.5]], [[9.0, 7.2], [1.0, 1.0]]]
    )
    s = sim_state(xy, 0.3, 5.0)
    nxt = step(s, zero_controls(s) + 1.0, zero_controls(s) + 0.4, 10 * DT)
    lane_candidates(s), lane_candidates(nxt)  # both hold theirs
    mask = torch.tensor([True, False, True])
    mixed = s.where(mask, nxt)
    kept = mixed.__dict__["_lane_candidates"][1]  # carried over, not computed
    fresh = near_lane_projection(mixed.xy, mixed.lane_xy, mixed.lane_valid)
    for got, want in zip((*kept[0], *kept[1:]), (*fresh[0], *fresh[1:]), strict=True):
        assert torch.equal(got, want)
    assert lane_candidates(mixed) is kept
    # without candidates on one side the mixed state computes its own when asked
    made = sim_state(xy + 1.0, 0.0, 5.0)
    assert lane_candidates(made) is made.__dict__["_lane_candidates"][1]  # create() kept its
    # replace() keeps them only while positions and map are the same tensors
    assert lane_candidates(made.replace(speed=made.speed + 1)) is lane_candidates(made)
    shifted = made.replace(xy=made.xy + 5.0)
    assert "_lane_candidates" not in shifted.__dict__
    bare = SimState(**made.tensors())
    other = s.where(mask, bare)
    assert "_lane_candidates" not in other.__dict__
    got = lane_candidates(other)
    assert torch.equal(got[1], near_lane_projection(other.xy, other.lane_xy, other.lane_valid)[1])


def test_off_road_per_step():
    s = sim_state([[0.0, 7.0]], math.pi / 2, 2.0)  # northwards off the left lane (y = 7)
    states = run_steps(s, zero_controls(s), zero_controls(s), 20)
    off = [bool(st.off_road[0, 0]) for st in states]
    # lane half-width 1.75 + margin 1.0: off road once y > 9.75 (y = 7 + 0.2 k)
    assert off == [False] * 14 + [True] * 7
    back = states[-1].replace(heading=torch.tensor([[-math.pi / 2]]))
    back_states = run_steps(back, zero_controls(back), zero_controls(back), 10)
    assert bool(back_states[0].off_road[0, 0]) and not bool(back_states[-1].off_road[0, 0])
    # driving past the end of the lanes (x1 = 170) is off road as well
    end = sim_state([[160.0, 0.0]], 0.0, 10.0)
    end_states = run_steps(end, zero_controls(end), zero_controls(end), 20)
    off_end = [bool(st.off_road[0, 0]) for st in end_states]
    assert off_end.index(True) == 13  # x = 160 + k > 172.75
    # a larger margin keeps it on the road longer
    far = run_steps(s, zero_controls(s), zero_controls(s), 20, SimConfig(off_road_margin=3.0))
    assert not any(bool(st.off_road[0, 0]) for st in far)  # y <= 11 < 11.75
    # no map: nobody is off road
    nomap = sim_state([[0.0, 100.0]], 0.0, 1.0, lanes=None)
    assert (
        nomap.num_lanes == 0
        and not step(nomap, zero_controls(nomap), zero_controls(nomap), DT).off_road.any()
    )
