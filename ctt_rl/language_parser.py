"""A parser from plain-text scene modes to mode factors (:func:`parse_scene_mode`).

It reads the sentences :func:`ctt_rl.language.describe_scene_mode` writes, and more,
into :class:`~ctt_rl.language.ModeConstraints`.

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

    # final-lane factor, explicit (the form :func:`~ctt_rl.language.describe_scene_mode` writes)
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
:func:`~ctt_rl.language.describe_scene_mode` uses) and ignored otherwise.

Every parse failure raises :class:`LanguageError` quoting the offending phrase: a
statement that matches no pattern, an unknown agent or lane id, an agent passing itself,
two statements giving one factor different values, a relational phrase without its
context, or a relation that does not exist in the map.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ctt_rl.language import LaneContext, LanguageError, ModeConstraints, agent_name
from ctt_rl.modes import Homotopy
from ctt_rl.scene import LaneRelation

__all__ = ["parse_scene_mode"]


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

    def __init__(self, lane_id: torch.Tensor, num_agents: int, ctx: LaneContext) -> None:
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
            raise self.fail(f"{agent_name(i, False)} cannot pass itself")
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
            raise self.fail(f"{agent_name(agent, False)} has no start lane")
        return s

    def side_lane(self, agent: int, word: str) -> int:
        s = self.start(agent)
        if self.ctx.rel is None:
            raise self.fail("a relational phrase needs lane_relation")
        side = LaneRelation.LEFT if word.lower() == "left" else LaneRelation.RIGHT
        cands = [e for e in range(self.ctx.m) if self.ctx.rel[s][e] == side]
        if not cands:
            raise self.fail(
                f"there is no lane {word.lower()} of {agent_name(agent, False)}'s start lane"
            )
        return cands[0]

    # ------------------------------------------------------------------ handlers
    def lane_explicit(self, m: re.Match[str]) -> list[_Assignment]:
        k = self.agent(m.group("a"))
        e = self.lane(m.group("lid"))
        ctx, who = self.ctx, agent_name(k, False)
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
    parser = _Parser(lane_id, num_agents, LaneContext(m, num_agents, start_lane, lane_relation))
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
