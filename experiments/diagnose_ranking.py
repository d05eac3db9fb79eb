"""Scene-mode ML-correct of a checkpoint under inference-side variants (no retraining).

Each variant keeps the weights and changes only how the ``K`` candidate scene modes are
ranked or decoded; every metric of :data:`~ctt_rl.metrics.METRIC_KEYS` is measured on the
given held-out windows, one JSON line per variant::

    python experiments/diagnose_ranking.py --data data/val/{highway,merge,roundabout,intersection}

Variants (:data:`VARIANTS`):

* ``scorer``: ``predict`` as shipped (the joint scorer ranks the candidates).
* ``marginal``: ranked by the summed factor marginals (``ranking="marginal"``).
* ``refine5_scorer``: five one-shot refinement rounds instead of the config's.
* ``consistent_scorer`` / ``consistent_marginal``: the candidates whose decode relabels
  to their own mode (every agent's final lane and every homotopy of the agents present
  now) first, each group in the scorer's / marginals' order.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable, Sequence

import torch

from ctt_rl.argtypes import positive_int
from ctt_rl.model.ctt import CTT, build_model
from ctt_rl.model.types import Prediction
from ctt_rl.modes import relabel
from ctt_rl.scene import SceneBatch
from ctt_rl.train.eval_ctt import evaluate_predictor

__all__ = ["VARIANTS", "consistent_first", "main", "predictor"]

VARIANTS = ("scorer", "marginal", "refine5_scorer", "consistent_scorer", "consistent_marginal")


def consistent_first(batch: SceneBatch, pred: Prediction) -> Prediction:
    """``pred`` with the candidates whose decode carries their own mode ranked first.

    In scenes with a consistent candidate, the log-probabilities of the inconsistent ones
    drop by ``1e4`` (in float64, so no tie is broken by rounding) before a fresh
    log-softmax: each group keeps its order and the most likely mode is the first
    consistent one. Scenes without one are returned as they were.
    """
    rel = relabel(batch, pred.xy, pred.heading, pred.speed)
    now = batch.agent_valid[:, :, batch.current]
    lane_ok = ((rel.final_lane == pred.final_lane) | ~now[:, None]).all(-1)
    pair = now[:, :, None] & now[:, None, :]
    a2a_ok = ((rel.a2a == pred.a2a) | ~pair[:, None]).flatten(2).all(-1)
    ok = lane_ok & a2a_ok & pred.mode_valid
    has = ok.any(-1, keepdim=True)
    shift = torch.where(ok | ~has, 0.0, -1e4).double()
    logp = (pred.log_prob.double().nan_to_num(neginf=-1e9) + shift).log_softmax(-1)
    logp = torch.where(has, logp.to(pred.log_prob.dtype), pred.log_prob)
    logp = logp.masked_fill(~pred.mode_valid, float("-inf"))
    return dataclasses.replace(pred, log_prob=logp)


def predictor(model: CTT, variant: str, k: int) -> Callable[[SceneBatch], Prediction]:
    """``batch -> Prediction`` of ``variant`` (one of :data:`VARIANTS`) with ``K = k``.

    Raises:
        ValueError: an unknown variant.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
    if variant == "refine5_scorer":
        m = build_model(
            dataclasses.replace(model.cfg, refine_rounds=5),
            model.lane_points,
            model.num_hist,
            model.num_fut,
            model.dt,
        )
        m.load_state_dict(model.state_dict())
        m.eval()
        return lambda b: m.predict(b, num_modes=k)
    ranking = "marginal" if variant.endswith("marginal") else "scorer"
    if variant.startswith("consistent"):
        return lambda b: consistent_first(b, model.predict(b, num_modes=k, ranking=ranking))
    return lambda b: model.predict(b, num_modes=k, ranking=ranking)


def main(argv: Sequence[str] | None = None) -> int:
    """Print one JSON line per variant: its metrics and its wall time."""
    p = argparse.ArgumentParser(prog="python experiments/diagnose_ranking.py")
    p.add_argument("--data", nargs="+", required=True, help="held-out dataset directories")
    p.add_argument("--ckpt", default=None, help="CTT checkpoint (default: the shipped one)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--modes", type=positive_int, default=6, help="K candidates (default 6)")
    p.add_argument("--max-batches", type=positive_int, default=None, help="only the first N")
    p.add_argument("--threads", type=positive_int, default=2, help="torch threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from ctt_rl.data.dataset import DatasetError
    from ctt_rl.model.checkpoint import CheckpointError, load_model
    from ctt_rl.pretrained import load_pretrained

    try:
        model = load_pretrained() if args.ckpt is None else load_model(args.ckpt)
    except (CheckpointError, OSError) as e:
        p.error(str(e))
    model.eval()
    if not model.cfg.mode_supervision:
        p.error("the checkpoint is a no-mode baseline: it has no scene-mode candidates to rank")
    for name in args.variants:
        t = time.perf_counter()
        try:
            r = evaluate_predictor(
                predictor(model, name, args.modes),
                args.data,
                max_batches=args.max_batches,
                progress=False,
                desc=name,
            )
        except DatasetError as e:
            p.error(str(e))
        print(json.dumps({"variant": name, "wall_s": round(time.perf_counter() - t, 1), **r}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
