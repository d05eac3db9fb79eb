"""Fixtures shared by the test modules: one torch thread per test, a private cache, a
tiny merge dataset and tiny checkpoints."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import torch
from helpers import tiny_ctt_config, tiny_merge_dataset

from ctt_rl.model.config import CTTConfig
from ctt_rl.train.train_ctt import train
from ctt_rl.train.train_ctt_config import TrainConfig

TINY = tiny_ctt_config()


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Every test starts on one torch thread, whatever an earlier test set.

    ``make test`` runs two pytest workers on two cores; a test that runs a pipeline with
    torch's default thread count (``--threads 0``) must not leave its worker on two.
    """
    torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory) -> Path:
    """``$CTT_RL_CACHE`` (start banks) in a temporary folder of the test session.

    Set in ``os.environ``, so the worker processes a test starts inherit it; a test
    never reads or writes the user's ``~/.cache/ctt-rl``.
    """
    path = tmp_path_factory.mktemp("cache")
    before = os.environ.get("CTT_RL_CACHE")
    os.environ["CTT_RL_CACHE"] = str(path)
    yield path
    if before is None:
        os.environ.pop("CTT_RL_CACHE", None)
    else:
        os.environ["CTT_RL_CACHE"] = before


@pytest.fixture(scope="session")
def data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval_data") / "merge"
    return tiny_merge_dataset(out)


def _train(data: Path, out: Path, model: CTTConfig) -> Path:
    cfg = TrainConfig(
        data=(str(data),), out=str(out), steps=2, batch_size=2, warmup=1, num_threads=1, model=model
    )
    train(cfg, progress=False)
    return out / "ckpt_last.pt"


@pytest.fixture(scope="session")
def ckpts(data, tmp_path_factory) -> tuple[Path, Path]:
    """(CTT checkpoint, no-mode baseline checkpoint), 2 training steps each."""
    root = tmp_path_factory.mktemp("eval_ckpts")
    ctt = _train(data, root / "ctt", TINY)
    nomode = _train(data, root / "nomode", dataclasses.replace(TINY, mode_supervision=False))
    return ctt, nomode
