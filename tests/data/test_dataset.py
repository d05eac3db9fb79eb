"""Tests of the sharded dataset format: shard IO, manifest, verification, atomic writes."""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import pytest
import torch

from ctt_rl.data import dataset as dataset_mod
from ctt_rl.data.dataset import (
    FORMAT,
    VERSION,
    DatasetError,
    SceneDataset,
    atomic_write_bytes,
    read_manifest,
    read_shard,
    write_manifest,
    write_shard,
)
from ctt_rl.scene import LaneRelation, SceneBatch, collate


def make_batch(b: int = 3, n: int = 4, t: int = 26, m: int = 5, p: int = 20, seed: int = 0):
    """A small random batch whose every field holds non-trivial values."""
    g = torch.Generator().manual_seed(seed)
    heading = torch.rand(b, m, p, generator=g) * 6.0 - 3.0
    xysc = torch.cat(
        [
            torch.randn(b, m, p, 2, generator=g) * 50.0,
            torch.sin(heading)[..., None],
            torch.cos(heading)[..., None],
        ],
        -1,
    )
    return SceneBatch(
        agent_xy=torch.randn(b, n, t, 2, generator=g) * 30.0,
        agent_heading=torch.rand(b, n, t, generator=g) * 6.0 - 3.0,
        agent_speed=torch.rand(b, n, t, generator=g) * 30.0,
        agent_valid=torch.rand(b, n, t, generator=g) > 0.3,
        agent_length=torch.rand(b, n, generator=g) * 3.0 + 3.0,
        agent_width=torch.rand(b, n, generator=g) + 1.5,
        agent_type=torch.randint(0, 4, (b, n), generator=g),
        agent_id=torch.randint(-1, 1000, (b, n), generator=g),
        lane_xysc=xysc,
        lane_width=torch.rand(b, m, generator=g) + 3.0,
        lane_valid=torch.rand(b, m, generator=g) > 0.2,
        lane_id=torch.randint(-1, 500, (b, m), generator=g),
        lane_source_id=torch.randint(-1, 50, (b, m), generator=g),
        lane_relation=torch.randint(0, len(LaneRelation), (b, m, m), generator=g),
        t0=torch.rand(b, generator=g) * 10.0,
        dt=0.2,
        num_hist=6,
    )


def assert_batches_equal(a: SceneBatch, b: SceneBatch) -> None:
    ta, tb = a.tensors(), b.tensors()
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k].dtype == tb[k].dtype, k
        assert ta[k].shape == tb[k].shape, k
        assert torch.equal(ta[k], tb[k]), k
    assert a.statics() == b.statics()


@pytest.fixture()
def shard(tmp_path: Path) -> tuple[Path, SceneBatch, dict]:
    batch = make_batch()
    path = tmp_path / "shard-00000.pt"
    record = write_shard(path, batch, {"job": 0, "source": "unit"})
    return path, batch, record


# ----------------------------------------------------------------------------- shards


def test_round_trip_equals_input_field_by_field(shard) -> None:
    path, batch, record = shard
    for loaded in (read_shard(path, record), read_shard(path)):
        assert isinstance(loaded, SceneBatch)
        assert_batches_equal(loaded, batch)
        assert loaded.lane_relation.dtype == torch.int64


def test_round_trip_of_collated_padded_scenes(tmp_path: Path) -> None:
    scenes = make_batch(b=2, n=3, m=4, seed=1).scenes() + make_batch(b=1, n=5, m=2).scenes()
    batch = collate(scenes).pad(N=16, M=32)
    path = tmp_path / "s.pt"
    loaded = read_shard(path, write_shard(path, batch))
    assert_batches_equal(loaded, batch)
    assert loaded.agent_id.shape == (3, 16)
    assert (loaded.agent_id[:, 5:] == -1).all()
    assert not loaded.lane_valid[:, 4:].any()


def test_lane_relation_is_stored_narrow_and_restored_to_int64(shard) -> None:
    path, batch, _ = shard
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT and payload["version"] == VERSION
    assert payload["tensors"]["lane_relation"].dtype == torch.int8
    assert payload["tensors"]["agent_xy"].dtype == torch.float32
    assert read_shard(path).lane_relation.dtype == torch.int64
    assert torch.equal(read_shard(path).lane_relation, batch.lane_relation)


def test_record_has_windows_bytes_sha256_and_meta(shard) -> None:
    path, batch, record = shard
    data = path.read_bytes()
    assert record["file"] == path.name
    assert record["windows"] == batch.batch_size == 3
    assert record["bytes"] == len(data) == path.stat().st_size
    assert record["sha256"] == hashlib.sha256(data).hexdigest()
    assert record["job"] == 0 and record["source"] == "unit"


