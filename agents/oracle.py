"""A privileged look-ahead planner: the upper bound of the benchmark's table.

At every decision, ``oracle`` tries each action of a grid of ``trajectory`` actions
(target speeds × lateral offsets, :data:`ORACLE_ACTIONS`) in copies of the real
simulator (:meth:`~ctt_rl.envs.core.DrivingCore.fork`: the same state, traffic model
and generator), holds it for :data:`ORACLE_HORIZON` decisions, and takes the one whose
copy scores best (:func:`oracle_score`). It sees the simulator's own traffic react, which
no planner in the benchmark can: what it cannot reach, the scenario does not allow at
this traffic. The copies' CTT draws are not the real ones (the traffic is stochastic),
so it can still be surprised; as a baseline it therefore drives with the follow guard
under its own plan (``follow_guard="all"``,
:data:`~ctt_rl.agents.baselines.BASELINE_ENV`), an automatic brake.
"""

from __future__ import annotations

import numpy as np
import torch

from ctt_rl.envs.core import DrivingCore

__all__ = ["ORACLE_ACTIONS", "ORACLE_HORIZON", "mode_oracle", "oracle", "oracle_score"]

_SPEEDS = (0.0, 0.35, 0.7, 1.0)  # fractions of the action space's top speed
_LATERALS = (0.0, -1.0, 1.0)  # lane widths; keeping the lane first (it wins ties)
ORACLE_ACTIONS = np.array(
    [[2 * v - 1, lat] for lat in _LATERALS for v in _SPEEDS], dtype=np.float32
)
"""``(C, 2)`` the candidate ``trajectory`` actions: 4 target speeds (0, 35, 70 and 100 %
of ``1.2 ref_speed``) × keep the lane, one lane right, one lane left."""

ORACLE_HORIZON = 5
"""Decisions each candidate is held for in its copy. Held 3 decisions, the candidates of
an ego waiting at a junction's mouth for crossing traffic all scored alike (none got far
in 3 s) and the first, standing, won; held 5, the intersection oracle finished 0.96
against 0.93 of the sanity gates' 100 held-out episodes (docs/BENCHMARK.md, "Revision
11"), at 5/3 of the cost."""

ORACLE_SAMPLES = 1
"""Copies per candidate, each with its own CTT draws; a candidate scores its worst copy."""


def oracle_score(metrics: dict[str, np.ndarray]) -> np.ndarray:
    """How good a copy's outcome is: ``(B,)`` from its ``(B, 1)`` metrics.

    ``progress_m`` [m], + 200 for success, - 500 for a collision (- 1 000 at fault),
    - 1 000 for leaving the drivable area, - 50 per metre driven against the lane's
    direction (a lateral candidate can put it in the oncoming lane of a two-lane road).
    """
    m = {k: np.asarray(v[:, 0], dtype=np.float64) for k, v in metrics.items()}
    return (
        m["progress_m"]
        + 200.0 * m["success"]
        - 500.0 * m["collision"]
        - 500.0 * m["at_fault_collision"]
        - 1000.0 * m["off_road"]
        - 50.0 * m["wrong_way_m"]
    )


def oracle(
    core: DrivingCore,
    rng: np.random.Generator,
    samples: int = ORACLE_SAMPLES,
    horizon: int = ORACLE_HORIZON,
) -> np.ndarray:
    """The best of :data:`ORACLE_ACTIONS` in copies of the simulator (module doc).

    ``samples`` copies of each candidate draw their own traffic (the rows of one batched
    CTT call); the candidate scores the worst of them, so a candidate that collides in
    one of the traffic's possible futures loses. Each copy holds its candidate for
    ``horizon`` decisions.

    Raises:
        ValueError: not ``trajectory`` actions, more than one controlled agent, or
            ``samples`` or ``horizon`` below 1.
    """
    if core.cfg.action_type != "trajectory":
        raise ValueError("oracle needs action_type='trajectory'")
    if core.k != 1:
        raise ValueError("oracle plans for one controlled agent")
    ep = core.episode
    assert ep is not None
    out = np.tile(ORACLE_ACTIONS[0], (core.num_envs, 1, 1))
    live = np.flatnonzero(~(ep.scene_done | ep.done[:, 0]).numpy())
    if live.size == 0:
        return out
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    c = len(ORACLE_ACTIONS)
    fork = core.fork(np.repeat(live, c * samples).tolist())
    acts = np.tile(np.repeat(ORACLE_ACTIONS, samples, axis=0), (live.size, 1))[:, None, :]
    with torch.no_grad():
        for _ in range(horizon):
            fork.step(acts)
    score = oracle_score(fork.metrics()).reshape(live.size, c, samples).min(-1)
    out[live, 0] = ORACLE_ACTIONS[score.argmax(-1)]
    return out


def mode_oracle(
    core: DrivingCore,
    rng: np.random.Generator,
    horizon: int = ORACLE_HORIZON,
) -> np.ndarray:
    """The best feasible ``mode`` action, tried in copies of the simulator.

    The mode-level counterpart of :func:`oracle`, and the upper bound of mode-level
    planning: each feasible action of a scene is taken in a copy
    (:meth:`~ctt_rl.envs.core.DrivingCore.fork`) and followed by the copy's most likely
    feasible mode (``ctt_greedy``) for ``horizon - 1`` decisions; the action whose copy
    scores best (:func:`oracle_score`) is chosen. A scene with one feasible action takes
    it without a copy. Ties go to the most likely action.

    Raises:
        ValueError: not ``mode`` actions, more than one controlled agent, or ``horizon``
            below 1.
    """
    if core.cfg.action_type != "mode":
        raise ValueError("mode_oracle needs action_type='mode'")
    if core.k != 1:
        raise ValueError("mode_oracle plans for one controlled agent")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    ep = core.episode
    assert ep is not None
    out = _most_likely(core)
    mask = core.action_masks()[:, 0]  # (B, A)
    live = ~(ep.scene_done | ep.done[:, 0]).numpy()
    # candidates, most likely first (so that a tie keeps the likelier action)
    prior = np.tile(core.decision.prior[:, 0].numpy(), len(core.cfg.mode_paces))
    scenes, acts = [], []
    for i in np.flatnonzero(live & (mask.sum(-1) > 1)):
        for a in sorted(np.flatnonzero(mask[i]), key=lambda a: -prior[i, a]):
            scenes.append(int(i))
            acts.append(int(a))
    if not scenes:
        return out
    fork = core.fork(scenes)
    with torch.no_grad():
        fork.step(np.array(acts)[:, None])
        for _ in range(horizon - 1):
            fork.step(_most_likely(fork))
    score = oracle_score(fork.metrics())
    best: dict[int, tuple[float, int]] = {}
    for i, a, s in zip(scenes, acts, score.tolist(), strict=True):
        if i not in best or s > best[i][0]:
            best[i] = (s, a)
    for i, (_, a) in best.items():
        out[i, 0] = a
    return out


def _most_likely(core: DrivingCore) -> np.ndarray:
    """``(B, k)`` the feasible mode action with the highest CTT prior (``ctt_greedy``)."""
    dec = core.decision
    if dec is None:
        raise ValueError("needs action_type='mode'")
    return torch.where(dec.mask, dec.prior, -1.0).argmax(-1).numpy()
