"""Scene-mode labelling (DESIGN §2): pure, batched, differentiable torch.

A scene mode is the product of

* one **a2l** factor per agent: the lane segment it is on at the end of the horizon
  (index ``m`` in ``[0, M)``), or *null* (index ``M``, see :func:`null_lane`);
* one **a2a** factor per unordered agent pair: the free-end homotopy class
  :class:`Homotopy` ``S / CW / CCW`` of their relative motion over the future.

Homotopy convention: ``theta_ij`` is the accumulated (wrapped) rotation of the bearing
``p_i - p_j`` over the future horizon, positive counterclockwise. It is symmetric
(``theta_ij == theta_ji``, the bearing ``p_j - p_i`` differs by a constant ``pi``).
Two cars side by side, ``i`` in the lane left of ``j`` (same direction): if ``i`` gets
ahead of ``j`` (the left car overtakes: the usual overtake on the left) the bearing
turns clockwise, ``CW``; if ``j`` gets ahead (the right car overtakes / undertakes) it
turns counterclockwise, ``CCW``. Cars that keep their relative order are ``S``.

Pairwise a2l labels (:class:`A2L`) are history features per (agent, frame, lane).
Every label has a margin, positive iff the label holds, differentiable in the
trajectory. Thresholds live in :class:`ModeThresholds`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import torch

from ctt_rl.geometry import PolylineProjection, project_to_polyline, wrap_angle
from ctt_rl.scene import LaneRelation, Scene, SceneBatch

__all__ = [
    "A2L",
    "Homotopy",
    "ModeThresholds",
    "SceneModes",
    "a2l_margins",
    "final_lane_mode",
    "homotopy",
    "label_scene_modes",
    "lane_continuation",
    "lane_ranking_key",
    "null_lane",
    "reachable_lanes",
    "relabel",
]


class A2L(enum.IntEnum):
    """Pairwise agent-to-lane labels (history features), in margin-channel order."""

    NOTON = 0
    ON = 1
    AHEAD = 2
    BEHIND = 3
    LEFTOF = 4
    RIGHTOF = 5
    MISALIGN = 6


class Homotopy(enum.IntEnum):
    """Free-end homotopy class of an agent pair, in margin-channel order."""

    S = 0
    CW = 1
    CCW = 2


@dataclass(frozen=True)
class ModeThresholds:
    """Label thresholds (the CTT reference implementation's values).

    Attributes:
        x_tolerance: how far before the lane start an agent still counts [m].
        x_scale: longitudinal margin normaliser [m].
        y_near: half-width of the ON band [m] where the lane width is not given.
        y_far: lateral reach of LEFTOF / RIGHTOF [m] where the lane width is not given;
            with a width, ``y_far - y_near`` beyond the band's edge.
        y_near_per_width: with the lane widths given, the ON band's half-width is this
            fraction of each lane's width (``0.5``: the lane itself; ``None``: ``y_near``
            for every lane). A fixed 1.8 m band misses cars on wide urban lanes and
            overlaps the neighbours of narrow ones.
        psi_max: largest heading difference that counts as aligned [rad].
        psi_scale: heading margin normaliser [rad].
        homotopy_angle: ``|theta|`` below which a pair is ``S`` [rad].
    """

    x_tolerance: float = 5.0
    x_scale: float = 30.0
    y_near: float = 1.8
    y_far: float = 5.0
    y_near_per_width: float | None = 0.5
    psi_max: float = math.pi / 4
    psi_scale: float = 0.5
    homotopy_angle: float = math.pi / 6


DEFAULT_THRESHOLDS = ModeThresholds()

_INVALID = -1e3  # margin given to labels of padded lanes (never positive)


def null_lane(num_lanes: int) -> int:
    """Index of the *null* lane factor: ``M`` (the a2l factor has ``M + 1`` values)."""
    return num_lanes


def a2l_margins(
    xy: torch.Tensor,
    heading: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_valid: torch.Tensor,
    th: ModeThresholds = DEFAULT_THRESHOLDS,
    proj: PolylineProjection | None = None,
    lane_width: torch.Tensor | None = None,
) -> torch.Tensor:
    """Margins of every pairwise a2l label.

    The agent is expressed in the frame of its projection on the lane: arc length ``s``
    (so the longitudinal offsets to the lane points are ``dx_l = s - s_l``, with
    ``max_l dx_l = s`` and ``min_l dx_l = s - length``), lateral offset ``y`` (positive
    left) and heading difference ``psi``.

    Args:
        xy: ``(..., N, T, 2)`` agent positions [m].
        heading: ``(..., N, T)`` [rad].
        lane_xy: ``(..., M, P, 2)`` lane points [m].
        lane_valid: ``(..., M)`` bool.
        th: thresholds.
        proj: the projection of ``xy`` onto ``lane_xy`` (fields ``(..., N, T, M)``) if
            the caller has it already; computed here otherwise.
        lane_width: ``(..., M)`` [m] lane widths: the ON band scales with them
            (``th.y_near_per_width``); ``None``: the fixed ``th.y_near`` band.

    Returns:
        ``(..., N, T, M, 7)`` margins in :class:`A2L` order; padded lanes get a large
        negative margin for every label except ``NOTON``.
    """
    if proj is None:
        pts = xy[..., :, :, None, :]  # (..., N, T, 1, 2)
        poly = lane_xy[..., None, None, :, :, :]  # (..., 1, 1, M, P, 2)
        proj = project_to_polyline(pts, poly)  # (..., N, T, M)
    psi = wrap_angle(heading[..., None] - proj.heading)
    y = proj.lateral
    xa = (th.x_tolerance + proj.s) / th.x_scale
    xb = (proj.length - proj.s) / th.x_scale
    if lane_width is None or th.y_near_per_width is None:
        y_near, y_far = th.y_near, th.y_far
    else:
        y_near = th.y_near_per_width * lane_width[..., None, None, :].to(y.dtype)
        y_far = y_near + (th.y_far - th.y_near)
    y_ln, y_rn = y_near + y, y_near - y
    y_lf, y_rf = y_far + y, y_far - y
    psi_m = (th.psi_max - psi.abs()) / th.psi_scale

    def mn(*xs: torch.Tensor) -> torch.Tensor:
        return torch.stack(xs, -1).amin(-1)

    on = mn(xa, xb, y_ln, y_rn, psi_m)
    ahead = mn(-xa, y_ln, y_rn, psi_m)
    behind = mn(-xb, y_ln, y_rn, psi_m)
    misalign = mn(y_ln, y_rn, -psi_m)
    leftof = mn(xa, xb, -y_ln, y_lf, psi_m)
    rightof = mn(xa, xb, -y_rn, y_rf, psi_m)
    others = torch.stack([on, ahead, behind, leftof, rightof, misalign], -1)
    valid = lane_valid[..., None, None, :, None]
    others = torch.where(valid, others, torch.full_like(others, _INVALID))
    noton = -others.amax(-1, keepdim=True)
    # channel order = A2L: NOTON, ON, AHEAD, BEHIND, LEFTOF, RIGHTOF, MISALIGN
    return torch.cat([noton, others], -1)


def final_lane_mode(on_margin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unitary a2l factor from the ON margins at the final frame.

    The margin of lane ``m`` is ``on_m - max(0, max_{m' != m} on_m')`` (ON, and more ON
    than any other lane); the null margin is ``-max_m on_m``.

    Args:
        on_margin: ``(..., N, M)`` ON margins at each agent's final frame.

    Returns:
        ``(labels, margins)``: ``(..., N)`` int64 in ``[0, M]`` (``M`` = null) and
        ``(..., N, M + 1)`` margins (the label is their argmax).
    """
    m = on_margin.shape[-1]
    if m == 0:
        margins = on_margin.new_ones(on_margin.shape[:-1] + (1,))
        return margins.argmax(-1), margins
    pos = on_margin.clamp_min(0)
    if m == 1:
        second = torch.zeros_like(on_margin)
    else:
        top2 = pos.topk(2, dim=-1).values  # (..., N, 2)
        is_top = pos >= top2[..., :1]
        # largest positive ON margin among the *other* lanes
        second = torch.where(is_top, top2[..., 1:2], top2[..., :1])
    lane_m = on_margin - second
    null_m = -on_margin.amax(-1, keepdim=True)
    margins = torch.cat([lane_m, null_m], -1)
    return margins.argmax(-1), margins


