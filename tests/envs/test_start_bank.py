"""The start bank (``ctt_rl.envs.start_bank``): entries are the starts their own seeds
draw, whoever built them; environments take copies; evaluations never use a bank."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

import ctt_rl.envs.start_bank as start_bank
from ctt_rl.agents.baselines import constant_speed
from ctt_rl.agents.evaluate import evaluate
from ctt_rl.envs.config import NUM_HIST, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import draw_starts, start_bank_key
from ctt_rl.envs.scenarios import Start, sample_start
from ctt_rl.envs.start_bank import BANK_SEED, bank_entry, bank_path, ensure_bank

CFG = EnvConfig(scenario="merge", traffic="idm", action_type="trajectory", episode_sec=2.0)


def _same(a: Start, b: Start) -> bool:
    for f in dataclasses.fields(Start):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CTT_RL_CACHE", str(tmp_path))
    monkeypatch.setattr(start_bank, "_LOADED", {})
    return tmp_path


def test_entry_i_is_the_start_its_seed_draws_however_the_bank_was_built(cache, monkeypatch) -> None:
    monkeypatch.setattr(start_bank, "_MIN_PER_PROC", 1)  # two workers for two entries
    key = start_bank_key(CFG)
    first = ensure_bank(key, 2, progress=False)  # one process
    assert bank_path(key).parent == cache / "starts"
    start_bank._LOADED.clear()  # as a new process: read the file, extend it in two workers
    more = ensure_bank(key, 4, procs=2, progress=False)
    assert all(_same(a, b) for a, b in zip(first, more[:2], strict=True))
    for i, s in enumerate(more):
        fresh = sample_start(
            "merge",
            np.random.default_rng([BANK_SEED, i]),
            num_agents=CFG.num_agents,
            num_hist=NUM_HIST,
            dt=CFG.dt,
            with_future=False,
            episode_sec=2.0,
        )
        assert _same(s, fresh), i
    assert len({s.name for s in more}) == 4
    # the map is stored once: every entry's lanes are one object after a read
    start_bank._LOADED.clear()
    again = ensure_bank(key, 4, progress=False)
    assert all(s.lane_relation is again[0].lane_relation for s in again)


def test_an_interrupted_build_resumes_from_its_last_chunk(cache, monkeypatch) -> None:
    key = start_bank_key(CFG)
    monkeypatch.setattr(start_bank, "CHUNK", 2)
    made: list[int] = []

    def entry(key, i):
        if i == 3:
            raise KeyboardInterrupt  # stopped while building entry 3
        made.append(i)
        return bank_entry(key, i)

    monkeypatch.setattr(start_bank, "bank_entry", entry)
    with pytest.raises(KeyboardInterrupt):
        ensure_bank(key, 5, progress=False)
    with open(bank_path(key), "rb") as f:
        assert len(pickle.load(f)["entries"]) == 2  # the first chunk was written
    monkeypatch.setattr(start_bank, "bank_entry", lambda k, i: made.append(i) or bank_entry(k, i))
    start_bank._LOADED.clear()
    assert len(ensure_bank(key, 4, progress=False)) == 4
    assert made == [0, 1, 2, 2, 3]  # entry 2's chunk was not written: it is built again


def test_an_environment_draws_copies_of_entries_from_its_generators(cache) -> None:
    cfg = dataclasses.replace(CFG, start_bank=3)
    bank = ensure_bank(start_bank_key(cfg), 3, progress=False)
    rngs = [np.random.default_rng(s) for s in range(6)]
    want = [bank[int(np.random.default_rng(s).integers(3))].name for s in range(6)]
    got = draw_starts(cfg, rngs)
    assert [s.name for s in got] == want
    before = bank[0].hist_xy.copy()
    for s in got:
        s.hist_xy[:] = 1e6  # an episode's changes stay in its copy
    assert np.array_equal(bank[0].hist_xy, before)
    core = DrivingCore(cfg, 2)
    core.reset([np.random.default_rng(0), np.random.default_rng(1)])
    assert [s.name for s in core.starts] == want[:2]


def test_held_out_evaluations_draw_fresh_starts_whatever_the_bank(cache) -> None:
    banked = dataclasses.replace(CFG, start_bank=2)
    a = evaluate(constant_speed, banked, episodes=2, seed=5, num_envs=2, episode_values=True)
    b = evaluate(constant_speed, CFG, episodes=2, seed=5, num_envs=2, episode_values=True)
    assert a["episode_values"]["progress_m"] == b["episode_values"]["progress_m"]
    assert a["episode_values"]["cls"] == b["episode_values"]["cls"]
    assert not bank_path(start_bank_key(banked)).exists()  # nothing asked for the bank


def test_bad_banks_and_sizes_are_refused(cache) -> None:
    key = start_bank_key(CFG)
    other = start_bank_key(dataclasses.replace(CFG, episode_sec=3.0))
    assert bank_path(other) != bank_path(key)
    with pytest.raises(ValueError, match="size >= 1"):
        ensure_bank(key, 0)
    path = bank_path(key)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a start bank.*delete it"):
        ensure_bank(key, 1, progress=False)
    path.write_bytes(pickle.dumps({"key": other, "entries": []}))
    with pytest.raises(ValueError, match="holds the bank of"):
        ensure_bank(key, 1, progress=False)
    for bad in (-1, True, 2.5):
        with pytest.raises(ValueError, match="start_bank"):
            EnvConfig(start_bank=bad)
