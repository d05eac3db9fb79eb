"""Multi-agent mode planning on merge (issue 24, item 5): 4 cars, one shared policy.

Trains MaskablePPO with parameter sharing on
:class:`~ctt_rl.envs.sb3_shared.SharedPolicyVecEnv` (16 scenes x 4 controlled cars,
CTT traffic, mode actions), then evaluates it, 4 ``ctt_greedy`` cars and 4 ``idm`` cars on
the same held-out starts (:func:`~ctt_rl.agents.evaluate_cars.evaluate_cars`)::

    python experiments/multi_agent/merge4.py --steps 100000 --out runs/multi_agent
    python experiments/multi_agent/merge4.py --eval-only --out runs/multi_agent
    python experiments/multi_agent/merge4.py --paced --steps 100000 --out runs/multi_agent_paced

``--steps`` counts car-decisions (4 per scene step). Writes ``OUT/model.zip`` and
``OUT/results.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from ctt_rl.agents.baselines import BASELINES, PACED_MODE_ENV
from ctt_rl.agents.evaluate_cars import evaluate_cars, shared_policy
from ctt_rl.agents.factory import algo_class, make_model
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.sb3_shared import SharedPolicyVecEnv

K = 4
ENV = {"scenario": "merge", "traffic": "ctt", "num_controlled": K}


class _Bar(BaseCallback):
    """Advances a tqdm bar by the car-decisions of each step."""

    def __init__(self, bar: tqdm) -> None:
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True


def main() -> None:
    """Train (unless ``--eval-only``), evaluate the three planners, write the results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000, help="car-decisions of training")
    p.add_argument("--out", type=Path, default=Path("runs/multi_agent"))
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--start-bank", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-only", action="store_true")
    p.add_argument(
        "--paced",
        action="store_true",
        help="the paced mode actions for every car (agents.baselines.PACED_MODE_ENV: paces "
        "1.0 / 1.25, the follow guard braking the controlled cars too)",
    )
    a = p.parse_args()
    torch.set_num_threads(1)
    extra = dict(PACED_MODE_ENV) if a.paced else {}
    a.out.mkdir(parents=True, exist_ok=True)
    model_path = a.out / "model.zip"
    train = {}
    if not a.eval_only:
        env = SharedPolicyVecEnv(
            a.scenes,
            K,
            seed=a.seed,
            action_type="mode",
            start_bank=a.start_bank,
            **{k: v for k, v in ENV.items() if k != "num_controlled"},
            **extra,
        )
        model = make_model("MaskablePPO", env, "mode", seed=a.seed, n_steps=32, batch_size=64)
        t0 = time.perf_counter()
        with tqdm(total=a.steps, desc="train", unit="car-decision") as bar:
            model.learn(a.steps, callback=_Bar(bar))
        train = {"car_decisions": int(model.num_timesteps), "wall_s": time.perf_counter() - t0}
        model.save(str(model_path))
    model = algo_class("MaskablePPO").load(str(model_path), device="cpu")
    res = {"train": train, "k": K, "scenario": "merge", "episodes": a.episodes, "env": extra}
    planners = {
        "mode_ppo_shared": (shared_policy(model), "mode"),
        "ctt_greedy": BASELINES["ctt_greedy"],
        "idm": BASELINES["idm"],
    }
    for name, (policy, action_type) in planners.items():
        # idm cars have no mode actions to pace; they get the follow guard alike
        env = (
            extra
            if action_type == "mode"
            else {"follow_guard": extra.get("follow_guard", "traffic")}
        )
        cfg = EnvConfig(action_type=action_type, **ENV, **env)
        res[name] = evaluate_cars(policy, cfg, episodes=a.episodes, progress=name)
        print(name, {k: v for k, v in res[name].items() if not k.endswith("ci95")}, flush=True)
    (a.out / "results.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
