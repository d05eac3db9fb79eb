"""Tiny configs, seeded models and hand-built scenes shared by the model tests."""

from __future__ import annotations

import dataclasses

import torch
from helpers import DT, NUM_FUT, NUM_HIST, make_scene, straight_lanes, track

from ctt_rl.model.base import SceneModel
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.ctt import build_model
from ctt_rl.modes import Homotopy
from ctt_rl.scene import Scene, SceneBatch

TINY = CTTConfig(
    d_model=16,
    d_edge=8,
    heads=2,
    enc_blocks=1,
    scorer_rounds=2,
    refine_rounds=2,
    num_modes=6,
    train_modes=4,
    decode_train_modes=1,
    free_factors=3,
    values_per_factor=3,
)
NOMODE = dataclasses.replace(TINY, mode_supervision=False)
K = TINY.num_modes
PRED_FIELDS = ("final_lane", "a2a", "log_prob", "mode_valid", "xy", "heading", "speed")


def build(cfg: CTTConfig = TINY, seed: int = 0, batch: SceneBatch | None = None) -> SceneModel:
    """A seeded model of ``cfg`` for the helpers' data settings (or ``batch``'s)."""
    torch.manual_seed(seed)
    if batch is None:
        return build_model(cfg, lane_points=20, num_hist=NUM_HIST, num_fut=NUM_FUT, dt=DT)
    return build_model(cfg, batch.lane_xysc.shape[-2], batch.num_hist, batch.num_fut, batch.dt)


# Scenes on the three straight lanes of tests/helpers (centres y = 0, 3.5, 7; lanes start
# at x = -30). No history position sits 5 m before a lane start or on a label boundary
# (checked by test_ctt.py::test_scenes_have_no_label_ties).
def scene_four() -> Scene:
    """Ego, a car merging right in front, one behind on the left lane, one far ahead."""
    return make_scene(
        torch.stack(
            [
                track(0, 0.3, 20),
                track(12, 3.6, 22, -3.5),
                track(-13, 6.8, 25),
                track(30, 3.4, 18),
            ]
        )
    )


def scene_two() -> Scene:
    """Ego changing lanes to the left, one car overtaking on the right."""
    return make_scene(torch.stack([track(5, 3.4, 20, 3.5), track(-8, 0.2, 24)]))


def scene_off_lane() -> Scene:
    """Adds an agent 6 m left of the leftmost lane (ground-truth final lane: null)."""
    return make_scene(
        torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(20, 13.0, 18)])
    )


def scene_two_lanes() -> Scene:
    """Two agents on a two-lane road (lane 2 is padding once collated with 3 lanes)."""
    return make_scene(
        torch.stack([track(2, 0.2, 21), track(10, 3.3, 19)]), lanes=straight_lanes((0.0, 3.5))
    )


def free(b: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A condition with every factor free."""
    return torch.full((b, n), -1, dtype=torch.long), torch.full((b, n, n), -1, dtype=torch.long)


def check_prediction(p, b: int, k: int, n: int, m: int, tf: int) -> None:
    """Shapes, dtypes and the log-softmax / validity contract of a Prediction."""
    assert p.final_lane.shape == (b, k, n) and p.final_lane.dtype == torch.int64
    assert p.a2a.shape == (b, k, n, n) and p.a2a.dtype == torch.int64
    assert p.log_prob.shape == (b, k) and p.mode_valid.shape == (b, k)
    assert p.mode_valid.dtype == torch.bool
    assert p.xy.shape == (b, k, n, tf, 2)
    assert p.heading.shape == p.speed.shape == (b, k, n, tf)
    assert p.a2l_marginal.shape == (b, n, m + 1) and p.a2a_marginal.shape == (b, n, n, 3)
    assert p.num_modes == k
    # log_prob: a log-softmax over the valid modes, -inf exactly where invalid
    assert p.mode_valid.any(-1).all()
    assert torch.isfinite(p.log_prob[p.mode_valid]).all()
    assert torch.isneginf(p.log_prob[~p.mode_valid]).all()
    assert torch.allclose(p.log_prob.logsumexp(-1), torch.zeros(b), atol=1e-5)
    assert p.mode_valid.gather(1, p.ml_index[:, None]).all()
    assert ((p.final_lane >= 0) & (p.final_lane <= m)).all()
    assert ((p.a2a >= 0) & (p.a2a < len(Homotopy))).all()
    assert torch.allclose(p.a2l_marginal.sum(-1), torch.ones(b, n), atol=1e-5)
    assert torch.allclose(p.a2a_marginal.sum(-1), torch.ones(b, n, n), atol=1e-5)
    for t in (p.xy, p.heading, p.speed):
        assert torch.isfinite(t).all()


def edge_scenes() -> dict[str, Scene]:
    """Scenes that take unusual paths: one agent, no lanes, late / missing frames."""
    xy = torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(-8, 7.1, 24)])
    late = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    late[1, :3] = False  # first history frames invalid
    gone = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    gone[2, NUM_HIST:] = False  # valid now, no future
    appear = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    appear[2, :NUM_HIST] = False  # not present now, appears in the future
    two = make_scene(xy[:2])
    no_lanes = two.replace(
        lane_xysc=two.lane_xysc[:0],
        lane_width=two.lane_width[:0],
        lane_valid=two.lane_valid[:0],
        lane_id=two.lane_id[:0],
        lane_source_id=two.lane_source_id[:0],
        lane_relation=two.lane_relation[:0, :0],
    )
    return {
        "one_agent": make_scene(xy[:1]),
        "no_lanes": no_lanes,
        "late_history": make_scene(xy, valid=late),
        "no_future": make_scene(xy, valid=gone),
        "appears_later": make_scene(xy, valid=appear),
    }
