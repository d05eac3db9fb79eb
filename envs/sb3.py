"""stable-baselines3 ``VecEnv`` running ``B`` scenes in one batched core (one process).

``CTTVecEnv(num_envs=8, scenario="merge", action_type="mode")`` follows SB3's conventions:
finished scenes are reset inside :meth:`step_wait`, the last observation of the finished
episode is in ``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]``
marks time-limit ends, and ``env_method("action_masks")`` gives MaskablePPO the
feasible mode actions.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ctt_rl.envs.gym_env import (
    _check_single_agent,
    _core,
    action_space,
    make_config,
    observation_space,
)

__all__ = ["CTTVecEnv"]


class CTTVecEnv(VecEnv):
    """``B`` driving scenes as an SB3 ``VecEnv`` (module doc).

    Args:
        num_envs: ``B``.
        seed: base seed (scene ``i``'s episodes come from ``SeedSequence(seed).spawn``).
        **kwargs: :class:`~ctt_rl.envs.core.EnvConfig` fields.
    """

    def __init__(self, num_envs: int = 1, seed: int | None = None, **kwargs: Any) -> None:
        self.cfg = make_config(**kwargs)
        _check_single_agent(self.cfg, "CTTVecEnv")
        self.core = _core(self.cfg, num_envs)
        super().__init__(num_envs, observation_space(self.cfg), action_space(self.cfg))
        self._seed = seed
        self._rngs = self._make_rngs(seed)
        self._actions: np.ndarray | None = None
        self.render_mode = None

    def _make_rngs(self, seed: int | None) -> list[np.random.Generator]:
        return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(self.num_envs)]

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[:, 0].copy() for k, v in obs.items()}

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed the next :meth:`reset`."""
        self._seed = seed
        self._rngs = self._make_rngs(seed)
        return [seed] * self.num_envs

    def rng_state(self) -> list[dict[str, Any]]:
        """The state of every scene's episode-start generator (for checkpoints)."""
        return [g.bit_generator.state for g in self._rngs]

    def set_rng_state(self, state: Sequence[dict[str, Any]]) -> None:
        """Continue every scene's episode starts from :meth:`rng_state`'s ``state``.

        Raises:
            ValueError: ``state`` of another number of scenes.
        """
        if len(state) != self.num_envs:
            raise ValueError(f"{len(state)} generator states for {self.num_envs} scenes")
        for g, st in zip(self._rngs, state, strict=True):
            g.bit_generator.state = st

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every scene."""
        obs = self.core.reset(list(self._rngs))
        return self._obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions of the next :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict]]:
        """Step every scene; reset finished ones (same-step autoreset)."""
        if self._actions is None:
            raise RuntimeError("step_async first")
        b = self.num_envs
        if self.cfg.action_type in ("mode", "meta"):
            a = self._actions.reshape(b, 1).astype(np.int64)
        else:
            a = self._actions.reshape(b, 1, 2)
        obs, reward, term, trunc, info = self.core.step(a)
        done = term[:, 0] | trunc
        out = self._obs(obs)
        infos: list[dict] = []
        for i in range(b):
            d = {
                "metrics": {k: v[i, 0].item() for k, v in info["metrics"].items()},
                "reward_terms": {k: float(v[i, 0]) for k, v in info["reward_terms"].items()},
                "TimeLimit.truncated": bool(trunc[i] and not term[i, 0]),
            }
            if done[i]:
                d["terminal_observation"] = {k: v[i].copy() for k, v in out.items()}
                d["episode_metrics"] = d["metrics"]
            infos.append(d)
        todo = np.flatnonzero(done)
        if todo.size:
            fresh = self._obs(self.core.reset([self._rngs[i] for i in todo], list(todo)))
            for k in out:
                out[k][todo] = fresh[k][todo]
        return out, reward[:, 0].astype(np.float32), done, infos

    def close(self) -> None:
        """Nothing to release."""

    def action_masks(self) -> np.ndarray:
        """``(B, A)`` feasible actions."""
        return self.core.action_masks()[:, 0]

    def _indices(self, indices: None | int | Iterable[int]) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """The attribute of this adapter, once per index (scenes share the adapter)."""
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(
        self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None
    ) -> None:
        """Set an attribute on the adapter."""
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: None | int | Iterable[int] = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """``action_masks`` per scene; other methods are called on the adapter."""
        idx = self._indices(indices)
        if method_name == "action_masks":
            masks = self.action_masks()
            return [masks[i] for i in idx]
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class: type, indices: None | int | Iterable[int] = None):
        """No scene is wrapped."""
        return [False for _ in self._indices(indices)]
