"""``ctt-rl benchmark`` on a tiny configuration: rows, files, caching."""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
import warnings
from pathlib import Path

import pytest
import torch

from ctt_rl.envs.config import ENV_REVISIONS
from ctt_rl.envs.scenarios import SCENARIO_REVISIONS
from ctt_rl.train.benchmark import run_benchmark
from ctt_rl.train.benchmark_config import BenchmarkConfig

torch.set_num_threads(1)

SMALL = (("num_agents", 6), ("episode_sec", 3.0))


def tiny(out: Path, **kw) -> BenchmarkConfig:
    """A benchmark of seconds: IDM traffic, small scenes, one seed, 32 decisions."""
    base = dict(
        out=str(out),
        seeds=1,
        budget=32,
        episodes=2,
        eval_every=16,
        eval_episodes=2,
        num_envs=2,
        num_procs=1,
        traffic="idm",
        env_kwargs=SMALL,
    )
    return BenchmarkConfig(**{**base, **kw})


def test_tiny_benchmark_writes_rows_and_files_and_caches(tmp_path: Path) -> None:
    cfg = tiny(
        tmp_path / "bm",
        scenarios=("highway",),
        planners=("meta_dqn", "constant_speed", "highway_env_dqn"),
        anchor_steps=40,
    )
    res = run_benchmark(cfg, progress=False)
    rows = {r["planner"]: r for r in res["rows"]}
    assert set(rows) == {"meta_dqn", "constant_speed", "highway_env_dqn"}
    for r in rows.values():
        assert 0 <= r["success_rate"] <= 1 and 0 <= r["collision_rate"] <= 1
        assert r["episodes"] == 2
    assert rows["meta_dqn"]["train_wall_s"] > 0 and rows["constant_speed"]["train_wall_s"] == 0
    lo, hi = rows["constant_speed"]["success_rate_ci95"]  # Wilson, over 2 episodes: wide
    assert lo <= rows["constant_speed"]["success_rate"] <= hi and hi - lo > 0.5
    for r in rows.values():  # bootstrap intervals of the means, over the same episodes
        lo, hi = r["progress_m_ci95"]
        assert lo <= r["progress_m"] <= hi
    assert rows["meta_dqn"]["cls_ci95"] is not None
    assert rows["highway_env_dqn"]["jerk_ci95"] is None  # highway-env has no jerk
    out = Path(cfg.out)
    assert (out / "benchmark.csv").read_text().startswith("scenario,planner,success_rate")
    header = (out / "benchmark.csv").read_text().splitlines()[0].split(",")
    assert header.index("progress_m_ci95") == header.index("at_fault_collision_rate_ci95") + 1
    assert "| highway | meta_dqn |" in (out / "benchmark.md").read_text()
    assert (out / "curves_highway.png").is_file()
    assert {Path(p).name for p in res["files"]["gifs"]} == {
        f"highway_meta_dqn_r{ENV_REVISIONS['meta']}_s{SCENARIO_REVISIONS['highway']}.gif",
        f"highway_constant_speed_r{ENV_REVISIONS['trajectory']}"
        f"_s{SCENARIO_REVISIONS['highway']}.gif",
    }
    # a second invocation reuses every cached run and evaluation
    stamp = (out / "runs/highway/meta_dqn/seed0/model.zip").stat().st_mtime
    again = run_benchmark(cfg, progress=False)
    assert (out / "runs/highway/meta_dqn/seed0/model.zip").stat().st_mtime == stamp
    assert json.dumps(again["rows"]) == json.dumps(res["rows"])
    # a cached run of another budget is an error, never a row labelled with the wrong one
    with pytest.raises(ValueError, match="trained for 32 decisions"):
        run_benchmark(dataclasses.replace(cfg, budget=64), progress=False)
    # ... and so is one trained on another revision of the environment
    meta = out / "runs/highway/meta_dqn/seed0/run.json"
    info = json.loads(meta.read_text())
    assert info["env_revision"] == ENV_REVISIONS["meta"]
    meta.write_text(json.dumps({**info, "env_revision": ENV_REVISIONS["meta"] + 1}))
    with pytest.raises(ValueError, match=r"trained on revision \d+ of the 'meta' environment"):
        run_benchmark(cfg, progress=False)
    # ... or on other episode starts of the scenario
    assert info["scenario_revision"] == SCENARIO_REVISIONS["highway"]
    other = SCENARIO_REVISIONS["highway"] + 1
    meta.write_text(json.dumps({**info, "scenario_revision": other}))
    with pytest.raises(ValueError, match=rf"trained on revision {other} of the 'highway' starts"):
        run_benchmark(cfg, progress=False)
    meta.write_text(json.dumps(info))
    # ... and so is one trained with other training settings, or another anchor length
    with pytest.raises(ValueError, match=r"'num_envs': 2\}, this invocation asks .*'num_envs': 4"):
        run_benchmark(dataclasses.replace(cfg, num_envs=4), progress=False)
    with pytest.raises(ValueError, match=r"eval_every=16 \(asked: 8\)"):
        run_benchmark(dataclasses.replace(cfg, eval_every=8), progress=False)
    with pytest.raises(ValueError, match="holds a 40-step highway-env DQN"):
        anchor = dataclasses.replace(cfg, planners=("highway_env_dqn",), anchor_steps=80)
        run_benchmark(anchor, progress=False)


