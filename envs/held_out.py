"""Held-out episode starts, simulated once per machine.

Evaluations draw episode ``i`` of seed ``s`` from ``default_rng(SeedSequence([s, i]))``
(:func:`~ctt_rl.agents.evaluate.evaluate`): every planner, training run and sanity gate
plays the same starts. A start that the logged expert must finish
(``EnvConfig.expert_starts``) costs 1-6 s of CPU to draw (docs/BENCHMARK.md, "Revision
9"), many times a planner's own episode, so :func:`held_out_start` keeps each drawn start
and its generator after the draw in ``$CTT_RL_CACHE/held_out``
(:func:`~ctt_rl.envs.start_bank.cache_dir`'s sibling): one file per start, written
atomically, keyed by the start settings (:func:`~ctt_rl.envs.start_bank.bank_key`, whose
code hash makes changed start code draw afresh), the seed and the episode. The episode
then plays exactly as it would from a fresh draw.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.scenarios import Start
from ctt_rl.envs.start_bank import cache_dir, start_of_key

__all__ = ["held_out_path", "held_out_start"]


def held_out_path(key: dict[str, Any], seed: int, i: int) -> Path:
    """The file of episode ``i`` of ``seed`` under start settings ``key``."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir().parent / "held_out" / f"{key['scenario']}-{digest}-{int(seed)}" / f"{i}.pkl"


def held_out_start(key: dict[str, Any], seed: int, i: int) -> tuple[Start, np.random.Generator]:
    """Episode ``i``'s start and its generator after the draw, from disk or drawn now.

    Args:
        key: the start settings (:func:`~ctt_rl.envs.start_bank.bank_key`).
        seed: the evaluation's seed.
        i: the episode.

    Raises:
        ValueError: the file holds another episode's start (delete it to draw again).
    """
    path = held_out_path(key, seed, i)
    if path.is_file():
        try:
            with open(path, "rb") as f:
                data = pickle.load(f)
        except (pickle.UnpicklingError, EOFError, AttributeError, TypeError) as e:
            raise ValueError(f"{path} is not a held-out start ({e}); delete it") from None
        if data.get("key") != key or data.get("episode") != [int(seed), int(i)]:
            raise ValueError(f"{path} holds another start; delete it to draw again")
        rng = np.random.default_rng()
        rng.bit_generator.state = data["rng"]
        return data["start"], rng
    rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
    start = start_of_key(key, rng)
    blob = {
        "key": key,
        "episode": [int(seed), int(i)],
        "start": start,
        "rng": rng.bit_generator.state,
    }
    atomic_write_bytes(path, pickle.dumps(blob, protocol=pickle.HIGHEST_PROTOCOL))
    return start, rng
