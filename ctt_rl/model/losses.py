"""Loss terms of the CTT and its no-mode baseline (DESIGN §3).

``L = L_a2l + L_a2a + L_SM + L_recon + L_a2l,con + L_a2a,con + L_reg``: marginal
cross-entropies (:func:`masked_ce` against :func:`ground_truth`), the joint scorer's
cross-entropy, reconstruction of one decoded mode and the regularisers
(:func:`trajectory_terms`), and the consistency of decoded modes with the factors they
were conditioned on (:func:`consistency_terms`). The weighted totals are the models'.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ctt_rl.geometry import wrap_angle
from ctt_rl.modes import A2L, a2l_margins, final_lane_mode, homotopy, label_scene_modes
from ctt_rl.scene import SceneBatch

__all__ = ["ground_truth", "masked_ce", "trajectory_terms", "consistency_terms", "best_of_k"]

ACCEL_SCALE = 3
"""Acceleration [m/s²] of unit control effort."""
YAW_RATE_SCALE = 0.5
"""Yaw rate [rad/s] of unit control effort."""
JERK_SCALE = 10
"""Jerk [m/s³] of unit jerk penalty."""
COLLISION_MARGIN = 0.2
"""Extra clearance [m] between two cars' discs before the collision penalty is zero."""


def ground_truth(batch: SceneBatch) -> tuple[torch.Tensor, ...]:
    """The ground-truth factors of the agents present now.

    Returns:
        ``final_lane (B, N)`` int64 (``M`` = null, also where the label is invalid),
        ``a2a (B, N, N)`` int64 (``S`` where invalid), ``final_valid (B, N)`` bool and
        ``a2a_valid (B, N, N)`` bool (pairs of agents both present at the current frame
        with a valid label).
    """
    modes = label_scene_modes(batch)
    m = batch.num_lanes
    fl = torch.where(modes.final_valid, modes.final_lane, torch.full_like(modes.final_lane, m))
    # Only pairs of agents present now are modelled (the sampler gives the others S,
    # the encoder has no current token for them); an agent that appears later would
    # otherwise get a homotopy label and a2a loss from its future alone.
    now = batch.agent_valid[:, :, batch.current]
    hvalid = modes.a2a_valid & now[:, :, None] & now[:, None, :]
    gh = torch.where(hvalid, modes.a2a, torch.zeros_like(modes.a2a))
    return fl, gh, modes.final_valid, hvalid


