"""Tests of CTT training and checkpoints on a tiny model and a tiny simulated dataset:
the loss goes down, checkpoints round-trip and refuse other networks, resuming is exact
(also from ``train-ctt --resume`` with the data spelled another way, keeping the run's
``--steps``), ``--threads 0`` is torch's default, and a two-process torchrun run works."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import tiny_ctt_config, tiny_merge_dataset

from ctt_rl.metrics import METRIC_KEYS
from ctt_rl.model.checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    load_into,
    load_model,
    save_checkpoint,
)
from ctt_rl.model.ctt import CTT, build_model
from ctt_rl.train.cli import build_parser
from ctt_rl.train.train_ctt import load_windows, train
from ctt_rl.train.train_ctt_config import TrainConfig, config_from_args, lr_factor

torch.set_num_threads(1)

TINY = tiny_ctt_config()
TINY_ARGS = "--d-model 16 --d-edge 8 --heads 2 --enc-blocks 1 --refine-rounds 1 --num-modes 4"
TINY_ARGS += " --train-modes 4 --decode-train-modes 1 --free-factors 2 --values-per-factor 2"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """2 merge episodes of 8 s: 6 windows in 2 shards."""
    out = tmp_path_factory.mktemp("ctt_data") / "merge"
    return tiny_merge_dataset(out)


def config(data: Path, out: Path, **kw) -> TrainConfig:
    base = {
        "data": (str(data),),
        "val": (str(data),),
        "out": str(out),
        "steps": 6,
        "batch_size": 4,
        "lr": 3e-3,
        "warmup": 2,
        "eval_every": 100,
        "ckpt_every": 100,
        "log_every": 1,
        "val_batches": 1,
        "num_threads": 1,
        "model": TINY,
    }
    return TrainConfig(**{**base, **kw})


def tiny_model(data: Path, **kw) -> CTT:
    b = load_windows([data])
    settings = {"lane_points": 20, "num_hist": b.num_hist, "num_fut": b.num_fut, "dt": b.dt}
    return build_model(TINY, **{**settings, **kw})


@pytest.fixture(scope="module")
def run(data, tmp_path_factory) -> tuple[TrainConfig, dict]:
    """A 20-step run with validation and checkpoints every 10 steps."""
    out = tmp_path_factory.mktemp("ctt_run") / "run"
    cfg = config(data, out, steps=20, eval_every=10, ckpt_every=10, log_every=5)
    return cfg, train(cfg, progress=False)


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


# ---------------------------------------------------------------------------- training
def test_training_lowers_the_loss(run) -> None:
    _, res = run
    losses = res["losses"]
    assert len(losses) == 20 and res["step"] == 20
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < first, (first, last)


def test_run_writes_checkpoints_and_jsonl(run) -> None:
    cfg, res = run
    out = Path(cfg.out)
    for name in ("ckpt_last.pt", "ckpt_step10.pt", "ckpt_step20.pt"):
        assert (out / name).is_file()
    assert res["checkpoint"] == str(out / "ckpt_last.pt")
    assert load_checkpoint(out / "ckpt_last.pt")["step"] == 20
    recs = records(out)
    train_recs = [r for r in recs if r["kind"] == "train"]
    val_recs = [r for r in recs if r["kind"] == "val"]
    assert [r["step"] for r in train_recs] == [5, 10, 15, 20]
    assert [r["step"] for r in val_recs] == [10, 20]
    terms = {"a2l", "a2a", "sm", "xy", "yaw", "a2l_con", "a2a_con", "effort", "jerk"}
    assert terms | {"loss", "lr", "steps_per_s", "grad_norm"} <= set(train_recs[0])
    assert set(METRIC_KEYS) | {"loss"} <= set(val_recs[0])
    assert res["val"]["scenes"] == 4.0  # val_batches=1 batch of 4 windows


def test_run_writes_tensorboard_scalars(run) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg, _ = run
    acc = EventAccumulator(str(Path(cfg.out) / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/xy", "train/sm", "train/lr", "train/steps_per_s", "val/ml_ade"} <= tags
    assert [e.step for e in acc.Scalars("val/min_fde")] == [10, 20]


def test_lr_schedule_warms_up_then_decays() -> None:
    cfg = TrainConfig(data=("x",), out="y", steps=100, warmup=10, min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[9:], f[10:], strict=False))
    assert f[-1] == pytest.approx(0.1, abs=1e-3)
    const = dataclasses.replace(cfg, schedule="constant")
    assert lr_factor(50, const) == 1.0


def test_every_parameter_gets_a_gradient(data) -> None:
    """DistributedDataParallel runs without find_unused_parameters: nothing may be unused."""
    batch = load_windows([data])[torch.arange(3)]
    for ms in (True, False):
        model = build_model(
            dataclasses.replace(TINY, mode_supervision=ms),
            20,
            batch.num_hist,
            batch.num_fut,
            batch.dt,
        )
        model.loss(batch)[0].backward()
        unused = [n for n, p in model.named_parameters() if p.grad is None]
        assert not unused, (ms, unused)


# ---------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(data, tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = tiny_model(data)
    path = tmp_path / "c.pt"
    save_checkpoint(
        path, model, step=7, epoch_state={"epoch": 1}, rng_state=capture_rng_state(), meta={"a": 1}
    )
    back = load_model(path)
    assert back.cfg == TINY and not back.training
    assert (back.lane_points, back.num_hist, back.num_fut, back.dt) == (
        model.lane_points,
        model.num_hist,
        model.num_fut,
        model.dt,
    )
    sd, sd2 = model.state_dict(), back.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    payload = load_checkpoint(path)
    assert payload["step"] == 7 and payload["epoch_state"] == {"epoch": 1}
    assert payload["meta"] == {"a": 1} and payload["optimizer"] is None
    batch = load_windows([data])[torch.arange(2)]
    model.eval()
    p1, p2 = model.predict(batch, num_modes=3), back.predict(batch, num_modes=3)
    assert torch.equal(p1.xy, p2.xy) and torch.equal(p1.log_prob, p2.log_prob)
    # load_into a fresh network of the same shape
    other = tiny_model(data)
    load_into(other, path)
    assert all(torch.equal(v, sd[k]) for k, v in other.state_dict().items())


def test_checkpoint_mismatch_names_file_and_keys(data, tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    save_checkpoint(path, tiny_model(data), step=0, epoch_state={}, rng_state={}, meta={})
    wider = build_model(dataclasses.replace(TINY, d_model=32), 20, 6, 20, 0.2)
    with pytest.raises(CheckpointError, match="d_model") as e:
        load_into(wider, path)
    assert str(path) in str(e.value) and "d_edge" not in str(e.value)
    shorter = tiny_model(data, num_fut=10)
    with pytest.raises(CheckpointError, match="num_fut"):
        load_into(shorter, path)
    nomode = build_model(dataclasses.replace(TINY, mode_supervision=False), 20, 6, 20, 0.2)
    with pytest.raises(CheckpointError, match="mode_supervision"):
        load_into(nomode, path)


def test_checkpoint_of_other_layers_is_a_short_error(data, tmp_path: Path) -> None:
    """Same config, other network code (renamed layers): a one-line summary, not a dump."""
    path = tmp_path / "c.pt"
    save_checkpoint(path, tiny_model(data), step=0, epoch_state={}, rng_state={}, meta={})
    payload = load_checkpoint(path)
    gone = sorted(payload["model"])[0]
    del payload["model"][gone]
    payload["model"]["old_layer.weight"] = torch.zeros(2)
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="do not fit") as e:
        load_model(path)
    msg = str(e.value)
    assert str(path) in msg and f"1 missing ({gone})" in msg
    assert "1 unexpected (old_layer.weight)" in msg and len(msg) < 600


def test_missing_and_corrupt_checkpoints_are_named(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="missing") as e:
        load_model(missing)
    assert str(missing) in str(e.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt") as e:
        load_model(bad)
    assert str(bad) in str(e.value)
    assert isinstance(e.value, ValueError)


# ---------------------------------------------------------------------------- resume
def test_resume_is_exact(data, tmp_path: Path) -> None:
    """6 steps in one go == 3 steps + 3 resumed (crossing an epoch of 6 windows, batch 4)."""
    one = config(data, tmp_path / "one", eval_every=3)
    res_one = train(one, progress=False)
    two = config(data, tmp_path / "two", eval_every=3)
    part = train(two, progress=False, stop_after=3)
    assert part["step"] == 3 and load_checkpoint(tmp_path / "two" / "ckpt_last.pt")["step"] == 3
    res_two = train(two, resume=True, progress=False)
    assert res_two["start_step"] == 3 and res_two["step"] == 6
    a = load_checkpoint(tmp_path / "one" / "ckpt_last.pt")
    b = load_checkpoint(tmp_path / "two" / "ckpt_last.pt")
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert a["epoch_state"] == b["epoch_state"] == {"epoch": 3, "index": 6, "windows": 6}
    assert res_one["losses"] == part["losses"] + res_two["losses"]
    steps = [r["step"] for r in records(tmp_path / "two") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4, 5, 6]
    # a finished run can be extended
    longer = train(dataclasses.replace(two, steps=8), resume=True, progress=False)
    assert (longer["start_step"], longer["step"]) == (6, 8)
    assert load_checkpoint(tmp_path / "two" / "ckpt_last.pt")["step"] == 8


def test_resume_and_restart_refusals(data, run, tmp_path: Path) -> None:
    cfg, _ = run
    with pytest.raises(CheckpointError, match="already holds"):
        train(cfg, progress=False)
    with pytest.raises(CheckpointError, match=r"lr \(checkpoint"):
        train(dataclasses.replace(cfg, lr=1e-4, steps=21), resume=True, progress=False)
    wide = dataclasses.replace(cfg, steps=21, model=dataclasses.replace(TINY, d_model=32))
    with pytest.raises(CheckpointError, match="d_model"):
        train(wide, resume=True, progress=False)
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        train(config(data, tmp_path / "empty"), resume=True, progress=False)
    # a finished run resumed with the same steps does nothing
    again = train(cfg, resume=True, progress=False)
    assert again["steps_run"] == 0 and again["step"] == 20


def test_init_warm_starts_from_weights_only(data, run, tmp_path: Path) -> None:
    cfg, _ = run
    src = Path(cfg.out) / "ckpt_last.pt"
    warm = config(data, tmp_path / "warm", steps=1, lr=1e-12, warmup=0, init=str(src))
    train(warm, progress=False)
    before = load_checkpoint(src)["model"]
    after = load_checkpoint(tmp_path / "warm" / "ckpt_last.pt")
    assert after["step"] == 1  # a fresh schedule, not the source's step 20
    for k, v in before.items():  # lr ~0: one step leaves the source weights
        torch.testing.assert_close(after["model"][k], v, atol=1e-6, rtol=0)
    wide = dataclasses.replace(TINY, d_model=32)
    other = config(data, tmp_path / "wide", init=str(src), model=wide)
    with pytest.raises(CheckpointError, match="d_model"):
        train(other, progress=False)


# ---------------------------------------------------------------------------- CLI
def test_cli_train_ctt(data, tmp_path: Path) -> None:
    from ctt_rl.train.cli import main

    out = tmp_path / "cli"
    argv = ["train-ctt", "--data", str(data), "--out", str(out), "--steps", "2"]
    argv += ["--batch-size", "2", "--quiet", "--threads", "1", "--no-mode-supervision"]
    argv += TINY_ARGS.split()
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(argv) == 0
    summary = json.loads(stdout.getvalue().strip().splitlines()[-1])
    assert summary["step"] == 2 and summary["val"] is None
    model = load_model(out / "ckpt_last.pt")
    assert not model.cfg.mode_supervision and model.cfg.d_model == 16
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        assert (
            main(["train-ctt", "--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "o")])
            == 2
        )
    assert "nodata" in stderr.getvalue()


def test_torchrun_two_processes(data, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).parent / "torchrun"
    launcher = (
        [str(torchrun)] if torchrun.exists() else [sys.executable, "-m", "torch.distributed.run"]
    )
    cmd = launcher + ["--standalone", "--nproc_per_node", "2", "-m", "ctt_rl.train.train_ctt"]
    cmd += ["--data", str(data), "--val", str(data), "--out", str(out), "--steps", "3"]
    cmd += [
        "--batch-size",
        "4",
        "--val-batches",
        "1",
        "--quiet",
        "--threads",
        "1",
        "--log-every",
        "1",
    ]
    cmd += TINY_ARGS.split()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = [line for line in res.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1, res.stdout  # only rank 0 prints
    summary = json.loads(lines[0])
    assert summary["world_size"] == 2 and summary["step"] == 3
    ckpt = load_checkpoint(out / "ckpt_last.pt")
    assert ckpt["step"] == 3 and ckpt["meta"]["world_size"] == 2
    assert [r["step"] for r in records(out) if r["kind"] == "train"] == [1, 2, 3]


def test_export_weights_drops_training_state(run, tmp_path: Path) -> None:
    from ctt_rl.model.checkpoint import export_weights, load_checkpoint, load_model

    cfg, _ = run
    src = Path(cfg.out) / "ckpt_last.pt"
    dst = export_weights(src, tmp_path / "ship.pt", {"note": "x"})
    payload = load_checkpoint(dst)
    assert payload["optimizer"] is None and payload["scheduler"] is None
    assert payload["meta"]["note"] == "x" and payload["step"] == load_checkpoint(src)["step"]
    assert dst.stat().st_size < src.stat().st_size
    a, b = load_model(src), load_model(dst)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    from ctt_rl.train.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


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
    args = build_parser().parse_args(["train-ctt", "--data", "d", "--out", str(tmp_path)])
    assert args.steps is None
    assert config_from_args(args).steps == TrainConfig.steps == 2000


def test_train_ctt_threads_zero_is_torch_default() -> None:
    base = ["train-ctt", "--data", "d", "--out", "o", "--steps", "1"]
    for threads, want in (("0", None), ("2", 2)):
        args = build_parser().parse_args([*base, "--threads", threads])
        assert config_from_args(args).num_threads == want
    assert config_from_args(build_parser().parse_args(base)).num_threads is None
