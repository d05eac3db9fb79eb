"""Tests of the ``ctt-rl`` command line, run in-process through ``main(argv)``."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ctt_rl.data.highway import SCENARIOS
from ctt_rl.train.cli import main

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
US101 = DATA / "USA_US101-1_1_T-1.xml"
SUBCOMMANDS = ("generate", "import-commonroad", "dataset-stats", "modes", "demo")
MODES = {"S", "CW", "CCW"}


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> tuple[Path, int, str, str]:
    """``ctt-rl generate`` of 2 tiny merge episodes: (dir, exit code, stdout, stderr)."""
    out = tmp_path_factory.mktemp("cli") / "merge"
    argv = ["generate", "--scenario", "merge", "--episodes", "2", "--duration", "8"]
    argv += ["--out", str(out), "--seed", "3", "--workers", "1", "--quiet"]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(argv)
    return out, rc, stdout.getvalue(), stderr.getvalue()


def one_json(text: str) -> dict:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return json.loads(lines[0])


def test_generate_prints_one_json_line(generated) -> None:
    out, rc, stdout, stderr = generated
    assert rc == 0
    summary = one_json(stdout)
    assert summary["out"] == str(out)
    assert summary["scenario"] == "merge" and summary["episodes"] == 2
    assert summary["shards"] == 1  # default --episodes-per-shard 5
    assert summary["windows"] > 0
    assert summary["wall_s"] >= 0
    assert "generate merge" not in stderr  # --quiet: no progress bar
    assert (out / "manifest.json").is_file()


def test_dataset_stats_json(generated, capsys) -> None:
    out, _, stdout, _ = generated
    assert main(["dataset-stats", str(out), "--json"]) == 0
    stats = one_json(capsys.readouterr().out)
    for key in (
        "windows",
        "agents_per_window",
        "lanes_per_window",
        "a2l_change_rate",
        "a2a_hist",
        "null_lane_rate",
    ):
        assert key in stats
    assert stats["windows"] == one_json(stdout)["windows"]
    assert set(stats["a2a_hist"]) == MODES
    assert sum(stats["a2a_hist"].values()) == stats["a2a_pairs"]
    assert 1 <= stats["agents_per_window"] <= 16
    assert 0 < stats["lanes_per_window"] <= 32
    assert 0 <= stats["a2l_change_rate"] <= 1 and 0 <= stats["null_lane_rate"] <= 1
    assert stats["shards"] == 1 and stats["kind"] == "highway-env"


def test_dataset_stats_text(generated, capsys) -> None:
    out, _, stdout, _ = generated
    assert main(["dataset-stats", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split(None, 1)[1] for line in lines}
    assert int(rows["windows"]) == one_json(stdout)["windows"]
    assert rows["kind"] == "highway-env"


def test_modes_of_a_commonroad_file_json(capsys) -> None:
    assert main(["modes", str(US101), "--json"]) == 0
    report = one_json(capsys.readouterr().out)
    assert report["source"] == str(US101)
    windows = report["windows"]
    # 6 s log at 1 s stride: current frames at 1..5 s
    assert [w["t0"] for w in windows] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0])
    for w in windows:
        assert w["agents"], w
        ids = [a["id"] for a in w["agents"]]
        assert len(set(ids)) == len(ids) and w["ego"] == ids[0]
        for a in w["agents"]:
            assert set(a) >= {"id", "final_lane"}
            assert a["final_lane"] is None or isinstance(a["final_lane"], int)
        for p in w["pairs"]:
            assert set(p) >= {"i", "j", "mode"}
            assert p["mode"] in MODES
            assert p["i"] in ids and p["j"] in ids and p["i"] != p["j"]
    assert any(a["final_lane"] is not None for w in windows for a in w["agents"])


def test_modes_of_a_dataset_dir(generated, capsys) -> None:
    out, _, stdout, _ = generated
    assert main(["modes", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("t0=") == one_json(stdout)["windows"]
    assert "agent" in text


def test_modes_of_a_missing_file(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nothing.xml"
    assert main(["modes", str(missing), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("ctt-rl modes: error: ")
    assert str(missing) in captured.err
    assert len(captured.err.strip().splitlines()) == 1


def test_dataset_stats_of_a_non_dataset_dir(tmp_path: Path, capsys) -> None:
    (tmp_path / "notes.txt").write_text("not a dataset\n")
    assert main(["dataset-stats", str(tmp_path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("ctt-rl dataset-stats: error: ")
    assert "missing manifest" in captured.err and str(tmp_path) in captured.err
    assert main(["dataset-stats", str(tmp_path / "nope")]) == 2
    assert "no such dataset directory" in capsys.readouterr().err


def test_import_commonroad_of_a_missing_file(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cr"
    missing = tmp_path / "nothing.xml"
    assert main(["import-commonroad", str(US101), str(missing), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ctt-rl import-commonroad: error: ") and str(missing) in err
    assert not (out / "manifest.json").exists()


def test_rerunning_the_same_generate_command_resumes(generated, capsys) -> None:
    out, _, stdout, _ = generated
    before = {f.name: f.read_bytes() for f in out.glob("shard-*.pt")}
    argv = ["generate", "--scenario", "merge", "--episodes", "2", "--duration", "8"]
    argv += ["--out", str(out), "--seed", "3", "--workers", "1", "--quiet"]
    assert main(argv) == 0, capsys.readouterr().err
    again = one_json(capsys.readouterr().out)
    assert again["windows"] == one_json(stdout)["windows"]
    assert {f.name: f.read_bytes() for f in out.glob("shard-*.pt")} == before


def test_generate_into_a_dir_of_other_settings(generated, capsys) -> None:
    out = generated[0]
    before = (out / "manifest.json").read_bytes()
    argv = ["generate", "--scenario", "merge", "--episodes", "2", "--duration", "8"]
    argv += ["--out", str(out), "--seed", "4", "--workers", "1", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ctt-rl generate: error: ") and "other settings" in err
    assert (out / "manifest.json").read_bytes() == before


def test_generate_unknown_scenario_is_a_usage_error(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["generate", "--scenario", "nowhere", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "nowhere" in err
    for name in SCENARIOS:
        assert name in err
    assert not (tmp_path / "x").exists()


def test_missing_subcommand_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 2
    assert "usage: ctt-rl" in capsys.readouterr().err


def test_console_script_help() -> None:
    exe = Path(sys.executable).parent / "ctt-rl"
    assert exe.is_file(), f"console script not installed next to {sys.executable}"
    res = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage: ctt-rl")
    for cmd in SUBCOMMANDS:
        assert cmd in res.stdout


def test_demo_writes_a_report_plot_and_gif(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes", "1", "--gif-decisions", "2"]) == 0
    text = capsys.readouterr().out
    assert "| ctt_greedy |" in text and "| idm |" in text
    from ctt_rl.agents.shipped import shipped_policies

    for meta in shipped_policies().values():  # the shipped merge policies join the table
        if meta["scenario"] == "merge":
            assert f"| {meta['planner']} |" in text
    assert "Ego ends on lane" in text and 'Instruction "Ego does not pass agent 1"' in text
    # the text is episode 0's first decision, and the GIF starts from episode 0's start
    assert "first scene mode in episode 0 (seed 10000, where the GIF starts)" in text
    for name in ("report.md", "planners.png", "merge_ctt_greedy.gif"):
        assert (out / name).is_file(), name
    assert "files:" in text


def test_import_commonroad_with_more_egos_and_a_shorter_stride(tmp_path: Path, capsys) -> None:
    f = str(DATA / "USA_US101-4_1_T-1.xml")
    assert main(["import-commonroad", f, "--out", str(tmp_path / "a"), "--quiet"]) == 0
    one = json.loads(capsys.readouterr().out)["windows"]
    args = ["--stride", "0.5", "--egos-per-time", "3", "--quiet"]
    assert main(["import-commonroad", f, "--out", str(tmp_path / "b"), *args]) == 0
    many = json.loads(capsys.readouterr().out)["windows"]
    assert one >= 1 and many >= 5 * one


# Bad values: (argv, the option the message names). Each is an argparse usage error
# (exit 2) before any work starts or any folder is written.
BAD_VALUES = [
    (["generate", "--scenario", "merge", "--episodes", "0"], "--episodes"),
    (["generate", "--scenario", "merge", "--duration", "-5"], "--duration"),
    (["generate", "--scenario", "merge", "--workers", "-3"], "--workers"),
    (["dataset-stats", "D", "--radius", "-5"], "--radius"),
    (["eval-ctt", "--data", "D", "--modes", "-3"], "--modes"),
    (["eval-ctt", "--data", "D", "--max-batches", "0"], "--max-batches"),
    (["eval-ctt", "--data", "D", "--threads", "-1"], "--threads"),
    (["bench", "--seconds", "0"], "--seconds"),
    (["bench", "--seconds", "nan"], "--seconds"),
    (["train-ctt", "--data", "D", "--steps", "-1"], "--steps"),
    (["train-ctt", "--data", "D", "--lr", "0"], "--lr"),
    (["train-rl", "--env", "ctt_rl/Merge-v0", "--action-type", "mode", "--algo",
      "MaskablePPO", "--steps", "-5"], "--steps"),
    (["train-rl", "--env", "ctt_rl/Merge-v0", "--action-type", "mode", "--algo", "Foo",
      "--steps", "5"], "--algo"),
    (["render", "--env", "ctt_rl/Foo-v0"], "--env"),
    (["render", "--env", "ctt_rl/Merge-v0", "--max-decisions", "-3"], "--max-decisions"),
    (["benchmark", "--num-envs", "0"], "--num-envs"),
    (["benchmark", "--n-steps", "x"], "--n-steps"),
    (["demo", "--episodes", "0"], "--episodes"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "option"), BAD_VALUES, ids=lambda x: " ".join(x)[:60])
def test_bad_values_are_usage_errors_naming_the_option(
    argv: list[str], option: str, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "out"
    if argv[0] not in ("bench", "dataset-stats"):  # the commands that write an --out
        argv = [*argv, "--out", str(out if argv[0] != "render" else out / "x.gif")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "Traceback" not in err
    assert not out.exists()


def test_values_argparse_cannot_see_fail_before_anything_is_written(tmp_path: Path, capsys) -> None:
    afile = tmp_path / "a_file"
    afile.write_text("not a folder")
    cases = [
        # an --out that is a file: one line, not a FileExistsError traceback
        (["generate", "--scenario", "merge", "--episodes", "1", "--out", str(afile)], "exists"),
        # a network setting the config rejects
        (["train-ctt", "--data", "D", "--out", str(tmp_path / "t"), "--heads", "0"], "heads"),
        # an environment field with a bad value: before the --out is tied to it
        (["benchmark", "--env", "follow_guard=bogus", "--out", str(tmp_path / "b")], "bogus"),
        (["benchmark", "--env", "episode_sec=-1", "--out", str(tmp_path / "b")], "episode_sec"),
        # a render target that is not a GIF, caught before the episode plays
        (["render", "--env", "ctt_rl/Merge-v0", "--out", str(tmp_path)], ".gif"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "b").exists() and not (tmp_path / "t").exists()


def test_a_file_that_is_no_checkpoint_is_named_in_one_line(tmp_path: Path, capsys) -> None:
    from ctt_rl.model.checkpoint import CheckpointError, load_checkpoint

    bad = tmp_path / "policy.zip"
    import zipfile

    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("data", "{}")
    with pytest.raises(CheckpointError, match=r"not a ctt-rl-checkpoint checkpoint") as e:
        load_checkpoint(bad)
    assert "\n" not in str(e.value) and str(bad) in str(e.value)


def test_modes_into_a_closed_pipe_subprocess(generated) -> None:
    """``ctt-rl modes ... | head``: no "error: [Errno 32] Broken pipe", no exit 2."""
    out = generated[0]
    exe = Path(sys.executable).parent / "ctt-rl"
    r, w = os.pipe()
    os.close(r)  # the reader is gone before anything is written
    try:
        res = subprocess.run(
            [str(exe), "modes", str(out)], stdout=w, stderr=subprocess.PIPE, timeout=120
        )
    finally:
        os.close(w)
    assert res.returncode == 141, res.stderr
    assert res.stderr == b"", res.stderr
