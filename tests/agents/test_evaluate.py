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


def test_watch_sees_every_episode_end_once_and_changes_nothing() -> None:
    from ctt_rl.agents.evaluate import evaluate

    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=2
    )
    policy = baseline("constant_speed")[0]
    ended: list[int] = []
    steps = []

    def watch(core, episode, done, info) -> None:
        steps.append(int((episode >= 0).sum()))
        ended.extend(int(episode[i]) for i in done)
        assert set(info["metrics"]) >= {"success", "collision"}

    quiet = evaluate(policy, cfg, episodes=5, num_envs=2)
    watched = evaluate(policy, cfg, episodes=5, num_envs=2, watch=watch)
    assert sorted(ended) == list(range(5))
    assert sum(steps) == watched["eval_decisions"]
    np.testing.assert_equal(quiet, watched)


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


def test_bootstrap_interval_of_a_constant_sample_is_the_constant() -> None:
    from ctt_rl.agents.evaluate import bootstrap_interval

    assert bootstrap_interval([0.1] * 7) == (0.1, 0.1)  # zero width, exactly at it
    assert bootstrap_interval(np.full(50, -2.5), resamples=10) == (-2.5, -2.5)
    assert bootstrap_interval([4.0]) == (4.0, 4.0)  # one value: nothing to resample


def test_bootstrap_interval_of_a_large_normal_sample_matches_the_normal_theory() -> None:
    """N(3, 2²), n = 2000: the interval covers the mean, and its width is the normal
    2 · 1.96 · s / sqrt(n) within 6 % (over 20 data seeds the ratio stayed in 0.96–1.04:
    the resampling noise of 2000 resamples' 2.5 / 97.5 % quantiles)."""
    from ctt_rl.agents.evaluate import bootstrap_interval

    x = np.random.default_rng(123).normal(3.0, 2.0, size=2000)
    lo, hi = bootstrap_interval(x)
    assert lo < x.mean() < hi and lo < 3.0 < hi
    assert hi - lo == pytest.approx(2 * 1.96 * x.std(ddof=1) / np.sqrt(x.size), rel=0.06)
    # a 50 % interval is narrower, inside the 95 % one (same resamples: same seed)
    lo50, hi50 = bootstrap_interval(x, level=0.5)
    assert lo < lo50 < x.mean() < hi50 < hi


def test_bootstrap_interval_is_seeded_and_drops_non_finite_values() -> None:
    from ctt_rl.agents.evaluate import bootstrap_interval

    x = np.random.default_rng(7).exponential(size=40)
    assert bootstrap_interval(x, seed=5) == bootstrap_interval(list(x), seed=5)
    assert bootstrap_interval(x, seed=5) != bootstrap_interval(x, seed=6)
    # NaN and ±inf are dropped: the interval of the finite values' mean
    dirty = np.concatenate([x[:10], [np.nan, np.inf], x[10:], [-np.inf]])
    assert bootstrap_interval(dirty) == bootstrap_interval(x)
    # nothing finite: (nan, nan), like evaluate()'s mean of no values
    assert np.isnan(bootstrap_interval([])).all()
    assert np.isnan(bootstrap_interval([np.nan, np.inf])).all()
    for bad in ({"resamples": 0}, {"level": 1.0}, {"level": 0.0}):
        with pytest.raises(ValueError):
            bootstrap_interval(x, **bad)
    with pytest.raises(ValueError, match="one-dimensional"):
        bootstrap_interval(np.ones((2, 3)))


def test_evaluate_gives_every_mean_its_bootstrap_interval() -> None:
    from ctt_rl.agents.evaluate import CI_MEANS, EVAL_KEYS, bootstrap_interval, evaluate

    assert set(CI_MEANS) <= set(EVAL_KEYS)
    cfg = EnvConfig(
        scenario="highway", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=2
    )
    res = evaluate(baseline("constant_speed")[0], cfg, episodes=3, num_envs=3, episode_values=True)
    values = res["episode_values"]
    assert set(values) == set(CI_MEANS)
    for key in CI_MEANS:
        lo, hi = res[f"{key}_ci95"]
        if key == "mode_consistency":  # a mode-action metric: no values, no interval
            assert values[key] == [] and np.isnan([lo, hi]).all()
            continue
        assert len(values[key]) == 3 and np.mean(values[key]) == pytest.approx(res[key])
        assert lo <= res[key] + 1e-12 and res[key] <= hi + 1e-12
        assert [lo, hi] == list(bootstrap_interval(values[key]))
    # the per-episode values only on request; the intervals always
    plain = evaluate(baseline("constant_speed")[0], cfg, episodes=3, num_envs=3)
    assert "episode_values" not in plain
    np.testing.assert_equal(plain, {k: v for k, v in res.items() if k != "episode_values"})


