"""Batched tensor driving simulator (DESIGN §4): the single transition function.

Every environment API (Gymnasium env, PettingZoo env, vector env) is a thin adapter over
:func:`step`, which advances ``B`` scenes of ``N`` agents by one step of the bounded
unicycle of :mod:`ctt_rl.model.dynamics` (one step of :func:`~ctt_rl.model.dynamics.rollout`,
so there is a single copy of the physics).

State: :class:`SimState`, a frozen dataclass of padded tensors (agents ``(B, N)``, map
``(B, M, P)``) validated on construction like :class:`ctt_rl.scene.Scene`.

Event semantics of :func:`step`:

* agents that are not ``valid`` never move, never collide and are never off road;
* ``crashed`` is **sticky**: an agent whose oriented box overlaps another valid agent's
  box (separating-axis test, :func:`ctt_rl.geometry.collisions`) becomes crashed and
  stays crashed; a crashed agent stops (speed and accel become 0) and stays put, but is
  still an obstacle for the others;
* ``off_road`` is **per step** (not sticky): it is recomputed from the current position
  at every step (an agent that comes back onto the road is no longer off road). A
  scene without any valid lane has no map, so nobody is off road there.

Controllers: :func:`track_trajectory` (pure pursuit + P speed control) turns a target
polyline into controls; :func:`ttc` is the time to collision with the agent ahead;
:func:`onto_road` pulls target points that cut a curve off the road back onto it.
Lanes: :func:`lane_candidates` is each agent's nearest-lane projection, computed once
per state and shared by the off-road test, lane keeping and the env's lane choices.
Coordinates: right-handed world frame, headings counterclockwise from ``+x`` [rad].
No Python loop runs over ``B`` or ``N``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar

import torch

from ctt_rl.geometry import PolylineProjection, collisions, project_to_polyline, rotate
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, DynamicsBounds, rollout
from ctt_rl.scene import Scene, SceneBatch, collate

__all__ = [
    "DEFAULT_SIM_CONFIG",
    "PairFrame",
    "Scripted",
    "SimConfig",
    "SimState",
    "SimStateValidationError",
    "lane_projection",
    "lane_candidates",
    "near_lane_projection",
    "off_road",
    "onto_road",
    "pairwise_frame",
    "point_along_polyline",
    "pure_pursuit_yaw_rate",
    "step",
    "step_unicycle",
    "track_trajectory",
    "ttc",
]


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings shared by :func:`step` and the :class:`SimState` constructors.

    Attributes:
        bounds: unicycle control / state bounds.
        off_road_margin: an agent is off road when its centre is farther than
            ``lane_width / 2 + off_road_margin`` [m] from every valid lane centreline.
    """

    bounds: DynamicsBounds = DEFAULT_BOUNDS
    off_road_margin: float = 1.0


DEFAULT_SIM_CONFIG = SimConfig()


class SimStateValidationError(ValueError):
    """A :class:`SimState` tensor has the wrong shape, dtype or a non-finite value."""


def _sfield(*spec: str | int, dtype: torch.dtype) -> Any:
    """Declare a tensor field of trailing shape ``spec`` after the leading ``B``."""
    return field(metadata={"spec": ("B", *spec), "dtype": dtype})


S_ = TypeVar("S_", bound="SimState")


