"""``ctt-rl render`` (``ctt_rl.train.render_env``) writing GIFs, on tiny settings. Moved
from tests/envs/test_env_cli.py; these belong in tests/train/test_render_env.py, which
another engineer owns: merge them there."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from PIL import Image

from ctt_rl.train.cli import main

torch.set_num_threads(1)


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
