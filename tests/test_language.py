import pytest
import torch

from ctt_rl.language import (
    LanguageError,
    ModeConstraints,
    constraints_from_factors,
    describe_constraints,
    describe_scene_mode,
)
from ctt_rl.language_parser import parse_scene_mode
from ctt_rl.modes import Homotopy
from ctt_rl.scene import LaneRelation as R

S, CW, CCW = Homotopy.S, Homotopy.CW, Homotopy.CCW


def random_mode(n: int, m: int, g: torch.Generator) -> tuple[torch.Tensor, ...]:
    final = torch.randint(0, m + 1, (n,), generator=g)
    a2a = torch.triu(torch.randint(0, 3, (n, n), generator=g), 1)
    a2a = a2a + a2a.T
    lane_id = torch.randperm(1000, generator=g)[:m] + 1
    return final, a2a, lane_id


# ----------------------------------------------------------------- hand-built map
# lane 0 (id 100) -NEXT-> lane 1 (id 101); lane 2 (id 102) is left of lane 1 only.
LANE_ID = torch.tensor([100, 101, 102])
REL = torch.zeros(3, 3, dtype=torch.int64)
REL[0, 1], REL[1, 0] = R.NEXT, R.PREVIOUS
REL[1, 2], REL[2, 1] = R.LEFT, R.RIGHT
#                        ego a1 a2 a3 a4 a5 a6 a7
START = torch.tensor([0, 2, 0, 0, 1, 3, 1, 1])
FINAL = torch.tensor([2, 1, 1, 0, 0, 1, 3, 2])
N = len(START)


def ctx() -> dict:
    return {"num_agents": N, "start_lane": START, "lane_relation": REL}


def no_pairs() -> torch.Tensor:
    return torch.zeros(N, N, dtype=torch.int64)


