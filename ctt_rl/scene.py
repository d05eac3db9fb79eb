"""Scene data model: frozen, typed, padded tensor dataclasses.

A :class:`Scene` holds one traffic window: the tracks of up to ``N`` agents over ``T``
frames (``num_hist`` history frames, the last of which is the current frame, then the
future), and up to ``M`` lane segments of ``P`` resampled points with their lane-graph
relations. A :class:`SceneBatch` holds ``B`` scenes padded to common sizes.

Every tensor field declares its shape with named dimensions (``B`` batch, ``N`` agents,
``T`` frames, ``M`` lanes, ``P`` lane points) and its dtype; construction validates
both, checks that named dimensions agree across fields and that float values are finite,
so a mis-shaped scene fails where it is made. Padded entries are zero (ids ``-1``) and
flagged by the ``valid`` masks.

Coordinates are a right-handed world frame: ``x`` east/forward, ``y`` north/left,
headings counterclockwise from ``+x`` [rad].

Generic operations (``.to()``, indexing, :func:`collate`) loop over
``dataclasses.fields`` so adding a field needs no other change.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import torch

__all__ = [
    "AgentType",
    "LaneRelation",
    "LANE_FEATURES",
    "Scene",
    "SceneBatch",
    "SceneValidationError",
    "collate",
]


class AgentType(enum.IntEnum):
    """Agent categories (``agent_type`` values)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    OTHER = 3


class LaneRelation(enum.IntEnum):
    """Relation of lane segment ``j`` to lane segment ``i`` in ``lane_relation[i, j]``.

    ``NEXT``: ``j`` continues ``i`` (j starts where i ends); ``PREVIOUS``: the reverse;
    ``LEFT`` / ``RIGHT``: ``j`` is the adjacent same-direction lane to the left / right of
    ``i`` (left = counterclockwise side of the driving direction).
    """

    NONE = 0
    NEXT = 1
    PREVIOUS = 2
    LEFT = 3
    RIGHT = 4


LANE_FEATURES: tuple[str, ...] = ("x", "y", "sin", "cos")
"""Named channels of ``Scene.lane_xysc``: position [m] and unit heading of each point."""


class SceneValidationError(ValueError):
    """A scene tensor has the wrong shape, dtype or a non-finite value."""


def _tfield(*spec: str | int, dtype: torch.dtype, pad: float | int | bool = 0) -> Any:
    """Declare a tensor field with its trailing shape ``spec`` (named or fixed dims)."""
    return field(metadata={"spec": spec, "dtype": dtype, "pad": pad})


T_ = TypeVar("T_", bound="Scene")


