"""The CTT decoder (DESIGN §3): futures conditioned on a scene mode, then dynamics.

Every agent gets ``Tk = ceil(Tf / dec_stride)`` future tokens per mode. A mode enters
through the edges: each agent's chosen lane (its lane token in the queries, an
``is chosen`` flag on its agent-lane edges) and each pair's homotopy (a one-hot on the
a2a edges), plus the current margins of both under the trajectories decoded so far.
One-shot decoding runs ``refine_rounds`` rounds, rebuilding the edges from the previous
round's trajectories (constant velocity before the first); the autoregressive variant
decodes one key token per round. The controls (acceleration, yaw rate) are rolled out
through unicycle dynamics (:mod:`ctt_rl.model.dynamics`), or read as position
increments with ``use_dynamics=False``. The model classes combine :class:`Decoder` by
inheritance, so its layers (``fut_time``, ``dec_in``, ...) are the model's attributes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ctt_rl.geometry import project_to_polyline, rotate, wrap_angle
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.dynamics import DynamicsBounds, rollout
from ctt_rl.model.encoder import Encoded
from ctt_rl.model.features import A2A_FEATURES, A2L_FEATURES, a2a_edges, a2l_edges
from ctt_rl.model.layers import MLP, EdgeAttention
from ctt_rl.modes import DEFAULT_THRESHOLDS, Homotopy, homotopy
from ctt_rl.scene import SceneBatch

__all__ = ["Decoder"]

FAR = 1e6
"""Distance [m] given to padded lanes when choosing the lanes an agent sees."""
MARGIN_CLIP = 3.0
"""The current a2l / a2a margins on the decoder's edges are clipped to ``±MARGIN_CLIP``."""
YAW_RATE_SCALE = 0.5
"""The decoded yaw rate is ``YAW_RATE_SCALE * tanh(control)`` [rad/s] before the
speed-dependent limit of the dynamics."""
STEP_SCALE = 2.0
"""Position increment per unit control [m] (``use_dynamics=False``)."""


@dataclass
class _Context:
    """What every round of one :meth:`Decoder.decode` call shares.

    Attributes:
        k: modes per scene.
        xy0: ``(B, N, 2)``, h0: ``(B, N)``, v0: ``(B, N)`` current poses and speeds.
        valid: ``(B, K, N)`` agents present now.
        sel_xy: ``(B, K, N, L, P, 2)`` the lanes each agent sees, sel_valid
            ``(B, K, N, L)``, sel_tok ``(B, K, N, L, D)`` their tokens, is_chosen
            ``(B, K, N, L)`` float, 1 for the mode's final lane.
        a2a: ``(B, K, N, N)`` int64 homotopy factors (``S`` without factors).
        h_onehot: ``(B, K, N, N, 3)`` their one-hot (zeros without factors).
        y0: ``(B, K, N, Tk, D)`` initial future tokens.
        hist: ``(B, K, N, Th, D)`` the history tokens they attend to.
        mask_t: ``(B, K, N, Tk, Th + Tk)`` temporal attention mask.
    """

    k: int
    xy0: torch.Tensor
    h0: torch.Tensor
    v0: torch.Tensor
    valid: torch.Tensor
    sel_xy: torch.Tensor
    sel_valid: torch.Tensor
    sel_tok: torch.Tensor
    is_chosen: torch.Tensor
    a2a: torch.Tensor
    h_onehot: torch.Tensor
    y0: torch.Tensor
    hist: torch.Tensor
    mask_t: torch.Tensor


