"""Train an RL ego policy on a driving environment (``ctt-rl train-rl``).

``ctt-rl train-rl --env ctt_rl/Merge-v0 --action-type mode --algo MaskablePPO --steps
20000 --out runs/rl/merge_mode`` trains on ``--num-envs`` scenes batched in one process
(:class:`~ctt_rl.envs.sb3.CTTVecEnv`; ``--num-procs W`` splits them over ``W`` worker
processes, :class:`~ctt_rl.envs.procs.ProcVecEnv`), logs to TensorBoard (``OUT/tb``),
evaluates every ``--eval-every`` decisions on held-out seeds (``OUT/eval.jsonl``: success,
collision, progress ... against decisions), checkpoints to ``OUT/model.zip`` (plus the
replay buffer of SAC / DQN) every ``--ckpt-every`` decisions and at the end, and
``--resume`` continues from the checkpoint. One environment step is one decision of the
ego.

Training episodes start from a bank of ``--start-bank`` starts (default
:data:`~ctt_rl.train.train_rl_config.DEFAULT_START_BANK`; ``0``: every start simulated
afresh), built once per machine before training, in as many processes as there are
cores (:mod:`~ctt_rl.envs.start_bank`; ``run.json`` records the build's wall time as
``start_bank_build_s``); the held-out evaluations draw fresh starts.

What defines what a run trains (:data:`SETTINGS`: env, action type, algorithm, traffic,
...) is recorded in ``run.json`` and with every checkpoint in ``progress.json``; a
``--resume`` that asks for other settings is refused, naming them. A fresh run into an
``--out`` holding the logs of a run stopped before its first checkpoint starts them anew.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import pickletools
import random
import re
import shutil
import sys
import time
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from ctt_rl.agents.evaluate import HeldOutStarts, evaluate, sb3_policy
from ctt_rl.agents.factory import algo_class, make_model
from ctt_rl.agents.prior import PRIOR_ENV, is_prior_policy
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.config import EnvConfig, revision_record
from ctt_rl.envs.episode import prepare_start_bank
from ctt_rl.envs.observe import EGO_OBS
from ctt_rl.envs.procs import make_sb3_vec
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.jsonio import strict_json
from ctt_rl.train.options import module_main
from ctt_rl.train.train_rl_config import add_arguments, config_from_args

__all__ = ["SETTINGS", "checkpoint_info", "main", "ppo_kwargs", "train_rl"]

MODEL = "model.zip"
BUFFER = "replay_buffer.pkl"
PROGRESS = "progress.json"  # decisions and wall time at the last checkpoint
RNG = "rng.pt"  # random states at the last checkpoint: scene starts, torch, numpy, random
EVAL_SEED = 10_000  # held-out episode starts; training uses seeds from --seed
EVAL_BATCH = 64
"""Scenes per batch of a periodic evaluation (fewer when it has fewer episodes): a
64-scene batch makes twice the decisions per second of an 8-scene one."""
EVAL_LOG = "eval.jsonl"
TB_DIR = "tb"
SETTINGS = (
    "env",
    "action_type",
    "algo",
    "traffic",
    "num_envs",
    "seed",
    "prior_logits",
    "env_kwargs",
    "algo_kwargs",
)
"""What defines what a run trains (``run.json`` and ``progress.json`` record it; a
``--resume`` must ask for the same)."""


class _Loop(BaseCallback):
    """Progress bar, periodic held-out evaluation and checkpoints."""

    def __init__(self, out: Path, cfg: EnvConfig, total: int, args: dict[str, Any]):
        super().__init__()
        self.out, self.cfg, self.total, self.a = out, cfg, total, args
        self.bar: Any = None
        self.next_eval = self.next_ckpt = 0
        self.t0 = time.perf_counter()
        self.eval_wall = args["eval_wall_before"]  # [s] of periodic evaluations so far
        self.held_out = HeldOutStarts()  # every evaluation plays the same starts

    def _on_training_start(self) -> None:
        n = self.model.num_timesteps
        self.bar = tqdm(
            total=self.total,
            initial=n,
            unit="dec",
            desc=f"train-rl {self.out.parent.name}/{self.out.name}",
            disable=self.a["quiet"],
            mininterval=0.5 if sys.stderr.isatty() else 30.0,  # a log file: a line each 30 s
        )
        every_e, every_c = self.a["eval_every"], self.a["ckpt_every"]
        self.next_eval = (n // every_e + 1) * every_e
        self.next_ckpt = (n // every_c + 1) * every_c

    def _on_step(self) -> bool:
        n = self.model.num_timesteps
        if self.bar is not None:
            self.bar.update(n - self.bar.n)
        if n >= self.next_eval:
            if n < self.total:  # at the budget the final evaluation, of the saved model, logs
                self.evaluate()
            self.next_eval += self.a["eval_every"]
        if n >= self.next_ckpt:
            save(self.model, self.out, self.cfg)
            wall = self.a["wall_before"] + time.perf_counter() - self.t0
            _write_json(
                self.out / PROGRESS,
                {
                    "decisions": n,
                    "train_wall_s": wall,
                    "eval_wall_s": self.eval_wall,
                    "settings": self.a["settings"],
                },
            )
            self.next_ckpt += self.a["ckpt_every"]
        return True

    def evaluate(self, model: Any = None, *, final: bool = False) -> dict[str, float]:
        """Evaluate on the held-out seeds and append a row to ``eval.jsonl``.

        Args:
            model: the model when this callback was never attached by ``learn`` (a
                resumed run that had already reached its budget); its row is then not
                logged to TensorBoard (SB3 sets the logger up in ``learn``).
            final: the evaluation after ``learn``, outside the training wall time:
                not counted in ``eval_wall_s`` either.
        """
        attached = model is None
        model = self.model if attached else model
        t0 = time.perf_counter()
        res = evaluate(
            sb3_policy(model),
            self.cfg,
            episodes=self.a["eval_episodes"],
            seed=EVAL_SEED,
            num_envs=min(EVAL_BATCH, self.a["eval_episodes"]),
            held_out=self.held_out,
        )
        if attached and not final:  # inside learn: part of the training wall time
            self.eval_wall += time.perf_counter() - t0
        row = {"decisions": model.num_timesteps, **res}
        row["wall_s"] = self.a["wall_before"] + time.perf_counter() - self.t0
        with open(self.out / EVAL_LOG, "a") as f:
            f.write(json.dumps(row) + "\n")
        if attached:
            for k, v in res.items():
                self.logger.record(f"eval/{k}", v)
        return row

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    """Write ``obj`` as JSON atomically (a reader sees the old file or the new one)."""
    atomic_write_bytes(path, json.dumps(obj, indent=2).encode())


def _wall_so_far(out: Path) -> tuple[float, float]:
    """``(train_wall_s, eval_wall_s)`` [s] of the run in ``out`` up to its checkpoint.

    ``eval_wall_s`` is the part of the training wall time its periodic evaluations took
    (0 where not recorded). From whichever of ``run.json`` (written when a run
    finishes) and ``progress.json`` (written with every checkpoint) is furthest along;
    without either, from the last ``eval.jsonl`` row (runs from before
    ``progress.json``: its time is that of the last evaluation, a little before the
    checkpoint).
    """
    seen = []
    for name in ("run.json", PROGRESS):
        if (out / name).is_file():
            d = json.loads((out / name).read_text())
            walls = (float(d.get("train_wall_s", 0.0)), float(d.get("eval_wall_s", 0.0)))
            seen.append((int(d.get("decisions", 0)), walls))
    if seen:
        return max(seen)[1]
    rows = (out / EVAL_LOG).read_text().splitlines() if (out / EVAL_LOG).is_file() else []
    rows = [r for r in rows if r.strip()]
    return (float(json.loads(rows[-1]).get("wall_s", 0.0)) if rows else 0.0), 0.0


def _drop_rows_after(path: Path, decisions: int) -> None:
    """Drop the learning-curve rows past a checkpoint (a resumed run trains them again)."""
    if not path.is_file():
        return
    rows = [r for r in path.read_text().splitlines() if r.strip()]
    keep = [r for r in rows if json.loads(r)["decisions"] <= decisions]
    if len(keep) != len(rows):
        atomic_write_bytes(path, "".join(r + "\n" for r in keep).encode())


def _plain(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists), for comparisons."""
    return json.loads(json.dumps(obj, default=float))


