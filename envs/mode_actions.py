"""``mode`` actions: the options, prior and mask of a decision and their CTT conditions.

A mode action of a controlled agent is one of its ``lane_options`` most likely final
lanes (ranked by the CTT's marginal) × its homotopy ``S / CW / CCW`` with its most
relevant agent (the nearest other car within ``relevant_radius``): action
``a = lane_slot * 3 + homotopy_slot``. :func:`prepare_mode_decision` encodes the scenes
once per decision and returns the :class:`ModeDecision`; :func:`choose_modes` turns the
agents' actions into the CTT condition the decision's joint decode is clamped to.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ctt_rl.envs.config import HOMOTOPY_OPTIONS, EnvConfig, InvalidActionError
from ctt_rl.envs.realisability import RealisabilityHead, action_features
from ctt_rl.envs.state import SimState
from ctt_rl.model.types import Prediction
from ctt_rl.modes import relabel
from ctt_rl.scene import SceneBatch

__all__ = [
    "ActionDecodes",
    "ModeChoice",
    "ModeDecision",
    "carried_out",
    "choose_modes",
    "conditions",
    "decode_actions",
    "decode_every_action",
    "decode_rows",
    "merge_decisions",
    "plan_consistency",
    "prepare_mode_decision",
    "relevant_agent",
    "sample_mode",
]


@dataclass(frozen=True)
class ModeDecision:
    """One ``mode`` decision of every scene (``A = num_mode_actions`` actions).

    Attributes:
        batch: the CTT input the decision was encoded from (``N'`` agents: ``N``, fewer
            with ``crop_agents``).
        enc: its encoding (``model.encode(batch)``).
        lane_idx: ``(B, k, lane_options)`` int64 lane of each lane option (index into
            ``batch``'s lanes).
        relevant: ``(B, k)`` int64 each agent's most relevant agent, -1 none.
        prior: ``(B, k, A)`` the CTT's probability of each action (final-lane × homotopy
            marginals), renormalised over the feasible ones.
        mask: ``(B, k, A)`` bool, the feasible actions (``EnvConfig.mode_mask``).
        scene_lanes: ``(B, L')`` window index of each of ``batch``'s lanes.
        plans: with ``k = 1`` and ``mode_mask="decoded"``: the executed decode of every
            action, ``(xy (B, A, N', Tf, 2), heading, speed (B, A, N', Tf))`` (NaN for
            actions not decoded); with ``mode_mask="learned"`` and ``verify_top > 0`` the
            same for the actions verified (NaN elsewhere); ``None`` otherwise.
    """

    batch: SceneBatch
    enc: Any
    lane_idx: torch.Tensor
    relevant: torch.Tensor
    prior: torch.Tensor
    mask: torch.Tensor
    scene_lanes: torch.Tensor
    plans: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def __post_init__(self) -> None:
        if self.prior.shape != self.mask.shape or self.mask.dtype != torch.bool:
            raise ValueError("ModeDecision.prior and mask must be (B, k, A), mask bool")
        if self.relevant.shape != self.mask.shape[:2]:
            raise ValueError("ModeDecision.relevant must be (B, k)")


def merge_decisions(
    old: ModeDecision, sub: ModeDecision, index: torch.Tensor
) -> ModeDecision | None:
    """``old`` with the scenes ``index`` ``(S,)`` replaced by ``sub``'s ``S`` scenes.

    Returns:
        The merged decision, or ``None`` where the two do not have the same shapes
        beyond the batch (e.g. cropped CTT inputs of other widths), or only one of them
        holds ``plans``.
    """

    def put(mine: torch.Tensor, theirs: torch.Tensor) -> torch.Tensor:
        out = mine.clone()
        out[index] = theirs
        return out

    old_t, sub_t = old.batch.tensors(), sub.batch.tensors()
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = [(old_t[k], sub_t[k]) for k in old_t]
    fields = [f.name for f in dataclasses.fields(old.enc)]
    pairs += [(getattr(old.enc, f), getattr(sub.enc, f)) for f in fields]
    names = ("lane_idx", "relevant", "prior", "mask", "scene_lanes")
    pairs += [(getattr(old, f), getattr(sub, f)) for f in names]
    if (old.plans is None) != (sub.plans is None):
        return None
    if old.plans is not None and sub.plans is not None:
        pairs += list(zip(old.plans, sub.plans, strict=True))
    if any(a.shape[1:] != b.shape[1:] or a.dtype != b.dtype for a, b in pairs):
        return None
    batch = dataclasses.replace(old.batch, **{k: put(old_t[k], sub_t[k]) for k in old_t})
    enc = dataclasses.replace(
        old.enc, **{f: put(getattr(old.enc, f), getattr(sub.enc, f)) for f in fields}
    )
    plans = None
    if old.plans is not None and sub.plans is not None:
        xy, hd, sp = (put(a, b) for a, b in zip(old.plans, sub.plans, strict=True))
        plans = (xy, hd, sp)
    return ModeDecision(
        batch,
        enc,
        *(put(getattr(old, f), getattr(sub, f)) for f in names),
        plans=plans,
    )


@dataclass(frozen=True)
class ModeChoice:
    """The mode actions taken at a decision and their CTT condition.

    Attributes:
        actions: ``(B, k)`` int64 the executed actions (masked ones replaced with
            ``infeasible="replace"``).
        replaced: ``(B, k)`` bool, the action was replaced.
        lane_slot: ``(B, k)`` int64 lane option.
        h_slot: ``(B, k)`` int64 homotopy option.
        final: ``(B, N')`` int64 clamped final lanes (-1 free).
        a2a: ``(B, N', N')`` int64 clamped homotopies (-1 free).
    """

    actions: torch.Tensor
    replaced: torch.Tensor
    lane_slot: torch.Tensor
    h_slot: torch.Tensor
    final: torch.Tensor
    a2a: torch.Tensor

    @property
    def condition(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(final, a2a)``, the CTT's ``condition`` argument."""
        return self.final, self.a2a


def relevant_agent(st: SimState, k: int, radius: float) -> torch.Tensor:
    """``(B, k)`` index of each controlled agent's nearest other valid agent, -1 none.

    Only agents within ``radius`` [m] count.
    """
    d = (st.xy[:, :k, None] - st.xy[:, None]).norm(dim=-1)  # (B, k, N)
    ok = st.valid[:, None] & st.valid[:, :k, None]
    ok = ok & ~torch.eye(k, st.num_agents, dtype=torch.bool)[None]
    d = torch.where(ok & (d <= radius), d, math.inf)
    best, j = d.min(-1)
    return torch.where(torch.isfinite(best), j, -1)


def sample_mode(
    log_prob: torch.Tensor, temperature: float, generator: torch.Generator
) -> torch.Tensor:
    """``(B,)`` mode index drawn from ``softmax(log_prob / T)`` (``T = 0``: argmax)."""
    if temperature == 0:
        return log_prob.argmax(-1)
    logits = (log_prob / temperature).nan_to_num(-1e9, neginf=-1e9)
    return torch.multinomial(logits.softmax(-1), 1, generator=generator)[:, 0]


@torch.no_grad()
def prepare_mode_decision(
    model: Any,
    batch: SceneBatch,
    scene_lanes: torch.Tensor,
    st: SimState,
    cfg: EnvConfig,
    generator: torch.Generator,
    head: RealisabilityHead | None = None,
) -> ModeDecision:
    """Encode the scenes and build the mode options, prior and mask.

    Args:
        model: the CTT.
        batch: its input (:func:`~ctt_rl.envs.scene_input.scene_batch`).
        scene_lanes: ``(B, L')`` window index of ``batch``'s lanes.
        st: the simulator state.
        cfg: the settings (``num_controlled``, ``lane_options``, ``relevant_radius``,
            ``mode_mask``, ``num_modes``, ``mode_temperature``).
        generator: draws the executed decodes (``mode_mask="decoded"``).
        head: the realisability head (``mode_mask="learned"``).
    """
    enc = model.encode(batch)
    a2l = enc.a2l_logits.softmax(-1)  # (B, N, L + 1)
    a2a = enc.a2a_logits.softmax(-1)  # (B, N, N, 3)
    k, lo = cfg.num_controlled, cfg.lane_options
    lanes = a2l[:, :k, :-1]  # (B, k, L)
    top = min(lo, lanes.shape[-1])
    p_lane, lane_idx = lanes.topk(top, -1) if top > 0 else (lanes[..., :0], lanes[..., :0])
    lane_idx = lane_idx.long()
    if top < lo:
        pad = lo - top
        p_lane = torch.cat([p_lane, torch.zeros(*p_lane.shape[:-1], pad)], -1)
        lane_idx = torch.cat(
            [lane_idx, torch.zeros(*lane_idx.shape[:-1], pad, dtype=torch.int64)], -1
        )
    lane_ok = (p_lane >= 1e-3) & batch.lane_valid.gather(1, lane_idx.flatten(1)).view_as(lane_idx)
    lane_ok[..., 0] |= top > 0  # the most likely lane is always offered
    rel = relevant_agent(st, k, cfg.relevant_radius)
    b = st.batch_size
    rows = torch.arange(b)[:, None]
    p_h = a2a[rows, torch.arange(k)[None], rel.clamp_min(0)]  # (B, k, 3)
    has_rel = rel >= 0
    h_ok = torch.ones(b, k, 3, dtype=torch.bool)
    h_ok[..., 1:] = has_rel[..., None]
    p_h = torch.where(has_rel[..., None], p_h, torch.tensor([1.0, 0.0, 0.0]))
    prior = p_lane[..., :, None] * p_h[..., None, :]  # (B, k, lo, 3)
    mask = lane_ok[..., :, None] & h_ok[..., None, :]
    mask = mask.flatten(-2)
    plans = None
    if cfg.mode_mask == "decoded":
        realised, plans = decode_every_action(
            model, batch, enc, mask, lane_idx, rel, cfg, generator
        )
        keep = mask & realised
        # never leave an agent without an action: fall back to the prior's feasible set
        mask = torch.where(keep.any(-1, keepdim=True), keep, mask)
    elif cfg.mode_mask == "learned":
        if head is None:
            raise ValueError("mode_mask='learned' needs the realisability head")
        logit = head(action_features(batch, enc, lane_idx, rel)).masked_fill(~mask, -math.inf)
        keep = mask & (logit >= head.logit_threshold)
        unsure = ~keep.any(-1)  # (B, k): the head keeps none of the agent's actions
        if k == 1 and cfg.verify_top > 0:
            # decode the head's best few once (a drawn mode each) where it is unsure, and
            # keep those realised: one decode each buys as much as K (issue 21 note)
            top = logit.topk(min(cfg.verify_top, logit.shape[-1]), -1).indices
            todo = torch.zeros_like(mask).scatter_(-1, top, True) & mask & unsure[..., None]
            realised, plans = decode_rows(
                model, batch, enc, todo, lane_idx, rel, cfg, generator, one=True
            )
            keep = keep | (realised & todo)
        # never leave an agent without an action: the one most likely carried out
        best = F.one_hot(logit.argmax(-1), mask.shape[-1]).bool()
        mask = torch.where(keep.any(-1, keepdim=True), keep, best & mask)
    prior = torch.where(mask, prior.flatten(-2), 0.0)
    prior = prior / prior.sum(-1, keepdim=True).clamp_min(1e-12)
    return ModeDecision(batch, enc, lane_idx, rel, prior, mask, scene_lanes, plans)


def conditions(
    lane_idx: torch.Tensor,
    relevant: torch.Tensor,
    num_agents: int,
    lane_slot: torch.Tensor,
    h_slot: torch.Tensor,
    clamp: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """CTT conditions of mode actions.

    Args:
        lane_idx: ``(B, k, lane_options)`` the decision's lane options.
        relevant: ``(B, k)`` the decision's relevant agents (-1 none).
        num_agents: ``N'``, agents of the decision's CTT input.
        lane_slot: ``(R, k)`` lane option per controlled agent.
        h_slot: ``(R, k)`` homotopy option.
        clamp: ``(R, k)`` bool, clamp this agent's factors (others stay free).

    Returns:
        ``(final (R, N'), a2a (R, N', N'), homotopy (R, k))`` for scenes ``R`` that
        repeat the decision's ``B`` scenes (``R`` a multiple of ``B``, scene-major).
    """
    r, k = lane_slot.shape
    rep = r // lane_idx.shape[0]
    lane_idx = lane_idx.repeat_interleave(rep, 0)
    rel = relevant.repeat_interleave(rep, 0)
    n = num_agents
    final = torch.full((r, n), -1, dtype=torch.int64)
    chosen = lane_idx.gather(-1, lane_slot[..., None])[..., 0]
    final[:, :k] = torch.where(clamp, chosen, -1)
    a2a = torch.full((r, n, n), -1, dtype=torch.int64)
    hom = torch.tensor([int(h) for h in HOMOTOPY_OPTIONS])[h_slot]
    for c in range(k - 1, -1, -1):  # lower index wins a shared pair
        bi = torch.nonzero((rel[:, c] >= 0) & clamp[:, c]).flatten()
        j = rel[bi, c]
        a2a[bi, c, j] = hom[bi, c]
        a2a[bi, j, c] = hom[bi, c]
    return final, a2a, hom


@dataclass(frozen=True)
class ActionDecodes:
    """The ``K`` conditioned decodes of a set of (scene, agent, action) rows.

    Row ``r`` of the ``B × k × A`` (scene-major) rows of a decision is decoded when
    ``sel`` holds it; the tensors below have one row per decoded row, ``S``.

    Attributes:
        sel: ``(S,)`` int64 flat row index ``(scene * k + agent) * A + action``.
        pred: the CTT's prediction of those rows (``K`` modes each).
        ok: ``(S, K)`` bool, the decode carries the row's clamped factors (final lane
            and homotopy with the relevant agent) and the mode exists.
    """

    sel: torch.Tensor
    pred: Any
    ok: torch.Tensor


def decode_actions(
    model: Any,
    batch: SceneBatch,
    enc: Any,
    todo: torch.Tensor,
    lane_idx: torch.Tensor,
    relevant: torch.Tensor,
    num_modes: int,
    draw: tuple[float, torch.Generator] | None = None,
) -> ActionDecodes:
    """Decode the (scene, agent, action) rows ``todo`` ``(B, k, A)``, one agent clamped each.

    Each row clamps one controlled agent's action (its final lane and its homotopy with
    its relevant agent) and leaves every other factor free; the rows go through one
    batched ``predict`` of ``num_modes`` modes, and every decode is relabelled to tell
    whether it carries the clamped factors. With ``draw = (temperature, generator)`` one
    of the ``num_modes`` proposed modes is drawn per row (:func:`sample_mode`) and only
    it is decoded: the decodes are then ``(S, 1, ...)``.
    """
    b, k, na = todo.shape
    rep = k * na
    a = torch.arange(na)
    lane_slot = (a // len(HOMOTOPY_OPTIONS))[None, None, :, None].expand(b, k, na, k)
    h_slot = (a % len(HOMOTOPY_OPTIONS))[None, None, :, None].expand(b, k, na, k)
    clamp = torch.eye(k, dtype=torch.bool)[None, :, None, :].expand(b, k, na, k)
    flat = (x.reshape(b * rep, k) for x in (lane_slot, h_slot, clamp))
    final, a2a, hom = conditions(lane_idx, relevant, batch.num_agents, *flat)
    sel = torch.nonzero(todo.flatten()).flatten()  # rows decoded, scene-major
    scene = sel // rep
    rb = batch.map_tensors(lambda t: t[scene])
    renc = dataclasses.replace(
        enc, **{f.name: getattr(enc, f.name)[scene] for f in dataclasses.fields(enc)}
    )
    final, a2a, hom = final[sel], a2a[sel], hom[sel]
    if draw is None:
        pred = model.predict(rb, num_modes=num_modes, condition=(final, a2a), encoded=renc)
    else:
        prop = model.propose(rb, num_modes=num_modes, condition=(final, a2a), encoded=renc)
        pick = sample_mode(prop.log_prob, draw[0], draw[1])[:, None]  # (S, 1)
        lanes, homotopies = prop.pick(pick)
        out = model.decode(rb, renc, lanes, homotopies)
        pred = Prediction(
            lanes,
            homotopies,
            prop.log_prob.gather(1, pick),
            prop.mode_valid.gather(1, pick),
            out["xy"],
            out["heading"],
            out["speed"],
            renc.a2l_logits.softmax(-1),
            renc.a2a_logits.softmax(-1),
        )
    # label all K decodes of every row
    modes = relabel(rb, pred.xy, pred.heading, pred.speed, history=False)  # (S, K, ...)
    rows = torch.arange(sel.numel())
    who = torch.arange(k).repeat_interleave(na).repeat(b)[sel]  # agent clamped per row
    rel = relevant[scene].gather(1, who[:, None])[:, 0]
    kk = pred.log_prob.shape[1]
    lane_ok = modes.final_lane[rows, :, who] == final[rows, who][:, None]  # (S, K)
    got = modes.a2a[rows[:, None], torch.arange(kk)[None], who[:, None], rel.clamp_min(0)[:, None]]
    h_ok = (rel[:, None] < 0) | (got == hom[rows, who][:, None])
    return ActionDecodes(sel, pred, lane_ok & h_ok & pred.mode_valid)


def decode_every_action(
    model: Any,
    batch: SceneBatch,
    enc: Any,
    mask: torch.Tensor,
    lane_idx: torch.Tensor,
    relevant: torch.Tensor,
    cfg: EnvConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
    """Decode every feasible (agent, action) alone; ``(B, k, A)`` bool, it is realised.

    Only the actions the prior ``mask`` allows are decoded (a scene with none decodes
    all of its actions; :func:`decode_rows`); masked ones come back unrealised.

    Returns:
        ``(realised (B, k, A), plans)``: with ``k = 1`` the drawn decodes
        (:attr:`ModeDecision.plans`), else ``None``.
    """
    todo = mask | ~mask.flatten(1).any(-1)[:, None, None]
    return decode_rows(model, batch, enc, todo, lane_idx, relevant, cfg, generator)


def decode_rows(
    model: Any,
    batch: SceneBatch,
    enc: Any,
    todo: torch.Tensor,
    lane_idx: torch.Tensor,
    relevant: torch.Tensor,
    cfg: EnvConfig,
    generator: torch.Generator,
    one: bool = False,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
    """Decode the (agent, action) rows ``todo`` ``(B, k, A)``; which are realised.

    Each row is decoded ``num_modes`` times (:func:`decode_actions`), or with ``one``
    in one mode drawn among the ``num_modes`` proposed. The executed decode of each row
    is drawn among its decodes that carry its factors (among all of them where none
    does), with one draw per (agent, action) whether decoded or not, so without ``one``
    the generator advances the same way whatever ``todo`` (with it, each decoded row
    takes one more draw).

    Returns:
        ``(realised (B, k, A), plans)``: with ``k = 1`` the drawn decodes
        (:attr:`ModeDecision.plans`, NaN in the rows not decoded), else ``None``.
    """
    b, k, na = todo.shape
    rep = k * na
    realised = torch.zeros(b * rep, dtype=torch.bool)
    if not bool(todo.any()):  # nothing to decode: draw as a decode would, plans all NaN
        sample_mode(
            torch.zeros(b * rep, 1 if one else cfg.num_modes), cfg.mode_temperature, generator
        )
        if k != 1:
            return realised.view(b, k, na), None
        n, tf = batch.num_agents, model.num_fut
        xy = torch.full((b, na, n, tf, 2), math.nan)
        return realised.view(b, k, na), (xy, xy[..., 0].clone(), xy[..., 0].clone())
    draw = (cfg.mode_temperature, generator) if one else None
    out = decode_actions(model, batch, enc, todo, lane_idx, relevant, cfg.num_modes, draw)
    sel, pred, ok = out.sel, out.pred, out.ok
    rows = torch.arange(sel.numel())
    kk = pred.log_prob.shape[1]
    realised[sel] = ok.any(-1)
    logp = torch.zeros(b * rep, kk)  # rows not decoded draw from a uniform (unused)
    logp[sel] = torch.where(
        realised[sel, None], pred.log_prob.masked_fill(~ok, -math.inf), pred.log_prob
    )
    choice = sample_mode(logp, cfg.mode_temperature, generator)[sel]
    plans = None
    if k == 1:
        out_plans = []
        for x in (pred.xy, pred.heading, pred.speed):
            full = x.new_full((b * rep, *x.shape[2:]), math.nan)
            full[sel] = x[rows, choice]
            out_plans.append(full.view(b, na, *x.shape[2:]))
        plans = (out_plans[0], out_plans[1], out_plans[2])
    return realised.view(b, k, na), plans


def choose_modes(
    dec: ModeDecision, actions: np.ndarray, done: torch.Tensor, infeasible: str
) -> ModeChoice:
    """The CTT condition of the agents' mode ``actions`` (``(B, k)``, in the space).

    Finished agents (``done`` ``(B, k)``) are driven like traffic, and agents absent at
    the current frame have nothing to drive: their factors stay free.

    Raises:
        InvalidActionError: a masked action, unless ``infeasible="replace"`` replaces it
            with the feasible action of the highest prior.
    """
    b, k = dec.relevant.shape
    a = torch.as_tensor(actions, dtype=torch.int64).reshape(b, k)
    ok = dec.mask.gather(-1, a[..., None])[..., 0]
    replaced = torch.zeros(b, k, dtype=torch.bool)
    if not bool(ok.all()) and infeasible == "replace":
        best = torch.where(dec.mask, dec.prior, -1.0).argmax(-1)
        replaced = ~ok
        a = torch.where(ok, a, best)
        ok = torch.ones_like(ok)
    if not bool(ok.all()):
        bad = torch.nonzero(~ok).tolist()
        raise InvalidActionError(
            f"masked (infeasible) mode action(s) at (scene, agent) {bad}: "
            f"{[int(a[i, j]) for i, j in bad]}; use action_masks() to choose among "
            "feasible modes"
        )
    lane_slot, h_slot = a // len(HOMOTOPY_OPTIONS), a % len(HOMOTOPY_OPTIONS)
    # a controlled car absent at the current frame (not yet entered, or gone) has no
    # factors to clamp
    present = dec.enc.valid_now[:, :k]
    final, a2a, _ = conditions(
        dec.lane_idx, dec.relevant, dec.batch.num_agents, lane_slot, h_slot, ~done & present
    )
    return ModeChoice(a, replaced, lane_slot, h_slot, final, a2a)


def carried_out(
    batch: SceneBatch,
    relevant: torch.Tensor,
    condition: tuple[torch.Tensor, torch.Tensor],
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether plans carry the controlled agents' clamped factors.

    Args:
        batch: the decision's CTT input (``B`` scenes of ``N'`` agents).
        relevant: ``(B, k)`` each controlled agent's relevant agent (-1 none).
        condition: ``(final (B, N'), a2a (B, N', N'))`` the clamped factors.
        xy: ``(B, N', Tf, 2)`` the plans [m].
        heading: ``(B, N', Tf)`` [rad].
        speed: ``(B, N', Tf)`` [m/s].

    Returns:
        ``(lane_ok, homotopy_ok)``, ``(B, k)`` bool each: the plan ends on the clamped
        final lane, and passes the relevant agent on the clamped side (always true
        without one). Against the homotopy the plans were conditioned on: where two
        controlled agents share a pair the lower index's choice is the one clamped.
    """
    b, k = relevant.shape
    modes = relabel(batch, xy, heading, speed, history=False)
    final, a2a_cond = condition
    lane_ok = modes.final_lane[:, :k] == final[:, :k]
    pair = (torch.arange(b)[:, None], torch.arange(k)[None], relevant.clamp_min(0))
    h_ok = (relevant < 0) | (modes.a2a[pair] == a2a_cond[pair])
    return lane_ok, h_ok


def plan_consistency(
    dec: ModeDecision,
    choice: ModeChoice,
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    window_index: torch.Tensor,
    carried: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, np.ndarray]]:
    """Whether the executed plans carry the chosen factors, and what to render of them.

    Args:
        dec: the decision.
        choice: the actions taken.
        xy: ``(B, N', Tf, 2)`` the executed plans [m].
        heading: ``(B, N', Tf)`` [rad].
        speed: ``(B, N', Tf)`` [m/s].
        window_index: ``(B, L)`` the lane window's full-map index.
        carried: :func:`carried_out` of these plans when the caller has it.

    Returns:
        ``(lane_ok, homotopy_ok, render_info)``: ``(B, k)`` bool each, and
        ``{"target_lane" (full-map lane, -1 free), "relevant", "homotopy": (B, k)}``.
    """
    b, k = dec.relevant.shape
    if carried is None:
        carried = carried_out(dec.batch, dec.relevant, choice.condition, xy, heading, speed)
    lane_ok, h_ok = carried
    final = choice.condition[0]
    rel = dec.relevant
    local = final[:, :k]
    target = window_index.gather(1, dec.scene_lanes.gather(1, local.clamp_min(0)))
    info = {
        "target_lane": torch.where(local >= 0, target, -1).numpy(),
        "relevant": rel.numpy().copy(),
        "homotopy": choice.h_slot.numpy().copy(),
    }
    return lane_ok, h_ok, info
