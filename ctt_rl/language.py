"""Scene modes as plain text.

A scene mode (see :mod:`ctt_rl.modes`) is one *final-lane* factor per agent (a lane
index in ``[0, M]``, ``M`` = null / no lane) and one *a2a* :class:`~ctt_rl.modes.Homotopy`
factor per unordered agent pair. This module writes those factors as English sentences
that a person or a language model can read and write (:func:`describe_scene_mode`);
:func:`ctt_rl.language_parser.parse_scene_mode` parses such text back into
:class:`ModeConstraints`, a partial assignment of the factors that
:meth:`ModeConstraints.to_factors` turns into the tensor format of the predictor's
``condition=`` argument.

Names: agent ``0`` is ``ego``, agent ``k > 0`` is ``agent k``; lanes are named by their
lane *id* (``lane_id[m]``), never by their index: ``lane 12``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import torch

from ctt_rl.modes import Homotopy, lane_continuation
from ctt_rl.scene import LaneRelation

__all__ = [
    "UNCONSTRAINED",
    "LanguageError",
    "ModeConstraints",
    "constraints_from_factors",
    "describe_constraints",
    "describe_scene_mode",
    "LaneContext",
    "agent_name",
]

UNCONSTRAINED = -1
"""Value of an unconstrained factor in :meth:`ModeConstraints.to_factors`."""


class LanguageError(ValueError):
    """A scene-mode text cannot be parsed.

    Attributes:
        phrase: the offending phrase, as written in the text.
    """

    def __init__(self, message: str, phrase: str) -> None:
        super().__init__(message)
        self.phrase = phrase


# --------------------------------------------------------------------------- constraints
@dataclass(frozen=True)
class ModeConstraints:
    """A partial scene mode: the factors a text or a caller constrains.

    Pair keys are normalised to ``(i, j)`` with ``i < j`` and values to
    :class:`~ctt_rl.modes.Homotopy` on construction.

    Attributes:
        final_lane: agent index -> final lane index in ``[0, M]`` (``M`` = null lane).
        a2a: unordered agent pair ``(i, j)``, ``i < j`` -> homotopy class.
    """

    final_lane: dict[int, int] = field(default_factory=dict)
    a2a: dict[tuple[int, int], Homotopy] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lanes: dict[int, int] = {}
        for agent, lane in self.final_lane.items():
            agent, lane = int(agent), int(lane)
            if agent < 0 or lane < 0:
                raise ValueError(f"final_lane {{{agent}: {lane}}}: indices must be >= 0")
            lanes[agent] = lane
        pairs: dict[tuple[int, int], Homotopy] = {}
        for (a, b), value in self.a2a.items():
            i, j = sorted((int(a), int(b)))
            if i < 0 or i == j:
                raise ValueError(f"a2a pair ({a}, {b}): need two distinct agent indices >= 0")
            h = Homotopy(int(value))
            if pairs.setdefault((i, j), h) != h:
                raise ValueError(
                    f"a2a pair ({i}, {j}) given both {pairs[(i, j)].name} and {h.name}"
                )
        object.__setattr__(self, "final_lane", lanes)
        object.__setattr__(self, "a2a", pairs)

    def to_factors(
        self, num_agents: int, num_lanes: int, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Dense factor tensors, ``-1`` where unconstrained.

        Args:
            num_agents: ``N``.
            num_lanes: ``M`` (lane indices go up to ``M``, the null lane).
            device: device of the returned tensors (default CPU).

        Returns:
            ``(final_lane, a2a)``: ``(N,)`` int64 lane indices in ``[0, M]`` or ``-1``;
            ``(N, N)`` int64 :class:`~ctt_rl.modes.Homotopy` values or ``-1``, symmetric,
            diagonal ``S``.

        Raises:
            ValueError: an agent index ``>= N`` or a lane index ``> M``.
        """
        final = torch.full((num_agents,), UNCONSTRAINED, dtype=torch.int64)
        for agent, lane in self.final_lane.items():
            if agent >= num_agents:
                raise ValueError(f"final_lane: agent {agent} >= num_agents={num_agents}")
            if lane > num_lanes:
                raise ValueError(f"final_lane: agent {agent} lane {lane} > num_lanes={num_lanes}")
            final[agent] = lane
        a2a = torch.full((num_agents, num_agents), UNCONSTRAINED, dtype=torch.int64)
        a2a.fill_diagonal_(int(Homotopy.S))
        for (i, j), h in self.a2a.items():
            if j >= num_agents:
                raise ValueError(f"a2a: pair ({i}, {j}) has an agent >= num_agents={num_agents}")
            a2a[i, j] = a2a[j, i] = int(h)
        return final.to(device), a2a.to(device)