def _recorded(out: Path) -> dict[str, Any]:
    """The :data:`SETTINGS` the run in ``out`` recorded (those it did: older runs less)."""
    had: dict[str, Any] = {}
    if (out / PROGRESS).is_file():
        had.update(json.loads((out / PROGRESS).read_text()).get("settings", {}))
    if (out / "run.json").is_file():
        meta = json.loads((out / "run.json").read_text())
        had.update({k: meta[k] for k in SETTINGS if k in meta})
    return had


def checkpoint_info(path: str | os.PathLike) -> dict[str, Any]:
    """What an SB3 ``.zip`` tells of itself, read without unpickling anything.

    ``algo`` (a key of :data:`~ctt_rl.agents.factory.ALGOS`) from its policy class
    (``Maskable*``: ``MaskablePPO``) and the hyperparameters saved with it;
    ``action_type`` from its action space where that tells: ``mode`` (the masked mode
    space), ``meta`` (a plain ``Discrete``), ``trajectory`` (a ``Box`` with a
    ``plan_prior`` observation; a ``Box`` alone is ``trajectory`` or ``control``);
    ``plan_prior``: whether it observes the CTT's plan; ``route_obs``: whether its
    ``ego`` observation carries the route (:attr:`EnvConfig.route_obs
    <ctt_rl.envs.config.EnvConfig>`).

    Returns:
        The keys the file tells (none for a file that is no SB3 zip).
    """
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
        raw = base64.b64decode(data["policy_class"][":serialized:"])
        names = [arg for _, arg, _ in pickletools.genops(raw) if isinstance(arg, str)]
    except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile):
        return {}
    info: dict[str, Any] = {}
    if names and names[-1].startswith("Maskable"):
        info["algo"] = "MaskablePPO"
    elif "n_epochs" in data:
        info["algo"] = "PPO"
    elif "target_entropy" in data:
        info["algo"] = "SAC"
    elif "exploration_final_eps" in data:
        info["algo"] = "DQN"
    action = str(data.get("action_space", {}).get(":type:", ""))
    observed = data.get("observation_space", {}).get("spaces")  # the spaces' repr
    if isinstance(observed, str):
        info["plan_prior"] = "'plan_prior'" in observed
        ego = re.search(r"'ego': Box\([^()]*\((\d+),\)", observed)
        if ego is not None:
            info["route_obs"] = int(ego.group(1)) == EGO_OBS
    if action.endswith(".ModeActionSpace'>"):
        info["action_type"] = "mode"
    elif action.endswith(".Discrete'>"):
        info["action_type"] = "meta"
    elif info.get("plan_prior"):
        info["action_type"] = "trajectory"
    return info