def test_shipped_policies_round_trip_and_quick_mode_evaluates_them(tmp_path: Path) -> None:
    from ctt_rl.agents.shipped import load_policy, shipped_policies
    from ctt_rl.train.benchmark_outputs import ship_policies

    cfg = tiny(
        tmp_path / "bm", scenarios=("merge",), planners=("trajectory_ppo",), n_steps=8, gifs=False
    )
    # trained on a start bank of 2 (a training-only setting the shipped env leaves out)
    cfg = dataclasses.replace(cfg, env_kwargs=(*cfg.env_kwargs, ("start_bank", 2)))
    trained = run_benchmark(cfg, progress=False)["rows"][0]
    dest = tmp_path / "policies"
    ship_policies(cfg, "ctt-rl benchmark (test)", dest)
    index = shipped_policies(dest)
    assert list(index) == ["merge/trajectory_ppo"]
    meta = index["merge/trajectory_ppo"]
    assert "start_bank" not in meta["env"] and meta["env"] == dict(SMALL)
    assert meta["algo"] == "PPO" and meta["decisions"] >= 32 and meta["command"]
    # the index and the card record the merge starts' revision
    sr = SCENARIO_REVISIONS["merge"]
    assert meta["scenario_revision"] == sr
    row = f"| merge/trajectory_ppo | PPO | {ENV_REVISIONS['trajectory']} s{sr} |"
    assert row in (dest / "POLICY_CARD.md").read_text()
    assert meta["held_out"]["success_rate"] == trained["success_rate"]
    assert "episode_values" not in meta["held_out"]  # the package keeps the summary
    assert meta["held_out"]["progress_m_ci95"] == trained["progress_m_ci95"]  # one seed
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # today's revisions: no warning
        model = load_policy("merge", "trajectory_ppo", dest)
    assert model.n_steps == 8  # the benchmark's rollout length reached the algorithm
    # processes that finish together ship in turn: every copy whole, the index complete
    errors: list[BaseException] = []

    def ship() -> None:
        try:
            ship_policies(cfg, "ctt-rl benchmark (test)", dest)
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    shippers = [threading.Thread(target=ship) for _ in range(3)]
    for t in shippers:
        t.start()
    for t in shippers:
        t.join()
    assert not errors and list(shipped_policies(dest)) == ["merge/trajectory_ppo"]
    assert not list(dest.glob("*.tmp"))
    load_policy("merge", "trajectory_ppo", dest)
    with pytest.raises(KeyError, match="shipped: merge/trajectory_ppo"):
        load_policy("highway", "mode_ppo", dest)
    # a policy of older merge starts still loads, with a warning naming both revisions
    stale = json.loads((dest / "policies.json").read_text())
    stale["merge/trajectory_ppo"]["scenario_revision"] = 1
    stale_dir = tmp_path / "stale"
    stale_dir.mkdir()
    (stale_dir / "policies.json").write_text(json.dumps(stale))
    name = Path(meta["file"]).name
    shutil.copy(dest / name, stale_dir / name)
    at = f"at {SCENARIO_REVISIONS['merge']} and {ENV_REVISIONS['trajectory']}"
    with pytest.warns(UserWarning, match=f"revision 1 of the merge starts.*{at}"):
        load_policy("merge", "trajectory_ppo", stale_dir)

    # --quick's path: the shipped policy is evaluated, nothing is trained
    quick = BenchmarkConfig(
        out=str(tmp_path / "quick"),
        scenarios=("merge",),
        planners=("trajectory_ppo",),
        seeds=1,
        episodes=2,
        num_envs=2,
        traffic="idm",
        gifs=False,
        use_shipped=True,
        policies_dir=str(dest),
        env_kwargs=SMALL,
    )
    row = run_benchmark(quick, progress=False)["rows"][0]
    assert row["success_rate"] == trained["success_rate"]  # same held-out episodes
    assert row["train_wall_s"] == meta["train_wall_s"]
    assert not (Path(quick.out) / "runs/merge/trajectory_ppo/seed0").exists()

    # a broken install (index without its zip) is an error, not an empty listing
    (dest / meta["file"]).unlink()
    with pytest.raises(FileNotFoundError, match="is missing"):
        shipped_policies(dest)