class Decoder(nn.Module):
    """The decoder part of a CTT model (combined by inheritance, see the module).

    The model sets ``cfg``, ``num_fut``, ``dt`` and ``bounds`` and calls
    :meth:`_init_decoder`.
    """

    cfg: CTTConfig
    num_fut: int
    dt: float
    bounds: DynamicsBounds

    def _init_decoder(self) -> None:
        """Create the decoder's layers (``cfg.dec_layers`` per round)."""
        cfg = self.cfg
        d, e, h = cfg.d_model, cfg.d_edge, cfg.heads
        self.num_keys = math.ceil(self.num_fut / cfg.dec_stride)
        self.fut_time = nn.Parameter(torch.randn(self.num_keys, d) * 0.02)
        self.dec_in = MLP(2 * d + 1, d)
        self.dec_aa = MLP(A2A_FEATURES + len(Homotopy) + 1, e)
        self.dec_al = MLP(A2L_FEATURES + 2, e)
        self.dec_t = nn.ModuleList([EdgeAttention(d, 0, h) for _ in range(cfg.dec_layers)])
        self.dec_a = nn.ModuleList([EdgeAttention(d, e, h) for _ in range(cfg.dec_layers)])
        self.dec_l = nn.ModuleList([EdgeAttention(d, e, h) for _ in range(cfg.dec_layers)])
        self.dec_out = MLP(d, 2 * cfg.dec_stride)

    def decode(
        self,
        batch: SceneBatch,
        enc: Encoded,
        final_lane: torch.Tensor | None,
        a2a: torch.Tensor | None,
        latent: torch.Tensor | None = None,
        autoregressive: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Decode every agent's future under each of ``K`` scene modes.

        Every mode is decoded on its own: the trajectories of one mode do not depend on
        the other modes decoded with it.

        Args:
            batch: the scenes.
            enc: their encoding.
            final_lane: ``(B, K, N)`` final-lane factors (``None`` with ``latent``).
            a2a: ``(B, K, N, N)`` homotopy factors (``None`` with ``latent``).
            latent: ``(B, K, D)`` latent codes of the no-mode baseline.
            autoregressive: decode key frame by key frame instead of one-shot.

        Returns:
            ``xy (B, K, N, Tf, 2)`` [m], ``heading`` [rad], ``speed`` [m/s], ``accel``
            [m/s²], ``yaw_rate`` [rad/s] ``(B, K, N, Tf)``.
        """
        ctx = self._context(batch, enc, final_lane, a2a, latent, autoregressive)
        xy, heading, speed, accel, yaw = self._refine(batch, ctx, autoregressive)
        return {"xy": xy, "heading": heading, "speed": speed, "accel": accel, "yaw_rate": yaw}

    # ---------------------------------------------------------------- set-up
    def _context(
        self,
        batch: SceneBatch,
        enc: Encoded,
        final_lane: torch.Tensor | None,
        a2a: torch.Tensor | None,
        latent: torch.Tensor | None,
        autoregressive: bool,
    ) -> _Context:
        """The lanes each agent sees, the initial queries and the masks of a decode."""
        cfg = self.cfg
        b, n = enc.valid_now.shape
        k = final_lane.shape[1] if final_lane is not None else latent.shape[1]
        m = batch.num_lanes
        dev = enc.x_l.device
        xy0, h0, v0 = self._current_state(batch)
        valid = enc.valid_now[:, None].expand(-1, k, -1)
        # the lanes each agent sees: the nearest ones, its chosen lane always included
        proj = project_to_polyline(xy0[:, :, None], batch.lane_xy[:, None])
        dist = proj.distance.masked_fill(~batch.lane_valid[:, None], FAR)[:, None].expand(
            -1, k, -1, -1
        )
        nl = min(cfg.dec_lanes, m)
        if final_lane is not None and m > 0:
            chosen = F.one_hot(final_lane, m + 1)[..., :m].bool()
            dist = dist.masked_fill(chosen, -1.0)
        lane_idx = (
            dist.topk(nl, -1, largest=False).indices
            if nl
            else torch.zeros(b, k, n, 0, dtype=torch.long, device=dev)
        )
        bi = torch.arange(b, device=dev)[:, None, None, None]
        sel_xy = batch.lane_xy[bi, lane_idx]  # (B, K, N, L, P, 2)
        sel_valid = batch.lane_valid[bi, lane_idx] & valid[..., None]
        sel_tok = enc.x_l[bi, lane_idx]  # (B, K, N, L, D)
        if final_lane is not None and m > 0:
            is_chosen = (lane_idx == final_lane[..., None]).float()
            lane_tok = enc.x_l[bi[..., 0], final_lane.clamp(max=m - 1)]
            null = (final_lane == m)[..., None].float()
            lane_tok = lane_tok * (1 - null)
        else:
            is_chosen = torch.zeros(lane_idx.shape, device=dev)
            lane_tok = torch.zeros(b, k, n, cfg.d_model, device=dev)
            null = torch.ones(b, k, n, 1, device=dev)
        # queries: the agent's current token, its lane's token (zero for null), null flag
        x_now = enc.x_a[:, None, :, -1].expand(-1, k, -1, -1)
        y0 = self.dec_in(torch.cat([x_now, lane_tok, null], -1))
        if latent is not None:
            y0 = y0 + latent[:, :, None]
        y0 = y0[..., None, :] + self.fut_time  # (B, K, N, Tk, D)
        hist = enc.x_a[:, None].expand(-1, k, -1, -1, -1)  # (B, K, N, Th, D)
        if a2a is None:
            h_onehot = torch.zeros(b, k, n, n, 3, device=dev)
            a2a = torch.zeros(b, k, n, n, dtype=torch.long, device=dev)
        else:
            h_onehot = F.one_hot(a2a, 3).float()
        # future tokens see the valid history frames and (all / the earlier) future tokens
        tk, th = self.num_keys, enc.x_a.shape[2]
        mask_hist = (
            enc.x_a.new_ones(b, k, n, tk, th, dtype=torch.bool)
            & (batch.agent_valid[:, None, :, None, :th])
        )
        if autoregressive:
            causal = torch.arange(tk, device=dev)[None, :] <= torch.arange(tk, device=dev)[:, None]
        else:
            causal = torch.ones(tk, tk, dtype=torch.bool, device=dev)
        mask_t = torch.cat([mask_hist, causal.expand(b, k, n, tk, tk)], -1)
        return _Context(
            k,
            xy0,
            h0,
            v0,
            valid,
            sel_xy,
            sel_valid,
            sel_tok,
            is_chosen,
            a2a,
            h_onehot,
            y0,
            hist,
            mask_t,
        )

    def _current_state(self, batch: SceneBatch) -> tuple[torch.Tensor, ...]:
        """``xy (B, N, 2)``, ``heading (B, N)``, ``speed (B, N)`` at the current frame."""
        c = batch.current
        return batch.agent_xy[:, :, c], batch.agent_heading[:, :, c], batch.agent_speed[:, :, c]

    def _constant_velocity(self, batch: SceneBatch, k: int) -> tuple[torch.Tensor, ...]:
        """Constant-speed, constant-heading futures ``xy (B, K, N, Tf, 2)``, heading, speed."""
        xy0, h0, v0 = self._current_state(batch)
        t = torch.arange(1, self.num_fut + 1, device=xy0.device, dtype=xy0.dtype) * self.dt
        d = (
            torch.stack([torch.cos(h0), torch.sin(h0)], -1)[..., None, :]
            * (v0[..., None] * t)[..., None]
        )
        xy = xy0[..., None, :] + d
        h = h0[..., None].expand(-1, -1, self.num_fut)
        v = v0[..., None].expand(-1, -1, self.num_fut)
        return tuple(z[:, None].expand(-1, k, *z.shape[1:]) for z in (xy, h, v))

    # ---------------------------------------------------------------- refinement
    def _refine(
        self, batch: SceneBatch, ctx: _Context, autoregressive: bool
    ) -> tuple[torch.Tensor, ...]:
        """The refinement loop: edges from the current futures, decoder layers, rollout.

        Returns:
            ``xy, heading, speed, accel, yaw_rate`` of the last round.
        """
        b, k, n = ctx.valid.shape
        tk, s = self.num_keys, self.cfg.dec_stride
        dev = ctx.y0.device
        key_frames = torch.clamp(torch.arange(tk, device=dev) * s + s - 1, max=self.num_fut - 1)
        aux = self._constant_velocity(batch, k)
        steps = range(tk) if autoregressive else range(self.cfg.refine_rounds)
        controls = torch.zeros(b, k, n, tk, 2 * s, device=dev)
        for r in steps:
            at_keys = tuple(
                z[..., key_frames, :] if z.dim() == 5 else z[..., key_frames] for z in aux
            )
            e_aa, m_aa = self._a2a_edges(batch, ctx, aux[0], at_keys)
            e_al, m_al = self._a2l_edges(ctx, aux[0], at_keys)
            y = ctx.y0
            for li in range(self.cfg.dec_layers):
                y = self.dec_t[li](y, torch.cat([ctx.hist, y], 3), ctx.mask_t)
                yt = y.transpose(2, 3)  # (B, K, Tk, N, D)
                yt = self.dec_a[li](yt, yt, m_aa, e_aa)
                y = yt.transpose(2, 3)
                y = self.dec_l[li](y, ctx.sel_tok, m_al, e_al)
            out = self.dec_out(y)  # (B, K, N, Tk, 2s)
            if autoregressive:
                controls = torch.where((torch.arange(tk, device=dev) == r)[:, None], out, controls)
            else:
                controls = out
            traj = self._integrate(controls, ctx.xy0, ctx.h0, ctx.v0, k)
            aux = tuple(z.detach() for z in traj[:3])
        return traj

    def _a2a_edges(
        self,
        batch: SceneBatch,
        ctx: _Context,
        fut_xy: torch.Tensor,
        at_keys: tuple[torch.Tensor, ...],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder a2a edges ``(B, K, Tk, N, N, E)`` and mask ``(B, K, Tk, N, N)``.

        Relative poses at the key frames, the mode's homotopy one-hot, and the margin of
        that homotopy under the futures ``fut_xy (B, K, N, Tf, 2)``.
        """
        b, k, n = ctx.valid.shape
        tk = self.num_keys
        a_xy, a_h, a_v = at_keys
        e_aa, m_aa = a2a_edges(
            a_xy.flatten(0, 1),
            a_h.flatten(0, 1),
            a_v.flatten(0, 1),
            ctx.valid.flatten(0, 1)[..., None].expand(-1, -1, tk),
            batch.agent_length.repeat_interleave(k, 0),
            batch.agent_width.repeat_interleave(k, 0),
        )
        e_aa = e_aa.unflatten(0, (b, k))  # (B, K, Tk, N, N, F)
        m_aa = m_aa.unflatten(0, (b, k))
        hom_m = homotopy(
            torch.cat([ctx.xy0[:, None, :, None].expand(-1, k, -1, -1, -1), fut_xy], 3),
            ctx.valid[..., None].expand(-1, -1, -1, self.num_fut + 1),
            DEFAULT_THRESHOLDS,
        )[1]
        hom_m = hom_m.gather(-1, ctx.a2a[..., None])
        e_aa = self.dec_aa(
            torch.cat(
                [
                    e_aa,
                    ctx.h_onehot[:, :, None].expand(-1, -1, tk, -1, -1, -1),
                    hom_m[:, :, None]
                    .expand(-1, -1, tk, -1, -1, -1)
                    .clamp(-MARGIN_CLIP, MARGIN_CLIP),
                ],
                -1,
            )
        )
        return e_aa, m_aa

    def _a2l_edges(
        self, ctx: _Context, fut_xy: torch.Tensor, at_keys: tuple[torch.Tensor, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder a2l edges ``(B, K, N, Tk, L, E)`` and mask ``(B, K, N, Tk, L)``.

        Agent-lane features at the key frames for the lanes each agent sees, the
        ``is chosen`` flag, and each lane's ON margin at the end of ``fut_xy``:
        ``min((y_near - |lateral|) / y_near, (length - s) / x_scale)`` with the fixed
        ``y_near`` and ``x_scale`` of :data:`~ctt_rl.modes.DEFAULT_THRESHOLDS` (the labels'
        band scales with the lane width; this feature keeps the 1.8 m band the networks
        were trained with).
        """
        tk = self.num_keys
        a_xy, a_h, _ = at_keys
        e_al, m_al = a2l_edges(
            a_xy, a_h, ctx.valid[..., None].expand(-1, -1, -1, tk), ctx.sel_xy, ctx.sel_valid
        )
        # e_al: (B, K, Tk, N, L, F) -> per agent (B, K, N, Tk, L, F)
        fin = project_to_polyline(fut_xy[..., -1, None, :], ctx.sel_xy)  # (B, K, N, L)
        th = DEFAULT_THRESHOLDS
        on_margin = torch.minimum(
            (th.y_near - fin.lateral.abs()) / th.y_near, (fin.length - fin.s) / th.x_scale
        ).clamp(-MARGIN_CLIP, MARGIN_CLIP)
        e_al = e_al.transpose(2, 3)
        m_al = m_al.transpose(2, 3)
        e_al = self.dec_al(
            torch.cat(
                [
                    e_al,
                    ctx.is_chosen[:, :, :, None, :, None].expand(*e_al.shape[:-1], 1),
                    on_margin[:, :, :, None, :, None].expand(*e_al.shape[:-1], 1),
                ],
                -1,
            )
        )
        return e_al, m_al

    # ---------------------------------------------------------------- integration
    def _integrate(
        self,
        controls: torch.Tensor,
        xy0: torch.Tensor,
        h0: torch.Tensor,
        v0: torch.Tensor,
        k: int,
    ) -> tuple[torch.Tensor, ...]:
        """Controls ``(B, K, N, Tk, 2 * stride)`` to ``xy, heading, speed, accel, yaw_rate``.

        With dynamics the two channels are the acceleration (``tanh`` into the bounds)
        and the yaw rate; without, position increments in the agent's current frame
        (``accel`` and ``yaw_rate`` are then zeros).
        """
        c = controls.unflatten(-1, (self.cfg.dec_stride, 2)).flatten(3, 4)[..., : self.num_fut, :]
        start = (z[:, None].expand(-1, k, *z.shape[1:]) for z in (xy0, h0, v0))
        xy0k, h0k, v0k = start
        if self.cfg.use_dynamics:
            lo, hi = self.bounds.accel
            accel = (lo + hi) / 2 + (hi - lo) / 2 * torch.tanh(c[..., 0])
            # then clamped to the speed-dependent limit in rollout
            yaw = YAW_RATE_SCALE * torch.tanh(c[..., 1])
            # Integrate the displacement from the origin and add the (possibly large,
            # hundreds of metres) start position once: accumulating the steps onto world
            # coordinates rounds at every step (float32 ulp ~6e-5 m at 1 km) and breaks
            # the rigid-motion invariance of the outputs.
            rel, heading, speed = rollout(
                torch.zeros_like(xy0k), h0k, v0k, accel, yaw, self.dt, self.bounds
            )
            return xy0k[..., None, :] + rel, heading, speed, accel, yaw
        # ablation: position increments in the agent's current frame
        step = rotate(c * STEP_SCALE, h0k[..., None])
        xy = xy0k[..., None, :] + step.cumsum(-2)
        # headings and speeds from the increments themselves, not from differences of
        # the (large) world positions, which cancel in float32
        speed = step.norm(dim=-1) / self.dt
        # A (near-)zero increment has no direction: atan2(0, 0) = 0 would be a world-frame
        # heading (e.g. the undecoded keys of the autoregressive decoder, whose controls
        # are still 0), breaking invariance, and its gradient is NaN. Such steps keep the
        # previous heading (the current one at the start).
        moving = speed > 1e-3
        safe = torch.where(moving[..., None], step, torch.ones_like(step))
        raw = torch.atan2(safe[..., 1], safe[..., 0])
        prev, hs = h0k, []
        for t in range(raw.shape[-1]):
            prev = torch.where(moving[..., t], raw[..., t], prev)
            hs.append(prev)
        heading = wrap_angle(torch.stack(hs, -1))
        zeros = torch.zeros_like(speed)
        return xy, heading, speed, zeros, zeros
