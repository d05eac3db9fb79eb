"""Whether the CTT decoder will carry out a ``mode`` action: features and a small head.

The exact test (``mode_mask="decoded"``) decodes every action the prior allows, ``K``
times each, only to learn which ones the decoder realises. :class:`RealisabilityHead`
predicts it instead from cheap per-action features (:func:`action_features`: the CTT's
marginals of the action's factors, the ego's state, the relevant agent's relative
motion and the target lane's geometry, all in the ego's frame), trained on the
decoder's own outcomes (``ctt-rl fit-mask``, :mod:`ctt_rl.train.fit_mask`, collects them
and fits the head). ``mode_mask="learned"`` keeps the actions whose predicted
probability of being carried out reaches the head's threshold.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ctt_rl.envs.config import HOMOTOPY_OPTIONS
from ctt_rl.scene import SceneBatch

__all__ = [
    "FEATURES",
    "RealisabilityHead",
    "action_features",
    "check_head",
    "load_head",
    "model_fingerprint",
    "save_head",
]

FEATURES = (
    "p_lane",
    "p_homotopy",
    "h_s",
    "h_cw",
    "h_ccw",
    "lane_slot0",
    "lane_slot1",
    "lane_slot2",
    "has_relevant",
    "speed",
    "rel_dx",
    "rel_dy",
    "rel_vx",
    "rel_vy",
    "lane_dist",
    "lane_dy",
    "lane_cos",
    "lane_ahead",
    "lane_end",
)
"""Names of the :func:`action_features` channels, in order."""


def _ego_frame(dxy: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """``dxy`` ``(..., 2)`` rotated into the frame of ``heading`` ``(...)``."""
    c, s = heading.cos(), heading.sin()
    return torch.stack([c * dxy[..., 0] + s * dxy[..., 1], -s * dxy[..., 0] + c * dxy[..., 1]], -1)


@torch.no_grad()
def action_features(
    batch: SceneBatch, enc: Any, lane_idx: torch.Tensor, relevant: torch.Tensor
) -> torch.Tensor:
    """``(B, k, A, F)`` features of every mode action of a decision (:data:`FEATURES`).

    Args:
        batch: the decision's CTT input (positions from its current frame).
        enc: its encoding (the final-lane and homotopy marginals).
        lane_idx: ``(B, k, lane_options)`` lane of each lane option.
        relevant: ``(B, k)`` each controlled agent's relevant agent (-1 none).
    """
    b, k, lo = lane_idx.shape
    nh = len(HOMOTOPY_OPTIONS)
    c = batch.current
    rows = torch.arange(b)[:, None]
    ag = torch.arange(k)[None]
    a2l = enc.a2l_logits.softmax(-1)[:, :k]  # (B, k, L + 1)
    p_lane = a2l.gather(-1, lane_idx)  # (B, k, lo)
    rel = relevant
    has_rel = rel >= 0
    p_h = enc.a2a_logits.softmax(-1)[rows, ag, rel.clamp_min(0)]  # (B, k, 3)
    p_h = torch.where(has_rel[..., None], p_h, torch.tensor([1.0, 0.0, 0.0]))
    xy = batch.agent_xy[:, :, c]  # (B, N, 2)
    hd = batch.agent_heading[:, :, c]
    sp = batch.agent_speed[:, :, c]
    vel = torch.stack([hd.cos() * sp, hd.sin() * sp], -1)
    ex, eh, ev = xy[:, :k], hd[:, :k], vel[:, :k]
    oxy = xy[rows, rel.clamp_min(0)]
    ovel = vel[rows, rel.clamp_min(0)]
    dpos = _ego_frame(oxy - ex, eh) * has_rel[..., None]
    dvel = _ego_frame(ovel - ev, eh) * has_rel[..., None]
    # target-lane geometry: nearest centreline point to the ego
    lanes = batch.lane_xysc[rows[..., None], lane_idx]  # (B, k, lo, P, 4)
    d = lanes[..., :2] - ex[:, :, None, None]
    dist = d.norm(dim=-1)  # (B, k, lo, P)
    dmin, j = dist.min(-1)
    near = d.gather(-2, j[..., None, None].expand(*j.shape, 1, 2))[..., 0, :]
    local = _ego_frame(near, eh[..., None].expand_as(dmin))
    lane_hd = torch.atan2(lanes[..., 2], lanes[..., 3]).gather(-1, j[..., None])[..., 0]
    p = lanes.shape[-2]
    seg = (lanes[..., 1:, :2] - lanes[..., :-1, :2]).norm(dim=-1)  # (B, k, lo, P - 1)
    ahead = (seg * (torch.arange(p - 1) >= j[..., None])).sum(-1)
    end_local = _ego_frame(lanes[..., -1, :2] - ex[:, :, None], eh[..., None].expand_as(dmin))
    lane_f = torch.stack(
        [
            (dmin / 3.5).clamp_max(10),
            (local[..., 1] / 3.5).clamp(-10, 10),
            (lane_hd - eh[..., None]).cos(),
            (ahead / 50).clamp_max(4),
            (end_local[..., 0] / 50).clamp(-4, 4),
        ],
        -1,
    )  # (B, k, lo, 5)
    eye_h = torch.eye(nh)
    eye_l = torch.eye(lo)
    per_lane = torch.cat([p_lane[..., None], eye_l.expand(b, k, lo, lo), lane_f], -1)
    per_h = torch.cat([p_h[..., None], eye_h.expand(b, k, nh, nh)], -1)
    agent_f = torch.cat(
        [
            has_rel[..., None].float(),
            (sp[:, :k, None] / 10),
            (dpos / 20).clamp(-5, 5),
            (dvel / 10).clamp(-5, 5),
        ],
        -1,
    )  # (B, k, 5)
    pl = per_lane[:, :, :, None].expand(b, k, lo, nh, per_lane.shape[-1])
    ph = per_h[:, :, None].expand(b, k, lo, nh, per_h.shape[-1])
    af = agent_f[:, :, None, None].expand(b, k, lo, nh, agent_f.shape[-1])
    f = torch.cat(
        [pl[..., :1], ph[..., :1], ph[..., 1:], pl[..., 1 : 1 + lo], af, pl[..., 1 + lo :]], -1
    )
    out = f.reshape(b, k, lo * nh, -1)
    if out.shape[-1] != len(FEATURES):
        raise AssertionError("action_features out of step with FEATURES")
    return torch.nan_to_num(out)


class RealisabilityHead(nn.Module):
    """A small MLP: :func:`action_features` ``(..., F)`` -> logit that the decode carries it out.

    Args:
        hidden: width of the two hidden layers.
        threshold: probability at or above which ``mode_mask="learned"`` keeps an action.
    """

    def __init__(self, hidden: int = 64, threshold: float = 0.5) -> None:
        super().__init__()
        f = len(FEATURES)
        self.hidden = hidden
        self.net = nn.Sequential(
            nn.Linear(f, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )
        self.threshold = threshold
        self.fingerprint = ""
        """:func:`model_fingerprint` of the CTT the head was fitted to."""
        self.source = "<unsaved head>"
        """Where it was loaded from."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(...,)`` logits."""
        return self.net(features)[..., 0]

    @property
    def logit_threshold(self) -> float:
        """The logit of :attr:`threshold`."""
        return math.log(self.threshold / (1 - self.threshold))


