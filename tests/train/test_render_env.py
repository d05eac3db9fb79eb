"""Tests of ``ctt-rl render``: a GIF of the episode's frames, ``ctt_plan`` given its
plan-prior env, bad policies refused, strict JSON on stdout, shipped SB3 zips played with
their own algorithm and action type, and a zip that does not tell its algorithm."""

from __future__ import annotations

import contextlib
import io
import json
import zipfile
from pathlib import Path

import torch
from PIL import Image

from ctt_rl.agents.shipped import POLICIES_DIR
from ctt_rl.train import render_env
from ctt_rl.train.cli import build_parser, main
from ctt_rl.train.train_rl import checkpoint_info

torch.set_num_threads(1)
MERGE = "ctt_rl/Merge-v0"


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_render_prints_strict_json(tmp_path: Path) -> None:
    # a real one-decision render: an ego that never closes in has min_ttc = inf
    argv = ["render", "--env", MERGE, "--policy", "idle", "--traffic", "idm"]
    argv += ["--action-type", "meta", "--max-decisions", "1", "--out", str(tmp_path / "x.gif")]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert render_env.run_from_args(build_parser().parse_args(argv)) == 0
    text = out.getvalue()
    got = strict_loads(text)
    assert "Infinity" not in text and "NaN" not in text and got["frames"] >= 1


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


def test_render_writes_a_gif(tmp_path: Path, capsys) -> None:
    out = tmp_path / "merge.gif"
    rc = main(
        ["render", "--env", "ctt_rl/Merge-v0", "--policy", "greedy", "--out", str(out)]
        + ["--max-decisions", "3"]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == 4 and res["decisions"] == 3
    with Image.open(out) as im:
        assert im.n_frames == 4 and im.size == (480, 480)


def test_render_gives_ctt_plan_its_plan_prior_env(tmp_path: Path, capsys) -> None:
    out = tmp_path / "plan.gif"
    args = ["render", "--env", "ctt_rl/Highway-v0", "--policy", "ctt_plan", "--out", str(out)]
    assert main([*args, "--action-type", "trajectory", "--max-decisions", "2"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == 3 and res["progress_m"] > 10.0


def test_render_refuses_bad_policies(tmp_path: Path, capsys) -> None:
    base = ["render", "--env", "ctt_rl/Highway-v0", "--out", str(tmp_path / "x.gif")]
    assert main([*base, "--policy", "greedy", "--action-type", "meta"]) == 2
    assert "needs action_type='mode'" in capsys.readouterr().err
    assert main([*base, "--policy", "nope.zip"]) == 2
    assert "no such policy checkpoint" in capsys.readouterr().err
