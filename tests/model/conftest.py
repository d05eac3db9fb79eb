"""Fixtures of the model tests: hand-built batches and seeded tiny models."""

from __future__ import annotations

import pytest
import torch
from ctt_cases import NOMODE, build, scene_four, scene_two

from ctt_rl.data.highway import TrafficConfig, simulate_episode
from ctt_rl.data.windows import cut_windows
from ctt_rl.model.base import SceneModel
from ctt_rl.scene import SceneBatch, collate

# one thread: the model tests compare floats of the same computation bit for bit
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def batch() -> SceneBatch:
    """Scene 0: four agents on three lanes; scene 1: two agents (agents 2, 3 padded)."""
    return collate([scene_four(), scene_two()])


@pytest.fixture(scope="session")
def highway_batch() -> SceneBatch:
    """Three windows of a tiny simulated merge episode, padded (N = 16, M = 32)."""
    scenes = cut_windows(simulate_episode("merge", 0, TrafficConfig(duration=8.0))[0])
    return collate(scenes[:3]).pad(N=16, M=32)


@pytest.fixture(scope="session")
def model() -> SceneModel:
    """The seeded tiny CTT, in eval mode (tests must not change its weights)."""
    return build().eval()


@pytest.fixture(scope="session")
def baseline() -> SceneModel:
    """The seeded tiny no-mode baseline, in eval mode."""
    return build(NOMODE).eval()
