"""Latency of ``CTT.predict`` for 1 scene and a batch of 64 (16 agents, 32 lanes).

One-shot and autoregressive decoding are timed side by side in the same process::

    python experiments/latency_ctt.py --ckpt runs/ctt/ckpt_last.pt --data data/val/highway
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

import torch

from ctt_rl.data.dataset import SceneDataset
from ctt_rl.model.checkpoint import load_model
from ctt_rl.scene import collate
from ctt_rl.train.eval_ctt import predict_latency


def main(argv: Sequence[str] | None = None) -> int:
    """Print one JSON object: latency per batch size, one-shot vs autoregressive."""
    p = argparse.ArgumentParser(prog="python experiments/latency_ctt.py")
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True, help="a dataset directory (windows are reused if < 64)")
    p.add_argument("--modes", type=int, default=None, help="K (default: the model's)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_model(args.ckpt)
    ds = SceneDataset(args.data)
    scenes = []
    for k in range(ds.num_shards):
        scenes += ds.shard(k).scenes()
        if len(scenes) >= 64:
            break
    scenes = (scenes * -(-64 // len(scenes)))[:64]  # latency does not need distinct windows
    batch = collate(scenes).pad(N=16, M=32)
    out = {
        f"b{b}": predict_latency(model, batch[:b], args.repeats, num_modes=args.modes)
        for b in (1, 64)
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
