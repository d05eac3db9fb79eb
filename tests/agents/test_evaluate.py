"""``ctt_rl.agents.evaluate``: the same episodes whatever the batch, the progress bar on
stderr changing nothing."""

from __future__ import annotations

import numpy as np
import pytest

from ctt_rl.agents.baselines import baseline
from ctt_rl.envs.config import EnvConfig


def test_evaluation_scores_the_same_episodes_whatever_the_batch() -> None:
    """A deterministic ego under IDM traffic: episode ``i`` is the same in any batch, so
    one scene at a time and four at once must score the same ``episodes`` episodes (the
    batched loop once started extra episodes when several scenes ended together and
    kept the first to finish)."""
    from ctt_rl.agents.evaluate import evaluate

    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=4
    )
    policy = baseline("constant_speed")[0]
    one = evaluate(policy, cfg, episodes=6, num_envs=1)
    four = evaluate(policy, cfg, episodes=6, num_envs=4)
    assert one["episodes"] == four["episodes"] == 6
    np.testing.assert_equal(one, four)  # NaN mode consistency compares equal


def test_evaluate_progress_bar_goes_to_stderr_and_changes_nothing(capsys) -> None:
    from ctt_rl.agents.evaluate import evaluate

    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=2
    )
    policy = baseline("constant_speed")[0]
    quiet = evaluate(policy, cfg, episodes=3, num_envs=2)
    assert capsys.readouterr().err == ""
    shown = evaluate(policy, cfg, episodes=3, num_envs=2, progress="held-out")
    out = capsys.readouterr()
    assert "held-out" in out.err and "/3 [" in out.err and out.out == ""
    np.testing.assert_equal(quiet, shown)


def test_closed_loop_score_known_values() -> None:
    from ctt_rl.agents.evaluate import closed_loop_score

    good = {
        "wrong_way_m": 0.0,
        "min_ttc": float("inf"),
        "progress_ratio": 1.0,
        "jerk": 1.0,
        "at_fault_collision": 0.0,
        "off_road": 0.0,
    }
    assert closed_loop_score(good) == {
        "driving_direction_compliance": 1.0,
        "ttc_compliance": 1.0,
        "cls": 1.0,
    }
    assert closed_loop_score({**good, "at_fault_collision": 1.0})["cls"] == 0.0
    assert closed_loop_score({**good, "off_road": 1.0})["cls"] == 0.0
    assert closed_loop_score({**good, "progress_ratio": 0.1})["cls"] == 0.0  # not moving on
    half = closed_loop_score({**good, "wrong_way_m": 3.0})
    assert half["driving_direction_compliance"] == 0.5 and half["cls"] == 0.5
    assert closed_loop_score({**good, "wrong_way_m": 7.0})["cls"] == 0.0
    # a near miss (TTC 0.5 s) and a jerky ride lose their weights: (5 * 0.5 + 0 + 0) / 12
    low = closed_loop_score({**good, "min_ttc": 0.5, "jerk": 5.0, "progress_ratio": 0.5})
    assert low["ttc_compliance"] == 0.0 and low["cls"] == pytest.approx(2.5 / 12)
