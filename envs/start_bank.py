"""A bank of episode starts: a fixed training set of starts, simulated once per machine.

Drawing a start of a simulated scenario runs highway-env through its warm-up
(:func:`~ctt_rl.envs.scenarios.sample_start`): 0.2-0.5 s of CPU per start, about half the
wall time of mode PPO training, whose early episodes last 10-20 decisions
(docs/PERFORMANCE.md, "Start bank"). An environment with ``EnvConfig.start_bank = S``
takes each episode's start as entry ``rng.integers(S)`` of a bank instead (a copy: an
episode cannot change the bank), with ``rng`` the scene's generator, which fresh draws
would have used.

* **Entries.** Entry ``i`` is the start :func:`~ctt_rl.envs.scenarios.sample_start`
  draws from ``default_rng([BANK_SEED, i])``, so an entry does not depend on the bank's
  size, the order it was built in or the processes that built it: a bank of 4096 holds
  the one of 1024 as its first entries.
* **Files.** A bank lives in ``$CTT_RL_CACHE/starts`` (default
  ``~/.cache/ctt-rl/starts``), one file per start configuration (:func:`bank_key`: the
  scenario, agents, history, time step, logged future, time limit, and a hash of the
  code that simulates starts, so that changed code builds a new bank instead of reusing
  a stale one). A missing or short bank is built on first use with a progress bar, in
  chunks of :data:`CHUNK` entries, each written atomically: an interrupted build
  resumes where it stopped. A file lock makes processes that need the same bank (the
  workers of :class:`~ctt_rl.envs.procs.ProcVecEnv`, parallel benchmark runs) wait for
  one builder; :func:`ensure_bank` builds it beforehand in several processes.
* **Held-out episodes** never come from a bank: :func:`~ctt_rl.agents.evaluate.evaluate`
  draws fresh starts from its seeds, which no entry shares (the entries' simulation
  seeds come from ``BANK_SEED``).
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import functools
import hashlib
import inspect
import json
import multiprocessing as mp
import os
import pickle
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import highway_env
import numpy as np
import torch
from tqdm.auto import tqdm

from ctt_rl.data import fast_road, highway, recording, routes
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.scenarios import Start, sample_start

__all__ = [
    "BANK_SEED",
    "CHUNK",
    "bank_entry",
    "bank_key",
    "bank_path",
    "bank_starts",
    "cache_dir",
    "ensure_bank",
    "start_of_key",
]

BANK_SEED = 0x5BA4C
"""First word of every bank entry's seed (``default_rng([BANK_SEED, i])``)."""

CHUNK = 64
"""Entries built between two writes of a bank's file."""

_FORMAT = 1
_MIN_PER_PROC = 8  # missing entries per process below which a build stays in-process
_LANE_FIELDS = ("lane_xysc", "lane_width", "lane_relation", "lane_id", "lane_source_id")
_LOADED: dict[Path, list[Start]] = {}


