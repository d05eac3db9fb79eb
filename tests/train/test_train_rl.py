"""``ctt-rl train-rl`` smoke runs: training, held-out evaluation, checkpoints, resume
(refused with other settings, naming them), fresh runs with clean logs and one evaluation
row per decision count, :func:`checkpoint_info` of SB3 zips, strict JSON on stdout."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest
import torch
from helpers import TINY_RL_ENV, tiny_rl_options

from ctt_rl.agents.shipped import POLICIES_DIR
from ctt_rl.envs.config import ENV_REVISIONS
from ctt_rl.envs.scenarios import SCENARIO_REVISIONS
from ctt_rl.train.cli import build_parser, main
from ctt_rl.train.render_env import policy_info
from ctt_rl.train.train_rl import PROGRESS, checkpoint_info, train_rl

torch.set_num_threads(1)
MERGE = "ctt_rl/Merge-v0"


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
        + ["--num-envs", "2", "--n-steps", "8", "--eval-every", "8", "--eval-episodes", "2"]
        + ["--quiet", "--start-bank", "3"]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["decisions"] == 16 and 0 <= res["eval"]["mode_consistency"] <= 1
    assert res["env_kwargs"] == {"start_bank": 3}  # training episodes from a bank of 3
    # the periodic evaluation (at 8) is a part of the training wall; the final one is not
    assert 0 < res["eval_wall_s"] < res["train_wall_s"]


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
    assert state["revisions"] == {
        "env": ENV_REVISIONS["meta"],
        "scenario": SCENARIO_REVISIONS["merge"],
    }
    torch.save({**state, "revisions": {"env": ENV_REVISIONS["meta"], "scenario": 1}}, out / RNG)
    with pytest.raises(ValueError, match="trained on environment revisions"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 96, out, resume=True, **kw)


def test_unmasked_algorithms_train_on_mode_actions(tmp_path: Path) -> None:
    """PPO and DQN draw masked modes; their env replaces those instead of raising."""
    for algo in ("PPO", "DQN"):
        ppo = {"n_steps": 8, "batch_size": 16} if algo == "PPO" else {}
        kw = tiny_rl_options(eval_every=1000, eval_episodes=1, ckpt_every=1000, algo_kwargs=ppo)
        res = train_rl("ctt_rl/Highway-v0", "mode", algo, 16, tmp_path / algo, **kw)
        assert res["decisions"] == 16


def tiny(**over) -> dict:
    """:func:`tiny_rl_options` with rare evaluations and checkpoints, 8-step rollouts."""
    base = {"eval_every": 1000, "eval_episodes": 1, "ckpt_every": 1000}
    algo = {"n_steps": 8, "batch_size": 16, "n_epochs": 1}
    return tiny_rl_options(**{**base, "algo_kwargs": algo, **over})


def decisions(out: Path) -> list[int]:
    return [json.loads(r)["decisions"] for r in (out / "eval.jsonl").read_text().splitlines()]


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_resume_refuses_other_settings_naming_them(tmp_path: Path) -> None:
    out = tmp_path / "run"
    train_rl(MERGE, "meta", "PPO", 16, out, **tiny(ckpt_every=16))
    assert json.loads((out / PROGRESS).read_text())["settings"]["env"] == MERGE
    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    asked = [  # (what differs, the expected message)
        ({"env_id": "ctt_rl/Highway-v0"}, r"env=ctt_rl/Merge-v0 \(asked: ctt_rl/Highway-v0\)"),
        ({"traffic": "ctt"}, r"traffic=idm \(asked: ctt\)"),
        ({"action_type": "trajectory"}, r"action_type=meta \(asked: trajectory\)"),
        ({"algo": "DQN"}, r"algo=PPO \(asked: DQN\)"),
        ({"num_envs": 3}, r"num_envs=2 \(asked: 3\)"),
        ({"env_kwargs": {**TINY_RL_ENV, "num_agents": 8}}, r"env_kwargs.num_agents=6 \(asked: 8\)"),
    ]
    for change, message in asked:
        kw = {"env_id": MERGE, "action_type": "meta", "algo": "PPO", **tiny(), **change}
        env_id, action_type, algo = kw.pop("env_id"), kw.pop("action_type"), kw.pop("algo")
        with pytest.raises(ValueError, match=message):
            train_rl(env_id, action_type, algo, 32, out, resume=True, **kw)
    # several at once are all named
    with pytest.raises(ValueError, match=r"algo=PPO \(asked: DQN\), traffic=idm \(asked: ctt\)"):
        train_rl(MERGE, "meta", "DQN", 32, out, resume=True, **tiny(traffic="ctt"))
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == files
    # a run stopped before run.json: its checkpoint's progress.json holds the record
    (out / "run.json").unlink()
    with pytest.raises(ValueError, match=r"env=ctt_rl/Merge-v0 \(asked: ctt_rl/Roundabout"):
        train_rl("ctt_rl/Roundabout-v0", "meta", "PPO", 32, out, resume=True, **tiny())
    # runs from before the record: the zip still tells its algorithm (no AssertionError)
    (out / PROGRESS).unlink()
    with pytest.raises(ValueError, match=r"algo=PPO \(asked: DQN\)"):
        train_rl(MERGE, "meta", "DQN", 32, out, resume=True, **tiny(algo_kwargs={}))
    # the recorded env_kwargs and algo_kwargs are reused when not given
    res = train_rl(MERGE, "meta", "PPO", 32, out, resume=True, **tiny(ckpt_every=16))
    assert res["decisions"] == 32 and res["env_kwargs"] == TINY_RL_ENV
    again = train_rl(
        MERGE, "meta", "PPO", 48, out, resume=True, **tiny(env_kwargs=None, algo_kwargs=None)
    )
    assert again["decisions"] == 48
    assert again["env_kwargs"] == TINY_RL_ENV
    assert again["algo_kwargs"] == {"n_steps": 8, "batch_size": 16, "n_epochs": 1}


def test_cli_resume_on_another_env_or_algo_is_a_usage_error(tmp_path: Path, capsys) -> None:
    out = tmp_path / "hw"
    base = ["train-rl", "--action-type", "trajectory", "--traffic", "idm", "--num-envs", "2"]
    base += ["--out", str(out), "--eval-episodes", "1", "--quiet", "--threads", "1"]
    base += ["--start-bank", "0"]  # every start simulated (the CLI's default is a bank)
    hw = ["--env", "ctt_rl/Highway-v0"]
    assert main([*base, *hw, "--algo", "PPO", "--n-steps", "4", "--steps", "8"]) == 0
    capsys.readouterr()
    meta = (out / "run.json").read_bytes()
    cases = [
        (["--env", "ctt_rl/Roundabout-v0", "--algo", "PPO"], "env=ctt_rl/Highway-v0 (asked: "),
        ([*hw, "--algo", "SAC"], "algo=PPO (asked: SAC)"),
        ([*hw, "--algo", "PPO", "--n-steps", "8"], "n_steps=4 (asked: 8)"),
    ]
    for argv, message in cases:
        assert main([*base, *argv, "--steps", "16", "--resume"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ctt-rl train-rl: error: ") and message in err
        assert len(err.splitlines()) == 1
    assert (out / "run.json").read_bytes() == meta
    # without --n-steps the run goes on with (and records) its n_steps=4 rollouts
    assert main([*base, *hw, "--algo", "PPO", "--steps", "16", "--resume"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["decisions"] == 16 and res["algo_kwargs"] == {"n_steps": 4, "batch_size": 8}
    assert json.loads((out / "run.json").read_text())["algo_kwargs"] == res["algo_kwargs"]
    # the run's own record tells render what it is
    assert policy_info(out / "model.zip") == {
        "algo": "PPO",
        "action_type": "trajectory",
        "plan_prior": False,
        "route_obs": True,
    }


def test_fresh_run_starts_clean_logs_and_one_row_per_decision_count(tmp_path: Path) -> None:
    """A run stopped after an evaluation but before its first checkpoint leaves eval.jsonl
    and tb/ behind: a fresh run starts them anew (train-ctt empties its log.jsonl)."""
    out = tmp_path / "run"
    (out / "tb" / "run_1").mkdir(parents=True)
    (out / "tb" / "run_1" / "events.out.tfevents.stale").write_bytes(b"old")
    (out / "eval.jsonl").write_text(json.dumps({"decisions": 16, "success_rate": 0.5}) + "\n")
    kw = tiny(eval_every=16, ckpt_every=16)
    res = train_rl(MERGE, "meta", "PPO", 32, out, **kw)
    # eval_every divides steps: the periodic row at 16 and the final one at 32, once each
    assert decisions(out) == [16, 32]
    assert res["eval"]["decisions"] == 32
    assert json.loads((out / "eval.jsonl").read_text().splitlines()[0]).get("success_rate") != 0.5
    assert not (out / "tb" / "run_1" / "events.out.tfevents.stale").exists()
    assert [p.name for p in (out / "tb").iterdir()] == ["run_1"]  # SB3's new run, not run_2
    # resuming the finished run re-evaluates it in place: no duplicate rows
    for _ in range(2):
        again = train_rl(MERGE, "meta", "PPO", 32, out, resume=True, **kw)
        assert again["decisions"] == 32
        assert decisions(out) == [16, 32]
    assert again["eval"]["success_rate"] == res["eval"]["success_rate"]  # same policy, seeds


def test_checkpoint_info_of_the_shipped_zips() -> None:
    assert checkpoint_info(POLICIES_DIR / "merge_mode_ppo.zip") == {
        "algo": "MaskablePPO",
        "action_type": "mode",
        "plan_prior": False,
        "route_obs": False,  # trained before the route observation
    }
    assert checkpoint_info(POLICIES_DIR / "merge_mode_ppo_prior.zip")["algo"] == "MaskablePPO"
    # a Box action space is trajectory or control: the zip alone does not say which
    assert checkpoint_info(POLICIES_DIR / "merge_trajectory_ppo.zip") == {
        "algo": "PPO",
        "plan_prior": False,
        "route_obs": False,
    }
    assert policy_info(POLICIES_DIR / "merge_trajectory_ppo.zip")["action_type"] == "trajectory"
    assert checkpoint_info(POLICIES_DIR / "policies.json") == {}  # not a zip


@pytest.mark.parametrize(
    ("algo", "action_type", "want"),
    [
        ("DQN", "meta", {"algo": "DQN", "action_type": "meta", "plan_prior": False}),
        ("SAC", "trajectory", {"algo": "SAC", "plan_prior": False}),
        ("PPO", "mode", {"algo": "PPO", "action_type": "mode", "plan_prior": False}),
        # every zip of today's environment observes the route
    ],
)
def test_checkpoint_info_of_each_algorithm(algo, action_type, want, tmp_path: Path) -> None:
    from ctt_rl.agents.factory import make_model
    from ctt_rl.envs.sb3 import CTTVecEnv

    kw = {"infeasible": "replace"} if action_type == "mode" else {}
    venv = CTTVecEnv(
        num_envs=1,
        seed=0,
        scenario="merge",
        traffic="idm",
        action_type=action_type,
        **TINY_RL_ENV,
        **kw,
    )
    extra = {"buffer_size": 64} if algo in ("DQN", "SAC") else {"n_steps": 8, "batch_size": 8}
    make_model(algo, venv, action_type, **extra).save(str(tmp_path / "m.zip"))
    assert checkpoint_info(tmp_path / "m.zip") == {**want, "route_obs": True}


def test_train_rl_prints_strict_json(tmp_path: Path) -> None:
    # a real 8-decision run: trajectory actions have no mode consistency (NaN)
    from ctt_rl.train import train_rl as module

    argv = ["train-rl", "--env", MERGE, "--action-type", "trajectory"]
    argv += ["--algo", "PPO", "--traffic", "idm", "--num-envs", "2", "--n-steps", "4"]
    argv += ["--steps", "8", "--eval-every", "8", "--eval-episodes", "1", "--quiet"]
    argv += ["--out", str(tmp_path / "m"), "--start-bank", "2"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert module.run_from_args(build_parser().parse_args(argv)) == 0
    text = out.getvalue()
    got = strict_loads(text)
    assert "NaN" not in text and got["eval"]["mode_consistency"] is None
