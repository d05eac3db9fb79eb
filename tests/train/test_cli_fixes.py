"""Known-answer tests of command-line fixes: ``train-rl --resume`` settings, fresh runs
and one evaluation row per decision count, ``import-commonroad`` sources, ``generate``
durations, ``train-ctt --threads 0`` and ``render`` of SB3 zips."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import pytest
import torch
from helpers import TINY_RL_ENV, tiny_rl_options

from ctt_rl.agents.shipped import POLICIES_DIR
from ctt_rl.data.dataset import DatasetError, read_manifest, write_manifest
from ctt_rl.data.highway import TrafficConfig
from ctt_rl.data.windows import WindowConfig
from ctt_rl.train.cli import build_parser, main
from ctt_rl.train.generate import GenerateConfig, import_commonroad
from ctt_rl.train.render_env import policy_info
from ctt_rl.train.train_ctt_config import config_from_args
from ctt_rl.train.train_rl import PROGRESS, checkpoint_info, train_rl

torch.set_num_threads(1)
DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
US101 = DATA / "USA_US101-1_1_T-1.xml"  # 61 steps (6.0 s), 2 vehicles
LANKER_SHORT = DATA / "USA_Lanker-1_4_T-1.xml"  # 16 steps
MERGE = "ctt_rl/Merge-v0"


def tiny(**over) -> dict:
    """:func:`tiny_rl_options` with rare evaluations and checkpoints, 8-step rollouts."""
    base = {"eval_every": 1000, "eval_episodes": 1, "ckpt_every": 1000}
    algo = {"n_steps": 8, "batch_size": 16, "n_epochs": 1}
    return tiny_rl_options(**{**base, "algo_kwargs": algo, **over})


def decisions(out: Path) -> list[int]:
    return [json.loads(r)["decisions"] for r in (out / "eval.jsonl").read_text().splitlines()]


# ------------------------------------------------------------ train-rl --resume (1, 5)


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
    }
    assert checkpoint_info(POLICIES_DIR / "merge_mode_ppo_prior.zip")["algo"] == "MaskablePPO"
    # a Box action space is trajectory or control: the zip alone does not say which
    assert checkpoint_info(POLICIES_DIR / "merge_trajectory_ppo.zip") == {
        "algo": "PPO",
        "plan_prior": False,
    }
    assert policy_info(POLICIES_DIR / "merge_trajectory_ppo.zip")["action_type"] == "trajectory"
    assert checkpoint_info(POLICIES_DIR / "policies.json") == {}  # not a zip


@pytest.mark.parametrize(
    ("algo", "action_type", "want"),
    [
        ("DQN", "meta", {"algo": "DQN", "action_type": "meta", "plan_prior": False}),
        ("SAC", "trajectory", {"algo": "SAC", "plan_prior": False}),
        ("PPO", "mode", {"algo": "PPO", "action_type": "mode", "plan_prior": False}),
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
    assert checkpoint_info(tmp_path / "m.zip") == want


# ------------------------------------------------------------- import-commonroad (2)


def test_import_resumes_only_from_the_same_files(tmp_path: Path) -> None:
    out = tmp_path / "cr"
    a, b, c = (tmp_path / d / US101.name for d in "abc")
    for d in (a, b, c):
        d.parent.mkdir()
    shutil.copy(US101, a)
    shutil.copy(US101, c)  # the same content elsewhere
    shutil.copy(LANKER_SHORT, b)  # other content under the same name
    manifest = import_commonroad([a], out, progress=False)
    (record,) = manifest["settings"]["files"]
    assert record["name"] == US101.name and len(record["sha256"]) == 64
    mtime = (out / "shard-00000.pt").stat().st_mtime_ns
    assert import_commonroad([c], out, progress=False) == manifest
    assert (out / "shard-00000.pt").stat().st_mtime_ns == mtime
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(DatasetError, match="imported from other files"):
        import_commonroad([b], out, progress=False)
    assert (out / "manifest.json").read_bytes() == before
    assert (out / "shard-00000.pt").stat().st_mtime_ns == mtime
    # an import from before the content was recorded is not resumed blindly
    old = read_manifest(out)
    old["settings"]["files"] = [US101.name]
    write_manifest(out, old)
    with pytest.raises(DatasetError, match="recorded only its files' names"):
        import_commonroad([a], out, progress=False)


# ---------------------------------------------------------------------- generate (7)


@pytest.mark.parametrize(
    ("duration", "window", "ok"),
    [
        (5.0, WindowConfig(), False),  # 50 log frames; a window spans 5 s + 1 frame
        (5.1, WindowConfig(), True),
        (1.4, WindowConfig(min_fut_sec=0.4), False),  # 1 s history + 0.4 s
        (1.5, WindowConfig(min_fut_sec=0.4), True),
    ],
)
def test_generate_duration_must_hold_a_window(duration, window, ok) -> None:
    make = lambda: GenerateConfig(  # noqa: E731
        scenario="merge", traffic=TrafficConfig(duration=duration), window=window
    )
    if ok:
        make()
    else:
        with pytest.raises(ValueError, match="too short for one window"):
            make()


def test_generate_cli_refuses_a_short_duration_before_writing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "g"
    argv = ["generate", "--scenario", "merge", "--episodes", "2", "--duration", "3"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "ctt-rl generate: error: duration 3 s is too short for one window (1 s history + "
        "4 s future at a 0.1 s log step): give --duration 5.1 or more"
    )
    assert not out.exists()


# --------------------------------------------------------------- train-ctt --threads (6)


def test_train_ctt_threads_zero_is_torch_default() -> None:
    base = ["train-ctt", "--data", "d", "--out", "o", "--steps", "1"]
    for threads, want in (("0", None), ("2", 2)):
        args = build_parser().parse_args([*base, "--threads", threads])
        assert config_from_args(args).num_threads == want
    assert config_from_args(build_parser().parse_args(base)).num_threads is None


# ---------------------------------------------------------------------- render (8)


def test_render_plays_shipped_zips_with_their_own_algo_and_action_type(
    tmp_path: Path, capsys
) -> None:
    gif = str(tmp_path / "x.gif")
    base = ["render", "--env", MERGE, "--out", gif, "--max-decisions", "1"]
    for name in ("merge_mode_ppo.zip", "merge_trajectory_ppo.zip"):
        assert main([*base, "--policy", str(POLICIES_DIR / name)]) == 0
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 2
    mode, traj = (
        str(POLICIES_DIR / "merge_mode_ppo.zip"),
        str(POLICIES_DIR / "merge_trajectory_ppo.zip"),
    )
    refused = [
        (["--policy", mode, "--algo", "SAC"], "trained with --algo MaskablePPO, not SAC"),
        (["--policy", traj, "--action-type", "mode"], "--action-type trajectory, not mode"),
        (["--policy", traj, "--plan-prior"], "trained on other observations than this env's"),
    ]
    for argv, message in refused:
        assert main([*base, *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ctt-rl render: error: ") and message in err
        assert len(err.splitlines()) == 1


def test_render_of_a_zip_that_does_not_tell_its_algorithm(tmp_path: Path, capsys) -> None:
    src = POLICIES_DIR / "merge_trajectory_ppo.zip"
    blind = tmp_path / "blind.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(blind, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "data":
                d = json.loads(data)
                del d["n_epochs"]  # the hint checkpoint_info reads for PPO
                data = json.dumps(d).encode()
            zout.writestr(item, data)
    assert "algo" not in checkpoint_info(blind)
    base = ["render", "--env", MERGE, "--policy", str(blind), "--out", str(tmp_path / "x.gif")]
    base += ["--action-type", "trajectory", "--max-decisions", "1"]
    assert main(base) == 2
    assert "cannot tell its SB3 algorithm; pass --algo" in capsys.readouterr().err
    assert main([*base, "--algo", "SAC"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot load it as a SAC policy" in err and len(err.splitlines()) == 1
    assert main([*base, "--algo", "PPO"]) == 0
