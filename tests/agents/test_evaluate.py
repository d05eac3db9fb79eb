"""``ctt_rl.agents.evaluate``: the same episodes whatever the batch, the progress bar on
stderr changing nothing."""

from __future__ import annotations

import numpy as np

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
