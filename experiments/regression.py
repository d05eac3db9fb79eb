"""Seeded rollouts and predictions recorded to a file and compared bit for bit.

A refactor that must not change behaviour runs this before (``record``) and after
(``compare``) in the same environment (same machine, same torch, one thread)::

    python experiments/regression.py record runs/regression/before.pt
    python experiments/regression.py compare runs/regression/before.pt

Cases: every scenario under ``mode`` / ``trajectory`` / ``control`` / ``meta`` actions
with CTT, IDM and replay traffic (batches of 2-3 scenes, resets of finished scenes),
the env options that take other code paths (two controlled agents, ``mode_mask="prior"``,
``plan_prior``, ``follow_guard``, ``crop_agents``), the Gymnasium, vector and PettingZoo
adapters, and the CTT's ``encode`` / ``propose`` / ``predict`` / ``loss`` (shipped model,
a tiny seeded one and the no-mode baseline).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.pretrained import load_pretrained

ENV_CASES: list[tuple[str, dict[str, Any], int, int]] = [
    # (name, EnvConfig fields, scenes, decisions)
    ("highway_mode_ctt", {"scenario": "highway", "action_type": "mode"}, 2, 8),
    ("merge_mode_ctt_k2", {"scenario": "merge", "num_controlled": 2}, 2, 6),
    ("merge_mode_prior_k2", {"scenario": "merge", "num_controlled": 2, "mode_mask": "prior"}, 2, 6),
    ("roundabout_mode_ctt", {"scenario": "roundabout"}, 2, 8),
    ("intersection_mode_idm", {"scenario": "intersection", "traffic": "idm"}, 2, 8),
    (
        "highway_mode_prior",
        {"scenario": "highway", "mode_mask": "prior", "crop_agents": True},
        3,
        6,
    ),
    ("highway_traj_ctt", {"scenario": "highway", "action_type": "trajectory"}, 3, 10),
    (
        "merge_traj_plan_prior",
        {"scenario": "merge", "action_type": "trajectory", "plan_prior": True},
        2,
        10,
    ),
    ("merge_traj_idm", {"scenario": "merge", "action_type": "trajectory", "traffic": "idm"}, 3, 12),
    ("roundabout_control_ctt", {"scenario": "roundabout", "action_type": "control"}, 2, 30),
    (
        "highway_control_idm",
        {"scenario": "highway", "action_type": "control", "traffic": "idm"},
        3,
        30,
    ),
    ("intersection_meta_ctt", {"scenario": "intersection", "action_type": "meta"}, 2, 10),
    (
        "highway_meta_idm_guard",
        {"scenario": "highway", "action_type": "meta", "traffic": "idm", "follow_guard": "all"},
        3,
        12,
    ),
    (
        "merge_traj_ctt_guard_crop",
        {
            "scenario": "merge",
            "action_type": "trajectory",
            "follow_guard": "traffic",
            "crop_agents": True,
        },
        3,
        10,
    ),
    (
        "ngsim_traj_replay",
        {"scenario": "ngsim", "action_type": "trajectory", "traffic": "replay"},
        2,
        10,
    ),
    ("ngsim_mode_ctt", {"scenario": "ngsim"}, 2, 6),
    ("ngsim_control_ctt", {"scenario": "ngsim", "action_type": "control"}, 2, 20),
    (
        "intersection_traj_ctt_short",
        {"scenario": "intersection", "action_type": "trajectory", "episode_sec": 3.0},
        3,
        12,
    ),
]


def _np(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach().numpy().copy()
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, dict):
        return {k: _np(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_np(v) for v in x]
    return x


def _actions(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    cfg, b, k = core.cfg, core.num_envs, core.k
    if cfg.action_type == "mode":
        mask = core.action_masks()
        out = np.zeros((b, k), dtype=np.int64)
        for i in range(b):
            for j in range(k):
                out[i, j] = rng.choice(np.flatnonzero(mask[i, j]))
        return out
    if cfg.action_type == "meta":
        return rng.integers(0, 5, size=(b, k))
    return rng.uniform(-1, 1, size=(b, k, 2)).astype(np.float32)


def run_env(model: Any, fields: dict[str, Any], b: int, n: int) -> dict[str, Any]:
    """Record every output of ``n`` decisions of ``b`` scenes, resetting finished ones."""
    cfg = EnvConfig(**fields)
    core = DrivingCore(cfg, num_envs=b, model=model)
    rng = np.random.default_rng(7)
    rec: dict[str, Any] = {
        "reset": _np(core.reset([np.random.default_rng(100 + i) for i in range(b)]))
    }
    steps = []
    for t in range(n):
        a = _actions(core, rng)
        out = {"mask": core.action_masks(), "action": a}
        obs, rew, term, trunc, info = core.step(a)
        out.update(obs=_np(obs), rew=_np(rew), term=_np(term), trunc=_np(trunc), info=_np(info))
        st = core.state
        out["state"] = {k: _np(v) for k, v in st.tensors().items()}
        out["render_info"] = _np(core.render_info)
        done = np.flatnonzero(trunc | term.all(-1))
        if len(done):
            out["reset"] = _np(
                core.reset([np.random.default_rng(1000 * t + int(i)) for i in done], list(done))
            )
        steps.append(out)
    rec["steps"] = steps
    return rec


def run_adapters(model: Any) -> dict[str, Any]:
    """Gymnasium, vector, SB3 and PettingZoo adapters for a few steps."""
    import gymnasium as gym

    import ctt_rl.envs  # noqa: F401  (registers the ids)
    from ctt_rl.envs.pz import DrivingParallelEnv

    rec: dict[str, Any] = {}
    env = gym.make("ctt_rl/Merge-v0", action_type="mode")
    obs, info = env.reset(seed=3)
    seq = [_np(obs), _np(info)]
    for _ in range(5):
        mask = env.unwrapped.action_masks()
        a = int(np.flatnonzero(mask)[0])
        seq.append(_np(env.step(a)))
    rec["gym_mode"] = seq
    env.close()
    venv = gym.make_vec(
        "ctt_rl/Highway-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        action_type="trajectory",
    )
    obs, info = venv.reset(seed=5)
    seq = [_np(obs), _np(info)]
    for _ in range(5):
        seq.append(_np(venv.step(np.full((2, 2), 0.3, dtype=np.float32))))
    rec["vec_traj"] = seq
    venv.close()
    pz = DrivingParallelEnv(scenario="merge", num_controlled=2, action_type="meta")
    obs, info = pz.reset(seed=11)
    seq = [_np(obs), _np(info)]
    for _ in range(5):
        seq.append(_np(pz.step({a: 1 for a in pz.agents})))
    rec["pz_meta"] = seq
    return rec


def run_model(model: Any) -> dict[str, Any]:
    """``encode`` / ``propose`` / ``predict`` / ``loss`` of three CTTs (shipped, tiny, no-mode)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from helpers import make_scene, track

    from ctt_rl.model.config import CTTConfig
    from ctt_rl.model.ctt import build_model
    from ctt_rl.scene import collate

    rec: dict[str, Any] = {}
    core = DrivingCore(EnvConfig(scenario="merge", action_type="trajectory"), 2, model=model)
    core.reset([np.random.default_rng(i) for i in range(2)])
    batch = core.scene_batch()
    torch.manual_seed(0)
    with torch.no_grad():
        enc = model.encode(batch)
        rec["enc"] = {f.name: _np(getattr(enc, f.name)) for f in dataclasses.fields(enc)}
        prop = model.propose(batch, num_modes=4)
        rec["prop_logp"] = _np(prop.log_prob)
        pred = model.predict(batch, num_modes=5)
        rec["pred"] = {
            f.name: _np(getattr(pred, f.name))
            for f in dataclasses.fields(pred)
            if isinstance(getattr(pred, f.name), torch.Tensor)
        }
    scenes = [
        make_scene(torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(-13, 6.8, 25)])),
        make_scene(torch.stack([track(5, 3.5, 18), track(25, 0.2, 16, 3.4)])),
    ]
    b2 = collate(scenes)
    for name, cfg in (
        (
            "tiny",
            CTTConfig(
                d_model=16,
                d_edge=8,
                heads=2,
                enc_blocks=1,
                refine_rounds=2,
                num_modes=6,
                train_modes=4,
                decode_train_modes=1,
                free_factors=3,
                values_per_factor=3,
            ),
        ),
        (
            "nomode",
            CTTConfig(
                d_model=16,
                d_edge=8,
                heads=2,
                enc_blocks=1,
                refine_rounds=2,
                num_modes=4,
                mode_supervision=False,
            ),
        ),
    ):
        torch.manual_seed(1)
        m = build_model(cfg, b2.lane_xysc.shape[-2], b2.num_hist, b2.num_fut, b2.dt)
        m.train()
        torch.manual_seed(2)
        total, terms = m.loss(b2)
        total.backward()
        rec[f"{name}_loss"] = [
            _np(total),
            terms,
            {k: _np(p.grad) for k, p in m.named_parameters() if p.grad is not None},
        ]
        m.eval()
        with torch.no_grad():
            torch.manual_seed(3)
            p = m.predict(b2, num_modes=4)
            rec[f"{name}_pred"] = {
                f.name: _np(getattr(p, f.name))
                for f in dataclasses.fields(p)
                if isinstance(getattr(p, f.name), torch.Tensor)
            }
    return rec


