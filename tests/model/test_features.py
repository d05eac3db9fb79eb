"""Tests of the node and edge features (ctt_rl.model.features): values, masks, invariance."""

from __future__ import annotations

import pytest
import torch
from ctt_cases import scene_four, scene_two_lanes
from helpers import NUM_HIST, make_scene, rigid, track

from ctt_rl.model.features import (
    A2A_FEATURES,
    A2L_FEATURES,
    AGENT_FEATURES,
    L2L_FEATURES,
    a2a_edges,
    a2l_edges,
    agent_features,
    l2l_edges,
    lane_feature_size,
    lane_features,
)
from ctt_rl.modes import A2L
from ctt_rl.scene import LaneRelation, collate

MOTIONS = [(0.7, (300.0, -450.0)), (3.9, (-800.0, 600.0))]


def all_features(b) -> dict[str, torch.Tensor]:
    th = b.num_hist
    xy, head, valid = b.agent_xy[..., :th, :], b.agent_heading[..., :th], b.agent_valid[..., :th]
    return {
        "agent": agent_features(b),
        "lane": lane_features(b),
        "a2a": a2a_edges(xy, head, b.agent_speed[..., :th], valid, b.agent_length, b.agent_width)[
            0
        ],
        "a2l": a2l_edges(xy, head, valid, b.lane_xy, b.lane_valid)[0],
        "l2l": l2l_edges(b)[0],
    }


def test_shapes():
    b = collate([scene_four(), scene_two_lanes()])
    f = all_features(b)
    bs, n, m, th = b.batch_size, b.num_agents, b.num_lanes, b.num_hist
    assert f["agent"].shape == (bs, n, th, AGENT_FEATURES)
    assert f["lane"].shape == (bs, m, lane_feature_size(20)) == (bs, m, 81)
    assert f["a2a"].shape == (bs, th, n, n, A2A_FEATURES)
    assert f["a2l"].shape == (bs, th, n, m, A2L_FEATURES)
    assert f["l2l"].shape == (bs, m, m, L2L_FEATURES)


@pytest.mark.parametrize(("angle", "shift"), MOTIONS)
def test_every_feature_is_invariant_to_a_rigid_motion(angle, shift):
    scenes = [scene_four(), scene_two_lanes()]
    b, moved = collate(scenes), collate([rigid(s, angle, shift) for s in scenes])
    # the rotated coordinates round differently in float32, hence the tolerance
    for (name, x), y in zip(all_features(b).items(), all_features(moved).values(), strict=True):
        torch.testing.assert_close(x, y, atol=2e-4, rtol=0, msg=name)


def test_agent_features_known_values_and_invalid_frames():
    valid = torch.ones(1, NUM_HIST + 20, dtype=torch.bool)
    valid[0, :2] = False
    b = collate([make_scene(track(0, 0.3, 20)[None], valid=valid)])
    f = agent_features(b)[0, 0]  # (Th, F)
    assert (f[:2] == 0).all()  # invalid frames are zeros
    torch.testing.assert_close(f[2:, 0], torch.full((NUM_HIST - 2,), 2.0))  # 20 m/s / 10
    assert (f[2:, 1:3] == 0).all()  # no acceleration, no yaw rate
    assert (f[2:, -1] == 1).all()  # the valid flag


def test_a2a_edges_describe_j_in_is_frame():
    # i at the origin heading north (+y), j 10 m north of it heading east
    xy = torch.tensor([[[0.0, 0.0]], [[0.0, 10.0]]])  # (N, T=1, 2)
    head = torch.tensor([[torch.pi / 2], [0.0]])
    speed = torch.tensor([[0.0], [10.0]])
    valid = torch.tensor([[True], [False]])
    size = torch.tensor([5.0, 2.0])
    e, mask = a2a_edges(xy, head, speed, torch.ones_like(valid), size, size)
    ij = e[0, 0, 1]  # j seen from i: 10 m ahead (x = forward), heading -90 degrees
    torch.testing.assert_close(ij[:2], torch.tensor([0.5, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(ij[2:4], torch.tensor([-1.0, 0.0]), atol=1e-6, rtol=0)  # sin, cos
    torch.testing.assert_close(ij[4:6], torch.tensor([0.0, -1.0]), atol=1e-6, rtol=0)  # velocity
    torch.testing.assert_close(ij[-1], torch.tensor(0.5))  # distance / 20 m
    assert mask.all()
    e, mask = a2a_edges(xy, head, speed, valid, size, size)
    assert not mask[0, 0, 1] and (e[0, 0, 1] == 0).all() and (e[0, 1, 0] == 0).all()


def test_a2l_edges_label_the_lane_an_agent_drives_on():
    b = collate([scene_four()])
    th = b.num_hist
    e, mask = a2l_edges(
        b.agent_xy[..., :th, :], b.agent_heading[..., :th], b.agent_valid[..., :th],
        b.lane_xy, b.lane_valid,
    )  # fmt: skip
    labels = e[..., -len(A2L) :]  # one-hot a2l labels
    now = labels[0, -1]  # (N, M, 7)
    # agent 0 drives on lane 0 (y = 0.3); agent 2 on lane 2 (y = 6.8)
    assert now[0, 0, A2L.ON] == 1 and now[0, 1, A2L.ON] == 0
    assert now[2, 2, A2L.ON] == 1
    assert (labels.sum(-1)[mask] == 1).all()
    torch.testing.assert_close(e[0, -1, 0, 0, 2], torch.tensor(0.3 / 5.0))  # lateral / 5 m


def test_padded_lanes_and_their_edges_are_zero():
    b = collate([scene_four(), scene_two_lanes()])  # scene 1: lane 2 is padding
    f = all_features(b)
    assert not b.lane_valid[1, 2]
    assert (f["lane"][1, 2] == 0).all()
    assert (f["a2l"][1, :, :, 2] == 0).all()
    assert (f["l2l"][1, 2] == 0).all() and (f["l2l"][1, :, 2] == 0).all()


def test_l2l_edges_carry_the_lane_relation():
    b = collate([scene_four()])
    e, mask = l2l_edges(b)
    rel = e[0, ..., -len(LaneRelation) :].argmax(-1)
    assert torch.equal(rel, b.lane_relation[0]) and mask.all()
    # lane 1 seen from lane 0's start: it starts 3.5 m to the left (y / 50 m)
    torch.testing.assert_close(e[0, 0, 1, :2], torch.tensor([0.0, 3.5 / 50]), atol=1e-6, rtol=0)
