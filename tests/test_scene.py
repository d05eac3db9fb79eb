import dataclasses

import pytest
import torch
from helpers import LANE_Y, make_scene, straight_lanes, track

from ctt_rl.scene import LaneRelation, Scene, SceneBatch, SceneValidationError, collate


def small(n_agents: int = 2, lanes=None) -> Scene:
    xy = torch.stack([track(float(-10 * k), LANE_Y[k % 3], 20.0) for k in range(n_agents)])
    return make_scene(xy, lanes=lanes)


def test_fields_document_shapes_and_validate():
    s = small()
    assert s.num_agents == 2 and s.num_frames == 26 and s.num_lanes == 3 and s.current == 5
    assert s.num_fut == 20
    assert s.lane_xy.shape == (3, 20, 2) and s.lane_heading.shape == (3, 20)


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda s: {"agent_xy": s.agent_xy[:, :, :1]}, "agent_xy: shape"),
        (lambda s: {"agent_heading": s.agent_heading[:1]}, "dimension N"),
        (lambda s: {"agent_valid": s.agent_valid.float()}, "agent_valid: dtype"),
        (lambda s: {"lane_relation": s.lane_relation[:2]}, "lane_relation"),
        (
            lambda s: {
                "agent_xy": s.agent_xy.clone().index_fill_(0, torch.tensor([1]), float("nan"))
            },
            "non-finite",
        ),
        (lambda s: {"lane_xysc": s.lane_xysc.clone().fill_(float("inf"))}, "non-finite"),
        (lambda s: {"num_hist": 0}, "num_hist"),
        (lambda s: {"num_hist": 27}, "num_hist"),
        (lambda s: {"agent_xy": s.agent_xy.numpy()}, "torch.Tensor"),
    ],
)
def test_bad_scenes_fail_where_made(change, match):
    s = small()
    with pytest.raises(SceneValidationError, match=match):
        s.replace(**change(s))


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        small().dt = 0.1


def test_collate_pads_and_indexes_back():
    a = small(2)
    lanes = straight_lanes(ys=(0.0, 3.5))
    b = small(4, lanes=lanes)
    batch = collate([a, b])
    assert isinstance(batch, SceneBatch) and len(batch) == 2
    assert batch.agent_xy.shape == (2, 4, 26, 2) and batch.lane_xysc.shape == (2, 3, 20, 4)
    # padding: invalid, zero, ids -1, relation NONE
    assert not batch.agent_valid[0, 2:].any() and (batch.agent_id[0, 2:] == -1).all()
    assert not batch.lane_valid[1, 2] and (batch.lane_relation[1, 2] == LaneRelation.NONE).all()
    assert (batch.agent_xy[0, 2:] == 0).all()
    first = batch[0]
    assert isinstance(first, Scene) and not isinstance(first, SceneBatch)
    for f in Scene.tensor_fields():
        orig = getattr(a, f.name)
        got = getattr(first, f.name)
        assert torch.equal(got[tuple(slice(0, k) for k in orig.shape)], orig), f.name
    sub = batch[torch.tensor([1])]
    assert isinstance(sub, SceneBatch) and len(sub) == 1
    assert torch.equal(sub.agent_xy[0], batch.agent_xy[1])
    assert len(batch[1:]) == 1 and len(batch.scenes()) == 2
    with pytest.raises(IndexError):
        batch[2]
    # a batch collates with scenes too
    assert len(collate([batch, a])) == 3


def test_collate_rejects_mismatched_statics_and_empty():
    a = small()
    with pytest.raises(ValueError, match="dt"):
        collate([a, a.replace(dt=0.1)])
    with pytest.raises(ValueError, match="at least one"):
        collate([])
    with pytest.raises(ValueError, match="points per lane"):
        collate([a, small(lanes=straight_lanes(points=10))])


def test_to_moves_every_tensor_and_keeps_dtypes():
    batch = collate([small()])
    moved = batch.to("cpu")
    assert isinstance(moved, SceneBatch)
    for f in Scene.tensor_fields():
        assert getattr(moved, f.name).dtype == f.metadata["dtype"]
    with pytest.raises(TypeError):
        batch.to(torch.float64)


def test_pad_refuses_to_shrink():
    with pytest.raises(ValueError, match="cannot pad"):
        small(3).pad(N=2)


def test_crop_undoes_pad_and_refuses_to_grow():
    b = collate([make_scene(torch.stack([track(0, 0.3, 20), track(12, 3.6, 22)]))])
    big = b.pad(N=5, M=6)
    back = big.crop(N=b.num_agents, M=b.num_lanes)
    for f in b.tensor_fields():
        assert torch.equal(getattr(back, f.name), getattr(b, f.name)), f.name
    with pytest.raises(ValueError, match="cannot crop N"):
        b.crop(N=b.num_agents + 1)
