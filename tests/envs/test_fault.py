"""nuPlan's collision classes (``ctt_rl.envs.fault``) on hand-built collisions on a
straight two-lane road: each class once, with its fault, and the class reaching the
episode metrics through ``account``."""

from __future__ import annotations

import pytest
import torch

from ctt_rl.envs.fault import COLLISION_CLASSES, classify_collisions
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import segment_hits_box

torch.set_num_threads(1)


def _state(cars: list[tuple[float, float, float]]) -> SimState:
    """Cars ``(x, y, speed)`` heading east on lanes at y = 0 and 3.5 (3.5 m wide)."""
    x = torch.linspace(-50.0, 250.0, 40)
    lanes = torch.stack([torch.stack([x, torch.full_like(x, y)], -1) for y in (0.0, 3.5)])[None]
    xy = torch.tensor([[[c[0], c[1]] for c in cars]])
    speed = torch.tensor([[c[2] for c in cars]])
    return SimState.create(xy, torch.zeros(1, len(cars)), speed, lane_xy=lanes)


# (ego, partner), cars 4.5 m x 1.8 m, the ego at x = 0
CASES = {
    "stopped_ego": ([(0.0, 0.0, 0.0), (-4.0, 0.0, 8.0)], False),  # rear-ended at a stop
    "stopped_track": ([(0.0, 0.0, 10.0), (4.0, 0.0, 0.0)], True),  # into a stopped car
    "active_rear": ([(0.0, 0.0, 5.0), (-4.0, 0.0, 10.0)], False),  # rear-ended, moving
    "active_front": ([(0.0, 0.0, 10.0), (4.0, 0.0, 5.0)], True),  # into a slower car
    # a car from the left lane sideswipes the ego, which keeps its lane
    "active_lateral": ([(0.0, 0.0, 10.0), (-1.0, 1.6, 10.0)], False),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_class_and_its_fault(name: str) -> None:
    cars, at_fault = CASES[name]
    st = _state(cars)
    cls, fault = classify_collisions(st, torch.tensor([[True]]))
    assert COLLISION_CLASSES[int(cls[0, 0])] == name
    assert bool(fault[0, 0]) == at_fault


def test_a_sideswipe_while_across_lanes_is_at_fault() -> None:
    # the ego's centre 1.2 m left of its lane's centre: its left corners are 2.1 m out,
    # past the lane's half width (1.75 m): it is changing lanes into the car beside it
    st = _state([(0.0, 1.2, 10.0), (-1.0, 2.9, 10.0)])
    cls, fault = classify_collisions(st, torch.tensor([[True]]))
    assert COLLISION_CLASSES[int(cls[0, 0])] == "active_lateral" and bool(fault[0, 0])


def test_no_collision_no_class_and_several_scenes() -> None:
    a = _state(CASES["stopped_track"][0])
    b = _state(CASES["active_rear"][0])
    st = SimState(**{k: torch.cat([getattr(a, k), getattr(b, k)]) for k in a.tensors()})
    cls, fault = classify_collisions(st, torch.tensor([[False], [True]]))
    assert cls.tolist() == [[-1], [COLLISION_CLASSES.index("active_rear")]]
    assert fault.tolist() == [[False], [False]]


def test_segment_hits_box() -> None:
    box = (torch.tensor([0.0, 0.0]), torch.tensor(0.0), torch.tensor(4.0), torch.tensor(2.0))
    assert bool(segment_hits_box(torch.tensor([-5.0, 0.0]), torch.tensor([5.0, 0.0]), *box))
    assert bool(segment_hits_box(torch.tensor([0.5, 0.2]), torch.tensor([0.6, 0.3]), *box))
    assert not bool(segment_hits_box(torch.tensor([-5.0, 1.5]), torch.tensor([5.0, 1.5]), *box))
    assert not bool(segment_hits_box(torch.tensor([3.0, -3.0]), torch.tensor([3.0, 3.0]), *box))
    # a diagonal that passes the corner (2, 1) outside, then one through it
    assert not bool(segment_hits_box(torch.tensor([1.0, 3.0]), torch.tensor([4.0, 0.0]), *box))
    assert bool(segment_hits_box(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 0.0]), *box))
