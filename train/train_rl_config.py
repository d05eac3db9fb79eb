"""What ``ctt-rl train-rl`` is asked to do: :class:`TrainRLConfig` and its options."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctt_rl.agents.factory import ALGOS
from ctt_rl.argtypes import nonnegative_int, positive_int
from ctt_rl.envs.config import ACTION_TYPES, TRAFFIC_POLICIES
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.train.options import add_options, config_kwargs, option

__all__ = ["DEFAULT_START_BANK", "TrainRLConfig", "add_arguments", "config_from_args"]

DEFAULT_START_BANK = 2048
"""Starts in ``train-rl``'s start bank by default (:mod:`~ctt_rl.envs.start_bank`): about
half as many as a 100k-decision run has episodes; building it takes 0.2-0.5 s of CPU per
start, once per machine and scenario."""


@dataclass(frozen=True)
class TrainRLConfig:
    """One ``train-rl`` invocation (:func:`~ctt_rl.train.train_rl.train_rl` checks it).

    Attributes:
        env: environment id.
        action_type: the ego's action space (each algorithm supports some:
            agents.factory.ALGOS).
        algo: SB3 algorithm.
        steps: decisions in total.
        out: run directory.
        traffic: traffic policy of the environment.
        num_envs: scenes per batch.
        num_procs: worker processes the scenes are split over, one torch thread each
            (1: all in this process; at most num_envs).
        seed: training seed.
        eval_every: decisions between held-out evaluations.
        eval_episodes: episodes per held-out evaluation.
        ckpt_every: decisions between checkpoints.
        resume: continue the run in --out.
        quiet: no progress bar.
        num_threads: torch intra-op threads (0 or unset: torch's default).
        n_steps: PPO rollout length per env (unset: the algorithm's).
        prior_logits: start from the CTT's prior: mode logits = log prior + learned;
            trajectory (PPO) mean = the CTT's plan + learned.
        start_bank: training episodes start from a bank of this many starts simulated
            once per machine (EnvConfig.start_bank; 0: each simulated afresh). Held-out
            evaluations draw fresh starts.
    """

    env: str = option(choices=sorted(ENV_IDS))
    action_type: str = option(choices=ACTION_TYPES)
    algo: str = option(choices=list(ALGOS))
    steps: int = option(type=positive_int)
    out: str = option(type=Path)
    traffic: str = option("ctt", choices=TRAFFIC_POLICIES)
    num_envs: int = option(4, type=positive_int)
    num_procs: int = option(1, type=positive_int)
    seed: int = 0
    eval_every: int = option(2000, type=positive_int)
    eval_episodes: int = option(20, type=positive_int)
    ckpt_every: int = option(2000, type=positive_int)
    resume: bool = False
    quiet: bool = False
    num_threads: int | None = option(None, flag="--threads", type=nonnegative_int)
    n_steps: int | None = option(None, type=positive_int)
    prior_logits: bool = False
    start_bank: int = option(DEFAULT_START_BANK, type=nonnegative_int)

    def train_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~ctt_rl.train.train_rl.train_rl` it sets."""
        keys = (
            *("traffic", "num_envs", "num_procs", "seed"),
            *("eval_every", "eval_episodes", "ckpt_every", "resume", "quiet", "prior_logits"),
        )
        kw = {k: getattr(self, k) for k in keys}
        if self.start_bank:
            kw["env_kwargs"] = {"start_bank": self.start_bank}
        return kw


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl train-rl``: one per :class:`TrainRLConfig` field."""
    add_options(p, TrainRLConfig)


def config_from_args(args: argparse.Namespace) -> TrainRLConfig:
    """The :class:`TrainRLConfig` of parsed :func:`add_arguments` options."""
    return TrainRLConfig(**config_kwargs(args, TrainRLConfig))
