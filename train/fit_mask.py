"""Fit the realisability head of ``mode_mask="learned"`` to a CTT's decodes (``ctt-rl fit-mask``).

1. *Collect*: roll out ``mode`` episodes of every scenario with the prior mask and
   random prior-feasible ego actions. At every decision every prior-feasible action is
   decoded ``K`` times (:func:`~ctt_rl.envs.mode_actions.decode_actions`, the exact
   ``"decoded"`` mask's work), and each (scene, action) row keeps its features
   (:func:`~ctt_rl.envs.realisability.action_features`) and whether some decode
   carried it out.
2. *Fit*: a :class:`~ctt_rl.envs.realisability.RealisabilityHead` by logistic loss on
   the training rows (episodes of seeds ``seed``), then the smallest threshold whose
   precision on held-out rows (episodes of seed ``seed + 1``) reaches ``precision``:
   of the actions the head keeps, that share is carried out by some decode.
3. *Save* the head with the CTT's fingerprint, the threshold and the held-out
   precision, recall and kept share; ``mode_mask="learned"`` loads it
   (``EnvConfig.realisability_head``).

The collected rows are kept next to the head (``OUT.rows/``, one file per scenario and
seed): a rerun, or one stopped half-way, collects only what is missing.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ctt_rl.argtypes import nonnegative_int, positive_int, probability
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.mode_actions import decode_actions
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.realisability import (
    RealisabilityHead,
    action_features,
    model_fingerprint,
    save_head,
)
from ctt_rl.train.options import add_options, config_kwargs, module_main, option

__all__ = ["FitMaskConfig", "add_arguments", "collect", "fit", "main", "run", "run_from_args"]

SCENARIOS = ("highway", "merge", "roundabout", "intersection")


@dataclass(frozen=True)
class FitMaskConfig:
    """Settings of ``ctt-rl fit-mask``.

    Attributes:
        out: where the head goes (``.pt``); the collected rows go to ``OUT.rows/``, one
            file per scenario and seed, and a rerun reads them instead of collecting.
        ckpt: the CTT checkpoint (``None``: the shipped one).
        scenarios: scenarios to collect on.
        decisions: scene-decisions collected per scenario for training (a third of it
            again, from other seeds, for the threshold).
        scenes: scenes per batch while collecting.
        seed: training episodes' seed (held-out: ``seed + 1``).
        precision: held-out precision the threshold must reach.
        steps: optimiser steps of the fit.
        num_threads: torch threads.
    """

    out: Path = option(Path("realisability.pt"), type=Path)
    ckpt: str | None = option(None)
    scenarios: tuple[str, ...] = option(SCENARIOS, choices=SCENARIOS)
    decisions: int = option(480, type=positive_int)
    scenes: int = option(8, type=positive_int)
    seed: int = option(0, type=nonnegative_int)
    precision: float = option(0.95, type=probability)
    steps: int = option(3000, type=positive_int)
    num_threads: int = option(1, type=positive_int)


def collect(
    ckpt: str | None, scenario: str, decisions: int, scenes: int, seed: int
) -> dict[str, np.ndarray]:
    """Rows of ``scenario``: ``features (R, F)``, ``ok (R, K)``, ``log_prob (R, K)``."""
    cfg = EnvConfig(scenario=scenario, mode_mask="prior", checkpoint=ckpt)
    core = DrivingCore(cfg, scenes, model=shared_model(ckpt))
    rng = np.random.default_rng(seed)
    core.reset([np.random.default_rng([seed, i]) for i in range(scenes)])
    rows: dict[str, list[np.ndarray]] = {"features": [], "ok": [], "log_prob": []}
    resets = 0
    for _ in tqdm(range(max(1, decisions // scenes)), desc=f"collect {scenario}", leave=False):
        dec = core.decision
        assert dec is not None
        todo = dec.mask & ~core.scene_done[:, None, None]
        with torch.no_grad():
            out = decode_actions(
                core.model, dec.batch, dec.enc, todo, dec.lane_idx, dec.relevant, cfg.num_modes
            )
            feats = action_features(dec.batch, dec.enc, dec.lane_idx, dec.relevant)
        rows["features"].append(feats.flatten(0, 2)[out.sel].numpy())
        rows["ok"].append(out.ok.numpy())
        rows["log_prob"].append(out.pred.log_prob.numpy())
        m = core.action_masks()
        core.step(np.array([[rng.choice(np.flatnonzero(m[i, 0]))] for i in range(scenes)]))
        done = np.flatnonzero(core.scene_done.numpy())
        if done.size:
            core.reset(
                [np.random.default_rng([seed, scenes + resets + j]) for j in range(done.size)],
                list(done),
            )
            resets += done.size
    return {k: np.concatenate(v) for k, v in rows.items()}


def fit(
    train: dict[str, np.ndarray],
    held: dict[str, np.ndarray],
    precision: float,
    steps: int,
    seed: int = 0,
) -> tuple[RealisabilityHead, dict[str, float]]:
    """The head fitted on ``train`` rows, its threshold chosen on ``held`` rows.

    Returns:
        ``(head, stats)``: ``stats`` has the held-out ``precision``, ``recall`` (share of
        realisable actions kept), ``kept`` (share of prior-feasible actions kept),
        ``base_rate`` (share realisable) and the ``threshold``.
    """
    torch.manual_seed(seed)
    x = torch.as_tensor(train["features"], dtype=torch.float32)
    y = torch.as_tensor(train["ok"].any(-1), dtype=torch.float32)
    head = RealisabilityHead()
    opt = torch.optim.Adam(head.parameters(), lr=3e-3, weight_decay=1e-4)
    for _ in tqdm(range(steps), desc="fit", leave=False):
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(head(x), y)
        loss.backward()
        opt.step()
    head.eval()
    with torch.no_grad():
        p = torch.sigmoid(head(torch.as_tensor(held["features"], dtype=torch.float32))).numpy()
    yh = held["ok"].any(-1)
    chosen = 0.5
    for t in np.linspace(0.05, 0.99, 95):
        keep = p >= t
        if keep.any() and yh[keep].mean() >= precision:
            chosen = float(t)
            break
    else:
        chosen = 0.99
    head.threshold = chosen
    keep = p >= chosen
    stats = {
        "threshold": chosen,
        "precision": float(yh[keep].mean()) if keep.any() else float("nan"),
        "recall": float(keep[yh].mean()) if yh.any() else float("nan"),
        "kept": float(keep.mean()),
        "base_rate": float(yh.mean()),
        "train_rows": int(len(y)),
        "held_rows": int(len(yh)),
        "train_loss": float(loss.detach()),
    }
    return head, stats


def _rows(cfg: FitMaskConfig, seed: int, decisions: int) -> dict[str, np.ndarray]:
    """Every scenario's rows, each collected once: kept in ``OUT.rows/`` (resumable)."""
    cache = cfg.out.with_suffix(".rows")
    cache.mkdir(parents=True, exist_ok=True)
    parts = []
    for s in cfg.scenarios:
        path = cache / f"{s}_seed{seed}_n{decisions}_b{cfg.scenes}.npz"
        if not path.is_file():
            rows = collect(cfg.ckpt, s, decisions, cfg.scenes, seed)
            tmp = path.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **rows)
            tmp.replace(path)
        with np.load(path) as blob:
            parts.append({k: blob[k] for k in blob.files})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def run(cfg: FitMaskConfig) -> dict[str, float]:
    """Collect (or read) the rows, fit the head, save it; return its held-out stats."""
    torch.set_num_threads(cfg.num_threads)
    train = _rows(cfg, cfg.seed, cfg.decisions)
    held = _rows(cfg, cfg.seed + 1, max(cfg.scenes, cfg.decisions // 3))
    head, stats = fit(train, held, cfg.precision, cfg.steps, cfg.seed)
    model = shared_model(cfg.ckpt)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    save_head(head, cfg.out, model_fingerprint(model), **stats, scenarios=list(cfg.scenarios))
    print(json.dumps(stats, indent=2))
    return stats


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``ctt-rl fit-mask``'s options: one per :class:`FitMaskConfig` field."""
    add_options(p, FitMaskConfig)


def run_from_args(args: argparse.Namespace) -> int:
    """Run parsed :func:`add_arguments` options."""
    run(FitMaskConfig(**config_kwargs(args, FitMaskConfig)))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.fit_mask``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
