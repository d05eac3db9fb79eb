"""``ctt-rl train-rl`` smoke runs: training, held-out evaluation, checkpoints, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ctt_rl.cli import main
from ctt_rl.train.train_rl import train_rl

torch.set_num_threads(1)
SMALL = {"num_agents": 6, "num_modes": 2, "episode_sec": 4.0}


def test_train_rl_evaluates_checkpoints_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    kw = {
        "traffic": "idm",
        "num_envs": 2,
        "eval_every": 32,
        "eval_episodes": 2,
        "ckpt_every": 32,
        "quiet": True,
        "env_kwargs": SMALL,
        "algo_kwargs": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
    }
    res = train_rl("ctt_rl/Merge-v0", "meta", "PPO", 64, out, **kw)
    assert res["decisions"] == 64 and (out / "model.zip").is_file()
    rows = [json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines()]
    assert [r["decisions"] for r in rows] == [32, 64, 64]  # periodic + final
    assert all(0 <= r["success_rate"] <= 1 and r["episodes"] == 2 for r in rows)
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    with pytest.raises(ValueError, match="pass --resume"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, **kw)
    more = train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, **kw)
    assert more["decisions"] == 96
    # resuming under another policy form is an error, not a silently relabelled run
    with pytest.raises(ValueError, match="trained with prior_logits=False"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 128, out, resume=True, prior_logits=True, **kw)
    assert more["train_wall_s"] > res["train_wall_s"]
    # a run stopped after its last checkpoint but before run.json: resuming at the full
    # budget trains nothing, evaluates, writes run.json and keeps the checkpoint's wall
    (out / "run.json").unlink()
    progress = json.loads((out / "progress.json").read_text())
    assert progress["decisions"] == 96 and 0 < progress["train_wall_s"] <= more["train_wall_s"]
    again = train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, **kw)
    assert again["decisions"] == 96 and (out / "run.json").is_file()
    assert again["train_wall_s"] >= progress["train_wall_s"]
    rows = [json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines()]
    assert [r["decisions"] for r in rows][-2:] == [96, 96]


def test_train_rl_cli_masked_modes(tmp_path: Path, capsys) -> None:
    rc = main(
        ["train-rl", "--env", "ctt_rl/Highway-v0", "--action-type", "mode"]
        + ["--algo", "MaskablePPO", "--steps", "16", "--out", str(tmp_path / "m")]
        + ["--num-envs", "2", "--n-steps", "8", "--eval-every", "1000", "--eval-episodes", "2"]
        + ["--quiet"]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["decisions"] == 16 and 0 <= res["eval"]["mode_consistency"] <= 1
