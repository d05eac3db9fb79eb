"""The simulator state (DESIGN §4): :class:`SimState`, a frozen dataclass of padded tensors.

Agents are ``(B, N)``, the map ``(B, M, P)``; every field is validated on construction
like :class:`ctt_rl.scene.Scene`. :func:`off_road` tells which agents are off the road,
and :func:`lane_candidates` is each agent's nearest-lane projection, computed once per
state and shared by the off-road test, lane keeping and the env's lane choices.

``off_road`` is **per step** (not sticky): it is recomputed from the current position at
every step (an agent that comes back onto the road is no longer off road). A scene
without any valid lane has no map, so nobody is off road there.
"""

from __future__ import annotations

import contextvars
import dataclasses
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch

from ctt_rl.envs.lanes import near_lane_projection, off_road_mask
from ctt_rl.geometry import PolylineProjection
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, DynamicsBounds
from ctt_rl.scene import Scene, SceneBatch, collate

__all__ = [
    "DEFAULT_SIM_CONFIG",
    "SimConfig",
    "SimState",
    "SimStateValidationError",
    "kept_lane_candidates",
    "lane_candidates",
    "off_road",
    "remember_lane_candidates",
]


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings of :func:`~ctt_rl.envs.sim.step` and the :class:`SimState` constructors.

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


@functools.cache
def _specs(cls: type) -> dict[str, tuple[tuple[str | int, ...], torch.dtype]]:
    """``{field: (shape spec, dtype)}`` of a :class:`SimState` class, in field order."""
    return {f.name: (f.metadata["spec"], f.metadata["dtype"]) for f in dataclasses.fields(cls)}


_FINITE = contextvars.ContextVar[dict[str, tuple[int, int]] | None]("_FINITE", default=None)
"""While :meth:`SimState.replace` builds a copy: the source's float fields found finite,
``{name: (id, version)}`` (:meth:`SimState.__post_init__` checks only the others)."""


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
        known = _FINITE.get() or {}
        finite: dict[str, tuple[int, int]] = {}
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
            if value.is_floating_point():
                seen = (id(value), value._version)
                # a field replace() kept from its source, unmodified, was checked there
                if known.get(name) != seen and not bool(torch.isfinite(value).all()):
                    bad = int((~torch.isfinite(value)).sum())
                    raise SimStateValidationError(f"{where}: {bad} non-finite value(s) (NaN/inf)")
                finite[name] = seen
        if dims["P"] < 2:
            raise SimStateValidationError("lane polylines need at least 2 points (P >= 2)")
        object.__setattr__(self, "_finite", finite)
        object.__setattr__(self, "_checked", (dims, device))

    def _replaced(self: S_, changes: dict[str, Any]) -> S_ | None:
        """``self`` with ``changes``, checking only what they can break; ``None`` if unsure.

        The changed fields get every check of :meth:`__post_init__` against ``self``'s
        sizes and device; a kept float field is scanned again only if it was modified in
        place since ``self`` was checked. ``None`` (check the copy in full) when a change
        is not a tensor or alters a size: then the full check gives the right error.
        """
        checked = self.__dict__.get("_checked")
        if checked is None:
            return None
        dims, device = checked
        specs = _specs(type(self))
        for name, value in changes.items():
            spec, dtype = specs[name]
            if (
                not isinstance(value, torch.Tensor)
                or value.dtype != dtype
                or value.device != device
                or value.dim() != len(spec)
                or any(
                    (dims[d] if isinstance(d, str) else d) != s
                    for d, s in zip(spec, value.shape, strict=True)
                )
            ):
                return None
        old_finite = self.__dict__["_finite"]
        finite: dict[str, tuple[int, int]] = {}
        for name, (_, dtype) in specs.items():
            if not dtype.is_floating_point:
                continue
            value = changes[name] if name in changes else self.__dict__[name]
            seen = (id(value), value._version)
            if old_finite.get(name) != seen and not bool(torch.isfinite(value).all()):
                bad = int((~torch.isfinite(value)).sum())
                raise SimStateValidationError(
                    f"SimState.{name}: {bad} non-finite value(s) (NaN/inf)"
                )
            finite[name] = seen
        new = object.__new__(type(self))
        for name in specs:
            new.__dict__[name] = changes[name] if name in changes else self.__dict__[name]
        new.__dict__["_finite"] = finite
        new.__dict__["_checked"] = checked
        return new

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

        The changed fields get every check against ``self``'s sizes; the fields it keeps
        from ``self`` passed them when ``self`` was built and are only scanned for
        non-finite values again if they were modified in place since. A change of a size
        (``N``, ``M``, ...) checks every field. The copy keeps :func:`lane_candidates`
        computed on ``self`` when the tensors they depend on are the same, unmodified ones.
        """
        unknown = changes.keys() - _specs(type(self)).keys()
        if unknown:
            raise TypeError(f"SimState has no field(s) {', '.join(sorted(unknown))}")
        new = self._replaced(changes)
        if new is None:
            token = _FINITE.set(self.__dict__.get("_finite"))
            try:
                new = dataclasses.replace(self, **changes)
            finally:
                _FINITE.reset(token)
        kept = kept_lane_candidates(self)
        if kept is not None and lane_key(new) == lane_key(self):
            remember_lane_candidates(new, kept)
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
            if theirs is mine:  # e.g. the lanes: keeping the tensor keeps what was kept on it
                return mine
            m = mask.view(-1, *([1] * (mine.dim() - 1)))
            return torch.where(m, theirs, mine)

        mixed = dataclasses.replace(
            self, **{k: pick(getattr(other, k), v) for k, v in self.tensors().items()}
        )
        # The lane candidates are computed per scene: mixing both states' ones is
        # exactly what computing them on the mixed state would give.
        mine, theirs = kept_lane_candidates(self), kept_lane_candidates(other)
        if mine is not None and theirs is not None:
            proj = type(mine[0])(*(pick(t, s) for t, s in zip(theirs[0], mine[0], strict=True)))
            remember_lane_candidates(
                mixed, (proj, pick(theirs[1], mine[1]), pick(theirs[2], mine[2]))
            )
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


def lane_key(state: SimState) -> tuple[int, ...]:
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
    res = kept_lane_candidates(state)
    if res is None:
        res = near_lane_projection(state.xy, state.lane_xy, state.lane_valid)
        remember_lane_candidates(state, res)
    return res


def kept_lane_candidates(
    state: SimState,
) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor] | None:
    """The lane candidates kept on ``state`` if they are still its own, else ``None``."""
    memo = state.__dict__.get("_lane_candidates")
    if memo is not None and memo[0] == lane_key(state):
        return memo[1]
    return None


def remember_lane_candidates(
    state: SimState, res: tuple[PolylineProjection, torch.Tensor, torch.Tensor]
) -> None:
    """Keep ``res`` on ``state`` as its :func:`lane_candidates` (the step computes them)."""
    # the key holds ids: keep the keyed tensors alive with it (they are fields anyway)
    object.__setattr__(state, "_lane_candidates", (lane_key(state), res))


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
    return off_road_mask(
        state.xy,
        state.valid,
        state.lane_xy,
        state.lane_width,
        state.lane_valid,
        margin,
        lane_candidates(state),
    )
