"""The learned mode mask (``ctt_rl.envs.realisability``): the per-action features of a
hand-built scene have their known values, a head is tied to the CTT it was fitted to,
and ``mode_mask="learned"`` keeps the actions the head predicts, never none, and
executes a decode that carries the chosen action out whenever one of its ``K`` does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.realisability import (
    FEATURES,
    RealisabilityHead,
    action_features,
    load_head,
    model_fingerprint,
    save_head,
)


def _core(cfg: EnvConfig, head: RealisabilityHead | None = None) -> DrivingCore:
    # the ego in the right lane at 10 m/s, a car 30 m ahead of it in the left lane
    start = straight_road_start([(0.0, 0.0, 10.0), (30.0, 3.5, 10.0)])
    model = shared_model(None)
    if head is not None:
        head.fingerprint = model_fingerprint(model)
    core = DrivingCore(cfg, 1, model=model, head=head)
    core.reset([np.random.default_rng(0)], starts=[start])
    return core


def test_action_features_of_a_hand_built_scene() -> None:
    core = _core(EnvConfig(num_agents=4, mode_mask="prior"))
    dec = core.decision
    assert dec is not None
    right, left = 0, 12  # straight_road_start: lane i * 12 + segment; the ego is in segment 2
    seg = int(core.state.xy[0, 0, 0] // 50 + 2)
    window = dec.scene_lanes[0]
    full = core.window.index[0, window]
    pos = {int(g): i for i, g in enumerate(full.tolist())}
    lane_idx = torch.tensor([[[pos[right + seg], pos[left + seg], pos[right + seg]]]])
    f = action_features(dec.batch, dec.enc, lane_idx, torch.tensor([[1]]))
    assert f.shape == (1, 1, 9, len(FEATURES))
    col = {n: i for i, n in enumerate(FEATURES)}
    own, other = f[0, 0, 0], f[0, 0, 3]  # lane option 0 (own lane, S), 1 (left lane, S)
    assert own[col["lane_dist"]] == pytest.approx(0.0, abs=0.05)
    assert other[col["lane_dist"]] == pytest.approx(1.0, abs=0.05)  # 3.5 m / 3.5
    assert other[col["lane_dy"]] == pytest.approx(1.0, abs=0.05)  # to the left
    assert own[col["lane_cos"]] == pytest.approx(1.0, abs=1e-4)
    assert own[col["rel_dx"]] == pytest.approx(30 / 20, abs=1e-3)
    assert own[col["rel_dy"]] == pytest.approx(3.5 / 20, abs=1e-3)
    assert own[col["rel_vx"]] == pytest.approx(0.0, abs=1e-3)
    assert own[col["speed"]] == pytest.approx(1.0, abs=1e-3)
    assert own[col["has_relevant"]] == 1
    # the homotopy one-hots run S, CW, CCW within a lane option; lane one-hots per option
    h = f[0, 0, :3, col["h_s"] : col["h_ccw"] + 1]
    assert torch.equal(h, torch.eye(3))
    assert f[0, 0, 4, col["lane_slot1"]] == 1 and f[0, 0, 4, col["lane_slot0"]] == 0
    # the marginals are the encoder's
    a2l = dec.enc.a2l_logits.softmax(-1)[0, 0]
    assert own[col["p_lane"]] == pytest.approx(float(a2l[lane_idx[0, 0, 0]]), rel=1e-5)
    # no relevant agent: the relative features are zero and only S is likely
    g = action_features(dec.batch, dec.enc, lane_idx, torch.tensor([[-1]]))
    assert g[0, 0, 0, col["has_relevant"]] == 0 and g[0, 0, 0, col["rel_dx"]] == 0
    assert g[0, 0, 0, col["p_homotopy"]] == 1 and g[0, 0, 1, col["p_homotopy"]] == 0


def test_a_head_loads_only_for_the_ctt_it_was_fitted_to(tmp_path) -> None:
    model = shared_model(None)
    head = RealisabilityHead(hidden=8, threshold=0.7)
    save_head(head, tmp_path / "h.pt", model_fingerprint(model), note="test")
    back = load_head(tmp_path / "h.pt", model)
    assert back.threshold == 0.7 and back.fingerprint == model_fingerprint(model)
    x = torch.randn(5, len(FEATURES))
    assert torch.equal(back(x), head(x))
    save_head(head, tmp_path / "other.pt", "0123456789abcdef")
    with pytest.raises(ValueError, match="fitted to another CTT"):
        load_head(tmp_path / "other.pt", model)
    with pytest.raises(FileNotFoundError):
        load_head(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="mode_mask"):
        EnvConfig(mode_mask="guess")


class _Const(RealisabilityHead):
    """A head whose logit is fixed per action slot (tests)."""

    def __init__(self, logits: list[float]) -> None:
        super().__init__(hidden=4, threshold=0.5)
        self.logits = torch.tensor(logits)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(features.shape[:-1])


def test_the_learned_mask_keeps_what_the_head_predicts_and_never_nothing() -> None:
    cfg = EnvConfig(num_agents=4, mode_mask="learned")
    keep_two = _Const([1.0, -1.0, -1.0, -1.0, 2.0, -1.0, -1.0, -1.0, -1.0])
    core = _core(cfg, keep_two)
    prior_core = _core(EnvConfig(num_agents=4, mode_mask="prior"))
    prior_mask = prior_core.decision.mask[0, 0]
    mask = core.decision.mask[0, 0]
    assert mask.tolist() == (prior_mask & torch.tensor([1, 0, 0, 0, 1, 0, 0, 0, 0]).bool()).tolist()
    p = core.decision.prior[0, 0]
    assert float(p.sum()) == pytest.approx(1.0) and bool((p[~mask] == 0).all())
    # nothing above the threshold: the action of the highest logit stays
    core.head = _Const([-3.0, -2.0, -1.5, -3.0, -3.0, -3.0, -3.0, -3.0, -3.0])
    core._prepare_decision()
    assert bool(prior_mask[2])  # lane option 0 and a relevant agent: CCW is possible
    assert core.decision.mask[0, 0].tolist() == [i == 2 for i in range(9)]


def test_the_learned_mask_executes_the_chosen_action_as_the_prior_mask_does() -> None:
    # the same action from the same seeded state: the same one decode is executed
    learned = _core(EnvConfig(num_agents=4, mode_mask="learned"), _Const([5.0] * 9))
    prior = _core(EnvConfig(num_agents=4, mode_mask="prior"))
    assert torch.equal(learned.decision.mask, prior.decision.mask)  # the head keeps all
    for core in (learned, prior):
        core.step(np.array([[3]]))
    assert torch.equal(learned.state.xy, prior.state.xy)
    assert torch.equal(learned.episode.plan_xy, prior.episode.plan_xy)


def test_an_autoreset_prepares_only_the_reset_scenes() -> None:
    model = shared_model(None)
    cfg = EnvConfig(num_agents=6, mode_mask="prior", scenario="merge")
    core = DrivingCore(cfg, 3, model=model)
    core.reset([np.random.default_rng(i) for i in range(3)])
    core.step(np.zeros((3, 1), dtype=np.int64))
    before = core.decision
    calls: list[int] = []
    encode = model.encode

    def counting(batch, *a, **k):
        calls.append(batch.batch_size)
        return encode(batch, *a, **k)

    model.encode = counting
    try:
        core.reset([np.random.default_rng(7)], [1])
    finally:
        del model.encode
    assert calls == [1]  # only the reset scene went through the CTT
    after = core.decision
    for i in (0, 2):  # the other scenes keep their rows
        assert torch.equal(after.prior[i], before.prior[i])
        assert torch.equal(after.batch.agent_xy[i], before.batch.agent_xy[i])
        assert torch.equal(after.enc.x_a[i], before.enc.x_a[i])
    # the reset scene's rows are what a decision of the whole batch gives it, up to
    # float rounding (another batch shape may take other kernels: 1e-4 tolerance)
    core._prepare_decision()
    full = core.decision
    assert torch.equal(full.mask[1], after.mask[1])
    assert torch.allclose(full.prior[1], after.prior[1], atol=1e-4)


def test_the_default_mask_loads_the_shipped_head_and_refuses_another_ctt(ckpts) -> None:
    core = DrivingCore(EnvConfig(scenario="merge", num_agents=4), 1)
    assert core.cfg.mode_mask == "learned"
    assert core.head is not None and core.head.fingerprint == model_fingerprint(core.model)
    with pytest.raises(ValueError, match="fitted to another CTT.*fit-mask"):
        DrivingCore(EnvConfig(scenario="merge", num_agents=4, checkpoint=str(ckpts[0])), 1)
    # the other masks need no head
    assert DrivingCore(EnvConfig(checkpoint=str(ckpts[0]), mode_mask="prior"), 1).head is None