@dataclass(frozen=True)
class Scene:
    """One traffic window (unbatched). Agent 0 is the ego.

    Attributes:
        agent_xy: ``(N, T, 2)`` float32 [m] positions (box centres).
        agent_heading: ``(N, T)`` float32 [rad] headings.
        agent_speed: ``(N, T)`` float32 [m/s] signed longitudinal speed.
        agent_valid: ``(N, T)`` bool, the agent is observed at that frame.
        agent_length: ``(N,)`` float32 [m] box length.
        agent_width: ``(N,)`` float32 [m] box width.
        agent_type: ``(N,)`` int64 :class:`AgentType` values.
        agent_id: ``(N,)`` int64 id of the agent in its source log (``-1`` padding).
        lane_xysc: ``(M, P, 4)`` float32 resampled centreline points, channels
            :data:`LANE_FEATURES` (``x, y`` [m], ``sin, cos`` of the heading).
        lane_width: ``(M,)`` float32 [m] lane width.
        lane_valid: ``(M,)`` bool, the segment exists (padding is ``False``).
        lane_id: ``(M,)`` int64 id of the segment in its map (``-1`` padding).
        lane_source_id: ``(M,)`` int64 id of the source lane the segment was cut from
            (CommonRoad lanelet id, or the index of the highway-env lane).
        lane_relation: ``(M, M)`` int64 :class:`LaneRelation` of ``j`` w.r.t. ``i``.
        t0: ``()`` float32 [s] time of the current frame in the source log.
        dt: [s] time between frames.
        num_hist: history frames including the current one; frame ``num_hist - 1`` is
            the current frame.
    """

    agent_xy: torch.Tensor = _tfield("N", "T", 2, dtype=torch.float32)
    agent_heading: torch.Tensor = _tfield("N", "T", dtype=torch.float32)
    agent_speed: torch.Tensor = _tfield("N", "T", dtype=torch.float32)
    agent_valid: torch.Tensor = _tfield("N", "T", dtype=torch.bool, pad=False)
    agent_length: torch.Tensor = _tfield("N", dtype=torch.float32)
    agent_width: torch.Tensor = _tfield("N", dtype=torch.float32)
    agent_type: torch.Tensor = _tfield("N", dtype=torch.int64)
    agent_id: torch.Tensor = _tfield("N", dtype=torch.int64, pad=-1)
    lane_xysc: torch.Tensor = _tfield("M", "P", 4, dtype=torch.float32)
    lane_width: torch.Tensor = _tfield("M", dtype=torch.float32)
    lane_valid: torch.Tensor = _tfield("M", dtype=torch.bool, pad=False)
    lane_id: torch.Tensor = _tfield("M", dtype=torch.int64, pad=-1)
    lane_source_id: torch.Tensor = _tfield("M", dtype=torch.int64, pad=-1)
    lane_relation: torch.Tensor = _tfield("M", "M", dtype=torch.int64)
    t0: torch.Tensor = _tfield(dtype=torch.float32)
    dt: float = 0.2
    num_hist: int = 6

    BATCHED: ClassVar[bool] = False

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        lead = 1 if self.BATCHED else 0
        batch: int | None = None
        for f in self.tensor_fields():
            value = getattr(self, f.name)
            spec, dtype = f.metadata["spec"], f.metadata["dtype"]
            if not isinstance(value, torch.Tensor):
                raise SceneValidationError(
                    f"{type(self).__name__}.{f.name}: expected a torch.Tensor, "
                    f"got {type(value).__name__}"
                )
            if value.dtype != dtype:
                raise SceneValidationError(
                    f"{type(self).__name__}.{f.name}: dtype {value.dtype}, expected {dtype}"
                )
            want = ("B",) * lead + tuple(spec)
            if value.dim() != len(want):
                raise SceneValidationError(
                    f"{type(self).__name__}.{f.name}: shape {tuple(value.shape)} does not "
                    f"match {want}"
                )
            for name, size in zip(want, value.shape, strict=True):
                if isinstance(name, int):
                    if size != name:
                        raise SceneValidationError(
                            f"{type(self).__name__}.{f.name}: shape {tuple(value.shape)} "
                            f"does not match {want}"
                        )
                    continue
                if name == "B":
                    batch = size if batch is None else batch
                    if size != batch:
                        raise SceneValidationError(
                            f"{type(self).__name__}.{f.name}: batch size {size} != {batch}"
                        )
                    continue
                if dims.setdefault(name, size) != size:
                    raise SceneValidationError(
                        f"{type(self).__name__}.{f.name}: dimension {name}={size} disagrees "
                        f"with {name}={dims[name]} of an earlier field"
                    )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                bad = int((~torch.isfinite(value)).sum())
                raise SceneValidationError(
                    f"{type(self).__name__}.{f.name}: {bad} non-finite value(s) (NaN/inf); "
                    "fill padding with zeros and mark it invalid instead"
                )
        if not 1 <= self.num_hist <= dims["T"]:
            raise SceneValidationError(f"num_hist={self.num_hist} must be in [1, T={dims['T']}]")
        if not self.dt > 0:
            raise SceneValidationError(f"dt={self.dt} must be positive")
        if dims.get("P", 2) < 2:
            raise SceneValidationError("lane polylines need at least 2 points (P >= 2)")

    # ------------------------------------------------------------------ introspection
    @classmethod
    def tensor_fields(cls) -> list[dataclasses.Field]:
        """The dataclass fields that hold tensors (those with a shape spec)."""
        return [f for f in dataclasses.fields(cls) if "spec" in f.metadata]

    @classmethod
    def static_fields(cls) -> list[dataclasses.Field]:
        """The plain (non-tensor) fields, equal across the scenes of a batch."""
        return [f for f in dataclasses.fields(cls) if "spec" not in f.metadata]

    @property
    def num_agents(self) -> int:
        """``N``, padded agent count."""
        return self.agent_valid.shape[-2]

    @property
    def num_frames(self) -> int:
        """``T``, frames per track."""
        return self.agent_valid.shape[-1]

    @property
    def num_fut(self) -> int:
        """Future frames after the current one."""
        return self.num_frames - self.num_hist

    @property
    def num_lanes(self) -> int:
        """``M``, padded lane-segment count."""
        return self.lane_valid.shape[-1]

    @property
    def current(self) -> int:
        """Index of the current frame along ``T``."""
        return self.num_hist - 1

    @property
    def lane_xy(self) -> torch.Tensor:
        """``(..., M, P, 2)`` lane points [m]."""
        return self.lane_xysc[..., :2]

    @property
    def lane_heading(self) -> torch.Tensor:
        """``(..., M, P)`` lane heading at every point [rad]."""
        return torch.atan2(self.lane_xysc[..., 2], self.lane_xysc[..., 3])

    @property
    def agent_present(self) -> torch.Tensor:
        """``(..., N)`` bool, the agent is valid in at least one frame."""
        return self.agent_valid.any(-1)

    # ------------------------------------------------------------------ generic ops
    def replace(self: T_, **changes: Any) -> T_:
        """Return a copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def map_tensors(self: T_, fn: Any) -> T_:
        """Apply ``fn(tensor) -> tensor`` to every tensor field."""
        return dataclasses.replace(
            self, **{f.name: fn(getattr(self, f.name)) for f in self.tensor_fields()}
        )

    def to(self: T_, *args: Any, **kwargs: Any) -> T_:
        """Move or cast every tensor like ``torch.Tensor.to`` (dtypes are kept)."""
        if any(isinstance(a, torch.dtype) for a in args) or "dtype" in kwargs:
            raise TypeError("Scene.to() moves devices only; dtypes are fixed by the schema")
        return self.map_tensors(lambda t: t.to(*args, **kwargs))

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensor fields by name (for saving)."""
        return {f.name: getattr(self, f.name) for f in self.tensor_fields()}

    def statics(self) -> dict[str, Any]:
        """The static fields by name (for saving)."""
        return {f.name: getattr(self, f.name) for f in self.static_fields()}

    def _resized(
        self, value: torch.Tensor, spec: tuple, sizes: dict[str, int], verb: str
    ) -> list[int]:
        """``value``'s shape with the named dimensions of ``sizes`` set.

        ``verb`` ``"pad"`` may only grow them, ``"crop"`` only shrink them; ``ValueError``
        otherwise.
        """
        lead = 1 if self.BATCHED else 0
        target = list(value.shape)
        for k, name in enumerate(spec):
            if isinstance(name, str) and name in sizes:
                have = value.shape[lead + k]
                if (sizes[name] < have) if verb == "pad" else (sizes[name] > have):
                    raise ValueError(f"cannot {verb} {name} from {have} to {sizes[name]}")
                target[lead + k] = sizes[name]
        return target

    def pad(self: T_, **sizes: int) -> T_:
        """Pad named dimensions (``N``, ``T``, ``M``) up to ``sizes`` with padding values.

        Raises:
            ValueError: if a requested size is smaller than the current one.
        """
        out = {}
        for f in self.tensor_fields():
            value = getattr(self, f.name)
            target = self._resized(value, f.metadata["spec"], sizes, "pad")
            if list(value.shape) != target:
                new = torch.full(target, f.metadata["pad"], dtype=value.dtype, device=value.device)
                new[tuple(slice(0, s) for s in value.shape)] = value
                value = new
            out[f.name] = value
        return dataclasses.replace(self, **out)

    def crop(self: T_, **sizes: int) -> T_:
        """Keep the first ``sizes[name]`` entries of named dimensions (``N``, ``T``, ``M``).

        The inverse of :meth:`pad`.

        Raises:
            ValueError: if a requested size is larger than the current one.
        """
        out = {}
        for f in self.tensor_fields():
            value = getattr(self, f.name)
            target = self._resized(value, f.metadata["spec"], sizes, "crop")
            out[f.name] = value[tuple(slice(0, s) for s in target)]
        return dataclasses.replace(self, **out)


