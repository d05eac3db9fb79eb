"""PettingZoo ``ParallelEnv``: ``k`` cars choose scene modes, decoded jointly with the rest.

``ctt_rl.envs.parallel_env(scenario="merge", num_controlled=3, action_type="mode")``: the
ego and its ``k - 1`` nearest cars are agents ``agent_0 ... agent_{k-1}``. Every step each
of them picks a scene mode (its final lane × homotopy with its most relevant car, as in
the single-agent env); all choices are clamped together in one CTT ``condition`` (on a
pair chosen by two agents the lower index wins), and one joint decode drives everyone.
An agent leaves ``agents`` when it collides, leaves the road or reaches the goal; its
car is then driven by the traffic policy. All agents are truncated at the time limit.
Feasible mode actions are in ``infos[agent]["action_mask"]`` (PettingZoo's convention);
an infeasible one raises :class:`~ctt_rl.envs.config.InvalidActionError`. :meth:`state` is
the global state for centralised critics: every controlled car's observation, flattened
and concatenated (``state_space``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.gym_env import (
    action_space,
    check_render_mode,
    make_config,
    observation_space,
    render_fps,
)

__all__ = ["DrivingParallelEnv"]


class DrivingParallelEnv(ParallelEnv):
    """``k`` controlled cars in one scene (module doc); kwargs: :class:`EnvConfig` fields.

    ``observation_spaces`` / ``action_spaces`` map every possible agent to the space
    :meth:`observation_space` / :meth:`action_space` return for it (the same objects).
    ``state_space`` is the ``Box`` of :meth:`state`.

    Args:
        scenario: scenario name.
        num_controlled: ``k``.
        render_mode: ``None`` or ``"rgb_array"``.
        **kwargs: other :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: an unknown ``render_mode``.
    """

    metadata = {"name": "ctt_rl_driving_v0", "render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        scenario: str = "merge",
        num_controlled: int = 2,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        self.cfg = make_config(scenario=scenario, num_controlled=num_controlled, **kwargs)
        check_render_mode(render_mode, self.metadata["render_modes"], "DrivingParallelEnv")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": render_fps(self.cfg)}
        self.core = DrivingCore(self.cfg, 1)
        self.possible_agents = [f"agent_{i}" for i in range(num_controlled)]
        self.agents: list[str] = []
        obs_space = observation_space(self.cfg)
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = {
            a: action_space(self.cfg, self.core, i) for i, a in enumerate(self.possible_agents)
        }
        flat = spaces.flatten_space(obs_space)
        self.state_space = spaces.Box(
            np.tile(flat.low, num_controlled),
            np.tile(flat.high, num_controlled),
            dtype=flat.dtype,
        )
        self._last_obs: dict[str, np.ndarray] | None = None
        self._rng: np.random.Generator | None = None

    def observation_space(self, agent: str) -> Any:
        """The Dict observation space (the same for every agent)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        """The action space of ``agent`` (``mode``: unmasked samples are feasible now)."""
        return self.action_spaces[agent]

    def state(self) -> np.ndarray:
        """The global state: every controlled car's observation, ``state_space``.

        The observations of ``agent_0 ... agent_{k-1}`` (as :meth:`step` returns them, also
        of agents that have left ``agents``, whose cars the traffic policy drives on),
        each flattened in its Dict's key order (``gymnasium.spaces.flatten``), end to end.

        Raises:
            RuntimeError: before :meth:`reset`.
        """
        if self._last_obs is None:
            raise RuntimeError("call reset() before state()")
        space = self.observation_spaces[self.possible_agents[0]]
        return np.concatenate(
            [
                spaces.flatten(space, {k: v[0, i] for k, v in self._last_obs.items()})
                for i in range(self.cfg.num_controlled)
            ]
        )

    def _split(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        return {
            a: {k: v[0, i].copy() for k, v in obs.items()}
            for i, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict]]:
        """Start an episode (``seed`` seeds the start and the CTT draws).

        ``options``: ``{"start": start}`` starts from a given
        :class:`~ctt_rl.envs.scenarios.Start`, as in the single-agent env. Other keys
        are ignored: PettingZoo's API test resets with options of its own.
        """
        start = (options or {}).get("start")
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        obs = self.core.reset([self._rng], starts=[start] if start is not None else None)
        self._last_obs = obs
        self.agents = list(self.possible_agents)
        masks = self.core.action_masks()[0]
        infos = {a: self._mask_info(masks, i) for i, a in enumerate(self.possible_agents)}
        return self._split(obs), infos

    def _mask_info(self, masks: np.ndarray, i: int) -> dict[str, Any]:
        """PettingZoo's ``info["action_mask"]`` convention (``mode`` only)."""
        if self.cfg.action_type != "mode":
            return {}
        return {"action_mask": masks[i].astype(np.int8)}

    def action_masks(self, agent: str) -> np.ndarray:
        """``(A,)`` feasible mode actions of ``agent``."""
        return self.core.action_masks()[0, self.possible_agents.index(agent)]

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """One joint decision of the live agents."""
        if not self.agents:
            raise RuntimeError("no live agents; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for {missing}")
        k = self.cfg.num_controlled
        masks = self.core.action_masks()[0]
        if self.cfg.action_type in ("mode", "meta"):
            arr = np.zeros((1, k), dtype=np.int64)
            for i, a in enumerate(self.possible_agents):
                arr[0, i] = int(actions[a]) if a in self.agents else int(masks[i].argmax())
        else:
            arr = np.zeros((1, k, 2), dtype=np.float32)
            for i, a in enumerate(self.possible_agents):
                if a in self.agents:
                    arr[0, i] = np.asarray(actions[a], dtype=np.float32)
        obs, reward, term, trunc, info = self.core.step(arr)
        self._last_obs = obs
        live = list(self.agents)
        all_obs = {
            a: {key: v[0, i].copy() for key, v in obs.items()}
            for i, a in enumerate(self.possible_agents)
        }
        idx = {a: self.possible_agents.index(a) for a in live}
        rewards = {a: float(reward[0, idx[a]]) for a in live}
        terms = {a: bool(term[0, idx[a]]) for a in live}
        truncs = {a: bool(trunc[0]) for a in live}
        masks = self.core.action_masks()[0]
        infos = {
            a: {
                "reward_terms": {t: float(v[0, idx[a]]) for t, v in info["reward_terms"].items()},
                "metrics": {m: v[0, idx[a]].item() for m, v in info["metrics"].items()},
                **self._mask_info(masks, idx[a]),
            }
            for a in live
        }
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return {a: all_obs[a] for a in live}, rewards, terms, truncs, infos

    def render(self) -> np.ndarray | None:
        """``(H, W, 3)`` uint8 frame (``rgb_array``); ``None`` (a warning) without a mode."""
        from ctt_rl.envs.render import render_scene

        if self.render_mode is None:
            gym.logger.warn("render() without render_mode; pass render_mode='rgb_array'")
            return None
        return render_scene(self.core, 0)

    def close(self) -> None:
        """Nothing to release."""