def test_quick_flag_evaluates_shipped_policies_at_reduced_sizes() -> None:
    import argparse

    from ctt_rl.train.benchmark_options import QUICK, add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config_from_args(p.parse_args(["--quick", "--out", "x"]))
    assert cfg.use_shipped and cfg.policies_dir is None  # the package's policies
    assert cfg.budget == QUICK["budget"] and cfg.episodes == QUICK["episodes"]
    # options given on the command line are kept
    mine = config_from_args(p.parse_args(["--quick", "--out", "x", "--scenarios", "roundabout"]))
    assert mine.scenarios == ("roundabout",) and mine.budget == QUICK["budget"]
    # also when the value given is the default
    same = config_from_args(p.parse_args(["--quick", "--out", "x", "--episodes", "100"]))
    assert same.episodes == 100 == BenchmarkConfig(out="x").episodes
    assert same.budget == QUICK["budget"]
    full = config_from_args(p.parse_args(["--out", "x", "--n-steps", "16"]))
    assert not full.use_shipped and full.n_steps == 16 and full.budget == 100_000


def test_env_fields_from_the_command_line_and_one_setting_per_out_dir(tmp_path: Path) -> None:
    import argparse

    from ctt_rl.train.benchmark_config import parse_env_fields
    from ctt_rl.train.benchmark_options import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = ["--out", "x", "--env", "follow_guard=traffic", "--env", "num_modes=2"]
    cfg = config_from_args(p.parse_args(args))
    assert dict(cfg.env_kwargs) == {"follow_guard": "traffic", "num_modes": 2}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_env_fields(["follow_guard"])
    with pytest.raises(ValueError, match="not an environment field; valid: .*follow_guard"):
        parse_env_fields(["no_such_field=1"])
    with pytest.raises(ValueError, match="not an environment field"):
        parse_env_fields(["traffic=idm"])  # has its own option
    # an out directory keeps the setting it was built with
    out = tmp_path / "bm"
    run_benchmark(tiny(out, scenarios=("highway",), planners=("constant_speed",)), False)
    assert json.loads((out / "settings.json").read_text()) == {
        "traffic": "idm",
        "env_kwargs": {"num_agents": 6, "episode_sec": 3.0},
        "num_envs": 2,
    }
    wider = tiny(out, scenarios=("highway",), planners=("constant_speed",), num_envs=4)
    with pytest.raises(ValueError, match="'num_envs': 2.*'num_envs': 4"):
        run_benchmark(wider, False)
    other = tiny(out, scenarios=("highway",), planners=("constant_speed",), traffic="replay")
    with pytest.raises(ValueError, match="choose another --out"):
        run_benchmark(other, False)
    guarded = tiny(
        out,
        scenarios=("highway",),
        planners=("constant_speed",),
        env_kwargs=(*SMALL, ("follow_guard", "traffic")),
    )
    with pytest.raises(ValueError, match="choose another --out"):
        run_benchmark(guarded, False)