def test_same_batch_gives_byte_identical_shards(tmp_path: Path) -> None:
    a = write_shard(tmp_path / "a.pt", make_batch())
    b = write_shard(tmp_path / "b.pt", make_batch())
    assert a["sha256"] == b["sha256"] and a["bytes"] == b["bytes"]
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()


def test_truncated_shard_is_an_error_naming_the_file(shard) -> None:
    path, _, record = shard
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated") as e:
        read_shard(path, record)
    assert str(path) in str(e.value)


def test_truncated_shard_without_record_is_an_error_naming_the_file(shard) -> None:
    path, _, _ = shard
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    with pytest.raises(DatasetError) as e:
        read_shard(path)
    assert str(path) in str(e.value)


def test_flipped_byte_is_corrupt(shard) -> None:
    path, _, record = shard
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert path.stat().st_size == record["bytes"]
    with pytest.raises(DatasetError, match="corrupt") as e:
        read_shard(path, record)
    assert str(path) in str(e.value)


def test_garbage_file_without_record_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"this is not a torch file\n" * 20)
    with pytest.raises(DatasetError) as e:
        read_shard(path)
    assert str(path) in str(e.value)


def test_torch_file_of_another_format_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(DatasetError, match=f"not a {FORMAT} shard") as e:
        read_shard(path)
    assert str(path) in str(e.value)


def test_shard_of_another_version_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "v99.pt"
    batch = make_batch(b=1)
    buf = io.BytesIO()
    torch.save(
        {"format": FORMAT, "version": 99, "tensors": batch.tensors(), "statics": batch.statics()},
        buf,
    )
    path.write_bytes(buf.getvalue())
    with pytest.raises(DatasetError, match="version 99") as e:
        read_shard(path)
    assert str(path) in str(e.value)


def test_missing_shard_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "shard-00007.pt"
    with pytest.raises(DatasetError, match="missing") as e:
        read_shard(path)
    assert str(path) in str(e.value)


# --------------------------------------------------------------------------- manifest


def _dataset(root: Path, shards: int = 3, complete: bool = True) -> list[tuple[SceneBatch, dict]]:
    """Write ``shards`` shards (sizes 1, 2, 3, ...) and a manifest listing them."""
    out = []
    for k in range(shards):
        batch = make_batch(b=k + 1, seed=10 + k)
        out.append((batch, write_shard(root / f"shard-{k:05d}.pt", batch, {"job": k})))
    write_manifest(
        root,
        {
            "kind": "unit",
            "planned_shards": shards,
            "complete": complete,
            "shards": [r for _, r in out],
        },
    )
    return out


def test_manifest_round_trip_adds_format_and_version(tmp_path: Path) -> None:
    write_manifest(tmp_path, {"kind": "unit", "complete": True, "shards": []})
    manifest = read_manifest(tmp_path)
    assert manifest["format"] == FORMAT and manifest["version"] == VERSION
    assert manifest["kind"] == "unit" and manifest["shards"] == []
    assert json.loads((tmp_path / "manifest.json").read_text()) == manifest


def test_missing_directory_names_the_path(tmp_path: Path) -> None:
    root = tmp_path / "no-such-dir"
    for fn in (read_manifest, SceneDataset):
        with pytest.raises(DatasetError) as e:
            fn(root)
        assert str(root) in str(e.value)
    assert not root.exists()


def test_missing_manifest_names_the_path(tmp_path: Path) -> None:
    (tmp_path / "shard-00000.pt").write_bytes(b"x")
    for fn in (read_manifest, SceneDataset):
        with pytest.raises(DatasetError, match="missing manifest") as e:
            fn(tmp_path)
        assert str(tmp_path / "manifest.json") in str(e.value)


def test_unreadable_and_foreign_manifests(tmp_path: Path) -> None:
    path = tmp_path / "manifest.json"
    path.write_text('{"format": "ctt-rl-sce')
    with pytest.raises(DatasetError, match="unreadable manifest") as e:
        read_manifest(tmp_path)
    assert str(path) in str(e.value)
    path.write_text(json.dumps({"format": "something-else", "shards": []}))
    with pytest.raises(DatasetError, match=f"not a {FORMAT} manifest"):
        SceneDataset(tmp_path)


def test_complete_dataset_reads_every_shard_in_order(tmp_path: Path) -> None:
    written = _dataset(tmp_path)
    ds = SceneDataset(tmp_path)
    assert ds.num_shards == 3
    assert len(ds) == 1 + 2 + 3
    for (batch, _), loaded in zip(written, ds.iter_shards(), strict=True):
        assert_batches_equal(loaded, batch)
    assert_batches_equal(ds.load_all(), collate([b for b, _ in written]))


