"""Tests of the dataset pipelines: simulated generation (seeding, workers, resuming,
extending, durations too short for a window) and the CommonRoad import (resumed only from
the same files), on tiny configurations."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ctt_rl.data.dataset import DatasetError, SceneDataset, read_manifest, write_manifest
from ctt_rl.data.highway import SCENARIOS, TrafficConfig, UnknownScenarioError, check_scenario
from ctt_rl.data.windows import WindowConfig
from ctt_rl.scene import SceneBatch
from ctt_rl.train.cli import build_parser, main
from ctt_rl.train.generate import (
    IMPORT_WINDOW,
    GenerateConfig,
    config_from_args,
    episode_seed,
    generate_dataset,
    import_commonroad,
    import_window_from_args,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
US101 = DATA / "USA_US101-1_1_T-1.xml"  # 61 steps (6.0 s), 2 vehicles
LANKER_SHORT = DATA / "USA_Lanker-1_4_T-1.xml"  # 16 steps: shorter than a full window

TINY = TrafficConfig(duration=8.0)


def cfg(**kw) -> GenerateConfig:
    base = {"scenario": "merge", "episodes": 4, "seed": 0, "episodes_per_shard": 1}
    return GenerateConfig(**{**base, "traffic": TINY, **kw})


def shard_files(root: Path) -> list[Path]:
    return sorted(root.glob("shard-*.pt"))


def assert_same_data(a: Path, b: Path) -> None:
    da, db = SceneDataset(a), SceneDataset(b)
    assert da.num_shards == db.num_shards > 0
    for sa, sb in zip(da.iter_shards(), db.iter_shards(), strict=True):
        assert sa.statics() == sb.statics()
        for k, v in sa.tensors().items():
            assert torch.equal(v, sb.tensors()[k]), k


def content(manifest: dict) -> dict:
    """A manifest without the format tag that only the file carries."""
    return {k: v for k, v in manifest.items() if k not in ("format", "version")}


def no_temp_files(root: Path) -> bool:
    return not [p for p in root.iterdir() if p.name.startswith(".")]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """merge, seed 0, 4 episodes of 8 s, one shard per episode (read-only: copy it)."""
    out = tmp_path_factory.mktemp("gen") / "base"
    generate_dataset(cfg(), out, progress=False)
    return out


@pytest.fixture()
def copy_of_base(base: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(base, out)
    return out


# ------------------------------------------------------------------------- generation


def test_manifest_of_a_generated_dataset(base: Path) -> None:
    manifest = read_manifest(base)
    assert manifest["kind"] == "highway-env"
    assert manifest["complete"] is True
    assert manifest["episodes"] == 4 and manifest["planned_shards"] == 4
    assert manifest["settings"] == json.loads(json.dumps(cfg().settings()))
    assert "episodes" not in manifest["settings"]
    assert manifest["settings"]["scenario"] == "merge"
    assert [r["job"] for r in manifest["shards"]] == [0, 1, 2, 3]
    assert [r["episodes"] for r in manifest["shards"]] == [[0], [1], [2], [3]]
    assert [r["file"] for r in manifest["shards"]] == [f.name for f in shard_files(base)]
    for r in manifest["shards"]:
        assert r["windows"] >= 1 and r["vehicles"] >= 1 and r["crashes"] >= 0
        assert len(r["sha256"]) == 64
    assert no_temp_files(base)
    ds = SceneDataset(base)
    assert len(ds) == sum(r["windows"] for r in manifest["shards"])
    assert ds.load_all().batch_size == len(ds)


def test_same_seed_same_data_and_records(base: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    ma = generate_dataset(cfg(episodes=2), a, progress=False)
    mb = generate_dataset(cfg(episodes=2), b, progress=False)
    assert ma["shards"] == mb["shards"]
    assert_same_data(a, b)
    # an episode's data do not depend on how many episodes the run has
    assert ma["shards"] == read_manifest(base)["shards"][:2]


def test_different_seeds_give_different_data(base: Path, tmp_path: Path) -> None:
    other = tmp_path / "seed1"
    m1 = generate_dataset(cfg(episodes=1, seed=1), other, progress=False)
    m0 = read_manifest(base)
    assert m1["shards"][0]["sha256"] != m0["shards"][0]["sha256"]
    a, b = SceneDataset(base).shard(0), SceneDataset(other).shard(0)
    same_shape = a.agent_xy.shape == b.agent_xy.shape
    assert not (same_shape and torch.equal(a.agent_xy, b.agent_xy))


def test_episode_seed_depends_on_seed_scenario_and_episode() -> None:
    def draw(*args) -> float:
        return float(np.random.default_rng(episode_seed(*args)).uniform())

    assert draw(0, "merge", 3) == draw(0, "merge", 3)
    values = {draw(0, "merge", 3), draw(1, "merge", 3), draw(0, "highway", 3), draw(0, "merge", 4)}
    assert len(values) == 4


def test_two_workers_give_byte_identical_shards(base: Path, tmp_path: Path) -> None:
    out = tmp_path / "w2"
    manifest = generate_dataset(cfg(), out, workers=2, progress=False)
    assert manifest["complete"] is True
    assert manifest["shards"] == read_manifest(base)["shards"]
    files = shard_files(base)
    assert [f.name for f in shard_files(out)] == [f.name for f in files]
    for f in files:
        assert (out / f.name).read_bytes() == f.read_bytes()


def test_resume_after_interruption_regenerates_the_missing_shard(copy_of_base: Path) -> None:
    out = copy_of_base
    before = read_manifest(out)
    kept = {f.name: f.stat().st_mtime_ns for f in shard_files(out) if f.name != "shard-00002.pt"}
    # as if the run had been interrupted while shard 2 was being produced
    (out / "shard-00002.pt").unlink()
    manifest = dict(before)
    manifest["complete"] = False
    manifest["shards"] = [r for r in before["shards"] if r["job"] != 2]
    write_manifest(out, manifest)
    with pytest.raises(DatasetError, match="incomplete"):
        SceneDataset(out)

    after = generate_dataset(cfg(), out, progress=False)
    assert after["complete"] is True
    assert after["shards"] == before["shards"]  # same sha256 for the regenerated shard
    assert content(read_manifest(out)) == after
    for name, mtime in kept.items():
        assert (out / name).stat().st_mtime_ns == mtime, f"{name} was rewritten"
    ds = SceneDataset(out)
    assert [b.batch_size for b in ds.iter_shards()] == [r["windows"] for r in before["shards"]]


def test_resume_regenerates_a_listed_but_truncated_shard(copy_of_base: Path, capsys) -> None:
    out = copy_of_base
    before = read_manifest(out)
    path = out / "shard-00001.pt"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="truncated"):
        SceneDataset(out).shard(1)

    after = generate_dataset(cfg(), out, progress=False)
    err = capsys.readouterr().err
    assert "warning" in err and str(path) in err and "regenerated" in err
    assert after["complete"] is True
    assert after["shards"] == before["shards"]
    assert path.read_bytes() == data
    ds = SceneDataset(out)
    assert sum(b.batch_size for b in ds.iter_shards()) == len(ds)


def test_rerun_with_other_settings_is_refused(copy_of_base: Path) -> None:
    out = copy_of_base
    before = (out / "manifest.json").read_bytes()
    files = {f.name: f.read_bytes() for f in shard_files(out)}
    for other, named in (
        (cfg(seed=7), "seed: "),
        (cfg(traffic=TrafficConfig(duration=9.0)), "traffic.duration: "),
        (cfg(scenario="highway"), "scenario: merge -> highway"),
        (cfg(episodes_per_shard=2), "episodes_per_shard: "),
    ):
        with pytest.raises(DatasetError, match="other settings") as e:
            generate_dataset(other, out, progress=False)
        assert str(out) in str(e.value) and named in str(e.value)  # names what differs
    assert (out / "manifest.json").read_bytes() == before
    assert {f.name: f.read_bytes() for f in shard_files(out)} == files


def test_rerun_of_a_finished_run_changes_nothing(copy_of_base: Path) -> None:
    out = copy_of_base
    before = read_manifest(out)
    mtimes = {f.name: f.stat().st_mtime_ns for f in shard_files(out)}
    assert generate_dataset(cfg(), out, progress=False) == content(before)
    assert {f.name: f.stat().st_mtime_ns for f in shard_files(out)} == mtimes


def test_more_episodes_extend_the_dataset(copy_of_base: Path) -> None:
    out = copy_of_base
    before = read_manifest(out)
    mtimes = {f.name: f.stat().st_mtime_ns for f in shard_files(out)}
    after = generate_dataset(cfg(episodes=5), out, progress=False)
    assert after["complete"] is True
    assert after["episodes"] == 5 and after["planned_shards"] == 5
    assert after["shards"][:4] == before["shards"]
    assert after["shards"][4]["episodes"] == [4]
    for name, mtime in mtimes.items():
        assert (out / name).stat().st_mtime_ns == mtime, f"{name} was rewritten"
    assert SceneDataset(out).num_shards == 5


def test_extending_redoes_a_partial_last_shard(tmp_path: Path) -> None:
    out = tmp_path / "partial"
    first = generate_dataset(cfg(episodes=3, episodes_per_shard=2), out, progress=False)
    assert [r["episodes"] for r in first["shards"]] == [[0, 1], [2]]
    after = generate_dataset(cfg(episodes=4, episodes_per_shard=2), out, progress=False)
    assert [r["episodes"] for r in after["shards"]] == [[0, 1], [2, 3]]
    assert after["shards"][0] == first["shards"][0]
    assert after["shards"][1]["windows"] > first["shards"][1]["windows"]
    assert SceneDataset(out).load_all().batch_size == sum(r["windows"] for r in after["shards"])


def test_fewer_episodes_are_refused_not_shrunk(copy_of_base: Path) -> None:
    """A smaller rerun would list 2 of the 4 episodes and leave the other shards unlisted."""
    out = copy_of_base
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(DatasetError, match="holds a dataset of 4 episodes, more than the 2"):
        generate_dataset(cfg(episodes=2), out, progress=False)
    assert (out / "manifest.json").read_bytes() == before
    assert len(shard_files(out)) == 4 and SceneDataset(out).num_shards == 4


def test_unknown_scenario_lists_the_valid_names(tmp_path: Path) -> None:
    for make in (lambda: GenerateConfig(scenario="nowhere"), lambda: check_scenario("nowhere")):
        with pytest.raises(UnknownScenarioError) as e:
            make()
        msg = str(e.value)
        assert "nowhere" in msg
        for name in SCENARIOS:
            assert name in msg
    assert issubclass(UnknownScenarioError, ValueError)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kw", [{"episodes": 0}, {"episodes_per_shard": 0}])
def test_bad_episode_counts_are_rejected(kw) -> None:
    with pytest.raises(ValueError, match=">= 1"):
        cfg(**kw)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_gives_padded_windows(scenario: str, tmp_path: Path) -> None:
    manifest = generate_dataset(cfg(scenario=scenario, episodes=1), tmp_path, progress=False)
    assert manifest["complete"] is True and len(manifest["shards"]) == 1
    batch = SceneDataset(tmp_path).load_all()
    assert isinstance(batch, SceneBatch)
    b = batch.batch_size
    assert b >= 1 and b == manifest["shards"][0]["windows"]
    assert batch.num_hist == 6 and batch.dt == pytest.approx(0.2)
    assert batch.agent_xy.shape == (b, 16, 26, 2)
    assert batch.agent_valid.shape == (b, 16, 26)
    assert batch.lane_xysc.shape == (b, 32, 20, 4)
    assert batch.lane_relation.shape == (b, 32, 32)
    assert batch.lane_relation.dtype == torch.int64
    # the ego (agent 0) is observed at the current frame, and there is a lane map
    assert batch.agent_valid[:, 0, batch.current].all()
    assert batch.lane_valid.any(-1).all()
    # padding agents carry id -1 and are never valid
    absent = ~batch.agent_valid.any(-1)
    assert (batch.agent_id[absent] == -1).all()
    assert (batch.lane_id[~batch.lane_valid] == -1).all()
    # windows start after 1 s of history and leave 4 s of future in an 8 s log
    assert set(batch.t0.tolist()) <= {1.0, 2.0, 3.0}


# --------------------------------------------------------------------- CommonRoad import


def test_import_two_real_files(tmp_path: Path) -> None:
    out = tmp_path / "cr"
    manifest = import_commonroad([US101, LANKER_SHORT], out, progress=False)
    assert manifest["kind"] == "commonroad" and manifest["complete"] is True
    assert manifest["planned_shards"] == 2
    assert [r["source"] for r in manifest["shards"]] == [US101.name, LANKER_SHORT.name]
    assert all(r["windows"] >= 1 for r in manifest["shards"])
    ds = SceneDataset(out)
    us101, lanker = list(ds.iter_shards())
    for b in (us101, lanker):
        assert b.agent_xy.shape[1:] == (16, 26, 2)
        assert b.lane_xysc.shape[1:] == (32, 20, 4)
    assert len(ds) == us101.batch_size + lanker.batch_size
    # the short log keeps what future it has; frames past its end (1.5 s) are invalid
    k = torch.arange(26, dtype=torch.float32) - lanker.current
    frame_time = lanker.t0[:, None] + k[None] * 0.2  # (B, T)
    past_end = frame_time > 1.5 + 1e-3
    assert past_end.any()
    assert not (lanker.agent_valid & past_end[:, None]).any()
    assert lanker.agent_valid[:, 0, lanker.current].all()


def test_import_one_file_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "cr"
    manifest = import_commonroad([US101], out, progress=False)
    assert manifest["complete"] is True
    # 61 steps of 0.1 s: current frames at 1, 2, 3, 4, 5 s keep >= 0.6 s of future
    batch = SceneDataset(out).load_all()
    assert batch.t0.tolist() == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0])
    assert batch.agent_valid[:, :, -1].sum(-1).tolist()[0] > 0  # t0=1 s has a full future
    assert not batch.agent_valid[-1, :, -1].any()  # t0=5 s: padded past the log end
    mtime = (out / "shard-00000.pt").stat().st_mtime_ns
    assert import_commonroad([US101], out, progress=False) == manifest
    assert (out / "shard-00000.pt").stat().st_mtime_ns == mtime
    with pytest.raises(DatasetError, match="other settings"):
        import_commonroad([US101], out, WindowConfig(min_fut_sec=1.0), progress=False)


def test_import_of_a_too_short_recording_names_the_file(tmp_path: Path) -> None:
    full_future = WindowConfig()  # needs 1 s history + 4 s future
    with pytest.raises(DatasetError, match="too short") as e:
        import_commonroad([LANKER_SHORT], tmp_path / "cr", full_future, progress=False)
    assert str(LANKER_SHORT) in str(e.value)


def test_import_of_a_missing_file_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "cr"
    missing = DATA / "no_such_scenario.xml"
    with pytest.raises(FileNotFoundError) as e:
        import_commonroad([US101, missing], out, progress=False)
    assert "no_such_scenario.xml" in str(e.value)
    assert not (out / "manifest.json").exists()
    assert not out.exists() or not any(out.iterdir())


def test_import_needs_a_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one file"):
        import_commonroad([], tmp_path / "cr", progress=False)


def test_generated_manifest_is_json_with_final_newline(base: Path) -> None:
    text = (base / "manifest.json").read_text()
    assert text.endswith("\n")
    assert json.loads(text) == read_manifest(base)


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


def test_the_cli_options_are_the_configs_fields_with_their_defaults() -> None:
    p = build_parser()
    args = p.parse_args(["generate", "--scenario", "merge", "--out", "d"])
    assert config_from_args(args) == GenerateConfig(scenario="merge")
    argv = "--episodes 3 --seed 7 --episodes-per-shard 2 --duration 9 --stride 0".split()
    got = config_from_args(p.parse_args(["generate", "--scenario", "highway", "--out", "d", *argv]))
    assert got == GenerateConfig(
        scenario="highway",
        episodes=3,
        seed=7,
        episodes_per_shard=2,
        traffic=TrafficConfig(duration=9.0),
        window=WindowConfig(stride_sec=0.0),
    )
    args = p.parse_args(["import-commonroad", "a.xml", "--out", "d"])
    assert import_window_from_args(args) == IMPORT_WINDOW == WindowConfig(min_fut_sec=0.4)
    args = p.parse_args(["import-commonroad", "a.xml", "--out", "d", "--egos-per-time", "3"])
    assert import_window_from_args(args).egos_per_time == 3
