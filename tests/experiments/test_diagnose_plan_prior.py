"""The plan-prior diagnostic on tiny settings (the 100-episode runs are benchmarks)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctt_rl.agents.baselines import baseline
from ctt_rl.agents.evaluate import evaluate
from ctt_rl.envs.config import EnvConfig
from experiments.diagnose_plan_prior import diagnose

torch.set_num_threads(1)
SMALL = {"num_agents": 8, "num_modes": 2, "episode_sec": 3.0}


def test_fitted_variant_is_ctt_plan_and_exact_changes_the_execution() -> None:
    kw = {"episodes": 2, "num_envs": 2}
    fitted = diagnose("highway", "fitted", **kw, **SMALL)
    cfg = EnvConfig(scenario="highway", action_type="trajectory", plan_prior=True, **SMALL)
    plain = evaluate(baseline("ctt_plan")[0], cfg, **kw)
    np.testing.assert_equal({k: fitted[k] for k in plain}, plain)  # the subclass is transparent
    assert fitted["fit_decisions"] >= 2 * 3 and 0 <= fitted["fit_median_m"] <= fitted["fit_p90_m"]
    exact = diagnose("highway", "exact", **kw, **SMALL)
    assert exact["progress_m"] > 20.0 and exact["progress_m"] != fitted["progress_m"]
    with pytest.raises(ValueError, match="valid: fitted, exact"):
        diagnose("highway", "both", **kw, **SMALL)
