"""Scene modes as plain text, and a parser back to mode factors.

A scene mode (see :mod:`ctt_rl.modes`) is one *final-lane* factor per agent (a lane
index in ``[0, M]``, ``M`` = null / no lane) and one *a2a* :class:`~ctt_rl.modes.Homotopy`
factor per unordered agent pair. This module writes those factors as English sentences
that a person or a language model can read and write (:func:`describe_scene_mode`), and
parses such text back (:func:`parse_scene_mode`) into :class:`ModeConstraints`, a
partial assignment of the factors that :meth:`ModeConstraints.to_factors` turns into the
tensor format of the predictor's ``condition=`` argument.

Names: agent ``0`` is ``ego``, agent ``k > 0`` is ``agent k``; lanes are named by their
lane *id* (``lane_id[m]``), never by their index: ``lane 12``.

Grammar (case-insensitive; any run of whitespace separates words). A text is a list of
*statements*, separated by ``.``, ``;``, newlines, ``,`` or the word ``and``::

    text       := statement (SEP statement)*
    AGENT      := "ego" | "the ego" | "ego vehicle" | "ego car" | "agent" INT
    START      := "its" ["start" | "starting" | "current" | "initial" | "own"] "lane"
    SIDE       := "left" | "right"
    DIR        := "clockwise" | "cw"
                | "counterclockwise" | "counter-clockwise" | "anticlockwise"
                | "anti-clockwise" | "ccw"
    END        := ("ends" | "will end" | "should end" | "must end" | "finishes")
                  ["up"] ("on" | "in")

    # final-lane factor, explicit (the form :func:`describe_scene_mode` writes)
    AGENT END "lane" INT [","] [CLAUSE]
    CLAUSE     := START                                  # "..., its start lane"
                | ("which" | "that") "continues" START   # "..., which continues ..."
                | "a continuation of" START
                | ["the"] "lane" ["to the"] SIDE "of" START
    AGENT END "no lane" | AGENT "ends off" ["the"] ("lane" | "lanes" | "road" | "map")

    # final-lane factor, relational (resolved with start_lane / lane_relation)
    AGENT END ["the"] "lane" ["to the"] SIDE "of" START
    AGENT END (START | "a continuation of" START)
    AGENT ("keeps" | "follows" | "stays in/on" | "remains in/on" | "continues in/on")
          (START | "lane")
    AGENT ("changes" | "switches" | "moves") ["lane" | "lanes"] ["to the"] SIDE ["lane"]

    # a2a factor (symmetric: the order of the two agents does not matter)
    AGENT "passes" AGENT DIR
    PAIR "pass" ("each other" | "one another") DIR
    AGENT ("does not" | "doesn't" | "never") ("pass" | "passes") AGENT        -> S
    PAIR ("do not" | "don't" | "never") "pass" ("each other" | "one another") -> S
    PAIR       := AGENT "and" AGENT | "agents" INT "and" INT

Relational phrases are resolved against ``start_lane`` (each agent's current lane index,
``M`` = none) and ``lane_relation`` (:class:`~ctt_rl.scene.LaneRelation`):

* *keep* ("keeps its lane", "ends on its start lane", ...) means the start lane index
  itself (not one of its ``NEXT`` continuations); it needs ``start_lane`` only.
* *left / right* ("ends on the lane left of its start lane", "changes to the right lane")
  means the lane ``e`` with ``lane_relation[s, e] == LEFT`` / ``RIGHT`` for the start lane
  ``s``; if several lanes qualify, the lowest index is taken. It needs both.

A CLAUSE after an explicit lane id is a gloss: the id decides the factor. The clause is
checked when the context it needs is given (``its start lane``: ``start_lane``; the
others: ``start_lane`` and ``lane_relation``, with the same meaning
:func:`describe_scene_mode` uses) and ignored otherwise.

Every parse failure raises :class:`LanguageError` quoting the offending phrase: a
statement that matches no pattern, an unknown agent or lane id, an agent passing itself,
two statements giving one factor different values, a relational phrase without its
context, or a relation that does not exist in the map.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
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
    "parse_scene_mode",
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
class _Context:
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


def _agent_name(k: int, capital: bool) -> str:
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
        The text; :func:`parse_scene_mode` reads it back to ``constraints``.

    Raises:
        ValueError: a lane index out of ``[0, M]`` or a lane id that is not unique.
    """
    ids = [int(i) for i in torch.as_tensor(lane_id).reshape(-1).tolist()]
    m = len(ids)
    ctx = _Context(m, None, start_lane, lane_relation)
    out: list[str] = []
    for agent, e in constraints.final_lane.items():
        who = _agent_name(agent, capital=True)
        if e == m:
            out.append(f"{who} ends on no lane.")
            continue
        if not 0 <= e < m:
            raise ValueError(f"agent {agent}: final lane index {e} out of [0, {m}]")
        if ids.count(ids[e]) > 1:
            raise ValueError(f"lane id {ids[e]} (index {e}) is not unique; text would be ambiguous")
        out.append(f"{who} ends on lane {ids[e]}{ctx.clause(agent, e)}.")
    for (i, j), h in constraints.a2a.items():
        a, b = _agent_name(i, capital=True), _agent_name(j, capital=False)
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