@dataclass(frozen=True)
class SimState:
    """State of ``B`` scenes of ``N`` agents (padded) on ``M`` lanes of ``P`` points.

    Attributes:
        xy: ``(B, N, 2)`` float32 box centres [m].
        heading: ``(B, N)`` float32 [rad].
        speed: ``(B, N)`` float32 signed longitudinal speed [m/s].
        accel: ``(B, N)`` float32 last applied acceleration [m/s²] (after the bounds).
        valid: ``(B, N)`` bool, the agent exists.
        length: ``(B, N)`` float32 box length [m].
        width: ``(B, N)`` float32 box width [m].
        t: ``(B,)`` int64 steps simulated since the start.
        crashed: ``(B, N)`` bool, sticky (see the module doc).
        off_road: ``(B, N)`` bool, recomputed every step (see the module doc).
        progress: ``(B, N)`` float32 signed arc length the agent travelled along its own
            path since the start [m] (reversing decreases it).
        lane_xy: ``(B, M, P, 2)`` float32 lane centreline points [m].
        lane_width: ``(B, M)`` float32 [m].
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation` of ``j``
            w.r.t. ``i``.
    """

    xy: torch.Tensor = _sfield("N", 2, dtype=torch.float32)
    heading: torch.Tensor = _sfield("N", dtype=torch.float32)
    speed: torch.Tensor = _sfield("N", dtype=torch.float32)
    accel: torch.Tensor = _sfield("N", dtype=torch.float32)
    valid: torch.Tensor = _sfield("N", dtype=torch.bool)
    length: torch.Tensor = _sfield("N", dtype=torch.float32)
    width: torch.Tensor = _sfield("N", dtype=torch.float32)
    t: torch.Tensor = _sfield(dtype=torch.int64)
    crashed: torch.Tensor = _sfield("N", dtype=torch.bool)
    off_road: torch.Tensor = _sfield("N", dtype=torch.bool)
    progress: torch.Tensor = _sfield("N", dtype=torch.float32)
    lane_xy: torch.Tensor = _sfield("M", "P", 2, dtype=torch.float32)
    lane_width: torch.Tensor = _sfield("M", dtype=torch.float32)
    lane_valid: torch.Tensor = _sfield("M", dtype=torch.bool)
    lane_relation: torch.Tensor = _sfield("M", "M", dtype=torch.int64)

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        device: torch.device | None = None
        for f in dataclasses.fields(self):
            name, value = f.name, getattr(self, f.name)
            spec, dtype = f.metadata["spec"], f.metadata["dtype"]
            where = f"SimState.{name}"
            if not isinstance(value, torch.Tensor):
                raise SimStateValidationError(
                    f"{where}: expected a torch.Tensor, got {type(value).__name__}"
                )
            if value.dtype != dtype:
                raise SimStateValidationError(f"{where}: dtype {value.dtype}, expected {dtype}")
            device = value.device if device is None else device
            if value.device != device:
                raise SimStateValidationError(f"{where}: on {value.device}, expected {device}")
            if value.dim() != len(spec) or any(
                isinstance(d, int) and d != s for d, s in zip(spec, value.shape, strict=True)
            ):
                raise SimStateValidationError(
                    f"{where}: shape {tuple(value.shape)} does not match {spec}"
                )
            for d, s in zip(spec, value.shape, strict=True):
                if isinstance(d, str) and dims.setdefault(d, s) != s:
                    raise SimStateValidationError(
                        f"{where}: dimension {d}={s} disagrees with {d}={dims[d]} of an "
                        "earlier field"
                    )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                bad = int((~torch.isfinite(value)).sum())
                raise SimStateValidationError(f"{where}: {bad} non-finite value(s) (NaN/inf)")
        if dims["P"] < 2:
            raise SimStateValidationError("lane polylines need at least 2 points (P >= 2)")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_scene(
        cls, batch: SceneBatch | Scene, config: SimConfig = DEFAULT_SIM_CONFIG
    ) -> SimState:
        """Initial state from each agent's current frame (``batch.current``).

        Agents not valid at the current frame are invalid (their entries zero). The
        initial ``accel`` is the finite difference of the speed over the last history
        step where both frames are valid (0 otherwise); ``t``, ``progress`` are 0,
        ``crashed`` is false (only collisions arising in simulation count) and
        ``off_road`` is computed.

        Args:
            batch: ``B`` scenes (a single :class:`~ctt_rl.scene.Scene` is batched with
                ``B = 1``).
            config: simulator settings (off-road margin).

        Returns:
            The state at the scenes' current frame.
        """
        if not isinstance(batch, SceneBatch):
            batch = collate([batch])
        c = batch.current
        valid = batch.agent_valid[:, :, c]
        zero = torch.zeros_like(batch.agent_heading[:, :, c])
        speed = torch.where(valid, batch.agent_speed[:, :, c], zero)
        if c >= 1:
            prev_ok = valid & batch.agent_valid[:, :, c - 1]
            diff = (batch.agent_speed[:, :, c] - batch.agent_speed[:, :, c - 1]) / batch.dt
            accel = torch.where(prev_ok, diff, zero)
        else:
            accel = zero.clone()
        return cls._initial(
            xy=torch.where(valid[..., None], batch.agent_xy[:, :, c], 0.0),
            heading=torch.where(valid, batch.agent_heading[:, :, c], zero),
            speed=speed,
            accel=accel,
            valid=valid,
            length=torch.where(valid, batch.agent_length, zero),
            width=torch.where(valid, batch.agent_width, zero),
            lane_xy=batch.lane_xysc[..., :2].contiguous(),
            lane_width=batch.lane_width,
            lane_valid=batch.lane_valid,
            lane_relation=batch.lane_relation,
            config=config,
        )

    @classmethod
    def create(
        cls,
        xy: torch.Tensor,
        heading: torch.Tensor,
        speed: torch.Tensor,
        *,
        length: float | torch.Tensor = 4.5,
        width: float | torch.Tensor = 1.8,
        valid: torch.Tensor | None = None,
        lane_xy: torch.Tensor | None = None,
        lane_width: float | torch.Tensor = 3.5,
        lane_valid: torch.Tensor | None = None,
        lane_relation: torch.Tensor | None = None,
        config: SimConfig = DEFAULT_SIM_CONFIG,
    ) -> SimState:
        """Initial state from raw tensors (``accel``, ``t``, ``progress`` zero, no crash).

        Args:
            xy: ``(B, N, 2)`` [m].
            heading: ``(B, N)`` [rad].
            speed: ``(B, N)`` [m/s].
            length: box length [m], scalar or ``(B, N)``.
            width: box width [m], scalar or ``(B, N)``.
            valid: ``(B, N)`` bool (default all valid).
            lane_xy: ``(B, M, P, 2)`` lane points [m] (default no lanes: ``M = 0``).
            lane_width: [m], scalar or ``(B, M)``.
            lane_valid: ``(B, M)`` bool (default all valid).
            lane_relation: ``(B, M, M)`` int64 (default all ``NONE``).
            config: simulator settings (off-road margin).

        Returns:
            The state, with ``off_road`` computed.
        """
        xy = torch.as_tensor(xy, dtype=torch.float32)
        b, n = xy.shape[:2]
        dev = xy.device
        f32 = {"dtype": torch.float32, "device": dev}

        def full(value: float | torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
            return torch.as_tensor(value, **f32).expand(shape).clone()

        if lane_xy is None:
            lane_xy = torch.zeros(b, 0, 2, 2, **f32)
        lane_xy = torch.as_tensor(lane_xy, **f32)
        m = lane_xy.shape[1]
        return cls._initial(
            xy=xy,
            heading=torch.as_tensor(heading, **f32),
            speed=torch.as_tensor(speed, **f32),
            accel=torch.zeros(b, n, **f32),
            valid=torch.ones(b, n, dtype=torch.bool, device=dev) if valid is None else valid,
            length=full(length, (b, n)),
            width=full(width, (b, n)),
            lane_xy=lane_xy,
            lane_width=full(lane_width, (b, m)),
            lane_valid=(
                torch.ones(b, m, dtype=torch.bool, device=dev) if lane_valid is None else lane_valid
            ),
            lane_relation=(
                torch.zeros(b, m, m, dtype=torch.int64, device=dev)
                if lane_relation is None
                else lane_relation
            ),
            config=config,
        )

    @classmethod
    def _initial(cls, *, config: SimConfig, **tensors: torch.Tensor) -> SimState:
        """Build a state at ``t = 0`` from the agent and map tensors."""
        valid = tensors["valid"]
        b = valid.shape[0]
        no = torch.zeros_like(valid)
        state = cls(
            **tensors,
            t=torch.zeros(b, dtype=torch.int64, device=valid.device),
            crashed=no,
            off_road=no,
            progress=torch.zeros_like(tensors["speed"]),
        )
        return state.replace(off_road=off_road(state, config.off_road_margin))

    # ------------------------------------------------------------------ introspection
    @property
    def batch_size(self) -> int:
        """``B``."""
        return self.valid.shape[0]

    @property
    def num_agents(self) -> int:
        """``N``."""
        return self.valid.shape[1]

    @property
    def num_lanes(self) -> int:
        """``M``."""
        return self.lane_valid.shape[1]

    @property
    def active(self) -> torch.Tensor:
        """``(B, N)`` bool, valid and not crashed: the agents that move."""
        return self.valid & ~self.crashed

    @property
    def velocity(self) -> torch.Tensor:
        """``(B, N, 2)`` world-frame velocity [m/s]."""
        return (
            torch.stack([torch.cos(self.heading), torch.sin(self.heading)], -1)
            * (self.speed[..., None])
        )

    # ------------------------------------------------------------------ generic ops
    def tensors(self) -> dict[str, torch.Tensor]:
        """The fields by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def replace(self: S_, **changes: Any) -> S_:
        """Return a copy with some fields replaced (validated again).

        The copy keeps :func:`lane_candidates` computed on ``self`` when the tensors they
        depend on are the same, unmodified ones.
        """
        new = dataclasses.replace(self, **changes)
        kept = _kept_lanes(self)
        if kept is not None and _lane_key(new) == _lane_key(self):
            _remember_lanes(new, kept)
        return new

    def map_tensors(self: S_, fn: Callable[[torch.Tensor], torch.Tensor]) -> S_:
        """Apply ``fn(tensor) -> tensor`` to every field."""
        return dataclasses.replace(self, **{k: fn(v) for k, v in self.tensors().items()})

    def to(self: S_, *args: Any, **kwargs: Any) -> S_:
        """Move every tensor like ``torch.Tensor.to`` (devices only; dtypes are fixed).

        Raises:
            TypeError: if a dtype is requested.
        """
        if any(isinstance(a, torch.dtype) for a in args) or "dtype" in kwargs:
            raise TypeError("SimState.to() moves devices only; dtypes are fixed by the schema")
        return self.map_tensors(lambda t: t.to(*args, **kwargs))

    def index(self: S_, index: int | slice | Sequence[int] | torch.Tensor) -> S_:
        """Select scenes along ``B``; the result is always batched.

        Args:
            index: an int (gives ``B = 1``), a slice, a sequence / tensor of indices or a
                ``(B,)`` bool mask.

        Returns:
            The selected scenes.

        Raises:
            IndexError: if an int index is out of range.
        """
        if isinstance(index, int):
            if not -self.batch_size <= index < self.batch_size:
                raise IndexError(f"scene {index} out of range for batch of {self.batch_size}")
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        elif not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.valid.device)
        return self.map_tensors(lambda t: t[index])

    def where(self: S_, mask: torch.Tensor, other: S_) -> S_:
        """Per scene, take ``other`` where ``mask`` (e.g. to reset finished scenes).

        Args:
            mask: ``(B,)`` bool.
            other: a state of the same shapes.

        Returns:
            The mixed state: ``other`` itself where ``mask`` is all true, ``self`` where
            it is all false (the same values, and whatever was computed on them once,
            such as :func:`lane_candidates`, is kept). When both states hold their lane
            candidates, the mixed state holds the mixed ones.
        """
        if bool(mask.all()):
            return other
        if not bool(mask.any()):
            return self

        def pick(theirs: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
            m = mask.view(-1, *([1] * (mine.dim() - 1)))
            return torch.where(m, theirs, mine)

        mixed = dataclasses.replace(
            self, **{k: pick(getattr(other, k), v) for k, v in self.tensors().items()}
        )
        # The lane candidates are computed per scene: mixing both states' ones is
        # exactly what computing them on the mixed state would give.
        mine, theirs = _kept_lanes(self), _kept_lanes(other)
        if mine is not None and theirs is not None:
            proj = type(mine[0])(*(pick(t, s) for t, s in zip(theirs[0], mine[0], strict=True)))
            _remember_lanes(mixed, (proj, pick(theirs[1], mine[1]), pick(theirs[2], mine[2])))
        return mixed

    @classmethod
    def cat(cls, states: Sequence[SimState]) -> SimState:
        """Concatenate states along ``B`` (``N``, ``M``, ``P`` must agree).

        Raises:
            ValueError: on an empty list.
        """
        if not states:
            raise ValueError("SimState.cat() needs at least one state")
        return cls(
            **{
                f.name: torch.cat([getattr(s, f.name) for s in states], 0)
                for f in dataclasses.fields(cls)
            }
        )


# ---------------------------------------------------------------------------- geometry
def lane_projection(xy: torch.Tensor, lane_xy: torch.Tensor) -> PolylineProjection:
    """Project every agent onto every lane of its scene.

    Args:
        xy: ``(B, N, 2)`` [m].
        lane_xy: ``(B, M, P, 2)`` [m].

    Returns:
        :class:`~ctt_rl.geometry.PolylineProjection` with fields ``(B, N, M)``.
    """
    return project_to_polyline(xy[:, :, None, :], lane_xy[:, None])


NEAR_LANES = 6
"""Lanes per agent that :func:`near_lane_projection` projects onto."""


def near_lane_projection(
    xy: torch.Tensor, lane_xy: torch.Tensor, lane_valid: torch.Tensor, count: int = NEAR_LANES
) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor]:
    """Project every agent onto its ``count`` nearest valid lanes only.

    The candidates are the lanes with the nearest *points* (one ``cdist``); the nearest
    lane by segment distance is among them unless ``count`` lanes have points closer
    than half a point spacing to it, so lane keeping and off-road tests need not project
    onto every lane of the map (which dominated the step time).

    Args:
        xy: ``(B, N, 2)`` [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        count: candidates per agent (at most ``M``).

    Returns:
        ``(projection, lane, ok)``: the projection with fields ``(B, N, C)``, the lane
        index of each candidate ``(B, N, C)`` int64 and ``ok`` ``(B, N, C)`` (a valid
        lane; scenes with fewer valid lanes than ``C`` pad with invalid ones).
    """
    b, n = xy.shape[:2]
    m, p = lane_xy.shape[1:3]
    c = min(count, m)
    d = torch.cdist(xy, lane_xy.reshape(b, m * p, 2)).view(b, n, m, p).amin(-1)
    d = torch.where(lane_valid[:, None], d, math.inf)
    near, lane = d.topk(c, dim=-1, largest=False, sorted=True)
    rows = torch.arange(b, device=xy.device)[:, None, None]
    proj = project_to_polyline(xy[:, :, None, :], lane_xy[rows, lane])
    return proj, lane, torch.isfinite(near)


def _lane_key(state: SimState) -> tuple[int, ...]:
    """Identity and in-place version of the tensors the lane candidates depend on."""
    ts = (state.xy, state.lane_xy, state.lane_valid)
    return tuple(v for t in ts for v in (id(t), t._version))


def lane_candidates(state: SimState) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor]:
    """:func:`near_lane_projection` of every agent of ``state``, computed once per state.

    Off-road tests, IDM lane keeping and the env's lane choices all ask for the nearest
    lanes of the same poses (the off-road test of a step's new poses is the next step's
    lane keeping); the result is kept on the state and computed again only when its
    positions or map are other tensors or were modified in place. Callers must not
    modify the returned tensors.

    Returns:
        ``(projection, lane, ok)`` with fields ``(B, N, C)`` (:func:`near_lane_projection`).
    """
    res = _kept_lanes(state)
    if res is None:
        res = near_lane_projection(state.xy, state.lane_xy, state.lane_valid)
        _remember_lanes(state, res)
    return res


def _kept_lanes(
    state: SimState,
) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor] | None:
    """The lane candidates kept on ``state`` if they are still its own, else ``None``."""
    memo = state.__dict__.get("_lane_candidates")
    if memo is not None and memo[0] == _lane_key(state):
        return memo[1]
    return None


def _remember_lanes(
    state: SimState, res: tuple[PolylineProjection, torch.Tensor, torch.Tensor]
) -> None:
    # the key holds ids: keep the keyed tensors alive with it (they are fields anyway)
    object.__setattr__(state, "_lane_candidates", (_lane_key(state), res))


def off_road(state: SimState, margin: float = DEFAULT_SIM_CONFIG.off_road_margin) -> torch.Tensor:
    """Which agents are off road at their current position.

    Off road: valid, the scene has a valid lane, and the centre is farther than
    ``lane_width / 2 + margin`` from every valid lane centreline (distance to the
    clamped polyline, so beyond a lane's end counts as off that lane).

    Args:
        state: the state.
        margin: tolerance beyond the lane edge [m].

    Returns:
        ``(B, N)`` bool.
    """
    if state.num_lanes == 0:
        return torch.zeros_like(state.valid)
    return _off_road(
        state.xy,
        state.valid,
        state.lane_xy,
        state.lane_width,
        state.lane_valid,
        margin,
        lane_candidates(state),
    )


def _off_road(
    xy: torch.Tensor,
    valid: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_width: torch.Tensor,
    lane_valid: torch.Tensor,
    margin: float,
    near: tuple[PolylineProjection, torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """:func:`off_road` on raw tensors (``(B, N, 2)``, ``(B, N)``, map tensors).

    ``near``: :func:`near_lane_projection` of ``xy`` when the caller has it.
    """
    if lane_xy.shape[1] == 0:
        return torch.zeros_like(valid)
    proj, lane, ok = near_lane_projection(xy, lane_xy, lane_valid) if near is None else near
    width = torch.gather(lane_width[:, None].expand(-1, xy.shape[1], -1), 2, lane)
    inside = (proj.distance <= width / 2 + margin) & ok
    has_map = lane_valid.any(-1, keepdim=True)
    return valid & has_map & ~inside.any(-1)


def onto_road(
    xy: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_width: torch.Tensor,
    lane_valid: torch.Tensor,
    inset: float = 0.5,
) -> torch.Tensor:
    """Pull points that lie beside the road back onto it.

    A point off every lane (farther than ``lane_width / 2`` from each centreline)
    moves straight towards the centreline of its nearest lane among those it projects
    *inside* (``0 <= s <= length``) until it is ``lane_width / 2 - inset`` from it.
    Points on some lane (between two adjacent lanes included), points beyond every
    lane's end (where the lane map, or its window, stops) and scenes without lanes are
    returned unchanged, so a path is only ever bent inwards at a curve or junction it
    cuts, never shortened.

    Args:
        xy: ``(B, S, 2)`` points [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_width: ``(B, M)`` [m].
        lane_valid: ``(B, M)`` bool.
        inset: how far inside the lane edge a moved point ends up [m].

    Returns:
        ``(B, S, 2)`` [m].
    """
    if lane_xy.shape[1] == 0:
        return xy
    proj, lane, ok = near_lane_projection(xy, lane_xy, lane_valid)  # (B, S, C)
    width = torch.gather(lane_width[:, None].expand(-1, xy.shape[1], -1), 2, lane)
    on_road = ((proj.distance <= width / 2) & ok).any(-1)
    beside = ok & (proj.s >= 0) & (proj.s <= proj.length)
    dist = torch.where(beside, proj.distance, math.inf)
    best = dist.argmin(-1, keepdim=True)  # (B, S, 1)
    d = torch.gather(dist, 2, best)[..., 0]
    ln = torch.gather(lane, 2, best)[..., 0]  # (B, S)
    rows = torch.arange(xy.shape[0], device=xy.device)[:, None]
    half = lane_width[rows, ln] / 2 - inset
    s = torch.gather(proj.s, 2, best)[..., 0]
    foot = point_along_polyline(lane_xy[rows, ln], s)  # nearest centreline point
    move = ~on_road & torch.isfinite(d)
    scale = torch.where(move, half.clamp_min(0) / d.clamp_min(1e-6), 1.0)
    return torch.where(move[..., None], foot + (xy - foot) * scale[..., None], xy)


class PairFrame(NamedTuple):
    """Every agent ``j`` seen from every agent ``i`` (all ``(B, N, N)``, index ``[i, j]``).

    Attributes:
        dx: longitudinal offset of ``j``'s centre in ``i``'s frame [m] (positive ahead).
        dy: lateral offset [m] (positive left).
        speed_along: ``j``'s velocity projected on ``i``'s heading [m/s].
        mask: both agents valid and ``i != j``.
    """

    dx: torch.Tensor
    dy: torch.Tensor
    speed_along: torch.Tensor
    mask: torch.Tensor


def pairwise_frame(state: SimState) -> PairFrame:
    """Relative positions and speeds of all agent pairs (see :class:`PairFrame`).

    Args:
        state: the state.

    Returns:
        :class:`PairFrame` of ``(B, N, N)`` tensors.
    """
    d = state.xy[:, None, :, :] - state.xy[:, :, None, :]  # [i, j] = p_j - p_i
    local = rotate(d, -state.heading[:, :, None])
    dpsi = state.heading[:, None, :] - state.heading[:, :, None]
    speed_along = state.speed[:, None, :] * torch.cos(dpsi)
    n = state.num_agents
    eye = torch.eye(n, dtype=torch.bool, device=state.xy.device)
    mask = state.valid[:, :, None] & state.valid[:, None, :] & ~eye
    return PairFrame(local[..., 0], local[..., 1], speed_along, mask)


def _locate(
    polyline: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Segment of each arc length: ``(k, d, seg_len, cum)`` with ``k`` in ``[0, P-2]``."""
    d = polyline[..., 1:, :] - polyline[..., :-1, :]  # (..., P-1, 2)
    seg = d.norm(dim=-1)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)  # (..., P)
    k = (cum[..., 1:-1] <= s[..., None]).sum(-1)
    return k, d, seg, cum


def _take(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``x[..., k]`` per leading index (``x`` ``(..., L)``, ``k`` ``(...)``)."""
    return torch.gather(x, -1, k[..., None]).squeeze(-1)


def point_along_polyline(polyline: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Point at arc length ``s`` along a polyline, extrapolated linearly past its ends.

    Args:
        polyline: ``(..., P, 2)`` [m], ``P >= 2``.
        s: ``(...)`` arc length from the first point [m]; broadcastable with the
            polyline's leading dims.

    Returns:
        ``(..., 2)`` [m]. Before the start / after the end the first / last segment's
        direction is followed (a zero-length end segment gives that end point).
    """
    shape = torch.broadcast_shapes(polyline.shape[:-2], s.shape)
    polyline = polyline.expand(*shape, *polyline.shape[-2:])
    s = s.expand(shape)
    k, d, seg, cum = _locate(polyline, s)
    idx = k[..., None, None].expand(*shape, 1, 2)
    a = torch.gather(polyline[..., :-1, :], -2, idx).squeeze(-2)
    dk = torch.gather(d, -2, idx).squeeze(-2)
    u = dk / _take(seg, k).clamp_min(1e-6)[..., None]
    return a + u * (s - _take(cum[..., :-1], k))[..., None]


def _value_along(
    polyline: torch.Tensor, values: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point ``values`` interpolated at arc length ``s`` (clamped) and ``d value / ds``.

    Args:
        polyline: ``(..., P, 2)`` [m].
        values: ``(..., P)``.
        s: ``(...)`` [m].

    Returns:
        ``(value, slope)``, both ``(...)``; the slope is 0 outside the polyline.
    """
    k, _, seg, cum = _locate(polyline, s)
    seg_k = _take(seg, k)
    v0, v1 = _take(values[..., :-1], k), _take(values[..., 1:], k)
    ok = seg_k > 1e-6
    w = torch.where(ok, (s - _take(cum[..., :-1], k)) / seg_k.clamp_min(1e-6), 0.0).clamp(0, 1)
    inside = ok & (s >= 0) & (s <= cum[..., -1])
    slope = torch.where(inside, (v1 - v0) / seg_k.clamp_min(1e-6), 0.0)
    return v0 + w * (v1 - v0), slope


def pure_pursuit_yaw_rate(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    target: torch.Tensor,
    min_distance: float = 1.0,
) -> torch.Tensor:
    """Pure-pursuit yaw rate towards a target point.

    ``yaw_rate = v * kappa`` with ``kappa = 2 y / max(L, min_distance)²``, ``y`` the
    target's lateral offset in the agent frame and ``L`` its distance: the arc through
    the target tangent to the heading (``2 sin(alpha) / L``).

    Args:
        xy: ``(...)`` + ``(2,)`` agent positions [m].
        heading: ``(...)`` [rad].
        speed: ``(...)`` [m/s].
        target: ``(..., 2)`` target points [m].
        min_distance: floor on ``L`` [m] (damps the steering near the target).

    Returns:
        ``(...)`` yaw rate [rad/s] (not clamped; :func:`step` applies the bounds).
    """
    local = rotate(target - xy, -heading)
    dist2 = (local**2).sum(-1).clamp_min(min_distance**2)
    return speed * 2.0 * local[..., 1] / dist2


# ---------------------------------------------------------------------------- dynamics
def step_unicycle(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    accel: torch.Tensor,
    yaw_rate: torch.Tensor,
    dt: float,
    bounds: DynamicsBounds = DEFAULT_BOUNDS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the bounded unicycle: :func:`~ctt_rl.model.dynamics.rollout` with ``Tf = 1``.

    Args:
        xy: ``(..., 2)`` [m].
        heading: ``(...)`` [rad].
        speed: ``(...)`` [m/s].
        accel: ``(...)`` requested acceleration [m/s²].
        yaw_rate: ``(...)`` requested yaw rate [rad/s].
        dt: step [s].
        bounds: dynamics bounds.

    Returns:
        ``(xy, heading, speed)`` after the step: ``(..., 2)``, ``(...)`` wrapped to
        ``[-pi, pi)``, ``(...)``.
    """
    p, h, v = rollout(xy, heading, speed, accel[..., None], yaw_rate[..., None], dt, bounds)
    return p[..., 0, :], h[..., 0], v[..., 0]


class Scripted(NamedTuple):
    """Agents whose next pose is given (log replay), all ``(B, N)`` (``xy`` ``(B, N, 2)``).

    Attributes:
        mask: bool, the agent is scripted this step (its controls are ignored).
        xy: its pose after the step [m].
        heading: [rad].
        speed: [m/s].
        valid: bool, it exists after the step (a log that ends makes the agent invalid).
    """

    mask: torch.Tensor
    xy: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    valid: torch.Tensor


def step(
    state: SimState,
    accel: torch.Tensor,
    yaw_rate: torch.Tensor,
    dt: float,
    config: SimConfig = DEFAULT_SIM_CONFIG,
    scripted: Scripted | None = None,
) -> SimState:
    """Advance every scene by one step (pure function).

    Active agents (valid, not crashed) follow :func:`step_unicycle` with the bounds of
    ``config``; invalid agents keep their state; crashed agents keep their pose with
    speed and accel 0. ``progress`` grows by the signed distance travelled
    (``(v_t + v_{t+1}) / 2 * dt``), ``accel`` becomes the applied acceleration
    ``(v_{t+1} - v_t) / dt``, ``t`` grows by one. Then ``crashed`` (sticky) and
    ``off_road`` (per step) are recomputed at the new poses (module doc). Controls of
    inactive agents are ignored (they may be NaN).

    Args:
        state: the current state.
        accel: ``(B, N)`` requested acceleration [m/s²].
        yaw_rate: ``(B, N)`` requested yaw rate [rad/s].
        dt: step [s], positive.
        config: simulator settings.
        scripted: agents that take a given pose instead of integrating their controls
            (non-reactive log replay). They move even when crashed (a log does not
            react), their ``progress`` grows by the distance moved and ``accel`` is their
            speed difference over ``dt``; collisions and off-road are checked at the
            scripted poses like everyone else's.

    Returns:
        The next state.

    Raises:
        ValueError: on control shapes other than ``(B, N)`` or a non-positive ``dt``.
    """
    want = tuple(state.valid.shape)
    if tuple(accel.shape) != want or tuple(yaw_rate.shape) != want:
        raise ValueError(
            f"accel {tuple(accel.shape)} and yaw_rate {tuple(yaw_rate.shape)} must be {want}"
        )
    if not dt > 0:
        raise ValueError(f"dt={dt} must be positive")
    dtype = state.speed.dtype
    accel, yaw_rate = accel.to(dtype), yaw_rate.to(dtype)
    active = state.active
    xy1, h1, v1 = step_unicycle(
        state.xy, state.heading, state.speed, accel, yaw_rate, dt, config.bounds
    )
    stopped = state.valid & state.crashed
    xy = torch.where(active[..., None], xy1, state.xy)
    heading = torch.where(active, h1, state.heading)
    speed = torch.where(active, v1, torch.where(stopped, 0.0, state.speed))
    applied = torch.where(active, (v1 - state.speed) / dt, torch.where(stopped, 0.0, state.accel))
    progress = state.progress + torch.where(active, 0.5 * (state.speed + v1) * dt, 0.0)
    valid = state.valid
    if scripted is not None:
        m = scripted.mask & (state.valid | scripted.valid)
        moved = (scripted.xy - state.xy).norm(dim=-1)
        keep = m & scripted.valid
        progress = torch.where(keep & state.valid, state.progress + moved, progress)
        applied = torch.where(keep, (scripted.speed - state.speed) / dt, applied)
        applied = torch.where(keep & ~state.valid, 0.0, applied)
        xy = torch.where(keep[..., None], scripted.xy.to(dtype), xy)
        heading = torch.where(keep, scripted.heading.to(dtype), heading)
        speed = torch.where(keep, scripted.speed.to(dtype), speed)
        valid = torch.where(m, scripted.valid, state.valid)
        zero = torch.zeros_like(speed)
        xy = torch.where(valid[..., None], xy, 0.0)
        heading, speed = torch.where(valid, heading, zero), torch.where(valid, speed, zero)
        applied = torch.where(valid, applied, zero)
    hit = collisions(xy[:, :, None], heading[:, :, None], state.length, state.width, valid)
    near = None
    if state.num_lanes > 0:
        near = near_lane_projection(xy, state.lane_xy, state.lane_valid)
    away = _off_road(
        xy, valid, state.lane_xy, state.lane_width, state.lane_valid, config.off_road_margin, near
    )
    new = state.replace(
        valid=valid,
        xy=xy,
        heading=heading,
        speed=speed,
        accel=applied,
        progress=progress,
        t=state.t + 1,
        crashed=(state.crashed | hit) & valid,
        off_road=away,
    )
    if near is not None:
        _remember_lanes(new, near)  # the next step's lane keeping asks for the same
    return new


# ---------------------------------------------------------------------------- control
def track_trajectory(
    state: SimState,
    target_xy: torch.Tensor,
    target_speed: torch.Tensor | None,
    dt: float,
    *,
    lookahead_time: float = 0.8,
    min_lookahead: float = 3.0,
    speed_time_constant: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Controls that follow a target trajectory (pure pursuit + P speed control).

    The agent is projected onto its target polyline (arc length ``s``). Yaw rate: pure
    pursuit (:func:`pure_pursuit_yaw_rate`) to the point ``L = max(min_lookahead,
    lookahead_time * |v|)`` further along it (extrapolated past the end). Accel:
    ``v * d v_ref / ds + (v_ref(s) - v) / speed_time_constant`` (feed-forward of the
    reference speed profile plus a P term). Tracking is spatial: where the agent is on
    the path matters, not when, so a trajectory can be tracked for several steps
    between re-plans.

    Args:
        state: the current state.
        target_xy: ``(B, N, Tk, 2)`` target points [m], ``Tk >= 2``, in driving order
            (e.g. the decoded future states after the current one).
        target_speed: ``(B, N, Tk)`` reference speed at every point [m/s], or ``None``
            to derive it from the point spacing (central differences over ``dt``).
        dt: time between consecutive target points [s].
        lookahead_time: pure-pursuit lookahead per unit speed [s].
        min_lookahead: smallest lookahead (and pure-pursuit distance floor) [m].
        speed_time_constant: speed P-control time constant [s].

    Returns:
        ``(accel, yaw_rate)``: ``(B, N)`` [m/s²] and ``(B, N)`` [rad/s], zero for
        invalid agents; unclamped (the bounds are applied by :func:`step`).

    Raises:
        ValueError: on mis-shaped targets.
    """
    b, n = state.valid.shape
    if target_xy.dim() != 4 or tuple(target_xy.shape[:2]) != (b, n) or target_xy.shape[-1] != 2:
        raise ValueError(f"target_xy {tuple(target_xy.shape)} must be ({b}, {n}, Tk, 2)")
    if target_xy.shape[2] < 2:
        raise ValueError("target_xy needs at least 2 points (Tk >= 2)")
    target_xy = target_xy.to(state.xy.dtype)
    if target_speed is None:
        seg = (target_xy[..., 1:, :] - target_xy[..., :-1, :]).norm(dim=-1) / dt
        target_speed = torch.cat(
            [seg[..., :1], 0.5 * (seg[..., 1:] + seg[..., :-1]), seg[..., -1:]], -1
        )
    elif tuple(target_speed.shape) != tuple(target_xy.shape[:-1]):
        raise ValueError(
            f"target_speed {tuple(target_speed.shape)} must be {tuple(target_xy.shape[:-1])}"
        )
    target_speed = target_speed.to(state.xy.dtype)
    v = state.speed
    s = project_to_polyline(state.xy, target_xy).s  # (B, N)
    v_ref, slope = _value_along(target_xy, target_speed, s)
    accel = slope * v.clamp_min(0) + (v_ref - v) / speed_time_constant
    look = (lookahead_time * v.abs()).clamp_min(min_lookahead)
    aim = point_along_polyline(target_xy, s + look)
    yaw_rate = pure_pursuit_yaw_rate(state.xy, state.heading, v, aim, min_lookahead)
    valid = state.valid
    return torch.where(valid, accel, 0.0), torch.where(valid, yaw_rate, 0.0)


def ttc(state: SimState) -> torch.Tensor:
    """Time to collision with the agents ahead in each agent's corridor.

    For agent ``i`` and every other valid agent ``j`` whose centre is ahead
    (``dx > 0`` in ``i``'s frame) and overlaps laterally (``|dy| < (w_i + w_j) / 2``):
    gap ``g = dx - (l_i + l_j) / 2``, closing speed ``c = v_i - v_j cos(psi_j - psi_i)``;
    ``ttc_ij = g / c`` when ``c > 0`` (0 when ``g <= 0``: already overlapping), else
    ``inf``. The result is the minimum over ``j``.

    Args:
        state: the state.

    Returns:
        ``(B, N)`` [s], ``inf`` when nothing is closing in ahead or the agent is invalid.
    """
    pf = pairwise_frame(state)
    wi, wj = state.width[:, :, None], state.width[:, None, :]
    li, lj = state.length[:, :, None], state.length[:, None, :]
    ahead = pf.mask & (pf.dx > 0) & (pf.dy.abs() < (wi + wj) / 2)
    gap = pf.dx - (li + lj) / 2
    closing = state.speed[:, :, None] - pf.speed_along
    t = torch.where(gap <= 0, 0.0, gap / closing.clamp_min(1e-9))
    t = torch.where(ahead & ((closing > 0) | (gap <= 0)), t, math.inf)
    return t.amin(-1) if state.num_agents > 0 else t.sum(-1)
