"""The pieces of ``ctt-rl bench`` (``ctt_rl.train.bench_env``, ``bench_rl``) on tiny
settings (the full runs are benchmarks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.episode import start_bank_key
from ctt_rl.envs.memory import heap_trimming
from ctt_rl.envs.start_bank import bank_path, ensure_bank
from ctt_rl.train.bench_env import (
    CROP_SETTINGS,
    bench,
    crop_speedup,
    ctt_call_flops,
    our_rate,
    soak,
)
from ctt_rl.train.bench_rl import (
    HIGHWAY_DQN_KWARGS,
    highway_env_dqn_rate,
    mode_decision_rates,
    mode_ppo_rate,
)

torch.set_num_threads(1)


def test_bench_pieces_measure_something() -> None:
    r = our_rate("merge", "idm", 2, seconds=0.5)
    assert r["sim_s_per_s"] > 0 and r["decisions"] >= 2
    f = ctt_call_flops(b=2, repeats=1)
    assert f["gflop"] > 0 and f["achieved_gflops"] > 0 and f["matmul_gflops"] > 0


def test_soak_counts_non_finite_values_and_memory() -> None:
    res = soak(steps=64, b=4, scenario="merge", progress=False)
    assert res["steps"] == 64 and res["non_finite"] == 0
    assert np.isfinite(res["rss_growth"]) and np.isfinite(res["rss_mid_growth"])
    assert res["heap_trimming"] == heap_trimming()
    assert 0 < res["rss_first_mb"] and 0 < res["rss_mid_mb"] and 0 < res["rss_last_mb"]


def test_crop_speedup_measures_both_settings_off_and_on(monkeypatch) -> None:
    small = {
        "mode_b2": {"b": 2, "action_type": "mode", "num_agents": 8},
        "trajectory_b2": {"b": 2, "action_type": "trajectory"},
    }
    assert set(CROP_SETTINGS) == {"mode_b8", "trajectory_b64"}
    res = crop_speedup(seconds=0.2, scenarios=("merge",), repeats=1, settings=small)
    assert set(res) == {"merge"} and set(res["merge"]) == set(small)
    for row in res["merge"].values():
        assert row["off"] > 0 and row["on"] > 0
        assert abs(row["speedup"] - row["on"] / row["off"]) < 1e-9
    # every setting runs off and on, in alternating order, with its own fields
    import ctt_rl.train.bench_env as bench_env

    calls: list[tuple] = []

    def fake(scenario, traffic, b, seconds, action_type, **kw):
        calls.append((scenario, b, action_type, kw.get("crop_agents"), kw.get("num_agents")))
        return {"sim_s_per_s": 2.0 if kw["crop_agents"] else 1.0}

    monkeypatch.setattr(bench_env, "our_rate", fake)
    res = crop_speedup(seconds=0.1, scenarios=("merge",), repeats=2, settings=small)
    assert res["merge"]["mode_b2"]["speedup"] == 2.0
    assert [c[3] for c in calls[:4]] == [False, True, True, False]
    assert calls[0][1:3] == (2, "mode") and calls[0][4] == 8
    assert calls[4][1:3] == (2, "trajectory") and calls[4][4] is None


def _positive(x: float) -> bool:
    return math.isfinite(x) and x > 0


def test_mode_decision_rates_time_both_masks_at_least_once() -> None:
    res = mode_decision_rates(seconds=1e-3, sizes=(1,), progress=False)
    assert res["default_mask"] == EnvConfig().mode_mask
    assert set(res["b1"]) == {"decoded", "default"}
    assert _positive(res["b1"]["decoded"]) and _positive(res["b1"]["default"])
    assert res["speedup_b1"] == pytest.approx(res["b1"]["default"] / res["b1"]["decoded"])
    # a budget shorter than one step still times one step of each mask
    assert res["timed_steps"] == {"b1": {"decoded": 1, "default": 1}}


def test_rl_rates_train_and_count_their_steps() -> None:
    # "prior" and a 1 s episode keep the run short; the bench runs the default mask
    env = {"mode_mask": "prior", "episode_sec": 1.0}
    ppo = mode_ppo_rate(
        rollouts=1, num_envs=1, n_steps=2, progress=False, env_kwargs=env, start_bank=2
    )
    assert ppo["decisions"] == 2 and ppo["mode_mask"] == "prior" and ppo["start_bank"] == 2
    # its training episodes started from a bank of 2, built in the session's cache
    key = start_bank_key(EnvConfig(scenario="highway", **env))
    assert len(ensure_bank(key, 2, progress=False)) == 2 and bank_path(key).is_file()
    assert _positive(ppo["decisions_per_s"]) and _positive(ppo["wall_s"]), ppo
    dqn = highway_env_dqn_rate(4, progress=False, learning_starts=4, buffer_size=100)
    assert dqn["steps"] == 8 and dqn["learning_starts"] == 4
    assert _positive(dqn["steps_per_s"]) and _positive(dqn["wall_s"])
    assert HIGHWAY_DQN_KWARGS["learning_starts"] == 200  # the recipe is left as documented


def test_bench_adds_mode_decisions_and_rl_and_their_ratios(monkeypatch) -> None:
    import ctt_rl.train.bench_env as bench_env

    monkeypatch.setattr(bench_env, "our_rate", lambda *a, **k: {"sim_s_per_s": 2.0})
    monkeypatch.setattr(bench_env, "highway_env_rate", lambda *a, **k: 1.0)
    monkeypatch.setattr(bench_env, "ctt_call_flops", lambda *a, **k: {})
    modes = {"default_mask": "m", "b8": {"decoded": 1.0, "default": 4.0}, "speedup_b8": 4.0}
    monkeypatch.setattr(bench_env, "mode_decision_rates", lambda *a, **k: modes)
    monkeypatch.setattr(bench_env, "mode_ppo_rate", lambda *a, **k: {"decisions_per_s": 3.0})
    monkeypatch.setattr(bench_env, "highway_env_dqn_rate", lambda *a, **k: {"steps_per_s": 6.0})
    res = bench(seconds=0.1, profile=False, progress=False)
    assert res["mode_decisions"] == modes
    assert res["rl"]["mode_ppo"] == 3.0 and res["rl"]["highway_env_dqn"] == 6.0
    assert res["rl_mode_ppo_vs_highway_dqn"] == 0.5
    assert res["ratios_vs_highway_fast"]["ctt_crop_b64"] == 2.0
    res = bench(seconds=0.1, profile=False, mode_decisions=False, rl=False, progress=False)
    assert not {"mode_decisions", "rl", "rl_mode_ppo_vs_highway_dqn"} & set(res)
