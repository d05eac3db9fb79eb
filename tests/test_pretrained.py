"""Tests of :func:`ctt_rl.pretrained.load_pretrained`'s errors: a missing file, a
directory, and a CUDA device where there is none."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ctt_rl.pretrained import load_pretrained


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
