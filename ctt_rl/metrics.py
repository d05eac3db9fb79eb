"""Evaluation metrics of the CTT paper, accumulated batch by batch.

* :func:`constant_velocity` is the constant-velocity baseline as a :class:`Prediction`;
* :class:`MetricAccumulator` accumulates every metric over batches (definitions in its
  docstring).

Shapes: ``B`` scenes, ``K`` modes, ``N`` agents, ``M`` lanes, ``Tf`` future frames (the
scene's frames after the current one).
"""

from __future__ import annotations

import math

import torch

from ctt_rl.geometry import collisions, pair_frame_collisions
from ctt_rl.model.types import Prediction
from ctt_rl.modes import DEFAULT_THRESHOLDS, ModeThresholds, SceneModes, label_scene_modes, relabel
from ctt_rl.scene import SceneBatch

__all__ = [
    "METRIC_KEYS",
    "MetricAccumulator",
    "SPEED_BINS",
    "constant_velocity",
]

SPEED_BINS: tuple[tuple[float, float], ...] = (
    (0.0, 4.0),
    (4.0, 8.0),
    (8.0, 15.0),
    (15.0, 25.0),
    (25.0, math.inf),
)
"""Current-speed bins ``[lo, hi)`` [m/s] of the ``ml_along_*`` / ``ml_cross_*`` keys."""

METRIC_KEYS: tuple[str, ...] = (
    "ml_ade",
    "min_ade",
    "ml_fde",
    "min_fde",
    "a2l_acc",
    "a2a_acc",
    "sm_acc",
    "sm_ml_correct",
    "sm_cover",
    "a2l_ml_correct",
    "a2l_cover",
    "a2a_ml_correct",
    "a2a_cover",
    "a2l_consistency",
    "a2a_consistency",
    "collision_ml",
    "collision_all",
    "diversity",
    "distinct_modes",
    "sm_ml_correct_agent",
    "sm_cover_agent",
    "a2l_consistency_cell",
    "collision_ml_pair",
    "collision_all_pair",
    "ml_claimed_lane",
    "ml_along",
    "ml_cross",
    *(f"ml_{kind}_{lo:g}_{hi:g}" for lo, hi in SPEED_BINS for kind in ("along", "cross")),
    "scenes",
)
"""The keys of :meth:`MetricAccumulator.compute`, in order."""


# ---------------------------------------------------------------------------- baseline
def constant_velocity(batch: SceneBatch, th: ModeThresholds = DEFAULT_THRESHOLDS) -> Prediction:
    """Constant-velocity baseline: one mode, every agent keeps its current speed and heading.

    ``xy_k = xy_0 + v_0 (k dt) [cos psi_0, sin psi_0]`` for future frame ``k = 1..Tf``
    (agents not valid now are zero). The factors are the labels of these trajectories
    (:func:`relabel`), so the prediction is trivially consistent; ``log_prob = 0``, the
    marginals are one-hot of the factors.

    Args:
        batch: ``B`` scenes with at least one future frame.
        th: label thresholds.

    Returns:
        :class:`~ctt_rl.model.types.Prediction` with ``K = 1``.
    """
    c, tf, dt = batch.current, batch.num_fut, batch.dt
    now = batch.agent_valid[:, :, c]  # (B, N)
    xy0 = batch.agent_xy[:, :, c]
    h0 = torch.where(now, batch.agent_heading[:, :, c], torch.zeros_like(now, dtype=torch.float32))
    v0 = torch.where(now, batch.agent_speed[:, :, c], torch.zeros_like(h0))
    k = torch.arange(1, tf + 1, device=xy0.device, dtype=xy0.dtype) * dt  # (Tf,)
    direction = torch.stack([torch.cos(h0), torch.sin(h0)], -1)  # (B, N, 2)
    xy = xy0[:, :, None] + (v0[:, :, None] * k)[..., None] * direction[:, :, None]
    xy = torch.where(now[:, :, None, None], xy, torch.zeros_like(xy))[:, None]  # (B,1,N,Tf,2)
    heading = h0[:, None, :, None].expand(-1, -1, -1, tf)
    speed = v0[:, None, :, None].expand(-1, -1, -1, tf)
    modes = relabel(batch, xy, heading, speed, th, history=False)
    m = batch.num_lanes
    b = batch.batch_size
    return Prediction(
        final_lane=modes.final_lane,
        a2a=modes.a2a,
        log_prob=xy0.new_zeros(b, 1),
        mode_valid=torch.ones(b, 1, dtype=torch.bool, device=xy0.device),
        xy=xy,
        heading=heading,
        speed=speed,
        a2l_marginal=torch.nn.functional.one_hot(modes.final_lane[:, 0], m + 1).float(),
        a2a_marginal=torch.nn.functional.one_hot(modes.a2a[:, 0], 3).float(),
    )