def test_held_out_starts_replay_the_evaluation_bit_for_bit(tmp_path, monkeypatch) -> None:
    """Starts are drawn once per machine: a first evaluation draws and writes them, a
    second (another process, say) reads them from disk, a third from its memo, none
    simulating a start again, all three the same bit for bit; the memo holds one entry
    per episode and refuses a start bank's settings; a file of another start is refused."""
    import dataclasses
    import pickle

    from ctt_rl.agents.evaluate import HeldOutStarts, evaluate
    from ctt_rl.envs import held_out as held_out_mod
    from ctt_rl.envs.episode import start_bank_key

    monkeypatch.setenv("CTT_RL_CACHE", str(tmp_path))
    cfg = EnvConfig(
        scenario="merge", action_type="trajectory", traffic="idm", num_agents=6, episode_sec=3
    )
    policy = baseline("constant_speed")[0]
    calls = []
    real = held_out_mod.start_of_key
    monkeypatch.setattr(
        held_out_mod, "start_of_key", lambda *a, **k: calls.append(a) or real(*a, **k)
    )
    drawn = evaluate(policy, cfg, episodes=4, num_envs=2)
    assert len(calls) == 4
    key = start_bank_key(cfg)
    assert all(held_out_mod.held_out_path(key, 10_000, i).is_file() for i in range(4))
    memo = HeldOutStarts()
    from_disk = evaluate(policy, cfg, episodes=4, num_envs=2, held_out=memo)
    assert len(calls) == 4 and len(memo) == 4
    again = evaluate(policy, cfg, episodes=4, num_envs=2, held_out=memo)
    assert len(calls) == 4 and len(memo) == 4
    np.testing.assert_equal(drawn, from_disk)
    np.testing.assert_equal(from_disk, again)
    # the kept generator is the one the draw left: the episode goes on with its draws
    start, rng = held_out_mod.held_out_start(key, 10_000, 1)
    fresh_rng = np.random.default_rng(np.random.SeedSequence([10_000, 1]))
    fresh = real(key, fresh_rng)
    assert rng.bit_generator.state == fresh_rng.bit_generator.state
    np.testing.assert_equal(start.hist_xy, fresh.hist_xy)
    with pytest.raises(ValueError, match="start_bank=0"):
        memo.draw(dataclasses.replace(cfg, start_bank=8), 0, 0)
    path = held_out_mod.held_out_path(key, 10_000, 2)
    with open(held_out_mod.held_out_path(key, 10_000, 3), "rb") as f:
        path.write_bytes(pickle.dumps({**pickle.load(f)}))  # episode 3's start in 2's file
    with pytest.raises(ValueError, match="another start"):
        held_out_mod.held_out_start(key, 10_000, 2)


def test_held_out_starts_are_the_experts_in_full_length_episodes_only() -> None:
    from ctt_rl.agents.evaluate import held_out_expert

    assert EnvConfig().expert_starts == "held_out"
    assert held_out_expert(EnvConfig()) == "all"
    assert held_out_expert(EnvConfig(episode_sec=60)) == "all"
    # a shortened episode has no route to finish: its starts are drawn without the test
    assert held_out_expert(EnvConfig(episode_sec=3)) == "off"
    assert held_out_expert(EnvConfig(expert_starts="off")) == "off"
    assert held_out_expert(EnvConfig(expert_starts="all", episode_sec=3)) == "all"
    # the switch it was
    assert EnvConfig(expert_starts=True).expert_starts == "all"
    assert EnvConfig(expert_starts=False).expert_starts == "off"
    with pytest.raises(ValueError, match="held_out"):
        EnvConfig(expert_starts="sometimes")
