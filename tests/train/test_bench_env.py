"""The pieces of ``ctt-rl bench`` (``ctt_rl.train.bench_env``) on tiny settings (the full
runs are benchmarks)."""

from __future__ import annotations

import numpy as np
import torch

from ctt_rl.envs.memory import heap_trimming
from ctt_rl.train.bench_env import CROP_SETTINGS, crop_speedup, ctt_call_flops, our_rate, soak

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