def _said(bad: dict[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{k}={have} (asked: {v})" for k, (have, v) in bad.items())


def _resume_settings(out: Path, asked: dict[str, Any]) -> dict[str, Any]:
    """The :data:`SETTINGS` a resume of the run in ``out`` trains with.

    ``asked`` is checked against what the run recorded (runs from before the record:
    against what its checkpoint tells, :func:`checkpoint_info`); empty ``env_kwargs``
    and ``algo_kwargs`` (not given) are the recorded ones, given ``algo_kwargs`` are
    added to them (:func:`train_rl` checks them against the checkpoint).

    Raises:
        ValueError: naming every setting that differs from the run's.
    """
    had = _recorded(out)
    for key, value in checkpoint_info(out / MODEL).items():
        had.setdefault(key, value)
    asked = dict(asked)
    if not asked["env_kwargs"] and "env_kwargs" in had:
        asked["env_kwargs"] = had["env_kwargs"]
    asked["algo_kwargs"] = {**had.get("algo_kwargs", {}), **asked["algo_kwargs"]}
    bad: dict[str, tuple[Any, Any]] = {}
    for key in SETTINGS:
        if key == "algo_kwargs" or key not in had or _plain(asked[key]) == _plain(had[key]):
            continue
        if key == "env_kwargs":  # name the fields that differ
            have, want = _plain(had[key]), _plain(asked[key])
            for k in sorted(set(have) | set(want)):
                if have.get(k, "unset") != want.get(k, "unset"):
                    bad[f"env_kwargs.{k}"] = (have.get(k, "unset"), want.get(k, "unset"))
        else:
            bad[key] = (had[key], asked[key])
    if bad:
        raise ValueError(
            f"{out / MODEL} was trained with {_said(bad)}; resume it with those or choose "
            "another --out"
        )
    return asked


def _start_fresh(out: Path) -> None:
    """Remove what a run in ``out`` stopped before its first checkpoint left behind.

    Its learning curve, TensorBoard events and progress records would otherwise mix
    with the new run's (``train-ctt`` empties its ``log.jsonl`` the same way).
    """
    for name in (PROGRESS, RNG, BUFFER, "run.json"):
        (out / name).unlink(missing_ok=True)
    if (out / TB_DIR).is_dir():
        shutil.rmtree(out / TB_DIR)
    (out / EVAL_LOG).write_text("")


def _revisions(cfg: EnvConfig) -> dict[str, int]:
    """The environment revisions a run trains on (checked on ``--resume``)."""
    rec = revision_record(cfg.scenario, cfg.action_type)
    return {k.removesuffix("_revision"): v for k, v in rec.items()}  # {"env", "scenario"}


def save(model: Any, out: Path, cfg: EnvConfig) -> None:
    """Write the model, the random states and an off-policy replay buffer atomically.

    The random states let ``--resume`` go on with new training episodes (SB3's ``load``
    re-seeds everything from the run's seed, which would replay the first ones); they are
    stored with the environment revisions of ``cfg``, which a resume must match.
    """
    tmp = out / "model.tmp.zip"
    model.save(str(tmp))
    os.replace(tmp, out / MODEL)
    venv = model.get_env()
    state = {
        "scenes": venv.rng_state() if hasattr(venv, "rng_state") else None,
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "random": random.getstate(),
        "revisions": _revisions(cfg),
    }
    tmp = out / "rng.tmp.pt"
    torch.save(state, tmp)
    os.replace(tmp, out / RNG)
    if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
        tmp = out / "replay_buffer.tmp.pkl"
        model.save_replay_buffer(str(tmp))
        os.replace(tmp, out / BUFFER)


def train_rl(
    env_id: str,
    action_type: str,
    algo: str,
    steps: int,
    out: str | os.PathLike,
    *,
    traffic: str = "ctt",
    num_envs: int = 4,
    seed: int = 0,
    eval_every: int = 2000,
    eval_episodes: int = 20,
    ckpt_every: int = 2000,
    resume: bool = False,
    quiet: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    algo_kwargs: dict[str, Any] | None = None,
    prior_logits: bool = False,
    num_procs: int = 1,
) -> dict[str, Any]:
    """Train (or resume) one run; returns its last evaluation and timings.

    ``num_procs`` > 1 steps the ``num_envs`` scenes in that many worker processes of one
    torch thread each (:class:`~ctt_rl.envs.procs.ProcVecEnv`; the held-out
    evaluations stay in this process). It is not a setting: a resume may use another
    (the scenes' episode starts go on either way), and ``run.json`` records it.

    Algorithms without action masks (``PPO``, ``DQN``) on ``mode`` actions train on
    an env with ``infeasible="replace"`` unless ``env_kwargs`` says otherwise: a masked
    mode they choose is replaced by a feasible one instead of raising.

    ``prior_logits`` builds a policy anchored on the CTT's prior
    (:mod:`ctt_rl.agents.prior`; on ``trajectory`` actions the env gets
    ``plan_prior=True``); ``run.json`` records it as ``"prior_logits"``.

    ``resume`` continues the checkpoint with the run's recorded :data:`SETTINGS`: asking
    for others (another env, traffic, action type, algorithm, ...) is an error naming
    them; ``env_kwargs`` / ``algo_kwargs`` not given (``None`` or empty) are the run's.
    A resume of a run that has reached ``steps`` trains nothing and evaluates again,
    replacing the final row of ``eval.jsonl`` (one row per decision count).

    Raises:
        ValueError: unknown env id, ``OUT`` holding a run without ``resume``, or a
            ``resume`` asking for other settings than the run's.
        FileNotFoundError: ``resume`` without a checkpoint.
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env {env_id!r}; valid: {', '.join(ENV_IDS)}")
    counts = {
        "steps": steps,
        "num_envs": num_envs,
        "eval_every": eval_every,
        "eval_episodes": eval_episodes,
        "ckpt_every": ckpt_every,
    }
    for name, value in {**counts, "num_procs": num_procs}.items():
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if num_procs > num_envs:
        raise ValueError(f"num_procs={num_procs} exceeds num_envs={num_envs} (scenes per worker)")
    algo_class(algo)  # an unknown algorithm fails before anything is written
    out = Path(out)
    ckpt = out / MODEL
    if ckpt.exists() and not resume:
        raise ValueError(f"{out} holds a run ({MODEL}); pass --resume or choose another --out")
    if resume and not ckpt.exists():
        raise FileNotFoundError(f"{ckpt}: nothing to resume")
    settings = {
        "env": env_id,
        "action_type": action_type,
        "algo": algo,
        "traffic": traffic,
        "num_envs": num_envs,
        "seed": seed,
        "prior_logits": prior_logits,
        "env_kwargs": dict(env_kwargs or {}),
        "algo_kwargs": dict(algo_kwargs or {}),
    }
    given_algo_kwargs = settings["algo_kwargs"]
    if resume:  # before anything is built: a mismatch is an error, not a relabelled run
        settings = _resume_settings(out, settings)
    env_kwargs, algo_kwargs = settings["env_kwargs"], settings["algo_kwargs"]
    kw = {"action_type": action_type, "traffic": traffic, **(env_kwargs or {})}
    if action_type == "mode" and algo != "MaskablePPO":
        # an unmasked policy draws masked modes: the env plays a feasible one instead
        kw.setdefault("infeasible", "replace")
    if prior_logits:
        for key, value in PRIOR_ENV.get(action_type, {}).items():
            if kw.setdefault(key, value) != value:
                raise ValueError(f"prior_logits on {action_type} actions needs {key}={value}")
    cfg = EnvConfig(scenario=ENV_IDS[env_id], **kw)  # bad fields fail here, before mkdir
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        _start_fresh(out)
    t_bank = time.perf_counter()  # before the workers start, which would each build it
    prepare_start_bank(cfg, procs=len(os.sched_getaffinity(0)), progress=not quiet)
    bank_wall = time.perf_counter() - t_bank
    venv = make_sb3_vec(num_envs, num_procs, seed=seed, scenario=cfg.scenario, **kw)
    try:
        meta_path = out / "run.json"
        wall_before = eval_wall_before = 0.0
        if resume:
            model = algo_class(algo).load(str(ckpt), env=venv, device="cpu")
            if (out / BUFFER).exists() and hasattr(model, "load_replay_buffer"):
                model.load_replay_buffer(str(out / BUFFER))
            wall_before, eval_wall_before = _wall_so_far(out)
            if (out / RNG).is_file():  # runs from before rng.pt restart the random streams
                state = torch.load(out / RNG, weights_only=False)
                had = state.get("revisions", _revisions(cfg))  # older files: not recorded
                if had != _revisions(cfg):
                    raise ValueError(
                        f"{ckpt} was trained on environment revisions {had}, this is "
                        f"{_revisions(cfg)}; choose another --out"
                    )
                if state["scenes"] is not None:
                    venv.set_rng_state(state["scenes"])
                torch.set_rng_state(state["torch"])
                np.random.set_state(state["numpy"])
                random.setstate(state["random"])

            if is_prior_policy(model.policy) != prior_logits:
                raise ValueError(
                    f"{ckpt} was trained with prior_logits={not prior_logits}; resume it the "
                    "same way (--prior-logits) or choose another --out"
                )
            # a resumed run keeps the checkpoint's settings: asking for others is an error
            asked = {"seed": seed, **given_algo_kwargs}
            bad = {k: (getattr(model, k, None), v) for k, v in asked.items()}
            bad = {k: hv for k, hv in bad.items() if hv[0] != hv[1]}
            if bad:
                raise ValueError(f"{ckpt} was trained with {_said(bad)}; resume it with those")
            _drop_rows_after(out / EVAL_LOG, model.num_timesteps)
        else:
            model = make_model(
                algo,
                venv,
                action_type,
                seed=seed,
                tensorboard_log=str(out / TB_DIR),
                prior_logits=prior_logits,
                **algo_kwargs,
            )
        args = {
            "eval_every": eval_every,
            "eval_episodes": eval_episodes,
            "ckpt_every": ckpt_every,
            "quiet": quiet,
            "wall_before": wall_before,
            "eval_wall_before": eval_wall_before,
            "settings": _plain(settings),
        }
        loop = _Loop(out, cfg, steps, args)
        t0 = time.perf_counter()
        remaining = max(0, steps - model.num_timesteps)
        if remaining:
            model.learn(remaining, callback=loop, reset_num_timesteps=not resume, tb_log_name="run")
        wall = wall_before + time.perf_counter() - t0
        save(model, out, cfg)
        # the saved model's row replaces any at its decision count (a periodic evaluation
        # of the policy before its last update, the final one of an earlier resume)
        _drop_rows_after(out / EVAL_LOG, model.num_timesteps - 1)
        last = loop.evaluate(final=True) if remaining else loop.evaluate(model)
        meta = {
            "env": env_id,
            "action_type": action_type,
            "algo": algo,
            "prior_logits": prior_logits,
            "plan_prior": cfg.plan_prior,
            "traffic": traffic,
            "steps": steps,
            "num_envs": num_envs,
            "num_procs": num_procs,
            "eval_every": eval_every,
            "eval_episodes": eval_episodes,
            "env_kwargs": _plain(env_kwargs),
            "algo_kwargs": _plain(algo_kwargs),
            "seed": seed,
            "decisions": model.num_timesteps,
            "train_wall_s": wall,  # periodic held-out evaluations included
            "eval_wall_s": loop.eval_wall,  # ... which took this much of it
            "start_bank_build_s": bank_wall,  # not in train_wall_s (0 for a built bank)
            "torch_threads": torch.get_num_threads(),
            **revision_record(cfg.scenario, cfg.action_type),
        }
        _write_json(meta_path, meta)
        return {**meta, "eval": last}
    finally:
        venv.close()  # ends the workers of num_procs > 1


def ppo_kwargs(algo: str, n_steps: int | None, num_envs: int) -> dict[str, Any]:
    """Rollout settings for a PPO-family ``algo`` (empty for the others or ``None``)."""
    if n_steps is None or "PPO" not in algo:
        return {}
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    return {"n_steps": n_steps, "batch_size": min(64, n_steps * num_envs)}


def run_from_args(args: argparse.Namespace) -> int:
    """Train as parsed (a :class:`~ctt_rl.train.train_rl_config.TrainRLConfig`).

    Prints one JSON summary.
    """
    cfg = config_from_args(args)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    algo_kwargs = ppo_kwargs(cfg.algo, cfg.n_steps, cfg.num_envs)
    res = train_rl(
        cfg.env,
        cfg.action_type,
        cfg.algo,
        cfg.steps,
        cfg.out,
        algo_kwargs=algo_kwargs,
        **cfg.train_kwargs(),
    )
    print(strict_json(res))  # NaN / inf: null
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.train_rl``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
