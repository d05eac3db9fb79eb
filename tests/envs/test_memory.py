"""Pinning glibc's mmap threshold (``ctt_rl.envs.memory``), each case in a fresh process."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

PROBE = (
    "from ctt_rl.envs.memory import pin_mmap_threshold as p; "
    "a = p(); b = p(); assert a == b; print(a)"
)


def _probe(code: str = PROBE, **env: str) -> str:
    """Run ``code`` in a fresh interpreter whose allocator settings are only ``env``."""
    clean = {
        k: v for k, v in os.environ.items() if k not in ("MALLOC_MMAP_THRESHOLD_", "CTT_RL_MALLOC")
    }
    out = subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="glibc only",
)
def test_pinned_on_glibc_unless_the_user_chose() -> None:
    assert _probe() == "True"
    assert _probe(CTT_RL_MALLOC="default") == "False"
    assert _probe(MALLOC_MMAP_THRESHOLD_="131072") == "False"  # glibc's own knob wins


def test_driving_core_with_a_ctt_pins_it() -> None:
    code = (
        "from ctt_rl.envs import memory; from ctt_rl.envs.core import DrivingCore, EnvConfig; "
        "DrivingCore(EnvConfig(scenario='merge', traffic='idm', action_type='trajectory')); "
        "print(memory._pinned); "
        "DrivingCore(EnvConfig(scenario='merge', traffic='ctt', action_type='trajectory')); "
        "print(memory._pinned)"
    )
    idm, ctt = _probe(code).split()
    assert idm == "None"  # no CTT: the allocator is left alone
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert ctt == str(glibc)
