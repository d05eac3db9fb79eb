"""Sharded scene datasets: atomic shard files plus a JSON manifest.

Layout of a dataset directory::

    DIR/manifest.json      what was asked for, and the finished shards
    DIR/shard-00000.pt     a padded SceneBatch (torch.save of plain tensors)
    ...

Writes are atomic (temporary file, fsync, rename), and a shard is only listed in the
manifest after its file is complete, with its size and SHA-256; the manifest says
``"complete": true`` once every planned shard is there. A reader verifies each shard
against the manifest, so a truncated or corrupt file is an error naming it, never a
silently shorter dataset.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from ctt_rl.scene import SceneBatch, collate

__all__ = [
    "FORMAT",
    "VERSION",
    "DatasetError",
    "atomic_write_bytes",
    "write_shard",
    "read_shard",
    "read_manifest",
    "write_manifest",
    "SceneDataset",
]

FORMAT = "ctt-rl-scenes"
VERSION = 1
MANIFEST = "manifest.json"

# Narrower on-disk dtypes for fields whose values fit (restored on load).
_STORAGE = {"lane_relation": torch.int8}


class DatasetError(ValueError):
    """A dataset directory or shard is missing, incomplete, corrupt or incompatible."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_shard(path: Path, batch: SceneBatch, meta: dict[str, Any] | None = None) -> dict:
    """Save a batch as one shard, atomically.

    Returns:
        The manifest record ``{"file", "windows", "bytes", "sha256"}`` (plus ``meta``).
    """
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "tensors": {
            k: v.to(_STORAGE[k]) if k in _STORAGE else v for k, v in batch.tensors().items()
        },
        "statics": batch.statics(),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    record = {
        "file": path.name,
        "windows": batch.batch_size,
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
    }
    record.update(meta or {})
    return record


def read_shard(path: Path, record: dict | None = None) -> SceneBatch:
    """Load and validate one shard.

    Args:
        path: the shard file.
        record: its manifest record; when given, size and SHA-256 must match.

    Raises:
        DatasetError: naming the file, if it is missing, truncated, corrupt or of
            another format.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: shard file is missing")
    data = path.read_bytes()
    if record is not None:
        if len(data) != record["bytes"]:
            raise DatasetError(
                f"{path}: truncated or changed shard ({len(data)} bytes, manifest says "
                f"{record['bytes']})"
            )
        if hashlib.sha256(data).hexdigest() != record["sha256"]:
            raise DatasetError(f"{path}: corrupt shard (SHA-256 does not match the manifest)")
    try:
        payload = torch.load(io.BytesIO(data), weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise DatasetError(f"{path}: corrupt shard, cannot be read ({e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} shard")
    if payload.get("version") != VERSION:
        raise DatasetError(
            f"{path}: shard version {payload.get('version')}, this code reads {VERSION}"
        )
    statics = payload.get("statics")
    need = {f.name for f in SceneBatch.static_fields()}
    if not isinstance(statics, dict) or not need <= set(statics):
        have = sorted(statics) if isinstance(statics, dict) else statics
        raise DatasetError(f"{path}: shard lacks its static fields {sorted(need)} (has {have})")
    if not isinstance(payload.get("tensors"), dict):
        raise DatasetError(f"{path}: shard holds no tensors")
    tensors = {k: v.to(torch.int64) if k in _STORAGE else v for k, v in payload["tensors"].items()}
    try:
        batch = SceneBatch(**tensors, **statics)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: invalid scene data ({e})") from e
    if record is not None and "windows" in record and batch.batch_size != record["windows"]:
        raise DatasetError(
            f"{path}: {batch.batch_size} windows, the manifest says {record['windows']}"
        )
    return batch


def read_manifest(root: Path) -> dict:
    """Read ``root/manifest.json``.

    Raises:
        DatasetError: if the folder or manifest is missing or unreadable.
    """
    root = Path(root)
    path = root / MANIFEST
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    if not path.is_file():
        raise DatasetError(f"{path}: missing manifest; is {root} a ctt-rl dataset?")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable manifest ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("version") != VERSION:
        raise DatasetError(
            f"{path}: dataset version {manifest.get('version')}, this code reads {VERSION}"
        )
    shards = manifest.get("shards", [])
    keys = ("file", "windows", "bytes", "sha256")
    if not isinstance(shards, list) or not all(
        isinstance(r, dict) and all(k in r for k in keys) for r in shards
    ):
        raise DatasetError(f"{path}: malformed shard list (each record needs {', '.join(keys)})")
    return manifest


def write_manifest(root: Path, manifest: dict) -> None:
    """Write ``root/manifest.json`` atomically."""
    manifest = {"format": FORMAT, "version": VERSION, **manifest}
    atomic_write_bytes(Path(root) / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())


class SceneDataset:
    """Read a dataset directory shard by shard.

    Args:
        root: the dataset directory.
        allow_incomplete: read the finished shards of an unfinished run instead of
            raising.

    Raises:
        DatasetError: if the manifest is missing, or the run is incomplete.
    """

    def __init__(self, root: str | os.PathLike, allow_incomplete: bool = False):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        if not self.manifest.get("complete", False) and not allow_incomplete:
            done = len(self.manifest.get("shards", []))
            planned = self.manifest.get("planned_shards", "?")
            raise DatasetError(
                f"{self.root}: incomplete dataset ({done} of {planned} shards); rerun the "
                "same command to resume it"
            )
        self.records: list[dict] = list(self.manifest.get("shards", []))
        planned = self.manifest.get("planned_shards")
        if self.manifest.get("complete", False) and planned not in (None, len(self.records)):
            raise DatasetError(
                f"{self.root}: the manifest says complete but lists {len(self.records)} of "
                f"{planned} planned shards"
            )

    def __len__(self) -> int:
        """Number of windows."""
        return sum(r["windows"] for r in self.records)

    @property
    def num_shards(self) -> int:
        """Finished shards."""
        return len(self.records)

    def shard(self, k: int) -> SceneBatch:
        """Load shard ``k`` (verified against the manifest)."""
        r = self.records[k]
        return read_shard(self.root / r["file"], r)

    def iter_shards(self) -> Iterator[SceneBatch]:
        """Yield the shards in manifest order."""
        for k in range(self.num_shards):
            yield self.shard(k)

    def load_all(self) -> SceneBatch:
        """All windows as one batch.

        Raises:
            DatasetError: for an empty dataset.
        """
        if not self.records:
            raise DatasetError(f"{self.root}: dataset has no windows")
        return collate(list(self.iter_shards()))
