"""The benchmark's anchor row: highway-env's own DQN recipe on ``highway-fast-v0``."""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ctt_rl.agents.evaluate import bootstrap_interval
from ctt_rl.train.benchmark_cache import cached
from ctt_rl.train.benchmark_config import BenchmarkConfig

__all__ = ["anchor_run"]


def anchor_run(cfg: BenchmarkConfig, seed: int) -> dict[str, Any]:
    """highway-env's recipe: DQN (MLP [256, 256]) on highway-fast-v0, evaluated there."""
    import gymnasium as gym
    import highway_env  # noqa: F401
    from stable_baselines3 import DQN

    run = Path(cfg.out) / "runs" / "highway" / "highway_env_dqn" / f"seed{seed}"
    model_path = run / "model.zip"

    def train() -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make("highway-fast-v0")
            model = DQN(
                "MlpPolicy",
                env,
                policy_kwargs={"net_arch": [256, 256]},
                learning_rate=5e-4,
                buffer_size=15000,
                learning_starts=200,
                batch_size=32,
                gamma=0.8,
                train_freq=1,
                gradient_steps=1,
                target_update_interval=50,
                seed=seed,
                verbose=0,
                device="cpu",
            )
            t = time.perf_counter()
            model.learn(cfg.anchor_steps)
            wall = time.perf_counter() - t
            run.mkdir(parents=True, exist_ok=True)
            model.save(str(model_path))
        return {"train_wall_s": wall, "decisions": cfg.anchor_steps}

    info = cached(run / "run.json", train)
    if info["decisions"] != cfg.anchor_steps:
        raise ValueError(
            f"{run} holds a {info['decisions']}-step highway-env DQN, this benchmark asks "
            f"for {cfg.anchor_steps} (--anchor-steps); choose another --out"
        )

    def final_eval() -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make("highway-fast-v0")
            model = DQN.load(str(model_path), device="cpu")
            crashed, prog, speed = [], [], []
            for ep in range(cfg.episodes):
                obs, _ = env.reset(seed=10_000 + ep)
                done = False
                x0 = env.unwrapped.vehicle.position[0]
                t = 0
                while not done:
                    a, _ = model.predict(obs, deterministic=True)
                    obs, _, term, trunc, info = env.step(int(a))
                    done = term or trunc
                    t += 1
                crashed.append(bool(info.get("crashed", False)))
                prog.append(float(env.unwrapped.vehicle.position[0] - x0))
                speed.append(prog[-1] / max(t / env.unwrapped.config["policy_frequency"], 1e-6))
        per_episode = {"progress_m": prog, "mean_speed": speed}
        return {
            # highway-env's task: survive the episode; success = no crash by its time limit
            "success_rate": 1 - float(np.mean(crashed)),
            "collision_rate": float(np.mean(crashed)),
            "offroad_rate": 0.0,
            "progress_m": float(np.mean(prog)),
            "mean_speed": float(np.mean(speed)),
            "jerk": float("nan"),
            "mode_consistency": float("nan"),
            "episodes": float(cfg.episodes),
            **{f"{k}_ci95": list(bootstrap_interval(v)) for k, v in per_episode.items()},
            "episode_values": per_episode,
        }

    res = cached(run / f"eval_{cfg.episodes}.json", final_eval)
    return {
        **res,
        "train_wall_s": info["train_wall_s"],
        "decisions_to_80": None,
        "decisions_to_90": None,
    }
