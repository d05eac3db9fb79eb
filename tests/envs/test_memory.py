"""Heap trimming after CTT steps (``ctt_rl.envs.memory``), each case in a fresh process."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def _probe(code: str, **env: str) -> str:
    """Run ``code`` in a fresh interpreter whose allocator settings are only ``env``."""
    clean = {k: v for k, v in os.environ.items() if k != "CTT_RL_MALLOC"}
    out = subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_trims_on_glibc_unless_switched_off() -> None:
    code = (
        "from ctt_rl.envs.memory import heap_trimming, trim_heap; "
        "trim_heap(); print(heap_trimming())"
    )
    assert _probe(code) == str(GLIBC)
    assert _probe(code, CTT_RL_MALLOC="default") == "False"


CTT_STEP = """
import numpy as np
from ctt_rl.envs import core
from ctt_rl.envs.config import EnvConfig

calls = []
core.trim_heap = lambda: calls.append(1)
for traffic in ("idm", "ctt"):
    cfg = EnvConfig(
        scenario="merge", traffic=traffic, action_type="trajectory", num_agents=6
    )
    c = core.DrivingCore(cfg)
    c.reset([np.random.default_rng(0)])
    c.step(np.zeros((1, 1, 2), np.float32))
    print(len(calls))
"""


def test_a_ctt_step_trims_and_an_idm_step_does_not() -> None:
    assert _probe(CTT_STEP).split() == ["0", "1"]
