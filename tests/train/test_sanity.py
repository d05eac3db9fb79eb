"""``ctt-rl bench --sanity`` (``ctt_rl.train.sanity``) on a few short episodes: every gate
is reported with its value, interval and verdict, the verdict follows the threshold,
and the oracle's gates can be left out; Wilson intervals against known values."""

from __future__ import annotations

import pytest
import torch

from ctt_rl.agents.evaluate import wilson_interval
from ctt_rl.train.bench_env import main as bench_main
from ctt_rl.train.sanity import GATES, sanity_gates

torch.set_num_threads(1)

TINY = {"num_agents": 6, "num_modes": 2, "episode_sec": 2.0}


def test_gates_of_a_few_short_episodes() -> None:
    res = sanity_gates(2, scenarios=("merge",), num_envs=2, progress=False, **TINY)
    gates = res["scenarios"]["merge"]
    assert set(gates) == set(GATES) | {"runs"}
    assert set(gates["runs"]) == {"brake", "idm", "constant_speed", "random_mode", "oracle"}
    for name, g in gates.items():
        if name == "runs":
            continue
        _, key, op, threshold = GATES[name]
        lo, hi = g["ci95"]
        assert 0.0 <= lo <= g["value"] <= hi <= 1.0
        assert (
            g["pass"]
            == {
                "<=": g["value"] <= threshold,
                "<": g["value"] < threshold,
                ">=": g["value"] >= threshold,
            }[op]
        )
    assert res["passed"] == all(g["pass"] for n, g in gates.items() if n != "runs")
    # 2 s episodes: nobody reaches the goal, so the oracle's success gate fails
    assert not gates["oracle_success"]["pass"] and not res["passed"]
    quick = sanity_gates(2, scenarios=("merge",), num_envs=2, progress=False, oracle=False, **TINY)
    assert "oracle_success" not in quick["scenarios"]["merge"]


def test_the_command_exits_1_when_a_gate_fails(capsys) -> None:
    import json

    env = ["--env", *(f"{k}={v}" for k, v in TINY.items())]
    # 2 s episodes: the oracle cannot reach the goal, its success gate fails
    assert bench_main(["--sanity", "--episodes", "1", "--json", *env]) == 1
    res = json.loads(capsys.readouterr().out)
    assert not res["passed"] and set(res["scenarios"]) == {
        "highway",
        "merge",
        "roundabout",
        "intersection",
    }
    # --scenarios splits the gates between processes
    args = ["--sanity", "--episodes", "1", "--json", "--no-oracle", "--scenarios", "merge"]
    assert bench_main([*args, *env]) in (0, 1)
    assert set(json.loads(capsys.readouterr().out)["scenarios"]) == {"merge"}


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(0.0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.0370, abs=1e-4)
    lo, hi = wilson_interval(0.5, 100)
    assert (lo, hi) == (pytest.approx(0.4038, abs=1e-4), pytest.approx(0.5962, abs=1e-4))
    assert wilson_interval(0.3, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="not in"):
        wilson_interval(1.5, 10)
