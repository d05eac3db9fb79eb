"""``ctt-rl fit-mask`` (``ctt_rl.train.fit_mask``): a tiny run collects rows, fits a head
that loads for the shipped CTT only, reuses the rows it already collected, and the
threshold it picks reaches the asked held-out precision on rows where that is possible."""

from __future__ import annotations

import numpy as np
import pytest

from ctt_rl.envs.models import shared_model
from ctt_rl.envs.realisability import FEATURES, load_head
from ctt_rl.train.cli import main as cli_main
from ctt_rl.train.fit_mask import fit


def test_a_tiny_fit_mask_run_saves_a_head_for_the_shipped_ctt(tmp_path, capsys) -> None:
    out = tmp_path / "head.pt"
    argv = ["fit-mask", "--out", str(out), "--scenarios", "merge", "--decisions", "2"]
    argv += ["--scenes", "2", "--steps", "20"]
    assert cli_main(argv) == 0
    head = load_head(out, shared_model(None))
    assert 0 < head.threshold < 1
    rows = sorted(p.name for p in (tmp_path / "head.rows").iterdir())
    assert rows == ["merge_seed0_n2_b2.npz", "merge_seed1_n2_b2.npz"]
    with np.load(tmp_path / "head.rows" / rows[0]) as blob:
        assert blob["features"].shape[1] == len(FEATURES)
        assert blob["ok"].shape == blob["log_prob"].shape and blob["ok"].dtype == bool
    # a rerun reads the rows instead of collecting them again
    mtimes = [p.stat().st_mtime_ns for p in sorted((tmp_path / "head.rows").iterdir())]
    assert cli_main(argv) == 0
    assert mtimes == [p.stat().st_mtime_ns for p in sorted((tmp_path / "head.rows").iterdir())]
    assert '"precision"' in capsys.readouterr().out


def test_the_threshold_reaches_the_asked_held_out_precision() -> None:
    rng = np.random.default_rng(0)
    # one informative feature: realisable exactly where it is positive, plus noise rows
    x = rng.normal(size=(2000, len(FEATURES))).astype(np.float32)
    ok = (x[:, 0] > 0) | (rng.random(2000) < 0.1)
    rows = {"features": x, "ok": np.stack([ok, np.zeros_like(ok), np.zeros_like(ok)], 1)}
    head, stats = fit(rows, rows, precision=0.9, steps=300)
    assert stats["precision"] >= 0.9
    assert 0.3 < stats["kept"] < 0.7 and stats["recall"] > 0.8
    assert stats["base_rate"] == pytest.approx(ok.mean())