def homotopy(
    xy: torch.Tensor,
    valid: torch.Tensor,
    th: ModeThresholds = DEFAULT_THRESHOLDS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Free-end homotopy of every agent pair over a horizon.

    ``theta_ij = sum_t wrap(bearing_ij(t+1) - bearing_ij(t))`` with
    ``bearing_ij = atan2(p_i - p_j)``, counting only steps where both agents are valid at
    ``t`` and ``t + 1``.

    Args:
        xy: ``(..., N, T, 2)`` positions over the horizon [m] (start frame first).
        valid: ``(..., N, T)`` bool.
        th: thresholds.

    Returns:
        ``(labels, margins, theta, pair_valid)``: ``(..., N, N)`` int64 :class:`Homotopy`;
        ``(..., N, N, 3)`` margins ``[a - |theta|, -theta - a, theta - a]``;
        ``(..., N, N)`` theta [rad]; ``(..., N, N)`` bool, at least one counted step and
        ``i != j``. Invalid pairs and the diagonal are ``S`` with ``theta = 0``.
    """
    d = xy[..., :, None, :, :] - xy[..., None, :, :, :]  # (..., N, N, T, 2)
    n = xy.shape[-3]
    eye = torch.eye(n, dtype=torch.bool, device=xy.device)
    both = valid[..., :, None, :] & valid[..., None, :, :]  # (..., N, N, T)
    both = both & ~eye[..., None]
    # Avoid atan2(0, 0) gradients on the diagonal / padding.
    safe = torch.where(both[..., None], d, torch.ones_like(d))
    bearing = torch.atan2(safe[..., 1], safe[..., 0])
    step = both[..., 1:] & both[..., :-1]
    inc = wrap_angle(bearing[..., 1:] - bearing[..., :-1])
    theta = torch.where(step, inc, torch.zeros_like(inc)).sum(-1)
    a = th.homotopy_angle
    margins = torch.stack([a - theta.abs(), -theta - a, theta - a], -1)
    labels = margins.argmax(-1)
    pair_valid = step.any(-1)
    labels = torch.where(pair_valid, labels, torch.zeros_like(labels))
    return labels, margins, theta, pair_valid


def lane_continuation(lane_relation: torch.Tensor, steps: int | None = None) -> torch.Tensor:
    """Which segments are reachable from each segment by following ``NEXT`` links.

    Args:
        lane_relation: ``(..., M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        steps: hops to follow (default ``M``, i.e. the transitive closure).

    Returns:
        ``(..., M, M)`` bool, ``[i, j]`` is true iff ``j`` is ``i`` or one of its
        continuations: an agent moving from ``i`` to ``j`` did not change lanes.
    """
    m = lane_relation.shape[-1]
    nxt = (lane_relation == LaneRelation.NEXT).to(torch.float32)
    reach = torch.eye(m, dtype=torch.float32, device=lane_relation.device).expand_as(nxt)
    for _ in range(m if steps is None else steps):
        new = ((reach + reach @ nxt) > 0).to(torch.float32)
        if torch.equal(new, reach):
            break
        reach = new
    return reach > 0


def reachable_lanes(start: torch.Tensor, lane_relation: torch.Tensor, hops: int) -> torch.Tensor:
    """Segments reachable from a set of segments within ``hops`` ``NEXT`` links.

    Args:
        start: ``(..., M)`` bool, the segments to start from.
        lane_relation: ``(..., M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        hops: links to follow (``0``: ``start`` itself).

    Returns:
        ``(..., M)`` bool: ``start`` and every continuation up to ``hops`` links on.
    """
    nxt = (lane_relation == LaneRelation.NEXT).to(torch.float32)
    reach = start.to(torch.float32)
    for _ in range(hops):
        reach = ((reach + (reach[..., None, :] @ nxt)[..., 0, :]) > 0).to(torch.float32)
    return reach > 0


REACH_HOPS = 3
"""``NEXT`` links followed from the lanes agents are on when scene lanes are chosen
(:func:`lane_ranking_key`): 3 segments of up to 50 m cover a 4 s horizon at 30 m/s."""

REACH_RADIUS = 2.0
"""An agent whose centre is within this distance of a segment is on it [m]."""

REACH_RANK = 4.0
"""Reachable segments rank as if this close to an anchor [m]: as near as the next lane."""


def lane_ranking_key(
    anchor_dist: torch.Tensor, current_dist: torch.Tensor, lane_relation: torch.Tensor
) -> torch.Tensor:
    """Sort key of the lane segments a scene keeps, smallest first.

    A segment's key is its distance to the nearest anchor (the agents' positions now and
    extrapolated at constant velocity), except that segments reachable within
    :data:`REACH_HOPS` ``NEXT`` links from one an agent is on now count at most
    :data:`REACH_RANK` away: the lanes of a turn are kept although a straight
    extrapolation passes far from them. Only the map and the current state are used.

    Args:
        anchor_dist: ``(..., M)`` [m] distance of each segment to the nearest anchor.
        current_dist: ``(..., M)`` [m] distance to the nearest agent's current position.
        lane_relation: ``(..., M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.

    Returns:
        ``(..., M)`` key [m] (``anchor_dist``'s dtype).
    """
    reach = reachable_lanes(current_dist <= REACH_RADIUS, lane_relation, REACH_HOPS)
    return torch.where(reach, anchor_dist.clamp_max(REACH_RANK), anchor_dist)


@dataclass(frozen=True)
class SceneModes:
    """Ground-truth scene-mode labels of a scene or batch (leading ``...`` = ``()`` or ``B``).

    Attributes:
        a2l_hist: ``(..., N, Th, M)`` int64 :class:`A2L` per history frame.
        a2l_hist_margins: ``(..., N, Th, M, 7)`` margins.
        current_lane: ``(..., N)`` int64 unitary lane at the current frame, ``M`` = null.
        final_lane: ``(..., N)`` int64 unitary lane at each agent's last valid future
            frame, ``M`` = null.
        final_lane_margins: ``(..., N, M + 1)`` margins of the final-lane factor.
        final_valid: ``(..., N)`` bool, the agent has a valid current and future frame.
        a2a: ``(..., N, N)`` int64 :class:`Homotopy`, symmetric, diagonal ``S``.
        a2a_margins: ``(..., N, N, 3)``.
        a2a_theta: ``(..., N, N)`` [rad].
        a2a_valid: ``(..., N, N)`` bool.
    """

    a2l_hist: torch.Tensor
    a2l_hist_margins: torch.Tensor
    current_lane: torch.Tensor
    final_lane: torch.Tensor
    final_lane_margins: torch.Tensor
    final_valid: torch.Tensor
    a2a: torch.Tensor
    a2a_margins: torch.Tensor
    a2a_theta: torch.Tensor
    a2a_valid: torch.Tensor


def _last_valid(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the last true entry along the last dim, and whether there is one."""
    t = valid.shape[-1]
    if t == 0:  # no frames (a scene without future): none is valid
        z = torch.zeros(valid.shape[:-1], dtype=torch.int64, device=valid.device)
        return z, z.bool()
    idx = torch.arange(t, device=valid.device).expand_as(valid)
    last = torch.where(valid, idx, torch.full_like(idx, -1)).amax(-1)
    return last.clamp_min(0), last >= 0


def label_scene_modes(scene: Scene, th: ModeThresholds = DEFAULT_THRESHOLDS) -> SceneModes:
    """Label the ground-truth scene mode of a scene (or batch).

    The final-lane factor is taken at each agent's last valid future frame (agents that
    leave the view early are labelled where they were last seen).

    Args:
        scene: a :class:`~ctt_rl.scene.Scene` or :class:`~ctt_rl.scene.SceneBatch`.
        th: thresholds.

    Returns:
        :class:`SceneModes`.
    """
    c = scene.current
    lane_xy, lane_valid = scene.lane_xy, scene.lane_valid
    width = scene.lane_width
    hist = a2l_margins(
        scene.agent_xy[..., : c + 1, :],
        scene.agent_heading[..., : c + 1],
        lane_xy,
        lane_valid,
        th,
        lane_width=width,
    )
    hist_valid = scene.agent_valid[..., : c + 1]
    hist = torch.where(hist_valid[..., None, None], hist, torch.zeros_like(hist))
    a2l_hist = hist.argmax(-1)
    a2l_hist = torch.where(hist_valid[..., None], a2l_hist, torch.full_like(a2l_hist, A2L.NOTON))
    current_lane, _ = final_lane_mode(hist[..., -1, :, A2L.ON])

    fut_valid = scene.agent_valid[..., c + 1 :]
    last, has_fut = _last_valid(fut_valid)
    last = (last + c + 1).clamp_max(scene.agent_xy.shape[-2] - 1)  # no future: any frame
    gather_t = last[..., None, None].expand(*last.shape, 1, 2)
    xy_f = torch.gather(scene.agent_xy, -2, gather_t)  # (..., N, 1, 2)
    h_f = torch.gather(scene.agent_heading, -1, last[..., None])  # (..., N, 1)
    fin = a2l_margins(xy_f, h_f, lane_xy, lane_valid, th, lane_width=width)[..., 0, :, A2L.ON]
    final_lane, final_margins = final_lane_mode(fin)
    final_valid = has_fut & scene.agent_valid[..., c]
    m = scene.num_lanes
    final_lane = torch.where(final_valid, final_lane, torch.full_like(final_lane, m))
    current_lane = torch.where(
        scene.agent_valid[..., c], current_lane, torch.full_like(current_lane, m)
    )

    labels, margins, theta, pair_valid = homotopy(
        scene.agent_xy[..., c:, :], scene.agent_valid[..., c:], th
    )
    return SceneModes(
        a2l_hist=a2l_hist,
        a2l_hist_margins=hist,
        current_lane=current_lane,
        final_lane=final_lane,
        final_lane_margins=final_margins,
        final_valid=final_valid,
        a2a=labels,
        a2a_margins=margins,
        a2a_theta=theta,
        a2a_valid=pair_valid,
    )


def relabel(
    batch: SceneBatch,
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    th: ModeThresholds = DEFAULT_THRESHOLDS,
    history: bool = True,
) -> SceneModes:
    """Scene-mode labels of predicted futures.

    Every agent valid at the current frame gets the predicted future (valid at every
    future frame); agents not valid now get no future (positions zeroed, invalid), so
    their ``final_valid`` is false and their pairs are invalid. The history is the
    scene's. With ``K`` modes, ``K`` is folded into the batch (each scene repeated ``K``
    times) and unfolded again in the result.

    Args:
        batch: the scenes, ``B`` of them with ``Tf = batch.num_fut >= 1``.
        xy: ``(B, N, Tf, 2)`` or ``(B, K, N, Tf, 2)`` predicted positions [m].
        heading: ``(B, [K,] N, Tf)`` [rad].
        speed: ``(B, [K,] N, Tf)`` [m/s].
        th: label thresholds.
        history: label every history frame (``a2l_hist*`` of ``Th`` frames, as
            :func:`~ctt_rl.modes.label_scene_modes`); ``False`` keeps only the current
            frame as history (``a2l_hist*`` then have one frame; the final-lane, current
            lane and a2a labels are the same), which is cheaper.

    Returns:
        :class:`~ctt_rl.modes.SceneModes` with leading ``(B,)`` or ``(B, K)``;
        differentiable in the predicted trajectories through the margins.

    Raises:
        ValueError: if the trajectories do not match the batch's ``B``, ``N``, ``Tf``.
    """
    b, n, c, tf = batch.batch_size, batch.num_agents, batch.current, batch.num_fut
    folded = xy.dim() == 5
    k = xy.shape[1] if folded else 1
    want = (b, k, n, tf, 2) if folded else (b, n, tf, 2)
    if tuple(xy.shape) != want:
        raise ValueError(f"xy has shape {tuple(xy.shape)}, expected {want}")
    if heading.shape != xy.shape[:-1] or speed.shape != xy.shape[:-1]:
        raise ValueError("heading and speed must have the shape of xy without its last dim")
    if folded:
        xy, heading, speed = (x.flatten(0, 1) for x in (xy, heading, speed))
        scenes = batch.map_tensors(lambda t: t.repeat_interleave(k, 0))
    else:
        scenes = batch
    start = 0 if history else c
    now = scenes.agent_valid[:, :, c]  # (BK, N)
    fut_valid = now[:, :, None].expand(-1, -1, tf)
    xy, heading, speed = (x.to(torch.float32) for x in (xy, heading, speed))
    xy = torch.where(fut_valid[..., None], xy, torch.zeros_like(xy))
    heading = torch.where(fut_valid, heading, torch.zeros_like(heading))
    speed = torch.where(fut_valid, speed, torch.zeros_like(speed))
    hist = slice(start, c + 1)
    scenes = scenes.replace(
        agent_xy=torch.cat([scenes.agent_xy[:, :, hist], xy], 2),
        agent_heading=torch.cat([scenes.agent_heading[:, :, hist], heading], 2),
        agent_speed=torch.cat([scenes.agent_speed[:, :, hist], speed], 2),
        agent_valid=torch.cat([scenes.agent_valid[:, :, hist], fut_valid], 2),
        num_hist=c + 1 - start,
    )
    modes = label_scene_modes(scenes, th)
    if not folded:
        return modes
    return SceneModes(
        **{
            f.name: getattr(modes, f.name).unflatten(0, (b, k))
            for f in dataclasses.fields(SceneModes)
        }
    )