# ---------------------------------------------------------------------------- accumulator
def _gather_k(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[b, index[b]]`` for ``x`` of shape ``(B, K, ...)``."""
    idx = index.view(-1, 1, *([1] * (x.dim() - 2))).expand(-1, 1, *x.shape[2:])
    return torch.gather(x, 1, idx)[:, 0]


class MetricAccumulator:
    """Accumulates the paper's metrics over batches; :meth:`compute` returns the averages.

    Notation: *agents valid now* are valid at the current frame; *valid modes* have
    ``mode_valid``; the *ML mode* is the valid mode with the largest ``log_prob``;
    *GT-valid factors* are the a2l factors of agents with ``gt.final_valid`` and the a2a
    factors of pairs ``i < j`` with ``gt.a2a_valid``. A mode *matches GT* on a factor when
    its factor equals the GT label. Ratios are (sum of hits) / (count) over everything
    accumulated; a metric with nothing to count is ``nan``.

    Keys of :meth:`compute` (:data:`METRIC_KEYS`):

    * ``ml_ade``, ``min_ade``, ``ml_fde``, ``min_fde`` [m]: an agent's ADE is its mean
      displacement over the future frames where its GT is valid, its FDE the displacement
      at its last GT-valid future frame; per scene and mode, the mean over the scene's
      agents valid now with some GT-valid future frame. ``ml_*`` take the ML mode,
      ``min_*`` the minimum over valid modes (joint, scene level); both are averaged
      over scenes with such agents (so with ``K = 1`` ``ml_* == min_*``).
    * ``a2l_acc``: ``argmax`` of ``a2l_marginal`` equals the GT final lane, over GT-valid
      a2l factors. ``a2a_acc``: the same for ``a2a_marginal`` over GT-valid pairs.
    * ``sm_acc``: per scene, the marginal argmaxes match GT on every GT-valid factor.
      ``sm_ml_correct``: the ML mode matches GT on every GT-valid factor. ``sm_cover``:
      some valid mode does. Averaged over scenes with a GT-valid factor and a valid mode.
    * ``a2l_ml_correct`` / ``a2l_cover``: the ML mode's final lane / some valid mode's
      final lane equals GT, over GT-valid a2l factors; ``a2a_ml_correct`` /
      ``a2a_cover``: the same over GT-valid pairs.
    * ``a2l_consistency``: over valid modes × agents valid now, the final lane of the
      relabelled decoded trajectories (:func:`relabel`) equals the mode's ``final_lane``.
      ``a2a_consistency``: over valid modes × pairs ``i < j`` valid in the relabelled
      output (both agents valid now), the relabelled homotopy equals the mode's ``a2a``.
    * ``collision_ml``: fraction of agents valid now whose decoded box overlaps another
      one (:func:`collisions`, boxes of the agents valid now, every future frame) in the
      ML mode. ``collision_all``: the same over valid modes × agents valid now.
    * ``diversity`` [m]: per scene, the mean over pairs of valid modes of their FDE
      distance (displacement at the last future frame, averaged over agents valid now);
      0 with fewer than two valid modes; averaged over all scenes.
    * ``distinct_modes``: per scene, the number of distinct factor assignments (final
      lanes of agents valid now, a2a of pairs ``i < j`` of agents valid now) among the
      valid modes; averaged over all scenes.
    * The CTT paper's reference implementation counts some of these per agent, per
      cell or per pair and frame, not per scene or agent; the ``*_agent`` / ``*_cell``
      / ``*_pair`` keys follow it, so the paper's numbers compare with them:
      ``sm_ml_correct_agent``: over agents valid now whose GT is valid over the whole
      future, the relabelled ML trajectory (:func:`relabel`) gets the agent's final
      lane and its homotopy with every other agent of a GT-valid pair right;
      ``sm_cover_agent``: some valid mode's does. ``a2l_consistency_cell``: the
      one-hot final lane (lanes valid in the scene plus the null lane) of the
      relabelled trajectories against the mode's, per (valid mode, agent valid now,
      lane) cell. ``collision_ml_pair``: overlapping (pair of agents valid now, future
      frame) in the ML mode over all of them; ``collision_all_pair``: the same over
      valid modes.
    * ``ml_claimed_lane``: over agents valid now (scenes with a valid mode), the ML
      mode's relabelled trajectory ends in the final lane its mode claims (the ML
      mode's share of ``a2l_consistency``).
    * ``ml_along`` [m]: the ML trajectory's error along the GT's heading, signed
      (positive: ahead of the GT), and ``ml_cross`` [m] the absolute error across it,
      averaged over the GT-valid future frames of agents valid now. ``ml_along_LO_HI``
      / ``ml_cross_LO_HI``: the same over the agents whose current speed is in
      ``[LO, HI)`` m/s (:data:`SPEED_BINS`; ``inf`` for the open bin).
    * ``scenes``: the number of scenes accumulated.

    Args:
        th: label thresholds (for the GT labels when not given, and for relabelling).
    """

    _RATIOS = METRIC_KEYS[:-1]

    def __init__(self, th: ModeThresholds = DEFAULT_THRESHOLDS) -> None:
        self.th = th
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._sum = dict.fromkeys(self._RATIOS, 0.0)
        self._count = dict.fromkeys(self._RATIOS, 0.0)
        self._scenes = 0

    def _add(self, key: str, values: torch.Tensor, mask: torch.Tensor) -> None:
        """Accumulate ``values`` (bool or float) where ``mask``."""
        values = values.to(torch.float64)
        mask = mask.expand_as(values)
        self._sum[key] += float(torch.where(mask, values, torch.zeros_like(values)).sum())
        self._count[key] += float(mask.sum())

    def _add_counts(
        self, key: str, hits: torch.Tensor, total: torch.Tensor, mask: torch.Tensor
    ) -> None:
        """Accumulate counted ``hits`` out of ``total`` where ``mask``."""
        self._sum[key] += float(hits.to(torch.float64)[mask].sum())
        self._count[key] += float(total.to(torch.float64)[mask].sum())

    @torch.no_grad()
    def update(self, batch: SceneBatch, pred: Prediction, gt: SceneModes | None = None) -> None:
        """Accumulate one batch.

        Args:
            batch: ``B`` scenes (ground-truth futures in their future frames,
                ``Tf = batch.num_fut >= 1``).
            pred: the prediction for ``batch`` (``Tf`` future frames).
            gt: the GT labels of ``batch`` (``label_scene_modes(batch)`` when ``None``).

        Raises:
            ValueError: if the prediction's shape does not match the batch.
        """
        b, n, c, tf = batch.batch_size, batch.num_agents, batch.current, batch.num_fut
        k = pred.num_modes
        if tuple(pred.xy.shape) != (b, k, n, tf, 2):
            raise ValueError(
                f"prediction xy {tuple(pred.xy.shape)} does not match (B, K, N, Tf, 2) = "
                f"{(b, k, n, tf, 2)}"
            )
        if gt is None:
            gt = label_scene_modes(batch, self.th)
        dev = batch.agent_xy.device
        self._scenes += b
        now = batch.agent_valid[:, :, c]  # (B, N)
        mv = pred.mode_valid  # (B, K)
        has_mode = mv.any(-1)  # (B,)
        log_prob = pred.log_prob.masked_fill(~mv, -math.inf)
        ml = log_prob.argmax(-1)  # (B,)
        tri = torch.ones(n, n, dtype=torch.bool, device=dev).triu(1)

        # ---- displacement errors
        fv = batch.agent_valid[:, :, c + 1 :] & now[:, :, None]  # (B, N, Tf)
        gt_xy = batch.agent_xy[:, :, c + 1 :].double()
        dist = (pred.xy.double() - gt_xy[:, None]).norm(dim=-1)  # (B, K, N, Tf)
        fv_k = fv[:, None].expand_as(dist)
        dist = torch.where(fv_k, dist, torch.zeros_like(dist))
        n_frames = fv.sum(-1)  # (B, N)
        ade = dist.sum(-1) / n_frames.clamp_min(1)[:, None]  # (B, K, N)
        t_idx = torch.arange(tf, device=dev).expand_as(fv)
        last = torch.where(fv, t_idx, torch.full_like(t_idx, -1)).amax(-1).clamp_min(0)
        fde = torch.gather(dist, -1, last[:, None, :, None].expand(b, k, n, 1))[..., 0]
        evaluable = n_frames > 0  # (B, N)
        n_eval = evaluable.sum(-1).clamp_min(1)[:, None]  # (B, 1)
        scene_ade = torch.where(evaluable[:, None], ade, torch.zeros_like(ade)).sum(-1) / n_eval
        scene_fde = torch.where(evaluable[:, None], fde, torch.zeros_like(fde)).sum(-1) / n_eval
        scored = evaluable.any(-1) & has_mode  # (B,)
        for name, err in (("ade", scene_ade), ("fde", scene_fde)):
            self._add(f"ml_{name}", _gather_k(err, ml), scored)
            best = err.masked_fill(~mv, math.inf).amin(-1)
            self._add(f"min_{name}", best, scored)

        # ---- factor accuracy / correctness / coverage
        l_valid = gt.final_valid  # (B, N)
        p_valid = gt.a2a_valid & tri  # (B, N, N)
        marg_l = pred.a2l_marginal.argmax(-1) == gt.final_lane
        marg_a = pred.a2a_marginal.argmax(-1) == gt.a2a
        self._add("a2l_acc", marg_l, l_valid)
        self._add("a2a_acc", marg_a, p_valid)
        l_match = pred.final_lane == gt.final_lane[:, None]  # (B, K, N)
        a_match = pred.a2a == gt.a2a[:, None]  # (B, K, N, N)
        l_ok = l_match | ~l_valid[:, None]
        a_ok = (a_match | ~p_valid[:, None]).flatten(-2)
        mode_all = l_ok.all(-1) & a_ok.all(-1)  # (B, K)
        marg_all = (marg_l | ~l_valid).all(-1) & (marg_a | ~p_valid).flatten(-2).all(-1)
        sm_scene = (l_valid.any(-1) | p_valid.flatten(-2).any(-1)) & has_mode
        self._add("sm_acc", marg_all, sm_scene)
        self._add("sm_ml_correct", _gather_k(mode_all, ml), sm_scene)
        self._add("sm_cover", (mode_all & mv).any(-1), sm_scene)
        l_scored = l_valid & has_mode[:, None]
        p_scored = p_valid & has_mode[:, None, None]
        self._add("a2l_ml_correct", _gather_k(l_match, ml), l_scored)
        self._add("a2l_cover", (l_match & mv[:, :, None]).any(1), l_scored)
        self._add("a2a_ml_correct", _gather_k(a_match, ml), p_scored)
        self._add("a2a_cover", (a_match & mv[:, :, None, None]).any(1), p_scored)

        # ---- consistency of the decoded trajectories with their modes
        rel = relabel(batch, pred.xy, pred.heading, pred.speed, self.th, history=False)
        self._add(
            "a2l_consistency", rel.final_lane == pred.final_lane, rel.final_valid & mv[:, :, None]
        )
        self._add(
            "a2a_consistency", rel.a2a == pred.a2a, rel.a2a_valid & tri & mv[:, :, None, None]
        )

        # ---- the reference implementation's counting (class doc)
        full = now & batch.agent_valid[:, :, c + 1 :].all(-1) & has_mode[:, None]  # (B, N)
        pair_gt = gt.a2a_valid & ~torch.eye(n, dtype=torch.bool, device=dev)  # (B, N, N)
        row_ok = ((rel.a2a == gt.a2a[:, None]) | ~pair_gt[:, None]).all(-1)  # (B, K, N)
        agent_ok = (rel.final_lane == gt.final_lane[:, None]) & row_ok
        self._add("sm_ml_correct_agent", _gather_k(agent_ok, ml), full)
        self._add("sm_cover_agent", (agent_ok & mv[:, :, None]).any(1), full)
        cells = batch.lane_valid.sum(-1)[:, None, None].to(torch.float64) + 1  # (B, 1, 1)
        same = (rel.final_lane == pred.final_lane).to(torch.float64)  # (B, K, N)
        cell_mask = now[:, None] & mv[:, :, None]  # (B, K, N)
        # equal one-hots agree on every cell; different ones on all but two
        cells = cells.expand_as(same)
        self._add_counts("a2l_consistency_cell", cells - 2 * (1 - same), cells, cell_mask)

        # ---- tracking errors of the ML mode, by current speed
        full_now = now & has_mode[:, None]
        rel_ml = _gather_k(rel.final_lane, ml)
        claimed = _gather_k(pred.final_lane, ml)
        self._add("ml_claimed_lane", rel_ml == claimed, _gather_k(rel.final_valid, ml) & full_now)
        err = _gather_k(pred.xy.double(), ml) - gt_xy  # (B, N, Tf, 2)
        h = batch.agent_heading[:, :, c + 1 :].double()
        along = err[..., 0] * torch.cos(h) + err[..., 1] * torch.sin(h)
        cross = (-err[..., 0] * torch.sin(h) + err[..., 1] * torch.cos(h)).abs()
        frames = fv & has_mode[:, None, None]
        self._add("ml_along", along, frames)
        self._add("ml_cross", cross, frames)
        speed = batch.agent_speed[:, :, c].abs()[:, :, None]  # (B, N, 1)
        for lo, hi in SPEED_BINS:
            in_bin = frames & (speed >= lo) & (speed < hi)
            self._add(f"ml_along_{lo:g}_{hi:g}", along, in_bin)
            self._add(f"ml_cross_{lo:g}_{hi:g}", cross, in_bin)

        # ---- collisions
        now_k = now[:, None].expand(b, k, n)
        col = collisions(
            pred.xy,
            pred.heading,
            batch.agent_length[:, None].expand(b, k, n),
            batch.agent_width[:, None].expand(b, k, n),
            now_k,
        )  # (B, K, N)
        self._add("collision_ml", _gather_k(col, ml), now & has_mode[:, None])
        self._add("collision_all", col, now_k & mv[:, :, None])
        hits, pairs = pair_frame_collisions(
            pred.xy,
            pred.heading,
            batch.agent_length[:, None].expand(b, k, n),
            batch.agent_width[:, None].expand(b, k, n),
            now_k,
        )  # (B, K) each
        self._add_counts("collision_ml_pair", _gather_k(hits, ml), _gather_k(pairs, ml), has_mode)
        self._add_counts("collision_all_pair", hits, pairs, mv)

        # ---- diversity and distinct modes
        final = pred.xy[:, :, :, -1].double()  # (B, K, N, 2)
        pair_d = (final[:, :, None] - final[:, None]).norm(dim=-1)  # (B, K, K, N)
        now_kk = now[:, None, None].expand_as(pair_d)
        pair_d = torch.where(now_kk, pair_d, torch.zeros_like(pair_d)).sum(-1)
        pair_d = pair_d / now.sum(-1).clamp_min(1)[:, None, None]  # (B, K, K)
        k_tri = torch.ones(k, k, dtype=torch.bool, device=dev).triu(1)
        mode_pairs = mv[:, :, None] & mv[:, None, :] & k_tri
        n_pairs = mode_pairs.flatten(1).sum(-1)
        div = torch.where(mode_pairs, pair_d, torch.zeros_like(pair_d)).flatten(1).sum(-1)
        div = div / n_pairs.clamp_min(1)
        self._add("diversity", div, torch.ones_like(has_mode))
        fl = torch.where(now[:, None], pred.final_lane, torch.full_like(pred.final_lane, -1))
        pair_now = now[:, :, None] & now[:, None, :] & tri  # (B, N, N)
        fa = torch.where(pair_now[:, None], pred.a2a, torch.full_like(pred.a2a, -1))
        factors = torch.cat([fl, fa.flatten(-2)], -1)  # (B, K, N + N²)
        same = torch.stack(
            [(factors == factors[:, j : j + 1]).all(-1) for j in range(k)], -1
        )  # (B, K, K): [b, i, j] modes i and j agree
        earlier = torch.ones(k, k, dtype=torch.bool, device=dev).tril(-1)  # j < i
        duplicate = (same & earlier & mv[:, None, :]).any(-1)  # (B, K)
        distinct = (mv & ~duplicate).sum(-1)
        self._add("distinct_modes", distinct, torch.ones_like(has_mode))

    def compute(self) -> dict[str, float]:
        """The metrics accumulated so far (keys :data:`METRIC_KEYS`, see the class doc).

        Returns:
            ``{key: value}``; ratios with nothing counted are ``nan``, ``scenes`` is the
            number of scenes accumulated.
        """
        out = {
            key: self._sum[key] / self._count[key] if self._count[key] > 0 else math.nan
            for key in self._RATIOS
        }
        out["scenes"] = float(self._scenes)
        return out