# --------------------------------------------------------------------------- grammar
_AGENT = r"(?:the\s+)?ego(?:\s+(?:vehicle|car))?|agent\s+#?\d+"
_START = r"its\s+(?:(?:start(?:ing)?|current|initial|own)\s+)?lane"
_END = r"(?:ends|will\s+end|should\s+end|must\s+end|finishes)(?:\s+up)?\s+(?:on|in)"
_DIR = r"(?P<dir>counter[\s-]*clockwise|anti[\s-]*clockwise|ccw|clockwise|cw)"
_EACH = r"(?:each\s+other|one\s+another)"
_NOT = r"(?:does\s+not|doesn['’]t|never)"
_DONT = r"(?:do\s+not|don['’]t|never)"
_LOOKAHEAD = r"(?=\s*(?:$|,|and\b))"


def _ag(name: str) -> str:
    return rf"(?P<{name}>{_AGENT})"


def _side_of(name: str) -> str:
    return rf"(?:the\s+)?lane\s+(?:to\s+the\s+)?(?P<{name}>left|right)\s+of\s+{_START}"


_PAIR = rf"(?:{_ag('a')}\s+and\s+{_ag('b')}|agents\s+#?(?P<a2>\d+)\s+and\s+#?(?P<b2>\d+))"
_CLAUSE = (
    rf"(?:(?P<c_same>{_START})"
    rf"|(?P<c_cont>(?:which|that)\s+continues\s+{_START}|a\s+continuation\s+of\s+{_START})"
    rf"|{_side_of('c_side')})"
)

_SEP = re.compile(r"(?:\s|,|\band\b)*", re.IGNORECASE)
_SENTENCE = re.compile(r"[.;\n]+")

_Assignment = tuple[str, object, int]  # ("lane" | "a2a", key, value)


@dataclass(frozen=True)
class _Rule:
    regex: re.Pattern[str]
    handler: Callable[[_Parser, re.Match[str]], list[_Assignment]]