@dataclass(frozen=True)
class SceneBatch(Scene):
    """``B`` scenes padded to common ``N``, ``T``, ``M``: every tensor gains a leading ``B``.

    Index with an int to get a :class:`Scene`, with a slice / index tensor / bool mask to
    get a smaller :class:`SceneBatch`.
    """

    BATCHED: ClassVar[bool] = True

    @property
    def batch_size(self) -> int:
        """``B``."""
        return self.agent_valid.shape[0]

    def __len__(self) -> int:
        return self.batch_size

    def __getitem__(self, index: int | slice | Sequence[int] | torch.Tensor) -> Scene:
        if isinstance(index, int):
            if not -self.batch_size <= index < self.batch_size:
                raise IndexError(f"scene {index} out of range for batch of {self.batch_size}")
            return Scene(**{k: v[index] for k, v in self.tensors().items()}, **self.statics())
        if not isinstance(index, slice):
            index = torch.as_tensor(index)
        return dataclasses.replace(self, **{k: v[index] for k, v in self.tensors().items()})

    def scenes(self) -> list[Scene]:
        """Split into a list of unbatched scenes."""
        return [self[i] for i in range(self.batch_size)]


def collate(scenes: Sequence[Scene]) -> SceneBatch:
    """Stack scenes (or batches) of different sizes into one padded :class:`SceneBatch`.

    ``N``, ``T`` and ``M`` are padded to the largest; ``P``, ``dt`` and ``num_hist`` must
    agree.

    Raises:
        ValueError: on an empty list or scenes whose static fields or ``P`` differ.
    """
    if not scenes:
        raise ValueError("collate() needs at least one scene")
    parts: list[SceneBatch] = []
    for s in scenes:
        if isinstance(s, SceneBatch):
            parts.append(s)
        else:
            parts.append(
                SceneBatch(**{k: v.unsqueeze(0) for k, v in s.tensors().items()}, **s.statics())
            )
    statics = parts[0].statics()
    for k, p in enumerate(parts):
        if p.statics() != statics:
            raise ValueError(f"scene {k} has {p.statics()}, expected {statics}")
        if p.lane_xysc.shape[-2] != parts[0].lane_xysc.shape[-2]:
            raise ValueError(
                f"scene {k} has {p.lane_xysc.shape[-2]} points per lane, "
                f"expected {parts[0].lane_xysc.shape[-2]}"
            )
    sizes = {
        "N": max(p.num_agents for p in parts),
        "T": max(p.num_frames for p in parts),
        "M": max(p.num_lanes for p in parts),
    }
    padded = [p.pad(**sizes) for p in parts]
    return SceneBatch(
        **{
            f.name: torch.cat([getattr(p, f.name) for p in padded], 0)
            for f in Scene.tensor_fields()
        },
        **statics,
    )