def test_prior_mode_planner_trains_a_prior_policy_and_checks_its_cache(tmp_path: Path) -> None:
    from sb3_contrib import MaskablePPO

    from ctt_rl.agents.prior import MaskablePriorPolicy

    cfg = tiny(
        tmp_path / "bm",
        scenarios=("merge",),
        planners=("mode_ppo_prior",),
        budget=16,
        eval_every=16,
        n_steps=8,
        gifs=False,
    )
    row = run_benchmark(cfg, progress=False)["rows"][0]
    assert row["planner"] == "mode_ppo_prior" and 0 <= row["success_rate"] <= 1
    run = Path(cfg.out) / "runs/merge/mode_ppo_prior/seed0"
    assert isinstance(MaskablePPO.load(run / "model.zip").policy, MaskablePriorPolicy)
    meta = run / "run.json"
    info = json.loads(meta.read_text())
    assert info["prior_logits"] is True
    meta.write_text(json.dumps({**info, "prior_logits": False}))
    with pytest.raises(ValueError, match="not mode_ppo_prior's policy"):
        run_benchmark(cfg, progress=False)


def test_trajectory_prior_planner_and_ctt_plan_run_on_the_plan_prior_env(tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    from ctt_rl.agents.prior import PlanPriorPolicy

    cfg = tiny(
        tmp_path / "bm",
        scenarios=("merge",),
        planners=("trajectory_ppo_prior", "ctt_plan"),
        traffic="ctt",
        budget=16,
        eval_every=16,
        n_steps=8,
        gifs=False,
    )
    rows = run_benchmark(cfg, progress=False)["rows"]
    assert [r["planner"] for r in rows] == ["trajectory_ppo_prior", "ctt_plan"]
    assert all(0 <= r["success_rate"] <= 1 and r["progress_m"] > 0 for r in rows)
    run = Path(cfg.out) / "runs/merge/trajectory_ppo_prior/seed0"
    assert isinstance(PPO.load(run / "model.zip").policy, PlanPriorPolicy)
    info = json.loads((run / "run.json").read_text())
    assert info["prior_logits"] is True and info["plan_prior"] is True


def test_settings_from_before_num_envs_was_recorded_take_the_invocations(tmp_path: Path) -> None:
    from ctt_rl.train.benchmark import SETTINGS, _check_settings

    out = tmp_path / "old"
    out.mkdir()
    (out / SETTINGS).write_text(json.dumps({"traffic": "idm", "env_kwargs": dict(SMALL)}))
    _check_settings(tiny(out, planners=("idm",)))
    assert json.loads((out / SETTINGS).read_text())["num_envs"] == 2
    with pytest.raises(ValueError, match="choose another --out"):
        _check_settings(tiny(out, planners=("idm",), num_envs=8))
    # planners whose environment cannot be built fail at once, naming the clash
    with pytest.raises(ValueError, match="ctt_plan on highway: plan_prior needs .*'idm'"):
        tiny(out, planners=("idm", "ctt_plan"))


def test_processes_on_one_out_dir_share_the_runs_and_wait_for_each_other(tmp_path: Path) -> None:
    from ctt_rl.train.benchmark import _rule_run
    from ctt_rl.train.benchmark_config import eval_file, run_lock

    cfg = tiny(tmp_path / "bm", scenarios=("highway",), planners=("idm", "constant_speed"))
    cfg = dataclasses.replace(cfg, gifs=False)
    out = Path(cfg.out) / "runs/highway"
    got: list[dict] = []
    # "another process" holds constant_speed's run: the benchmark does idm first, then waits
    with run_lock(cfg, "highway_constant_speed", wait=False):
        worker = threading.Thread(target=lambda: got.append(run_benchmark(cfg, progress=False)))
        worker.start()
        mine = _rule_run(cfg, "highway", "constant_speed")
        idm_eval = out / "idm" / eval_file(cfg, "highway", "control")
        for _ in range(600):
            if idm_eval.is_file():
                break
            time.sleep(0.5)
        assert idm_eval.is_file() and worker.is_alive()  # the free run done, waiting on ours
    cached = out / "constant_speed" / eval_file(cfg, "highway", "trajectory")
    stamp = cached.stat().st_mtime
    worker.join(timeout=600)
    assert got, "the benchmark thread failed (its traceback is above)"
    rows = {r["planner"]: r for r in got[0]["rows"]}
    # the waiting benchmark took the other process's result instead of evaluating again
    assert rows["constant_speed"]["success_rate"] == mine["success_rate"]
    assert rows["constant_speed"]["progress_m"] == mine["progress_m"]
    assert cached.stat().st_mtime == stamp
    assert [r["planner"] for r in got[0]["rows"]] == ["idm", "constant_speed"]


def test_unknown_planner_scenario_or_traffic_is_a_usage_error_naming_the_valid_ones(capsys) -> None:
    from ctt_rl.train.benchmark import main

    for argv, valid in (
        (["--planners", "mode_ppo", "modeppo"], "trajectory_sac"),
        (["--scenarios", "ringroad"], "roundabout"),
        (["--traffic", "sumo"], "replay"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert valid in capsys.readouterr().err


def test_json_flag_prints_only_the_rows_on_stdout_and_progress_on_stderr(
    tmp_path: Path, capsys
) -> None:
    from ctt_rl.train.benchmark import main
    from ctt_rl.train.benchmark_config import ROW_KEYS

    argv = ["--out", str(tmp_path / "bm"), "--scenarios", "highway"]
    argv += ["--planners", "idm", "meta_dqn", "--seeds", "1", "--budget", "16"]
    argv += ["--eval-every", "16", "--eval-episodes", "2", "--episodes", "2", "--num-envs", "2"]
    argv += ["--traffic", "idm", "--no-gifs", "--json"]
    argv += ["--env", "num_agents=6", "--env", "episode_sec=3.0"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    rows = json.loads(cap.out)["rows"]
    assert [(r["scenario"], r["planner"]) for r in rows] == [
        ("highway", "idm"),
        ("highway", "meta_dqn"),
    ]
    assert set(ROW_KEYS) <= set(rows[0])
    assert "[benchmark 0/2] highway_idm" in cap.err
    assert f"[benchmark 1/2] highway_idm: success {rows[0]['success_rate']:.2f}" in cap.err
    assert "train-rl meta_dqn/seed0" in cap.err  # the training's own bar


def test_a_run_locked_by_another_process_is_busy_until_that_process_ends(tmp_path: Path) -> None:
    import subprocess
    import sys

    from ctt_rl.train.benchmark_config import RunBusy, run_lock

    cfg = tiny(tmp_path / "bm", scenarios=("highway",), planners=("idm",))
    path = Path(cfg.out) / "locks" / "highway_idm.lock"
    path.parent.mkdir(parents=True)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'w'); "
         "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)", str(path)],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(RunBusy):
            with run_lock(cfg, "highway_idm", wait=False):
                pass
    finally:
        holder.kill()
        holder.wait()
    with run_lock(cfg, "highway_idm", wait=False):  # a killed holder leaves no stale lock
        pass


def test_row_intervals_of_the_means_pool_the_episodes_of_every_seed() -> None:
    """Two seeds' evaluations: the row's bootstrap interval is that of their episodes
    pooled (like the Wilson intervals of the rates); a seed without per-episode values
    (an evaluation cached before they were kept) leaves it unknown."""
    import numpy as np

    from ctt_rl.agents.evaluate import CI_MEANS, bootstrap_interval, wilson_interval
    from ctt_rl.train.benchmark import _mean_rows

    def run(progress: list[float]) -> dict:
        vals = {k: [] for k in CI_MEANS} | {"progress_m": progress, "jerk": [1.0] * 4}
        return {
            "success_rate": 0.5,
            "collision_rate": 0.25,
            "progress_m": float(np.mean(progress)),
            "jerk": 1.0,
            "mode_consistency": float("nan"),
            "episodes": 4.0,
            "decisions_to_80": None,
            "decisions_to_90": None,
            "episode_values": vals,
        }

    a, b = run([10.0, 20.0, 30.0, 40.0]), run([50.0, 60.0, 70.0, 80.0])
    row = _mean_rows("highway", "idm", [a, b], budget=0)
    assert row["progress_m"] == 45.0
    assert row["progress_m_ci95"] == list(bootstrap_interval([10.0 * i for i in range(1, 9)]))
    assert row["jerk_ci95"] == [1.0, 1.0]
    assert row["mode_consistency_ci95"] is None and row["cls_ci95"] is None
    assert row["success_rate_ci95"] == list(wilson_interval(0.5, 8))
    old = {k: v for k, v in b.items() if k != "episode_values"}
    assert _mean_rows("highway", "idm", [a, old], budget=0)["progress_m_ci95"] is None


def test_ray_executor_builds_the_same_rows_on_a_local_two_cpu_instance(tmp_path: Path) -> None:
    """The grid as Ray tasks (a local 2-CPU instance) gives the local executor's rows, and
    its runs are cached: the local executor then reads them back instead of rebuilding."""
    pytest.importorskip("ray")  # the cluster extra; `make venv` installs it
    planners = ("constant_speed", "brake")
    ray_cfg = tiny(tmp_path / "ray", scenarios=("highway", "merge"), planners=planners)
    res = run_benchmark(ray_cfg, progress=False, executor="ray", ray_cpus=2)
    local = run_benchmark(
        tiny(tmp_path / "local", scenarios=("highway", "merge"), planners=planners), progress=False
    )
    key = lambda r: (r["scenario"], r["planner"])  # noqa: E731
    by_ray, by_local = {key(r): r for r in res["rows"]}, {key(r): r for r in local["rows"]}
    assert set(by_ray) == {(s, p) for s in ("highway", "merge") for p in planners}
    for k, r in by_ray.items():  # same seeded episodes, same computation: equal
        for m in ("success_rate", "collision_rate", "progress_m", "mean_speed"):
            assert r[m] == by_local[k][m], (k, m)
    cached = list((tmp_path / "ray").rglob("eval_*.json"))
    assert len(cached) == 4
    stamps = {p: p.stat().st_mtime_ns for p in cached}
    again = run_benchmark(ray_cfg, progress=False)  # local executor on the Ray-built cache
    assert [key(r) for r in again["rows"]] == [key(r) for r in res["rows"]]
    assert {p: p.stat().st_mtime_ns for p in cached} == stamps


def test_executor_settings_are_checked(tmp_path: Path) -> None:
    cfg = tiny(tmp_path / "bm", scenarios=("highway",), planners=("brake",))
    with pytest.raises(ValueError, match="unknown executor 'dask'"):
        run_benchmark(cfg, progress=False, executor="dask")
    with pytest.raises(ValueError, match="settings of executor='ray'"):
        run_benchmark(cfg, progress=False, address="ray://head:10001")


def test_results_reads_the_built_runs_and_builds_nothing(tmp_path: Path) -> None:
    from ctt_rl.train.benchmark import results

    built = run_benchmark(
        tiny(tmp_path / "bm", scenarios=("highway",), planners=("brake",)), progress=False
    )
    files = {p: p.stat().st_mtime_ns for p in (tmp_path / "bm").rglob("*") if p.is_file()}
    # another planner and scenario asked for: reported missing, not built
    ask = tiny(tmp_path / "bm", scenarios=("highway", "merge"), planners=("brake", "meta_dqn"))
    table = results(ask)
    assert [(r["scenario"], r["planner"]) for r in table["rows"]] == [("highway", "brake")]
    assert table["rows"][0]["success_rate"] == built["rows"][0]["success_rate"]
    assert table["rows"][0]["budget"] == 0 and table["rows"][0]["seeds"] == 1
    assert set(table["missing"]) == {
        "highway_meta_dqn_seed0",
        "merge_brake",
        "merge_meta_dqn_seed0",
    }
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "bm").rglob("*") if p.is_file()} == files
    with pytest.raises(FileNotFoundError, match="no benchmark there"):
        results(tiny(tmp_path / "empty", planners=("brake",)))