def masked_ce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy over the masked entries (0 when there are none).

    Args:
        logits: ``(..., C)``.
        target: ``(...)`` int64 classes.
        mask: ``(...)`` bool, the entries that count.
    """
    ce = F.cross_entropy(logits.flatten(0, -2), target.flatten(), reduction="none")
    m = mask.flatten().to(ce.dtype)
    return (ce * m).sum() / m.sum().clamp_min(1)


def trajectory_terms(
    batch: SceneBatch,
    valid_now: torch.Tensor,
    dec: dict[str, torch.Tensor],
    k: int | torch.Tensor,
    dt: float,
    num_fut: int,
) -> dict[str, torch.Tensor]:
    """Reconstruction of mode ``k`` and the regularisers of every decoded mode.

    Args:
        batch: the scenes.
        valid_now: ``(B, N)`` agents present now (the others count nowhere).
        dec: :meth:`~ctt_rl.model.decoder.Decoder.decode` output, ``K`` modes.
        k: the reconstructed mode, an int or ``(B,)`` int64 indices.
        dt: frame step [s].
        num_fut: future frames ``Tf``.

    Returns:
        ``xy`` (smooth-L1 [m] per valid future point), ``yaw`` (``|wrapped error|`` [rad]),
        ``effort`` (``(accel / 3)² + (yaw_rate / 0.5)²`` per agent step), ``jerk``
        (``(jerk / 10)²``), ``collision`` (disc overlap [m] of mode ``k``'s agents per
        pair and future frame).
    """
    c = batch.current
    b = batch.batch_size
    idx = torch.as_tensor(k, device=dec["xy"].device).expand(b)
    bi = torch.arange(b, device=idx.device)
    xy, head = dec["xy"][bi, idx], dec["heading"][bi, idx]
    gt_xy, gt_h = batch.agent_xy[:, :, c + 1 :], batch.agent_heading[:, :, c + 1 :]
    fv = batch.agent_valid[:, :, c + 1 :] & valid_now[..., None]
    err = F.smooth_l1_loss(xy, gt_xy, reduction="none").sum(-1)

    yaw_err = wrap_angle(head - gt_h).abs()
    cnt = fv.sum().clamp_min(1)
    terms = {"xy": (err * fv).sum() / cnt, "yaw": (yaw_err * fv).sum() / cnt}
    now = valid_now[:, None, :, None]
    cnt_all = (now.expand_as(dec["accel"])).sum().clamp_min(1)
    terms["effort"] = (
        (dec["accel"] / ACCEL_SCALE) ** 2 + (dec["yaw_rate"] / YAW_RATE_SCALE) ** 2
    ).mul(now).sum() / cnt_all
    jerk = (dec["accel"][..., 1:] - dec["accel"][..., :-1]) / dt / JERK_SCALE
    terms["jerk"] = (jerk**2).mul(now).sum() / cnt_all
    # soft collision penalty between the decoded agents of mode k: each box is covered
    # by three discs of half its width along its length (one disc per car missed
    # nose-to-tail overlaps of 5 m cars)
    width, length = batch.agent_width, batch.agent_length
    off = ((length - width).clamp_min(0) / 2)[..., None] * xy.new_tensor([-1.0, 0.0, 1.0])
    u = torch.stack([torch.cos(head), torch.sin(head)], -1)  # (B, N, Tf, 2)
    discs = xy[:, :, None] + off[..., None, None] * u[:, :, None]  # (B, N, 3, Tf, 2)
    d = (discs[:, :, :, None, None] - discs[:, None, None]).norm(dim=-1)  # (B,N,3,N,3,Tf)
    r = (width[:, :, None] + width[:, None]) / 2 + COLLISION_MARGIN  # (B, N, N)
    n = xy.shape[1]
    pair = (
        valid_now[:, :, None]
        & valid_now[:, None]
        & ~torch.eye(n, dtype=torch.bool, device=xy.device)
    )
    pen = F.relu(r[:, :, None, :, None, None] - d).amax((2, 4)) * pair[..., None]
    terms["collision"] = pen.sum() / pair.sum().clamp_min(1) / num_fut
    return terms


def consistency_terms(
    batch: SceneBatch,
    valid_now: torch.Tensor,
    dec: dict[str, torch.Tensor],
    final_lane: torch.Tensor,
    a2a: torch.Tensor,
    mode_valid: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """ReLU(-margin) of each decoded mode's conditioned a2l and a2a classes.

    A decoded future that ends on its mode's final lane and passes every other agent on
    its mode's side has zero loss; the loss grows with the margin by which a label of
    the future (:mod:`ctt_rl.modes`) differs from the mode.

    Args:
        batch: the scenes.
        valid_now: ``(B, N)`` agents present now.
        dec: :meth:`~ctt_rl.model.decoder.Decoder.decode` output of ``K`` modes.
        final_lane: ``(B, K, N)`` the modes' final-lane factors.
        a2a: ``(B, K, N, N)`` their homotopy factors.
        mode_valid: ``(B, K)`` bool, the modes that count.

    Returns:
        ``(a2l, a2a)`` mean hinge over the valid (mode, agent) and (mode, pair ``i < j``).
    """
    c = batch.current
    xy, head = dec["xy"], dec["heading"]
    lanes = batch.lane_xy[:, None]
    on = a2l_margins(
        xy[..., -1:, :],
        head[..., -1:],
        lanes,
        batch.lane_valid[:, None],
        lane_width=batch.lane_width[:, None],
    )[..., 0, :, A2L.ON]
    _, lm = final_lane_mode(on)  # (B, K, N, M+1)
    ml = lm.gather(-1, final_lane[..., None])[..., 0]
    now = valid_now[:, None] & mode_valid[..., None]
    con_l = (F.relu(-ml) * now).sum() / now.sum().clamp_min(1)
    k = xy.shape[1]
    full = torch.cat([batch.agent_xy[:, None, :, c : c + 1].expand(-1, k, -1, -1, -1), xy], 3)
    fvalid = valid_now[:, None, :, None].expand(-1, k, -1, full.shape[3])
    _, hm, _, _ = homotopy(full, fvalid)
    mh = hm.gather(-1, a2a[..., None])[..., 0]
    n = xy.shape[2]
    upper = torch.triu(torch.ones(n, n, dtype=torch.bool, device=xy.device), 1)
    pv = (valid_now[:, :, None] & valid_now[:, None])[:, None] & upper & mode_valid[..., None, None]
    con_h = (F.relu(-mh) * pv).sum() / pv.sum().clamp_min(1)
    return con_l, con_h


def best_of_k(batch: SceneBatch, valid_now: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """``(B,)`` int64 index of the mode with the smallest mean displacement error.

    Args:
        batch: the scenes (their logged futures).
        valid_now: ``(B, N)`` agents present now.
        xy: ``(B, K, N, Tf, 2)`` decoded positions [m].
    """
    c = batch.current
    fv = batch.agent_valid[:, :, c + 1 :] & valid_now[..., None]
    err = (xy - batch.agent_xy[:, None, :, c + 1 :]).norm(dim=-1)  # (B, K, N, Tf)
    scene_err = (err * fv[:, None]).sum((2, 3)) / fv[:, None].sum((2, 3)).clamp_min(1)
    return scene_err.argmin(-1)
