"""Tests of the loss terms (ctt_rl.model.losses) on hand-built futures with known values."""

from __future__ import annotations

import math

import torch
from ctt_cases import edge_scenes, scene_four, scene_two
from helpers import make_scene, track

from ctt_rl.model.losses import (
    best_of_k,
    consistency_terms,
    ground_truth,
    masked_ce,
    trajectory_terms,
)
from ctt_rl.modes import Homotopy, label_scene_modes
from ctt_rl.scene import collate


def logged_future(batch, k: int = 1) -> dict[str, torch.Tensor]:
    """The batch's own future as a ``K``-mode decode, zero controls."""
    c = batch.current
    xy = batch.agent_xy[:, None, :, c + 1 :].expand(-1, k, -1, -1, -1)
    head = batch.agent_heading[:, None, :, c + 1 :].expand(-1, k, -1, -1)
    speed = batch.agent_speed[:, None, :, c + 1 :].expand(-1, k, -1, -1)
    zeros = torch.zeros_like(speed)
    return {"xy": xy, "heading": head, "speed": speed, "accel": zeros, "yaw_rate": zeros}


def test_masked_ce_known_values():
    logits = torch.zeros(2, 3, 4)  # uniform over 4 classes: log 4 each
    target = torch.zeros(2, 3, dtype=torch.long)
    mask = torch.zeros(2, 3, dtype=torch.bool)
    assert masked_ce(logits, target, mask) == 0  # nothing counts
    mask[0, 1] = mask[1, 2] = True
    assert math.isclose(float(masked_ce(logits, target, mask)), math.log(4), rel_tol=1e-6)
    logits[0, 1, 0] = 100.0  # one certain and right, one uniform
    assert math.isclose(float(masked_ce(logits, target, mask)), math.log(4) / 2, rel_tol=1e-6)


def test_ground_truth_ignores_agents_absent_now():
    b = collate([edge_scenes()["appears_later"]])
    gl, gh, fvalid, hvalid = ground_truth(b)
    assert label_scene_modes(b).a2a_valid[0, 2, :2].any()  # the raw label exists ...
    assert not hvalid[0, 2].any() and not hvalid[0, :, 2].any()  # ... but is not modelled
    assert (gh[0, 2] == Homotopy.S).all() and not fvalid[0, 2] and gl[0, 2] == b.num_lanes
    assert hvalid[0, 0, 1] and fvalid[0, :2].all()


def test_ground_truth_is_the_labels_of_the_logged_future():
    b = collate([scene_four(), scene_two()])
    gl, gh, fvalid, hvalid = ground_truth(b)
    modes = label_scene_modes(b)
    assert torch.equal(gl[fvalid], modes.final_lane[fvalid])
    assert gl[0].tolist() == [0, 0, 2, 1]  # scene_four: the merging car ends on lane 0
    assert gl[1, :2].tolist() == [2, 0]  # scene_two: the ego moves left
    assert (gl[1, 2:] == b.num_lanes).all()  # padding: null
    assert torch.equal(gh, gh.transpose(1, 2)) and not hvalid[1, 2:].any()


def test_the_logged_future_reconstructs_with_zero_error():
    b = collate([scene_four(), scene_two()])
    valid = b.agent_valid[:, :, b.current]
    terms = trajectory_terms(b, valid, logged_future(b), 0, b.dt, b.num_fut)
    assert set(terms) == {"xy", "yaw", "effort", "jerk", "collision"}
    for name in ("xy", "yaw", "effort", "jerk", "collision"):  # the cars are >= 3 m apart
        assert float(terms[name]) == 0.0, name


def test_effort_and_jerk_known_values():
    b = collate([scene_two()])
    valid = b.agent_valid[:, :, b.current]
    dec = logged_future(b)
    accel = torch.zeros_like(dec["accel"])
    accel[..., 1::2] = 3.0  # 0, 3, 0, 3, ... m/s²: effort (3 / 3)² on half the steps
    dec = {**dec, "accel": accel}
    terms = trajectory_terms(b, valid, dec, 0, b.dt, b.num_fut)
    assert math.isclose(float(terms["effort"]), 0.5, rel_tol=1e-6)
    # jerk (±3 / 0.2 / 10)² = 2.25 on Tf - 1 of Tf steps
    want = 2.25 * (b.num_fut - 1) / b.num_fut
    assert math.isclose(float(terms["jerk"]), want, rel_tol=1e-5)


def test_two_cars_on_top_of_each_other_have_the_full_collision_penalty():
    # the same track twice: the centre discs coincide at every frame, the penalty is
    # the disc radius sum (width 1.8) plus the 0.2 m margin, per pair and frame
    xy = torch.stack([track(0, 0.3, 20), track(0, 0.3, 20)])
    b = collate([make_scene(xy)])
    valid = b.agent_valid[:, :, b.current]
    terms = trajectory_terms(b, valid, logged_future(b), 0, b.dt, b.num_fut)
    assert math.isclose(float(terms["collision"]), 2.0, rel_tol=1e-5)
    gone = valid.clone()
    gone[0, 1] = False  # an absent agent collides with nobody
    assert float(trajectory_terms(b, gone, logged_future(b), 0, b.dt, b.num_fut)["collision"]) == 0


def test_consistency_is_zero_for_the_logged_future_under_its_own_modes():
    b = collate([scene_four(), scene_two()])
    valid = b.agent_valid[:, :, b.current]
    gl, gh, _, _ = ground_truth(b)
    dec = logged_future(b)
    ok = torch.ones(2, 1, dtype=torch.bool)
    con_l, con_h = consistency_terms(b, valid, dec, gl[:, None], gh[:, None], ok)
    assert float(con_l) == 0.0 and float(con_h) == 0.0
    # another final lane (the ego of scene 0 ends on lane 0, not 2) is inconsistent
    wrong = gl.clone()
    wrong[0, 0] = 2
    con_l, _ = consistency_terms(b, valid, dec, wrong[:, None], gh[:, None], ok)
    assert float(con_l) > 0
    # ... unless that mode does not count
    con_l, _ = consistency_terms(b, valid, dec, wrong[:, None], gh[:, None], ~ok)
    assert float(con_l) == 0.0


def test_best_of_k_picks_the_mode_closest_to_the_log():
    b = collate([scene_four(), scene_two()])
    valid = b.agent_valid[:, :, b.current]
    xy = logged_future(b, 3)["xy"].clone()
    xy[:, 0] += 1.0
    xy[0, 2] += 0.5  # scene 0: mode 1 exact; scene 1: modes 1 and 2 exact, the first wins
    assert best_of_k(b, valid, xy).tolist() == [1, 1]
    xy[1, 1] += 3.0
    assert best_of_k(b, valid, xy).tolist() == [1, 2]