class _Parser:
    """Turns matched statements into factor assignments."""

    rules: list[_Rule] = []

    def __init__(self, lane_id: torch.Tensor, num_agents: int, ctx: _Context) -> None:
        self.ids: dict[int, list[int]] = {}
        for idx, lid in enumerate(torch.as_tensor(lane_id).reshape(-1).tolist()):
            self.ids.setdefault(int(lid), []).append(idx)
        self.n = num_agents
        self.ctx = ctx
        self.phrase = ""

    # ------------------------------------------------------------------ helpers
    def fail(self, message: str) -> LanguageError:
        return LanguageError(f"{message} in {self.phrase!r}", self.phrase)

    def agent(self, token: str) -> int:
        digits = re.search(r"\d+", token)
        k = int(digits.group()) if digits else 0
        if k >= self.n:
            raise self.fail(f"unknown agent {k} (the scene has {self.n} agents)")
        return k

    def pair(self, m: re.Match[str]) -> tuple[int, int]:
        if m.groupdict().get("a2") is not None:
            i, j = self.agent(m.group("a2")), self.agent(m.group("b2"))
        else:
            i, j = self.agent(m.group("a")), self.agent(m.group("b"))
        if i == j:
            raise self.fail(f"{_agent_name(i, False)} cannot pass itself")
        return (min(i, j), max(i, j))

    def lane(self, lid: str) -> int:
        idx = self.ids.get(int(lid), [])
        if not idx:
            raise self.fail(f"unknown lane id {lid}")
        if len(idx) > 1:
            raise self.fail(f"lane id {lid} is ambiguous (lane indices {idx})")
        return idx[0]

    def start(self, agent: int) -> int:
        if self.ctx.start is None:
            raise self.fail("a relational phrase needs start_lane")
        s = self.ctx.start_of(agent)
        if s == self.ctx.m:
            raise self.fail(f"{_agent_name(agent, False)} has no start lane")
        return s

    def side_lane(self, agent: int, word: str) -> int:
        s = self.start(agent)
        if self.ctx.rel is None:
            raise self.fail("a relational phrase needs lane_relation")
        side = LaneRelation.LEFT if word.lower() == "left" else LaneRelation.RIGHT
        cands = [e for e in range(self.ctx.m) if self.ctx.rel[s][e] == side]
        if not cands:
            raise self.fail(
                f"there is no lane {word.lower()} of {_agent_name(agent, False)}'s start lane"
            )
        return cands[0]

    # ------------------------------------------------------------------ handlers
    def lane_explicit(self, m: re.Match[str]) -> list[_Assignment]:
        k = self.agent(m.group("a"))
        e = self.lane(m.group("lid"))
        ctx, who = self.ctx, _agent_name(k, False)
        if m.group("c_same") and ctx.start is not None and ctx.start_of(k) != e:
            raise self.fail(f"lane {m.group('lid')} is not {who}'s start lane")
        needs_rel = m.group("c_cont") or m.group("c_side")
        if needs_rel and ctx.start is not None and ctx.rel is not None and ctx.cont is not None:
            s = ctx.start_of(k)
            if s == ctx.m:
                raise self.fail(f"{who} has no start lane")
            if m.group("c_cont") and not ctx.cont[s][e]:
                raise self.fail(f"lane {m.group('lid')} does not continue {who}'s start lane")
            if m.group("c_side"):
                word = m.group("c_side").lower()
                side = LaneRelation.LEFT if word == "left" else LaneRelation.RIGHT
                if not ctx.side_of(s, e, side):
                    raise self.fail(f"lane {m.group('lid')} is not {word} of {who}'s start lane")
        return [("lane", k, e)]

    def lane_null(self, m: re.Match[str]) -> list[_Assignment]:
        return [("lane", self.agent(m.group("a")), self.ctx.m)]

    def lane_side(self, m: re.Match[str]) -> list[_Assignment]:
        k = self.agent(m.group("a"))
        return [("lane", k, self.side_lane(k, m.group("side")))]

    def lane_keep(self, m: re.Match[str]) -> list[_Assignment]:
        k = self.agent(m.group("a"))
        return [("lane", k, self.start(k))]

    def passes(self, m: re.Match[str]) -> list[_Assignment]:
        key = self.pair(m)
        d = re.sub(r"[\s-]", "", m.group("dir").lower())
        h = Homotopy.CCW if d in ("counterclockwise", "anticlockwise", "ccw") else Homotopy.CW
        return [("a2a", key, int(h))]

    def no_pass(self, m: re.Match[str]) -> list[_Assignment]:
        return [("a2a", self.pair(m), int(Homotopy.S))]


def _rule(pattern: str, handler: Callable[[_Parser, re.Match[str]], list[_Assignment]]) -> _Rule:
    return _Rule(re.compile(pattern + _LOOKAHEAD, re.IGNORECASE), handler)