def cache_dir() -> Path:
    """``$CTT_RL_CACHE/starts``, or ``~/.cache/ctt-rl/starts`` without the variable."""
    root = os.environ.get("CTT_RL_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "ctt-rl"
    return base / "starts"


@functools.cache
def _code_hash() -> str:
    """Hash of the code that simulates and shapes starts (and highway-env's version)."""
    h = hashlib.sha256(getattr(highway_env, "__version__", "?").encode())
    for module in (highway, routes, fast_road, recording, inspect.getmodule(sample_start)):
        h.update(inspect.getsource(module).encode())
    return h.hexdigest()[:16]


def bank_key(
    scenario: str,
    *,
    num_agents: int,
    num_hist: int,
    dt: float,
    with_future: bool,
    episode_sec: float | None,
    expert_finishes: bool = False,
) -> dict[str, Any]:
    """What a bank's entries depend on; banks of equal keys are the same bank.

    That is :func:`~ctt_rl.envs.scenarios.sample_start`'s arguments and a hash of the
    code behind it.
    """
    return {
        "format": _FORMAT,
        "scenario": scenario,
        "num_agents": int(num_agents),
        "num_hist": int(num_hist),
        "dt": float(dt),
        "with_future": bool(with_future),
        "episode_sec": None if episode_sec is None else float(episode_sec),
        "expert_finishes": bool(expert_finishes),
        "code": _code_hash(),
    }


def bank_path(key: dict[str, Any]) -> Path:
    """The file of the bank of ``key`` (in :func:`cache_dir`)."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir() / f"{key['scenario']}-{digest}.pkl"


def start_of_key(key: dict[str, Any], rng: np.random.Generator) -> Start:
    """The start drawn from ``rng`` under the start settings ``key`` (:func:`bank_key`).

    That is :func:`~ctt_rl.envs.scenarios.sample_start` with the key's arguments.
    """
    args = {k: v for k, v in key.items() if k not in ("format", "scenario", "code")}
    return sample_start(key["scenario"], rng, **args)


def bank_entry(key: dict[str, Any], i: int) -> Start:
    """Entry ``i`` of the bank of ``key``: the start drawn from ``default_rng([BANK_SEED, i])``."""
    return start_of_key(key, np.random.default_rng([BANK_SEED, int(i)]))


def _entry_job(job: tuple[dict[str, Any], int]) -> Start:
    torch.set_num_threads(1)  # a worker process of the build
    return bank_entry(*job)


def _read(path: Path, key: dict[str, Any]) -> list[Start]:
    """The entries in ``path`` (none if it does not exist).

    Raises:
        ValueError: the file holds another key's bank or is not a bank.
    """
    if not path.is_file():
        return []
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
        if data.get("key") != key:
            raise ValueError(f"{path} holds the bank of {data.get('key')}, not of {key}")
        return list(data["entries"])
    except (pickle.UnpicklingError, EOFError, AttributeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a start bank ({e}); delete it to rebuild") from None


def _intern(s: Start, seen: dict[bytes, np.ndarray]) -> Start:
    """``s`` with its lane arrays replaced by equal ones already in ``seen`` (or added).

    A scenario's starts share one map: the bank's file then holds it once (pickle keeps
    shared objects shared).
    """
    s = copy.copy(s)
    for name in _LANE_FIELDS:
        a = getattr(s, name)
        tag = hashlib.sha256(f"{name}{a.dtype}{a.shape}".encode() + a.tobytes()).digest()
        object.__setattr__(s, name, seen.setdefault(tag, a))
    return s


def _write(path: Path, key: dict[str, Any], entries: list[Start]) -> None:
    """Write the bank atomically."""
    blob = pickle.dumps({"key": key, "entries": entries}, protocol=pickle.HIGHEST_PROTOCOL)
    atomic_write_bytes(path, blob)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _build(
    path: Path, key: dict[str, Any], entries: list[Start], size: int, procs: int, progress: bool
) -> list[Start]:
    """Extend ``entries`` to ``size``, writing the file after every :data:`CHUNK`."""
    seen: dict[bytes, np.ndarray] = {}
    entries = [_intern(s, seen) for s in entries]
    todo = [(key, i) for i in range(len(entries), size)]
    bar = tqdm(
        total=size,
        initial=len(entries),
        desc=f"start bank {key['scenario']}",
        unit="start",
        disable=not progress,
    )
    pool = None
    procs = min(procs, len(todo) // _MIN_PER_PROC)  # a few starts: not worth the processes
    if procs > 1:
        # "spawn": no fork of a process holding torch's threads (envs.procs' reason)
        pool = ProcessPoolExecutor(procs, mp_context=mp.get_context("spawn"))
    try:
        for lo in range(0, len(todo), CHUNK):
            jobs = todo[lo : lo + CHUNK]
            made = (bank_entry(*j) for j in jobs) if pool is None else pool.map(_entry_job, jobs)
            for s in made:
                entries.append(_intern(s, seen))
                bar.update(1)
            _write(path, key, entries)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        bar.close()
    return entries


def ensure_bank(
    key: dict[str, Any], size: int, *, procs: int = 1, progress: bool = True
) -> list[Start]:
    """The first ``size`` entries of the bank of ``key``, built where missing.

    Args:
        key: :func:`bank_key`.
        size: entries wanted (>= 1).
        procs: processes that simulate missing entries (each one torch thread).
        progress: a progress bar (stderr) while building.

    Returns:
        The entries (shared: copy one before changing it).

    Raises:
        ValueError: ``size < 1``, or the bank's file is not a bank of ``key``.
    """
    if size < 1:
        raise ValueError(f"a start bank needs size >= 1, got {size}")
    path = bank_path(key)
    have = _LOADED.get(path, [])
    if len(have) < size:
        with _locked(path):
            have = _read(path, key)
            if len(have) < size:
                have = _build(path, key, have, size, procs, progress)
        _LOADED[path] = have
    return have[:size]


def bank_starts(key: dict[str, Any], size: int, rngs: list[np.random.Generator]) -> list[Start]:
    """One start per generator: a copy of entry ``rng.integers(size)`` of the bank of ``key``."""
    bank = ensure_bank(key, size)
    return [copy.deepcopy(bank[int(rng.integers(size))]) for rng in rngs]