def record() -> dict[str, Any]:
    """Every case's outputs (one torch thread, the shipped CTT)."""
    torch.set_num_threads(1)
    model = load_pretrained()
    out: dict[str, Any] = {}
    for name, fields, b, n in ENV_CASES:
        print(name, file=sys.stderr, flush=True)
        out[name] = run_env(model, fields, b, n)
    print("adapters", file=sys.stderr, flush=True)
    out["adapters"] = run_adapters(model)
    print("model", file=sys.stderr, flush=True)
    out["model"] = run_model(model)
    return out


def diff(a: Any, b: Any, path: str = "") -> list[str]:
    """Paths where ``a`` and ``b`` differ (bit for bit; NaN equals NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}: keys {sorted(set(a) ^ set(b))}"] if set(a) != set(b) else []
        for k in a.keys() & b.keys():
            out += diff(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [
            d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in diff(x, y, f"{path}[{i}]")
        ]
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype:
            return [f"{path}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"]
        if not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
            return [f"{path}: values differ"]
        return []
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return []
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def main() -> None:
    """``record PATH`` or ``compare PATH``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("command", choices=("record", "compare"))
    p.add_argument("path", type=Path)
    args = p.parse_args()
    rec = record()
    if args.command == "record":
        args.path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(rec, args.path)
        print(f"recorded {len(rec)} groups to {args.path}")
        return
    ref = torch.load(args.path, weights_only=False)
    bad = diff(ref, rec)
    for line in bad[:50]:
        print(line)
    print(f"{len(bad)} differences" if bad else "identical")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