def test_incomplete_dataset_raises_unless_allowed(tmp_path: Path) -> None:
    written = _dataset(tmp_path, shards=2, complete=False)
    manifest = read_manifest(tmp_path)
    manifest["planned_shards"] = 5
    write_manifest(tmp_path, manifest)
    with pytest.raises(DatasetError, match="incomplete") as e:
        SceneDataset(tmp_path)
    assert "2 of 5" in str(e.value)
    assert str(tmp_path) in str(e.value)
    ds = SceneDataset(tmp_path, allow_incomplete=True)
    assert ds.num_shards == 2 and len(ds) == 1 + 2
    for (batch, _), loaded in zip(written, ds.iter_shards(), strict=True):
        assert_batches_equal(loaded, batch)


def test_dataset_reader_verifies_each_shard(tmp_path: Path) -> None:
    _dataset(tmp_path)
    path = tmp_path / "shard-00001.pt"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0x01
    path.write_bytes(bytes(data))
    ds = SceneDataset(tmp_path)
    ds.shard(0)
    ds.shard(2)
    with pytest.raises(DatasetError, match="corrupt") as e:
        ds.shard(1)
    assert str(path) in str(e.value)
    with pytest.raises(DatasetError):
        ds.load_all()
    path.unlink()
    with pytest.raises(DatasetError, match="missing") as e:
        list(ds.iter_shards())
    assert str(path) in str(e.value)


def test_empty_dataset_has_no_windows(tmp_path: Path) -> None:
    write_manifest(tmp_path, {"kind": "unit", "planned_shards": 0, "complete": True, "shards": []})
    ds = SceneDataset(tmp_path)
    assert len(ds) == 0 and ds.num_shards == 0
    with pytest.raises(DatasetError, match="no windows"):
        ds.load_all()


# ----------------------------------------------------------------------- atomic writes


def test_atomic_write_leaves_no_temp_files(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "dir" / "file.bin"
    atomic_write_bytes(target, b"first")
    assert target.read_bytes() == b"first"
    atomic_write_bytes(target, b"second, longer")
    assert target.read_bytes() == b"second, longer"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]
    write_shard(tmp_path / "s.pt", make_batch(b=1))
    write_manifest(tmp_path, {"complete": True, "shards": []})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "s.pt", "sub"]


def test_failed_atomic_write_creates_nothing(tmp_path: Path, monkeypatch) -> None:
    def boom(src, dst):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(dataset_mod.os, "replace", boom)
    target = tmp_path / "file.bin"
    with pytest.raises(OSError, match="simulated"):
        atomic_write_bytes(target, b"data")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OSError, match="simulated"):
        write_shard(tmp_path / "shard-00000.pt", make_batch(b=1))
    assert list(tmp_path.iterdir()) == []


def test_failed_atomic_write_keeps_the_old_file(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "manifest.json"
    write_manifest(tmp_path, {"complete": False, "shards": []})
    before = target.read_bytes()

    def boom(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        write_manifest(tmp_path, {"complete": True, "shards": []})
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]


def _save_payload(path: Path, **payload) -> None:
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, buf)
    path.write_bytes(buf.getvalue())


def test_a_shard_without_its_statics_is_rejected_not_defaulted(tmp_path: Path) -> None:
    # missing statics used to take the SceneBatch defaults (dt, num_hist) silently
    batch = make_batch(b=1)
    path = tmp_path / "s.pt"
    _save_payload(path, tensors=batch.tensors(), statics={})
    with pytest.raises(DatasetError, match="static fields") as e:
        read_shard(path)
    assert str(path) in str(e.value)


def test_a_record_whose_window_count_is_wrong_is_an_error(tmp_path: Path) -> None:
    (_, rec), *_ = _dataset(tmp_path, shards=1)
    with pytest.raises(DatasetError, match="1 windows, the manifest says 4"):
        read_shard(tmp_path / rec["file"], {**rec, "windows": 4})


def test_a_complete_manifest_missing_shards_is_an_error(tmp_path: Path) -> None:
    _dataset(tmp_path, shards=3)
    m = read_manifest(tmp_path)
    write_manifest(tmp_path, {**m, "shards": m["shards"][:2]})
    with pytest.raises(DatasetError, match="complete but lists 2 of 3 planned shards"):
        SceneDataset(tmp_path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[1, 2]", "not a ctt-rl-scenes manifest"),
        (json.dumps({"format": FORMAT, "version": 99, "shards": []}), "dataset version 99"),
        (
            json.dumps({"format": FORMAT, "version": VERSION, "shards": [{"file": "x"}]}),
            "malformed shard list",
        ),
    ],
)
def test_malformed_manifests_are_dataset_errors(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DatasetError, match=match):
        read_manifest(tmp_path)