# ----------------------------------------------------------------- round trip
@pytest.mark.parametrize("n,m", [(1, 0), (1, 1), (2, 3), (5, 4), (9, 12)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_random(n: int, m: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    final, a2a, lane_id = random_mode(n, m, g)
    text = describe_scene_mode(final, a2a, lane_id)
    got = parse_scene_mode(text, lane_id, num_agents=n)
    assert got == constraints_from_factors(final, a2a)
    fl, aa = got.to_factors(n, m)
    assert torch.equal(fl, final)
    assert torch.equal(aa, a2a)


def test_round_trip_covers_null_and_all_classes() -> None:
    g = torch.Generator().manual_seed(3)
    final, a2a, lane_id = random_mode(12, 4, g)
    assert (final == 4).any()
    assert {int(v) for v in a2a[torch.triu_indices(12, 12, 1).unbind()]} == {0, 1, 2}
    text = describe_scene_mode(final, a2a, lane_id, sep="\n")
    assert "ends on no lane." in text
    assert " clockwise." in text and "counterclockwise." in text and "do not pass" in text
    fl, aa = parse_scene_mode(text, lane_id, num_agents=12).to_factors(12, 4)
    assert torch.equal(fl, final) and torch.equal(aa, a2a)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_round_trip_random_with_relations(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    n, m = 8, 6
    final, a2a, lane_id = random_mode(n, m, g)
    rel = torch.randint(0, 5, (m, m), generator=g)
    start = torch.randint(0, m + 1, (n,), generator=g)
    kw = {"start_lane": start, "lane_relation": rel}
    agents, pairs = [5, 0, 3], [(2, 1), (0, 7)]
    text = describe_scene_mode(final, a2a, lane_id, agents=agents, pairs=pairs, **kw)
    got = parse_scene_mode(text, lane_id, num_agents=n, **kw)
    assert got == constraints_from_factors(final, a2a, agents, pairs)
    assert set(got.final_lane) == {0, 3, 5} and set(got.a2a) == {(1, 2), (0, 7)}
    # the explicit ids decide: parsing without context gives the same factors
    assert parse_scene_mode(text, lane_id, num_agents=n) == got


def test_sentences() -> None:
    a2a = no_pairs()
    a2a[0, 3] = a2a[3, 0] = CCW
    a2a[1, 4] = a2a[4, 1] = CW
    pairs = [(0, 3), (1, 4), (0, 2)]
    text = describe_scene_mode(FINAL, a2a, LANE_ID, pairs=pairs, sep="\n")
    assert text.splitlines()[-3:] == [
        "Ego passes agent 3 counterclockwise.",
        "Agent 1 passes agent 4 clockwise.",
        "Ego and agent 2 do not pass each other.",
    ]
    assert text.splitlines()[0] == "Ego ends on lane 102."


# ----------------------------------------------------------------- relational
def test_relational_descriptions() -> None:
    text = describe_scene_mode(
        FINAL, no_pairs(), LANE_ID, start_lane=START, lane_relation=REL, pairs=[], sep="\n"
    )
    assert text.splitlines() == [
        "Ego ends on lane 102, the lane left of its start lane.",  # left of continuation
        "Agent 1 ends on lane 101, the lane right of its start lane.",
        "Agent 2 ends on lane 101, which continues its start lane.",
        "Agent 3 ends on lane 100, its start lane.",
        "Agent 4 ends on lane 100.",  # PREVIOUS: no clause
        "Agent 5 ends on lane 101.",  # no start lane
        "Agent 6 ends on no lane.",
        "Agent 7 ends on lane 102, the lane left of its start lane.",
    ]
    got = parse_scene_mode(text, LANE_ID, **ctx())
    assert got.final_lane == dict(enumerate(FINAL.tolist()))
    assert got.a2a == {}


def test_no_clause_without_lane_relation() -> None:
    text = describe_scene_mode(FINAL, no_pairs(), LANE_ID, start_lane=START, pairs=[])
    assert "start lane" not in text and "continues" not in text


def test_relational_phrases_resolve() -> None:
    text = (
        "agent 7 ends on the lane left of its start lane. "
        "Agent 1 ends in the lane to the right of its current lane; "
        "agent 4 changes to the left lane, agent 3 keeps its lane and "
        "agent 2 stays in its lane\n"
        "ego ends on its start lane"
    )
    got = parse_scene_mode(text, LANE_ID, **ctx())
    assert got.final_lane == {7: 2, 1: 1, 4: 2, 3: 0, 2: 0, 0: 0}


def test_keep_needs_only_start_lane() -> None:
    got = parse_scene_mode("ego keeps its lane", LANE_ID, num_agents=N, start_lane=START)
    assert got.final_lane == {0: 0}


# ----------------------------------------------------------------- human variants
@pytest.mark.parametrize(
    "text,lanes,pairs",
    [
        ("agent 3 ends in lane 102", {3: 2}, {}),
        ("  AGENT   3 ENDS   ON LANE 100 .", {3: 0}, {}),
        ("the ego vehicle ends up in no lane", {0: 3}, {}),
        ("ego ends off-lane", {0: 3}, {}),
        ("agent 0 ends on lane 101", {0: 1}, {}),
        ("ego passes agent 3 clockwise", {}, {(0, 3): CW}),
        ("ego passes agent 3 counterclockwise", {}, {(0, 3): CCW}),
        ("ego passes agent 3 counter-clockwise", {}, {(0, 3): CCW}),
        ("Ego passes agent 3 anticlockwise", {}, {(0, 3): CCW}),
        ("agent 3 passes ego clockwise", {}, {(0, 3): CW}),
        ("ego does not pass agent 2", {}, {(0, 2): S}),
        ("agent 5 doesn't pass agent 2", {}, {(2, 5): S}),
        ("agents 1 and 4 do not pass each other", {}, {(1, 4): S}),
        ("ego and agent 2 don't pass each other", {}, {(0, 2): S}),
        ("agents 4 and 1 pass each other clockwise", {}, {(1, 4): CW}),
        (
            "ego ends on lane 100 and agent 1 passes agent 2 ccw, agent 2 ends on lane 101;"
            "agents 1 and 3 do not pass each other\nagent 5 ends on no lane.",
            {0: 0, 2: 1, 5: 3},
            {(1, 2): CCW, (1, 3): S},
        ),
        ("ego ends on lane 100. Ego ends on lane 100.", {0: 0}, {}),
        ("", {}, {}),
    ],
)
def test_human_variants(text: str, lanes: dict, pairs: dict) -> None:
    got = parse_scene_mode(text, LANE_ID, num_agents=N)
    assert got == ModeConstraints(final_lane=lanes, a2a=pairs)


# ----------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "text,phrase,kw",
    [
        ("ego ends on lane 100. agent 9 ends on lane 101", "agent 9 ends on lane 101", {}),
        ("ego passes agent 8 clockwise", "ego passes agent 8 clockwise", {}),
        ("ego ends on lane 7", "ego ends on lane 7", {}),
        ("ego ends on lane 100, agent 2 flies away", "agent 2 flies away", {}),
        ("ego ends on lane 100 quickly", "ego ends on lane 100 quickly", {}),
        ("Ego ends on lane 100. ego ends on lane 101", "ego ends on lane 101", {}),
        ("ego passes agent 2 cw; agent 2 passes ego ccw", "agent 2 passes ego ccw", {}),
        ("ego does not pass agent 2, ego passes agent 2 cw", "ego passes agent 2 cw", {}),
        ("agent 3 passes agent 3 clockwise", "agent 3 passes agent 3 clockwise", {}),
        ("ego keeps its lane", "ego keeps its lane", {}),
        ("ego changes to the left lane", "ego changes to the left lane", {}),
        (
            "agent 7 ends on the lane left of its start lane",
            "agent 7 ends on the lane left of its start lane",
            {"start_lane": START},
        ),
        (
            "ego changes to the left lane",  # only a left lane of the continuation
            "ego changes to the left lane",
            {"start_lane": START, "lane_relation": REL},
        ),
        (
            "agent 5 keeps its lane",  # no start lane
            "agent 5 keeps its lane",
            {"start_lane": START, "lane_relation": REL},
        ),
        (
            "agent 3 ends on lane 101, its start lane",  # clause does not hold
            "agent 3 ends on lane 101, its start lane",
            {"start_lane": START},
        ),
        (
            "agent 3 ends on lane 102, the lane right of its start lane",
            "agent 3 ends on lane 102, the lane right of its start lane",
            {"start_lane": START, "lane_relation": REL},
        ),
        (
            "agent 4 ends on lane 100, which continues its start lane",
            "agent 4 ends on lane 100, which continues its start lane",
            {"start_lane": START, "lane_relation": REL},
        ),
    ],
)
def test_errors(text: str, phrase: str, kw: dict) -> None:
    with pytest.raises(LanguageError) as info:
        parse_scene_mode(text, LANE_ID, num_agents=N, **kw)
    assert phrase in str(info.value)
    assert info.value.phrase == phrase
    assert isinstance(info.value, ValueError)


def test_ambiguous_lane_id() -> None:
    lane_id = torch.tensor([5, 5, 6])
    with pytest.raises(LanguageError, match="ambiguous"):
        parse_scene_mode("ego ends on lane 5", lane_id, num_agents=1)
    with pytest.raises(ValueError, match="not unique"):
        describe_scene_mode(torch.tensor([1]), torch.zeros(1, 1, dtype=torch.long), lane_id)


# ----------------------------------------------------------------- factors
def test_to_factors_symmetric() -> None:
    c = ModeConstraints(final_lane={2: 3, 0: 1}, a2a={(3, 1): CW, (0, 2): CCW, (0, 1): S})
    assert set(c.a2a) == {(1, 3), (0, 2), (0, 1)}
    fl, aa = c.to_factors(4, 3)
    assert fl.tolist() == [1, -1, 3, -1]
    assert fl.dtype == aa.dtype == torch.int64
    assert torch.equal(aa, aa.T)
    assert aa.diagonal().tolist() == [S] * 4
    assert aa[1, 3] == CW and aa[2, 0] == CCW and aa[0, 1] == S and aa[2, 3] == -1
    assert constraints_from_factors(fl, aa) == c


def test_factor_validation() -> None:
    with pytest.raises(ValueError):
        ModeConstraints(final_lane={0: 4}).to_factors(2, 3)
    with pytest.raises(ValueError):
        ModeConstraints(final_lane={2: 0}).to_factors(2, 3)
    with pytest.raises(ValueError):
        ModeConstraints(a2a={(0, 2): CW}).to_factors(2, 3)
    with pytest.raises(ValueError):
        ModeConstraints(a2a={(1, 1): CW})
    with pytest.raises(ValueError):
        ModeConstraints(a2a={(0, 1): CW, (1, 0): CCW})
    with pytest.raises(ValueError):
        constraints_from_factors(torch.zeros(2, dtype=torch.long), torch.tensor([[0, 1], [2, 0]]))


def test_describe_constraints_matches_factors() -> None:
    c = ModeConstraints(final_lane={4: 0, 1: 3}, a2a={(2, 0): CW})
    text = describe_constraints(c, LANE_ID)
    assert (
        text == "Agent 4 ends on lane 100. Agent 1 ends on no lane. Ego passes agent 2 clockwise."
    )
    assert parse_scene_mode(text, LANE_ID, num_agents=5) == c
