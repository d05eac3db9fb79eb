"""``ctt-rl bench --consistency`` (``ctt_rl.train.mode_consistency``): rates over the
decisions of held-out episodes, each bounded by the ones it refines, seeded, and every
asked episode played."""

from __future__ import annotations

import pytest

from ctt_rl.train.mode_consistency import mode_consistency


def test_consistency_rates_of_a_few_short_episodes() -> None:
    kw = {"episodes": 3, "mode_mask": "prior", "scenes": 2, "progress": False}
    out = mode_consistency("merge", episode_sec=2.0, **kw)
    assert out["episodes"] == 3 and out["mode_mask"] == "prior"
    assert out["decisions"] >= 3 * 2  # 2 s episodes of 1 s decisions, unless one crashes
    for k in ("lane", "homotopy", "carried_out", "tracked"):
        assert 0.0 <= out[k] <= 1.0
    assert out["carried_out"] <= min(out["lane"], out["homotopy"])
    assert out["tracked"] <= out["carried_out"]
    again = mode_consistency("merge", episode_sec=2.0, **kw)
    assert {k: v for k, v in again.items() if k != "decisions_per_s"} == {
        k: v for k, v in out.items() if k != "decisions_per_s"
    }
    with pytest.raises(ValueError, match="policy"):
        mode_consistency("merge", policy="greedy")