def constraints_from_factors(
    final_lane: torch.Tensor,
    a2a: torch.Tensor,
    agents: Iterable[int] | None = None,
    pairs: Iterable[tuple[int, int]] | None = None,
) -> ModeConstraints:
    """Constraints holding the given factors of a (possibly partial) scene mode.

    Entries equal to ``-1`` are skipped, so this inverts :meth:`ModeConstraints.to_factors`.

    Args:
        final_lane: ``(N,)`` int64 lane indices in ``[0, M]`` (or ``-1``).
        a2a: ``(N, N)`` int64 :class:`~ctt_rl.modes.Homotopy` values (or ``-1``),
            symmetric.
        agents: agent indices whose final lane to keep (default all, in order).
        pairs: agent pairs whose a2a factor to keep (default all ``i < j``).

    Returns:
        :class:`ModeConstraints`.

    Raises:
        ValueError: wrong shapes, an index out of range or an asymmetric ``a2a`` entry.
    """
    fl = torch.as_tensor(final_lane).tolist()
    aa = torch.as_tensor(a2a).tolist()
    n = len(fl)
    if len(aa) != n or any(len(row) != n for row in aa):
        raise ValueError(f"a2a must be ({n}, {n}) to match final_lane ({n},)")
    lanes: dict[int, int] = {}
    for k in range(n) if agents is None else agents:
        k = int(k)
        if not 0 <= k < n:
            raise ValueError(f"agent {k} out of range [0, {n})")
        if fl[k] != UNCONSTRAINED:
            lanes[k] = fl[k]
    if pairs is None:
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    hom: dict[tuple[int, int], Homotopy] = {}
    for a, b in pairs:
        i, j = sorted((int(a), int(b)))
        if not (0 <= i < j < n):
            raise ValueError(f"pair ({a}, {b}) is not two distinct agents in [0, {n})")
        if aa[i][j] != aa[j][i]:
            raise ValueError(f"a2a is not symmetric at ({i}, {j}): {aa[i][j]} != {aa[j][i]}")
        if aa[i][j] != UNCONSTRAINED:
            hom[(i, j)] = Homotopy(aa[i][j])
    return ModeConstraints(final_lane=lanes, a2a=hom)


# --------------------------------------------------------------------------- context
class LaneContext:
    """Start lanes and lane relations as python lists, with the NEXT closure."""

    def __init__(
        self,
        num_lanes: int,
        num_agents: int | None,
        start_lane: torch.Tensor | None,
        lane_relation: torch.Tensor | None,
    ) -> None:
        self.m = num_lanes
        self.start: list[int] | None = None
        self.rel: list[list[int]] | None = None
        self.cont: list[list[bool]] | None = None
        if start_lane is not None:
            self.start = [int(s) for s in torch.as_tensor(start_lane).reshape(-1).tolist()]
            if num_agents is not None and len(self.start) != num_agents:
                raise ValueError(f"start_lane has {len(self.start)} entries, expected {num_agents}")
            if any(not 0 <= s <= num_lanes for s in self.start):
                raise ValueError(f"start_lane values must be in [0, {num_lanes}]")
        if lane_relation is not None:
            rel = torch.as_tensor(lane_relation)
            if tuple(rel.shape) != (num_lanes, num_lanes):
                raise ValueError(
                    f"lane_relation shape {tuple(rel.shape)}, expected ({num_lanes}, {num_lanes})"
                )
            self.rel = rel.tolist()
            self.cont = lane_continuation(rel.cpu()).tolist()

    def start_of(self, agent: int) -> int:
        """Start lane index of ``agent`` (``M`` = none); needs ``start``."""
        assert self.start is not None
        return self.start[agent] if agent < len(self.start) else self.m

    def side_of(self, s: int, e: int, side: LaneRelation) -> bool:
        """``e`` is ``side`` of ``s`` or of a ``NEXT`` continuation of ``s``."""
        assert self.rel is not None and self.cont is not None
        return any(self.cont[s][c] and self.rel[c][e] == side for c in range(self.m))

    def clause(self, agent: int, e: int) -> str:
        """Relational clause of an end lane ``e`` (``""`` if none or no context)."""
        if self.start is None or self.rel is None or self.cont is None or e == self.m:
            return ""
        s = self.start_of(agent)
        if s == self.m:
            return ""
        if e == s:
            return ", its start lane"
        if self.cont[s][e]:
            return ", which continues its start lane"
        for side, word in ((LaneRelation.LEFT, "left"), (LaneRelation.RIGHT, "right")):
            if self.rel[s][e] == side:
                return f", the lane {word} of its start lane"
        for side, word in ((LaneRelation.LEFT, "left"), (LaneRelation.RIGHT, "right")):
            if self.side_of(s, e, side):
                return f", the lane {word} of its start lane"
        return ""


