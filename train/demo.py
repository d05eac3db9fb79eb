"""The main job (``ctt-rl demo`` / ``make demo``): planners on the merge scenario.

Evaluates the rule planners (CTT-greedy and random scene modes, constant speed, an IDM
ego) and the shipped RL policies of merge (mode- and trajectory-level PPO,
:func:`ctt_rl.agents.shipped.shipped_policies`) on the same held-out merge episodes with
CTT traffic, then writes to ``--out``:

* ``report.md``: the table (success, collision, off-road, progress, speed, jerk, mode
  consistency) and the ego's first scene mode in episode 0 in plain English;
* ``planners.png``: success and collision rate per planner;
* the mode chosen for the instruction "Ego does not pass agent 1" by the
  :class:`~ctt_rl.agents.language_planner.LanguagePlanner`;
* ``merge_ctt_greedy.gif``: a CTT-greedy episode from episode 0's start (target lane in
  green, the relevant car ringed with the chosen homotopy, everyone's decoded plan). It
  plays on its own and the table's episodes in a batch, so the two need not stay
  identical after the first decisions.

Episode ``i`` of the table starts from ``SeedSequence([seed, i])``
(:func:`ctt_rl.agents.evaluate.evaluate`); the GIF's ``env.reset(seed=seed)`` draws from
``SeedSequence(seed)``, the same generator as ``SeedSequence([seed, 0])`` for every seed
below ``2**96`` (NumPy pads entropy shorter than its pool with zeros), so both start
episode 0 alike (:func:`gif_starts_episode_0`; the report says so only where it holds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctt_rl.agents.baselines import BASELINES, ctt_greedy
from ctt_rl.agents.evaluate import evaluate, sb3_policy
from ctt_rl.agents.language_planner import LanguagePlanner
from ctt_rl.agents.shipped import load_policy, shipped_policies
from ctt_rl.argtypes import positive_int
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model
from ctt_rl.language import describe_scene_mode
from ctt_rl.train.render_env import render_episode

__all__ = ["add_arguments", "episode_rng", "gif_starts_episode_0", "run_demo", "run_from_args"]

PLANNERS = ("ctt_greedy", "random_mode", "constant_speed", "idm")
KEYS = ("success_rate", "collision_rate", "offroad_rate", "progress_m", "mean_speed", "jerk")


def episode_rng(seed: int, episode: int = 0) -> np.random.Generator:
    """The generator episode ``episode`` of the table starts from (``evaluate``'s)."""
    return np.random.default_rng(np.random.SeedSequence([seed, episode]))


def gif_starts_episode_0(seed: int) -> bool:
    """Whether ``env.reset(seed=seed)`` (the GIF) starts where the table's episode 0 does."""
    gif = np.random.default_rng(seed)  # gymnasium's np_random(seed)
    return gif.bit_generator.state == episode_rng(seed, 0).bit_generator.state


def _first_decision(seed: int, planner: Any) -> str:
    """The ego's scene mode chosen by ``planner`` at episode 0's first decision, as text."""
    core = DrivingCore(EnvConfig(scenario="merge", action_type="mode"), 1, model=shared_model(None))
    core.reset([episode_rng(seed, 0)])
    a = planner(core, np.random.default_rng(0))
    dec = core.decision
    assert dec is not None
    lane = int(dec.lane_idx[0, 0, int(a[0, 0]) // 3])
    rel = int(dec.relevant[0, 0])
    n = core.cfg.num_agents
    final = torch.full((n,), -1, dtype=torch.int64)
    final[0] = lane
    a2a = torch.zeros(n, n, dtype=torch.int64)
    pairs = []
    if rel >= 0:
        a2a[0, rel] = a2a[rel, 0] = int(a[0, 0]) % 3
        pairs = [(0, rel)]
    return describe_scene_mode(final, a2a, dec.batch.lane_id[0], agents=[0], pairs=pairs, sep=" ")


def _describe_first_mode(seed: int) -> str:
    return _first_decision(seed, ctt_greedy)


INSTRUCTION = "Ego does not pass agent 1"


def _follow_instruction(seed: int) -> tuple[str, str]:
    return INSTRUCTION, _first_decision(seed, LanguagePlanner(INSTRUCTION))


def run_demo(
    out: str | Path, episodes: int = 16, seed: int = 10_000, gif_decisions: int | None = None
) -> dict[str, Any]:
    """Run the demo (module doc); returns the rows and the written files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in PLANNERS:
        policy, action_type = BASELINES[name]
        print(f"[demo] evaluating {name} on {episodes} held-out merge episodes (CTT traffic)")
        cfg = EnvConfig(scenario="merge", action_type=action_type, traffic="ctt")
        res = evaluate(policy, cfg, episodes=episodes, seed=seed, num_envs=episodes, progress=name)
        rows.append({"planner": name, **res})
    shipped = {k: m for k, m in shipped_policies().items() if m["scenario"] == "merge"}
    for _, meta in sorted(shipped.items()):
        name = meta["planner"]
        print(f"[demo] evaluating the shipped {name} policy ({meta['decisions']} decisions)")
        cfg = EnvConfig(
            scenario="merge", action_type=meta["action_type"], traffic="ctt", **meta.get("env", {})
        )
        policy = sb3_policy(load_policy("merge", name))
        res = evaluate(policy, cfg, episodes=episodes, seed=seed, num_envs=episodes, progress=name)
        rows.append({"planner": name, **res})
    note = (
        f"shipped RL policies: {', '.join(m['planner'] for m in shipped.values())}"
        if shipped
        else "no shipped RL policies for merge (the benchmark trains them: ctt-rl benchmark)"
    )
    text = _describe_first_mode(seed)
    instruction, followed = _follow_instruction(seed)
    lines = [
        "# ctt-rl demo: planners on the merge scenario with CTT traffic",
        "",
        f"{episodes} held-out episodes (seed {seed}); {note}.",
        "",
        "| planner | " + " | ".join(KEYS) + " | mode_consistency |",
        "|---|" + "---|" * (len(KEYS) + 1),
    ]
    for r in rows:
        mc = r["mode_consistency"]
        vals = [f"{r[k]:.3g}" for k in KEYS] + ["–" if not np.isfinite(mc) else f"{mc:.3g}"]
        lines.append(f"| {r['planner']} | " + " | ".join(vals) + " |")
    lines += [
        "",
        f"The CTT-greedy ego's first scene mode in episode 0 (seed {seed}"
        + (", where the GIF starts" if gif_starts_episode_0(seed) else "; the GIF starts elsewhere")
        + f"): *{text}*",
        "",
        f'Instruction "{instruction}" (parsed by ctt_rl.language, CTT ranks the rest): '
        f"*{followed}*",
        "",
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["success_rate"] for r in rows], 0.4, label="success")
    ax.bar(x + 0.2, [r["collision_rate"] for r in rows], 0.4, label="collision")
    ax.set_xticks(x, [r["planner"] for r in rows])
    ax.set_ylim(0, 1)
    ax.set_ylabel("rate")
    ax.set_title(f"merge, CTT traffic, {episodes} episodes")
    ax.legend()
    fig.tight_layout()
    plot = out / "planners.png"
    fig.savefig(plot, dpi=100)
    plt.close(fig)
    print("[demo] rendering one CTT-greedy episode")
    gif = render_episode(
        "ctt_rl/Merge-v0",
        "greedy",
        out / "merge_ctt_greedy.gif",
        seed=seed,
        action_type="mode",
        max_decisions=gif_decisions,
    )["gif"]
    print("\n".join(lines))
    files = {"report": str(report), "plot": str(plot), "gif": gif}
    print(f"[demo] files: {json.dumps(files)}")
    return {"rows": rows, "files": files}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl demo``."""
    p.add_argument(
        "--out", type=Path, default=Path("out/demo"), help="report directory (default: out/demo)"
    )
    p.add_argument(
        "--episodes", type=positive_int, default=16, help="held-out episodes per planner"
    )
    p.add_argument(
        "--seed", type=int, default=10_000, help="first held-out episode seed (default: 10000)"
    )
    p.add_argument(
        "--gif-decisions",
        type=positive_int,
        default=None,
        help="stop the GIF's episode after N decisions (default: play it to its end)",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run the demo as parsed."""
    if args.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    run_demo(args.out, args.episodes, args.seed, args.gif_decisions)
    return 0
