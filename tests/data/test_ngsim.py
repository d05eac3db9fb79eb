"""The NGSIM split: copies found by content, whole recordings held out."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ctt_rl.data.commonroad import load_commonroad
from ctt_rl.data.ngsim import position_overlap, split_recordings
from ctt_rl.train.generate import import_ngsim

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
A, A_COPY, B = "USA_US101-1_1_T-1.xml", "USA_US101-1_2_T-1.xml", "USA_US101-6_2_T-1.xml"


@pytest.fixture(scope="module")
def recs() -> dict[str, object]:
    return {n: load_commonroad(DATA / n) for n in (A, A_COPY, B)}


def test_the_readme_pair_is_a_copy_and_distinct_recordings_are_not(recs) -> None:
    assert position_overlap(recs[A], recs[A_COPY]) >= 0.95
    assert position_overlap(recs[A], recs[B]) < 0.05
    assert position_overlap(recs[A], recs[A]) == 1.0


def test_a_shifted_recording_is_not_a_copy(recs) -> None:
    moved = dataclasses.replace(recs[A], xy=recs[A].xy + np.array([0.5, 0.0]))
    assert position_overlap(recs[A], moved) < 0.05


def test_split_drops_the_later_copy_and_holds_out_whole_files(recs) -> None:
    paths = [A_COPY, B, A]
    split = split_recordings(paths, [recs[p] for p in paths], held_out=("USA_US101-6_2_T-1",))
    assert split.train == (A,)
    assert split.held_out == (B,)
    assert split.duplicates == ((A_COPY, A),)


def test_a_held_out_name_survives_its_copy(recs) -> None:
    paths = [A, A_COPY]
    split = split_recordings(paths, [recs[p] for p in paths], held_out=("USA_US101-1_2_T-1",))
    assert split.held_out == (A_COPY,) and split.train == ()
    assert split.duplicates == ((A, A_COPY),)


def test_unknown_held_out_name_is_an_error(recs) -> None:
    with pytest.raises(ValueError, match="USA_nowhere"):
        split_recordings([A], [recs[A]], held_out=("USA_nowhere",))


def test_import_ngsim_writes_both_parts_and_the_record(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for n in (A, A_COPY, B):
        shutil.copy(DATA / n, src / n)
    # the default held-out list (HELD_OUT) names files absent here: the split says so
    with pytest.raises(ValueError, match="not among the files"):
        import_ngsim(src, tmp_path / "out", progress=False)
    record = import_ngsim(src, tmp_path / "out", held_out=("USA_US101-1_1_T-1",), progress=False)
    assert record["duplicates"] == [[A_COPY, A]]
    assert record["train"] == [B] and record["val"] == [A]
    assert record["train_windows"] > 0 and record["val_windows"] > 0
    shared = record["largest_train_held_out_overlap"]
    assert shared["files"] == [B, A] and 0.0 <= shared["fraction"] < 0.05
    assert json.loads((tmp_path / "out" / "split.json").read_text()) == record
    # what the parts hold: the windows of their own recordings only
    from ctt_rl.data.dataset import SceneDataset

    assert [r["source"] for r in SceneDataset(tmp_path / "out" / "val").records] == [A]
    assert [r["source"] for r in SceneDataset(tmp_path / "out" / "train").records] == [B]