def agent_name(k: int, capital: bool) -> str:
    """``ego`` / ``Ego`` for agent 0, ``agent k`` / ``Agent k`` otherwise."""
    if k == 0:
        return "Ego" if capital else "ego"
    return f"{'Agent' if capital else 'agent'} {k}"


# --------------------------------------------------------------------------- describe
def describe_constraints(
    constraints: ModeConstraints,
    lane_id: torch.Tensor,
    *,
    start_lane: torch.Tensor | None = None,
    lane_relation: torch.Tensor | None = None,
    sep: str = " ",
) -> str:
    """Write constraints as sentences, one per factor (final lanes first, dict order).

    Args:
        constraints: the factors to describe.
        lane_id: ``(M,)`` int64 lane index -> id.
        start_lane: optional ``(N,)`` int64 start lane index per agent (``M`` = none).
        lane_relation: optional ``(M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`;
            with ``start_lane`` it adds a relational clause to final-lane sentences.
        sep: string between sentences.

    Returns:
        The text; :func:`~ctt_rl.language_parser.parse_scene_mode` reads it back to ``constraints``.

    Raises:
        ValueError: a lane index out of ``[0, M]`` or a lane id that is not unique.
    """
    ids = [int(i) for i in torch.as_tensor(lane_id).reshape(-1).tolist()]
    m = len(ids)
    ctx = LaneContext(m, None, start_lane, lane_relation)
    out: list[str] = []
    for agent, e in constraints.final_lane.items():
        who = agent_name(agent, capital=True)
        if e == m:
            out.append(f"{who} ends on no lane.")
            continue
        if not 0 <= e < m:
            raise ValueError(f"agent {agent}: final lane index {e} out of [0, {m}]")
        if ids.count(ids[e]) > 1:
            raise ValueError(f"lane id {ids[e]} (index {e}) is not unique; text would be ambiguous")
        out.append(f"{who} ends on lane {ids[e]}{ctx.clause(agent, e)}.")
    for (i, j), h in constraints.a2a.items():
        a, b = agent_name(i, capital=True), agent_name(j, capital=False)
        if h == Homotopy.S:
            out.append(f"{a} and {b} do not pass each other.")
        else:
            word = "clockwise" if h == Homotopy.CW else "counterclockwise"
            out.append(f"{a} passes {b} {word}.")
    return sep.join(out)


def describe_scene_mode(
    final_lane: torch.Tensor,
    a2a: torch.Tensor,
    lane_id: torch.Tensor,
    *,
    start_lane: torch.Tensor | None = None,
    lane_relation: torch.Tensor | None = None,
    agents: Iterable[int] | None = None,
    pairs: Iterable[tuple[int, int]] | None = None,
    sep: str = " ",
) -> str:
    """Describe a scene mode in plain English, one sentence per factor.

    Examples of the sentences: ``"Agent 3 ends on lane 12, the lane left of its start
    lane."``, ``"Ego ends on lane 7, its start lane."``, ``"Agent 2 ends on lane 9, which
    continues its start lane."``, ``"Agent 5 ends on no lane."``, ``"Ego passes agent 3
    counterclockwise."``, ``"Ego and agent 2 do not pass each other."``.

    The relational clause (only with ``start_lane`` and ``lane_relation``) says whether the
    end lane is the start lane, a ``NEXT`` continuation of it (transitive), or the
    ``LEFT`` / ``RIGHT`` neighbour of the start lane or of one of its continuations;
    otherwise there is no clause.

    Args:
        final_lane: ``(N,)`` int64 lane indices in ``[0, M]`` (``M`` = null).
        a2a: ``(N, N)`` int64 :class:`~ctt_rl.modes.Homotopy`, symmetric.
        lane_id: ``(M,)`` int64 lane index -> id.
        start_lane: optional ``(N,)`` int64 current lane index per agent (``M`` = none).
        lane_relation: optional ``(M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        agents: agents whose final lane to describe (default all).
        pairs: agent pairs whose homotopy to describe (default all ``i < j``, ``S``
            included).
        sep: string between sentences.

    Returns:
        The text.

    Raises:
        ValueError: inconsistent shapes, out-of-range indices or a non-unique lane id.
    """
    constraints = constraints_from_factors(final_lane, a2a, agents, pairs)
    return describe_constraints(
        constraints, lane_id, start_lane=start_lane, lane_relation=lane_relation, sep=sep
    )
