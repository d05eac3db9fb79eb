"""experiments/latency_ctt.py on a tiny dataset and checkpoint."""

from __future__ import annotations

import json

import torch

from experiments.latency_ctt import main as latency_main

torch.set_num_threads(1)


def test_latency_script_times_one_and_64_scenes(data, ckpts, capsys) -> None:
    ctt, _ = ckpts
    argv = ["--ckpt", str(ctt), "--data", str(data), "--repeats", "1", "--threads", "1"]
    assert latency_main([*argv, "--modes", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"b1", "b64"}
    assert out["b64"]["batch_size"] == 64 and out["b1"]["batch_size"] == 1
    assert out["b64"]["one_shot_s"] > 0 and out["b64"]["autoregressive_s"] > 0