def model_fingerprint(model: nn.Module) -> str:
    """A short hash of ``model``'s parameter names and values (which CTT a head fits)."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def save_head(head: RealisabilityHead, path: str | Path, fingerprint: str, **info: Any) -> None:
    """Save ``head`` for the CTT of ``fingerprint`` (:func:`model_fingerprint`)."""
    blob = {
        "state_dict": head.state_dict(),
        "hidden": head.hidden,
        "threshold": head.threshold,
        "features": list(FEATURES),
        "ctt_fingerprint": fingerprint,
        "info": info,
    }
    torch.save(blob, path)


def load_head(path: str | Path, model: nn.Module | None = None) -> RealisabilityHead:
    """The :class:`RealisabilityHead` saved at ``path`` (:func:`save_head`), in eval mode.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the head was fitted to other features, or to another CTT than
            ``model`` (:func:`check_head`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no realisability head there")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if list(blob["features"]) != list(FEATURES):
        raise ValueError(f"{path}: fitted to other features than this version computes")
    head = RealisabilityHead(int(blob["hidden"]), float(blob["threshold"]))
    head.load_state_dict(blob["state_dict"])
    head.fingerprint = str(blob["ctt_fingerprint"])
    head.source = str(path)
    if model is not None:
        check_head(head, model)
    return head.eval()


def check_head(head: RealisabilityHead, model: nn.Module) -> None:
    """Check that ``head`` was fitted to ``model``'s weights.

    Raises:
        ValueError: the fingerprints differ, saying what to do instead.
    """
    mine = model_fingerprint(model)
    if head.fingerprint != mine:
        raise ValueError(
            f"{head.source}: the realisability head was fitted to another CTT (fingerprint "
            f"{head.fingerprint}, this one's {mine}); use mode_mask='decoded' (exact) or "
            "'prior', or fit a head to this checkpoint (`ctt-rl fit-mask --ckpt CKPT "
            "--out HEAD.pt`, then realisability_head=HEAD.pt)"
        )
