"""``ctt-rl train-rl`` smoke runs: training, held-out evaluation, checkpoints, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import TINY_RL_ENV, tiny_rl_options

from ctt_rl.train.cli import main
from ctt_rl.train.train_rl import train_rl

torch.set_num_threads(1)


def test_train_rl_evaluates_checkpoints_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    kw = tiny_rl_options()
    res = train_rl("ctt_rl/Merge-v0", "meta", "PPO", 64, out, **kw)
    assert res["decisions"] == 64 and (out / "model.zip").is_file()
    rows = [json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines()]
    assert [r["decisions"] for r in rows] == [32, 64]  # periodic, final (one row each)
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
    assert [r["decisions"] for r in rows] == [32, 64, 96]  # the final row replaced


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


def test_resumed_run_goes_on_with_new_training_episodes(tmp_path: Path, monkeypatch) -> None:
    """``--resume`` restores the scenes' episode-start generators from the checkpoint
    (SB3's load re-seeds from the run's seed, which would replay the first episodes)
    and refuses settings other than the checkpoint's."""
    from ctt_rl.envs.sb3 import CTTVecEnv
    from ctt_rl.train.train_rl import RNG

    out = tmp_path / "run"
    kw = tiny_rl_options(eval_every=1000, eval_episodes=1)
    train_rl("ctt_rl/Merge-v0", "meta", "PPO", 32, out, **kw)
    saved = torch.load(out / RNG, weights_only=False)["scenes"]
    fresh = CTTVecEnv(
        num_envs=2, seed=0, scenario="merge", traffic="idm", **TINY_RL_ENV
    ).rng_state()
    assert saved != fresh  # the first leg drew its episodes
    seen: list = []
    reset = CTTVecEnv.reset

    def spy(self):
        seen.append(self.rng_state())
        return reset(self)

    monkeypatch.setattr(CTTVecEnv, "reset", spy)
    train_rl("ctt_rl/Merge-v0", "meta", "PPO", 64, out, resume=True, **kw)
    assert seen[0] == saved
    with pytest.raises(ValueError, match="n_steps=16 \\(asked: 32\\)"):
        bad = {**kw, "algo_kwargs": {"n_steps": 32}}
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, **bad)
    with pytest.raises(ValueError, match="seed=0 \\(asked: 1\\)"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, seed=1, **kw)
    # a checkpoint of other episode starts (an older scenario revision) is not resumed
    state = torch.load(out / RNG, weights_only=False)
    assert state["revisions"] == {"env": 1, "scenario": 2}
    torch.save({**state, "revisions": {"env": 1, "scenario": 1}}, out / RNG)
    with pytest.raises(ValueError, match="trained on environment revisions"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, **kw)


def test_unmasked_algorithms_train_on_mode_actions(tmp_path: Path) -> None:
    """PPO and DQN draw masked modes; their env replaces those instead of raising."""
    for algo in ("PPO", "DQN"):
        ppo = {"n_steps": 8, "batch_size": 16} if algo == "PPO" else {}
        kw = tiny_rl_options(eval_every=1000, eval_episodes=1, ckpt_every=1000, algo_kwargs=ppo)
        res = train_rl("ctt_rl/Highway-v0", "mode", algo, 16, tmp_path / algo, **kw)
        assert res["decisions"] == 16
