"""Bitwise check of the shipped checkpoint under the default CTTConfig.

Saves (``--save``) or compares (``--compare``) ``load_pretrained()``'s ``predict`` and
``encode`` outputs on a fixed batch of held-out windows::

    git stash; python experiments/lean_bitwise.py --data D --save /tmp/ref.pt; git stash pop
    python experiments/lean_bitwise.py --data D --compare /tmp/ref.pt
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import torch

from ctt_rl.data.dataset import SceneDataset
from ctt_rl.pretrained import load_pretrained
from ctt_rl.scene import collate


def outputs(data: str, n: int = 24) -> dict[str, torch.Tensor]:
    """The tensors compared: predict (K = 3 and 6) and encode on the first ``n`` windows."""
    torch.manual_seed(0)
    model = load_pretrained().eval()
    ds = SceneDataset(data)
    scenes = []
    for k in range(ds.num_shards):
        scenes += ds.shard(k).scenes()
        if len(scenes) >= n:
            break
    batch = collate(scenes[:n])
    out = {}
    for k in (3, 6):
        p = model.predict(batch, num_modes=k)
        for f in dataclasses.fields(p):
            out[f"predict{k}.{f.name}"] = getattr(p, f.name)
    with torch.no_grad():
        enc = model.encode(batch)
    for f in dataclasses.fields(enc):
        out[f"encode.{f.name}"] = getattr(enc, f.name)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Save the outputs, or compare them with saved ones (exit 1 if any differs)."""
    p = argparse.ArgumentParser(prog="python experiments/lean_bitwise.py")
    p.add_argument("--data", required=True)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save")
    g.add_argument("--compare")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = outputs(args.data)
    if args.save:
        torch.save(out, args.save)
        print(f"saved {len(out)} tensors")
        return 0
    ref = torch.load(args.compare)
    bad = [k for k in ref if not torch.equal(ref[k], out[k])]
    print(f"{len(ref) - len(bad)}/{len(ref)} tensors bit for bit equal; differ: {bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
