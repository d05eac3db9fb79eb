"""Tests of the reviewer's polish findings: checkpoint-loading messages, ``eval-ctt`` on
an empty dataset and the ``K`` it reports, ``train-ctt`` resume paths and ``--steps``,
strict JSON on stdout, and the demo's episode-0 label."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import tiny_ctt_config, tiny_merge_dataset

from ctt_rl.data.dataset import write_manifest
from ctt_rl.jsonio import strict_json
from ctt_rl.model.checkpoint import load_checkpoint, save_checkpoint
from ctt_rl.model.ctt import build_model
from ctt_rl.pretrained import load_pretrained
from ctt_rl.train.cli import build_parser, main
from ctt_rl.train.train_ctt import load_windows

torch.set_num_threads(1)

TINY = tiny_ctt_config()  # num_modes 4
TINY_ARGS = "--d-model 16 --d-edge 8 --heads 2 --enc-blocks 1 --refine-rounds 1 --num-modes 4"
TINY_ARGS += " --train-modes 4 --decode-train-modes 1 --free-factors 2 --values-per-factor 2"


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_merge_dataset(tmp_path_factory.mktemp("polish_data") / "merge")


@pytest.fixture(scope="module")
def nomode_ckpt(data, tmp_path_factory) -> Path:
    """An untrained no-mode baseline (4 latent codes) for the tiny dataset."""
    b = load_windows([data])
    torch.manual_seed(0)
    model = build_model(
        dataclasses.replace(TINY, mode_supervision=False), 20, b.num_hist, b.num_fut, b.dt
    )
    path = tmp_path_factory.mktemp("polish_ckpt") / "nomode.pt"
    save_checkpoint(path, model, step=0, epoch_state={}, rng_state={}, meta={})
    return path


# ---------------------------------------------------------------- 2. load_pretrained
def test_a_missing_user_path_says_the_file_does_not_exist(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError) as e:
        load_pretrained(missing)
    msg = str(e.value)
    assert msg.startswith(f"{missing}: checkpoint file is missing") and "shipped" not in msg
    assert "copy it to" not in msg


def test_a_directory_says_it_is_a_directory(tmp_path: Path) -> None:
    with pytest.raises(IsADirectoryError, match="is a directory, not a checkpoint file"):
        load_pretrained(tmp_path)
    (tmp_path / "ckpt_last.pt").write_bytes(b"")
    with pytest.raises(IsADirectoryError, match=r"ckpt_last\.pt"):  # names the run's file
        load_pretrained(tmp_path)


def test_cuda_without_cuda_says_so() -> None:
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA device"):
            load_pretrained(map_location=f"cuda:{torch.cuda.device_count()}")
        return
    for where in ("cuda", "cuda:0", torch.device("cuda")):
        with pytest.raises(ValueError, match="CUDA is not available") as e:
            load_pretrained(map_location=where)
        assert "corrupt" not in str(e.value)
    assert load_pretrained(map_location=torch.device("cpu")).cfg.num_modes >= 1


def test_eval_ctt_ckpt_errors_are_one_line(data, tmp_path: Path) -> None:
    for ckpt, needle in ((tmp_path, "is a directory"), (tmp_path / "x.pt", "is missing")):
        rc, _, err = run_cli(["eval-ctt", "--ckpt", str(ckpt), "--data", str(data), "--quiet"])
        assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
        assert err.startswith("ctt-rl eval-ctt: error: ")


# ---------------------------------------------------------------- 3. eval-ctt
def test_eval_ctt_on_an_empty_dataset_is_an_error(nomode_ckpt, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    write_manifest(empty, {"complete": True, "shards": []})
    rc, out, err = run_cli(
        ["eval-ctt", "--ckpt", str(nomode_ckpt), "--data", str(empty), "--json", "--quiet"]
    )
    assert rc == 2 and out == ""
    assert "no windows to evaluate" in err and str(empty) in err
    assert len(err.strip().splitlines()) == 1


def test_eval_ctt_reports_the_modes_a_no_mode_model_used(data, nomode_ckpt) -> None:
    argv = ["eval-ctt", "--ckpt", str(nomode_ckpt), "--data", str(data), "--modes", "8"]
    argv += ["--baseline-ckpt", str(nomode_ckpt), "--max-batches", "1", "--batch-size", "2"]
    rc, out, err = run_cli([*argv, "--json", "--quiet", "--latency"])
    assert rc == 0, err
    report = strict_loads(out)
    assert report["num_modes"] == 4  # its 4 latent codes, not the 8 asked for
    assert report["baselines"]["no_mode_latent"]["num_modes"] == 4
    assert report["latency"]["num_modes"] == 4
    rc, out, _ = run_cli([*argv, "--quiet"])
    assert rc == 0 and "K=4" in out


# ---------------------------------------------------------------- 4. train-ctt resume
def test_resume_compares_resolved_data_paths_and_keeps_the_runs_steps(
    data, tmp_path: Path, monkeypatch
) -> None:
    out = tmp_path / "run"
    base = ["train-ctt", "--out", str(out), "--batch-size", "2", "--warmup", "1"]
    base += ["--quiet", "--threads", "1", *TINY_ARGS.split()]
    rc, stdout, err = run_cli([*base, "--data", str(data), "--steps", "4", "--stop-after", "1"])
    assert rc == 0, err
    assert strict_loads(stdout.strip().splitlines()[-1])["step"] == 1
    # the same directory, spelled relative to another working directory
    monkeypatch.chdir(data.parent)
    rel = ["--data", f"./{data.name}/../{data.name}"]
    rc, stdout, err = run_cli([*base, *rel, "--resume", "--stop-after", "1"])
    assert rc == 0, err
    assert strict_loads(stdout.strip().splitlines()[-1])["step"] == 2
    ckpt = load_checkpoint(out / "ckpt_last.pt")
    assert ckpt["meta"]["train_config"]["steps"] == 4  # not the default 2000
    assert "note" not in err  # same total: the schedule is unchanged
    # another total extends the run, saying how the cosine schedule moves
    rc, stdout, err = run_cli([*base, *rel, "--resume", "--steps", "5"])
    assert rc == 0, err
    assert strict_loads(stdout.strip().splitlines()[-1])["step"] == 5
    assert "cosine schedule now ends at step 5" in err and "the run had 4" in err
    # another directory is still refused
    other = tiny_merge_dataset(tmp_path / "other")
    rc, _, err = run_cli([*base, "--data", str(other), "--resume"])
    assert rc == 2 and "data (checkpoint" in err


def test_steps_left_out_without_resume_is_the_default(tmp_path: Path) -> None:
    from ctt_rl.train.train_ctt_config import TrainConfig, config_from_args

    args = build_parser().parse_args(["train-ctt", "--data", "d", "--out", str(tmp_path)])
    assert args.steps is None
    assert config_from_args(args).steps == TrainConfig.steps == 2000


# ---------------------------------------------------------------- 5. strict JSON
def test_strict_json_turns_nan_and_inf_into_null() -> None:
    obj = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float32("nan")}
    obj |= {"d": np.float64(2.0), "e": (np.int64(3),), "f": {"g": torch.tensor(float("inf"))}}
    text = strict_json(obj)
    assert strict_loads(text) == {
        "a": None,
        "b": [None, None, 1.5],
        "c": None,
        "d": 2.0,
        "e": [3],
        "f": {"g": None},
    }
    assert "\n" not in text


def _capture(fn, args: argparse.Namespace) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert fn(args) == 0
    return out.getvalue()


def test_render_prints_strict_json(tmp_path: Path) -> None:
    # a real one-decision render: an ego that never closes in has min_ttc = inf
    from ctt_rl.train import render_env

    argv = ["render", "--env", "ctt_rl/Merge-v0", "--policy", "idle", "--traffic", "idm"]
    argv += ["--action-type", "meta", "--max-decisions", "1", "--out", str(tmp_path / "x.gif")]
    text = _capture(render_env.run_from_args, build_parser().parse_args(argv))
    got = strict_loads(text)
    assert "Infinity" not in text and "NaN" not in text and got["frames"] >= 1


def test_train_rl_prints_strict_json(tmp_path: Path) -> None:
    # a real 8-decision run: trajectory actions have no mode consistency (NaN)
    from ctt_rl.train import train_rl

    argv = ["train-rl", "--env", "ctt_rl/Merge-v0", "--action-type", "trajectory"]
    argv += ["--algo", "PPO", "--traffic", "idm", "--num-envs", "2", "--n-steps", "4"]
    argv += ["--steps", "8", "--eval-every", "8", "--eval-episodes", "1", "--quiet"]
    argv += ["--out", str(tmp_path / "m")]
    text = _capture(train_rl.run_from_args, build_parser().parse_args(argv))
    got = strict_loads(text)
    assert "NaN" not in text and got["eval"]["mode_consistency"] is None


# ---------------------------------------------------------------- 7. demo
@pytest.mark.parametrize("seed", [0, 7, 10_000, 2**40 + 3])
def test_the_gif_episode_starts_where_the_tables_episode_0_does(seed: int) -> None:
    """``env.reset(seed=seed)`` (gymnasium) and ``evaluate``'s episode 0 draw alike."""
    from gymnasium.utils.seeding import np_random

    from ctt_rl.train.demo import episode_rng, gif_starts_episode_0

    assert gif_starts_episode_0(seed)
    gym_rng, _ = np_random(seed)
    want = np.random.default_rng(np.random.SeedSequence([seed, 0])).random(8)
    assert np.array_equal(gym_rng.random(8), want)
    assert np.array_equal(episode_rng(seed, 0).random(8), want)
    assert not np.array_equal(episode_rng(seed, 1).random(8), want)


def test_the_demo_label_is_not_claimed_where_it_fails() -> None:
    from ctt_rl.train.demo import gif_starts_episode_0

    assert not gif_starts_episode_0(2**100)  # entropy longer than NumPy's pool