_Parser.rules = [
    _rule(
        rf"{_ag('a')}\s+{_END}\s+lane\s+#?(?P<lid>-?\d+)(?:\s*,?\s*{_CLAUSE})?",
        _Parser.lane_explicit,
    ),
    _rule(
        rf"{_ag('a')}\s+(?:{_END}\s+no\s+lane|ends\s+off[\s-]+(?:the\s+)?(?:lanes?|road|map))",
        _Parser.lane_null,
    ),
    _rule(rf"{_ag('a')}\s+{_END}\s+{_side_of('side')}", _Parser.lane_side),
    _rule(
        rf"{_ag('a')}\s+(?:changes|switches|moves)\s+(?:lanes?\s+)?(?:to\s+the\s+)?"
        rf"(?P<side>left|right)(?:\s+lane)?",
        _Parser.lane_side,
    ),
    _rule(
        rf"{_ag('a')}\s+{_END}\s+(?:{_START}|a\s+continuation\s+of\s+{_START})",
        _Parser.lane_keep,
    ),
    _rule(
        rf"{_ag('a')}\s+(?:keeps|follows|(?:stays|remains|continues)\s+(?:in|on))\s+"
        rf"(?:{_START}|lane)",
        _Parser.lane_keep,
    ),
    _rule(rf"{_ag('a')}\s+passes\s+{_ag('b')}\s+{_DIR}", _Parser.passes),
    _rule(rf"{_PAIR}\s+pass\s+{_EACH}\s+{_DIR}", _Parser.passes),
    _rule(rf"{_ag('a')}\s+{_NOT}\s+pass(?:es)?\s+{_ag('b')}", _Parser.no_pass),
    _rule(rf"{_PAIR}\s+{_DONT}\s+pass\s+{_EACH}", _Parser.no_pass),
]


# --------------------------------------------------------------------------- parse
def parse_scene_mode(
    text: str,
    lane_id: torch.Tensor,
    *,
    num_agents: int,
    start_lane: torch.Tensor | None = None,
    lane_relation: torch.Tensor | None = None,
) -> ModeConstraints:
    """Parse a scene-mode text (grammar in the module docstring) into constraints.

    Args:
        text: the statements; ``""`` gives empty constraints.
        lane_id: ``(M,)`` int64 lane index -> id.
        num_agents: ``N``; agents ``>= N`` are unknown.
        start_lane: optional ``(N,)`` int64 start lane index per agent (``M`` = none),
            needed by relational phrases.
        lane_relation: optional ``(M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`,
            needed by left / right phrases.

    Returns:
        :class:`ModeConstraints` with the stated factors (lane indices, not ids).

    Raises:
        LanguageError: the text cannot be parsed, names an unknown agent or lane, is
            contradictory, or uses a relation that is missing or does not exist; the
            message quotes the offending phrase.
        ValueError: ``start_lane`` / ``lane_relation`` have the wrong shape.
    """
    m = int(torch.as_tensor(lane_id).numel())
    parser = _Parser(lane_id, num_agents, _Context(m, num_agents, start_lane, lane_relation))
    lanes: dict[int, tuple[int, str]] = {}
    pairs: dict[tuple[int, int], tuple[int, str]] = {}
    for sentence in _SENTENCE.split(text):
        pos = _SEP.match(sentence).end()
        while pos < len(sentence):
            best: tuple[re.Match[str], _Rule] | None = None
            for rule in _Parser.rules:
                hit = rule.regex.match(sentence, pos)
                if hit and (best is None or hit.end() > best[0].end()):
                    best = (hit, rule)
            if best is None:
                phrase = sentence[pos:].split(",")[0].strip()
                raise LanguageError(f"cannot parse {phrase!r}: no statement matches", phrase)
            hit, rule = best
            parser.phrase = hit.group(0).strip()
            for kind, key, value in rule.handler(parser, hit):
                store: dict = lanes if kind == "lane" else pairs
                old = store.setdefault(key, (value, parser.phrase))
                if old[0] != value:
                    raise LanguageError(f"{parser.phrase!r} contradicts {old[1]!r}", parser.phrase)
            pos = _SEP.match(sentence, hit.end()).end()
    return ModeConstraints(
        final_lane={k: v for k, (v, _) in lanes.items()},
        a2a={k: Homotopy(v) for k, (v, _) in pairs.items()},
    )
