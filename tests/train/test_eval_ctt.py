"""Tests of CTT evaluation: metrics over every window, the baselines, the ``eval-ctt``
JSON report, latency timing, the missing-checkpoint errors (one line each), an empty
dataset and the ``K`` a no-mode model reports."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path

import pytest
import torch
from helpers import tiny_ctt_config

import ctt_rl.pretrained
from ctt_rl.data.dataset import SceneDataset, write_manifest
from ctt_rl.metrics import METRIC_KEYS
from ctt_rl.model.checkpoint import load_model, save_checkpoint
from ctt_rl.model.ctt import build_model
from ctt_rl.pretrained import load_pretrained
from ctt_rl.train.cli import main
from ctt_rl.train.eval_ctt import eval_report, evaluate, predict_latency
from ctt_rl.train.train_ctt import load_windows

torch.set_num_threads(1)

TINY = tiny_ctt_config()
REQUIRED = (
    "ml_ade",
    "min_ade",
    "ml_fde",
    "min_fde",
    "a2l_acc",
    "a2a_acc",
    "sm_acc",
    "a2l_consistency",
    "a2a_consistency",
    "collision_ml",
    "collision_all",
    "sm_ml_correct",
    "sm_cover",
)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_eval_ctt_json_report(data, ckpts) -> None:
    ctt, nomode = ckpts
    argv = ["eval-ctt", "--ckpt", str(ctt), "--data", str(data), "--json", "--quiet"]
    rc, out, err = run_cli(argv + ["--baseline-ckpt", str(nomode), "--modes", "3"])
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])  # strict JSON: NaN would have been written as null
    assert set(REQUIRED) <= set(report) and set(METRIC_KEYS) <= set(report)
    assert report["num_modes"] == 3 and report["scenes"] == 6.0
    base = report["baselines"]
    assert set(base) == {"constant_velocity", "no_mode_latent"}
    for name in ("constant_velocity", "no_mode_latent"):
        assert set(METRIC_KEYS) <= set(base[name]), name
        assert base[name]["scenes"] == 6.0
    cv = base["constant_velocity"]
    assert cv["ml_ade"] == pytest.approx(cv["min_ade"])  # one mode
    assert cv["a2l_consistency"] == 1.0  # its factors are its own labels
    assert report["min_ade"] <= report["ml_ade"] + 1e-9


def test_eval_ctt_without_baseline_and_autoregressive(data, ckpts) -> None:
    ctt, _ = ckpts
    argv = ["eval-ctt", "--ckpt", str(ctt), "--data", str(data), "--json", "--quiet"]
    rc, out, err = run_cli(argv + ["--autoregressive", "--max-batches", "1", "--batch-size", "2"])
    assert rc == 0, err
    report = json.loads(out)
    assert report["baselines"]["no_mode_latent"] is None
    assert report["autoregressive"] is True and report["scenes"] == 2.0
    rc, out, _ = run_cli(["eval-ctt", "--ckpt", str(ctt), "--data", str(data), "--quiet"])
    assert rc == 0 and "ml_ade" in out and "const-vel" in out


def test_eval_ctt_marginal_ranking(data, ckpts) -> None:
    # the ranking moves the most likely mode only: the candidates (so min-over-K and
    # cover), and the baselines, are the same as under the scorer
    ctt, nomode = ckpts
    argv = ["eval-ctt", "--ckpt", str(ctt), "--data", str(data), "--json", "--quiet"]
    argv += ["--baseline-ckpt", str(nomode), "--modes", "3"]
    reports = {}
    for ranking in ("scorer", "marginal"):
        rc, out, err = run_cli(argv + ["--ranking", ranking])
        assert rc == 0, err
        reports[ranking] = json.loads(out)
        assert reports[ranking]["ranking"] == ranking
    s, m = reports["scorer"], reports["marginal"]
    for key in ("min_ade", "min_fde", "sm_cover", "sm_cover_agent", "collision_all"):
        assert m[key] == pytest.approx(s[key]), key
    assert m["baselines"] == s["baselines"]
    with pytest.raises(SystemExit) as exit_info:  # argparse: usage error, exit 2
        run_cli(argv + ["--ranking", "energy"])
    assert exit_info.value.code == 2


def test_baseline_must_be_a_no_mode_model(data, ckpts) -> None:
    ctt, _ = ckpts
    argv = ["eval-ctt", "--ckpt", str(ctt), "--data", str(data), "--json", "--quiet"]
    rc, _, err = run_cli(argv + ["--baseline-ckpt", str(ctt)])
    assert rc == 2 and "no-mode" in err and str(ctt) in err


def test_missing_checkpoint_errors(data, tmp_path: Path, monkeypatch) -> None:
    missing = tmp_path / "missing.pt"
    rc, _, err = run_cli(["eval-ctt", "--ckpt", str(missing), "--data", str(data), "--json"])
    assert rc == 2 and str(missing) in err and "missing" in err
    monkeypatch.setattr(ctt_rl.pretrained, "PRETRAINED_PATH", tmp_path / "none" / "ctt.pt")
    rc, _, err = run_cli(["eval-ctt", "--data", str(data), "--json"])
    assert rc == 2 and "no shipped checkpoint at" in err and "train-ctt" in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(FileNotFoundError, match="no shipped checkpoint"):
        load_pretrained()


def test_load_pretrained_loads_a_given_file(ckpts) -> None:
    ctt, _ = ckpts
    assert load_pretrained(ctt).cfg == TINY


def test_evaluate_covers_every_window(data, ckpts) -> None:
    model = load_model(ckpts[0])
    full = evaluate(model, [data], num_modes=2, batch_size=4, progress=False)
    assert full["scenes"] == float(len(SceneDataset(data))) == 6.0
    assert set(full) == set(METRIC_KEYS)
    assert all(isinstance(v, float) for v in full.values())
    part = evaluate(model, [data], num_modes=2, batch_size=2, max_batches=1, progress=False)
    assert part["scenes"] == 2.0
    # batch size does not change the metrics (per-window accumulation)
    other = evaluate(model, [data], num_modes=2, batch_size=1, progress=False)
    for k in full:
        assert (math.isnan(full[k]) and math.isnan(other[k])) or full[k] == pytest.approx(other[k])


def test_evaluate_pads_shorter_windows(data) -> None:
    """A model predicting further than the data (e.g. short recordings) scores what exists."""
    torch.manual_seed(0)
    model = build_model(TINY, lane_points=20, num_hist=6, num_fut=25, dt=0.2)
    res = evaluate(model, [data], num_modes=2, progress=False)
    assert res["scenes"] == 6.0 and math.isfinite(res["ml_ade"])


def test_evaluate_names_an_incompatible_dataset(data) -> None:
    model = build_model(TINY, lane_points=20, num_hist=6, num_fut=10, dt=0.2)
    with pytest.raises(ValueError, match="merge") as e:
        evaluate(model, [data], progress=False)
    assert "future" in str(e.value)


def test_eval_report_and_latency(data, ckpts) -> None:
    ctt, nomode = ckpts
    rep = eval_report(ctt, [data], nomode, num_modes=2, max_batches=1, batch_size=3, latency=True)
    assert rep["baselines"]["no_mode_latent"]["num_modes"] == 2
    lat = rep["latency"]
    assert lat["one_shot_s"] > 0 and lat["autoregressive_s"] > 0 and lat["batch_size"] == 3
    batch = SceneDataset(data).shard(0)[:2]
    lat = predict_latency(load_model(ctt), batch, repeats=2, num_modes=2, warmup=0)
    assert set(lat) >= {"one_shot_s", "autoregressive_s", "one_shot_min_s", "repeats"}
    assert lat["one_shot_min_s"] <= lat["one_shot_s"]


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def nomode_ckpt(data, tmp_path_factory) -> Path:
    """An untrained no-mode baseline (4 latent codes) for the tiny dataset."""
    b = load_windows([data])
    torch.manual_seed(0)
    model = build_model(
        dataclasses.replace(TINY, mode_supervision=False), 20, b.num_hist, b.num_fut, b.dt
    )
    path = tmp_path_factory.mktemp("nomode_ckpt") / "nomode.pt"
    save_checkpoint(path, model, step=0, epoch_state={}, rng_state={}, meta={})
    return path


def test_eval_ctt_ckpt_errors_are_one_line(data, tmp_path: Path) -> None:
    for ckpt, needle in ((tmp_path, "is a directory"), (tmp_path / "x.pt", "is missing")):
        rc, _, err = run_cli(["eval-ctt", "--ckpt", str(ckpt), "--data", str(data), "--quiet"])
        assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
        assert err.startswith("ctt-rl eval-ctt: error: ")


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


def test_the_shipped_ctt_is_evaluated_against_the_shipped_no_mode_baseline(data, ckpts):
    """Without ``--ckpt`` the baseline defaults to the shipped one; ``--no-baseline``
    leaves it out, and naming both is a usage error."""
    from ctt_rl.pretrained import shipped_no_mode

    argv = ["eval-ctt", "--data", str(data), "--json", "--quiet", "--max-batches", "1"]
    _, nomode = ckpts
    with pytest.raises(SystemExit) as e:
        run_cli(argv + ["--no-baseline", "--baseline-ckpt", str(nomode)])
    assert e.value.code == 2
    assert shipped_no_mode() is not None  # the package ships checkpoints/nomode_default.pt
    rc, out, err = run_cli(argv)
    assert rc == 0, err
    assert json.loads(out)["baselines"]["no_mode_latent"] is not None
    rc, out, err = run_cli(argv + ["--no-baseline"])
    assert rc == 0, err
    assert json.loads(out)["baselines"]["no_mode_latent"] is None
