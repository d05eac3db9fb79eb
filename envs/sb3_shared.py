"""stable-baselines3 ``VecEnv`` of the ``k`` controlled cars of ``B`` scenes: one shared policy.

``SharedPolicyVecEnv(num_scenes=16, num_controlled=4, scenario="merge",
action_type="mode")`` is the parameter-sharing view of the PettingZoo
:class:`~ctt_rl.envs.pz.DrivingParallelEnv`: slot ``i * k + j`` is controlled car ``j``
of scene ``i`` (``B * k`` slots), every car acts on its own observation with the same
policy, and the scene steps once for all of them (one joint CTT decode). A car whose
episode ends (collision, off road, goal) while its scene goes on reports ``done`` in its
slot and then sits out ("black death"): zero observations, zero reward and its action
ignored (its car is driven by the traffic policy), until the scene ends and every slot of
it starts the scene's next episode. ``env_method("action_masks")`` gives MaskablePPO each
slot's feasible modes (all actions for a slot that sits out).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import draw_starts
from ctt_rl.envs.gym_env import action_space, make_config, observation_space

__all__ = ["SharedPolicyVecEnv"]


class SharedPolicyVecEnv(VecEnv):
    """``k`` controlled cars of each of ``B`` scenes as ``B * k`` SB3 slots (module doc).

    Args:
        num_scenes: ``B``.
        num_controlled: ``k`` (at least 2; ``CTTVecEnv`` is the one-car env).
        seed: base seed (scene ``i``'s episodes come from ``SeedSequence(seed).spawn``).
        **kwargs: other :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: ``num_controlled`` below 2.
    """

    def __init__(
        self, num_scenes: int, num_controlled: int, seed: int | None = None, **kwargs: Any
    ) -> None:
        if num_controlled < 2:
            raise ValueError(
                f"SharedPolicyVecEnv is for several controlled cars, got {num_controlled}; "
                "use CTTVecEnv for one"
            )
        self.cfg = make_config(num_controlled=num_controlled, **kwargs)
        self.render_mode = None
        self.core = DrivingCore(self.cfg, num_scenes)
        self.num_scenes, self.k = num_scenes, num_controlled
        super().__init__(
            num_scenes * num_controlled, observation_space(self.cfg), action_space(self.cfg)
        )
        self._rngs = [
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(num_scenes)
        ]
        self._out = np.zeros((num_scenes, num_controlled), dtype=bool)  # sitting out
        self._actions: np.ndarray | None = None

    def _flat(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``{key: (B, k, ...)}`` -> ``{key: (B * k, ...)}``, zero for the cars sitting out."""
        flat = {}
        for key, v in obs.items():
            v = np.where(self._out.reshape(*self._out.shape, *[1] * (v.ndim - 2)), 0, v)
            flat[key] = v.reshape(self.num_envs, *v.shape[2:]).astype(v.dtype, copy=False)
        return flat

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every scene."""
        self._out[:] = False
        return self._flat(self.core.reset(list(self._rngs)))

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions of the next :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict]]:
        """Step every scene once; a scene that ends starts its next episode in all its slots.

        Returns:
            ``(obs {key: (B * k, ...)}, rewards (B * k,) float32, dones (B * k,) bool,
            infos)``; a slot's ``done`` is its car's episode end, or the end of its scene
            for a slot that sat out.
        """
        if self._actions is None:
            raise RuntimeError("step_async first")
        b, k = self.num_scenes, self.k
        a = self._actions.reshape(b, k).astype(np.int64)
        feasible = self.core.action_masks()
        a = np.where(self._out, feasible.argmax(-1), a)  # a car sitting out: any feasible
        obs, reward, term, trunc, info = self.core.step(a)
        scene_end = self.core.scene_done.numpy()
        ended = (term & ~self._out) | (scene_end[:, None] & ~self._out)  # the car's episode
        done = ended | (scene_end[:, None] & self._out)  # and the sat-out slots' dummy one
        reward = np.where(self._out, 0.0, reward)
        out = self._flat(obs)
        infos: list[dict] = []
        for i in range(b):
            for j in range(k):
                d: dict[str, Any] = {
                    "TimeLimit.truncated": bool(trunc[i] and not term[i, j] and not self._out[i, j])
                }
                if ended[i, j]:
                    d["episode_metrics"] = {n: v[i, j].item() for n, v in info["metrics"].items()}
                if done[i, j]:
                    d["terminal_observation"] = {n: v[i * k + j].copy() for n, v in out.items()}
                infos.append(d)
        self._out |= ended
        todo = np.flatnonzero(scene_end)
        if todo.size:
            self._out[todo] = False
            idx = [int(i) for i in todo]
            starts = draw_starts(self.cfg, [self._rngs[i] for i in idx])
            obs = self.core.reset([self._rngs[i] for i in idx], idx, starts=starts)
        out = self._flat(obs)  # cars that ended sit out from this observation on
        return out, reward.reshape(-1).astype(np.float32), done.reshape(-1), infos

    def action_masks(self) -> np.ndarray:
        """``(B * k, A)`` feasible actions (all of them for a slot sitting out)."""
        m = self.core.action_masks()
        m[self._out] = True
        return m.reshape(self.num_envs, -1)

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """The adapter's attribute, once per slot asked for."""
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None):
        """Set an attribute of the adapter (shared by every slot)."""
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: None | int | Iterable[int] = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """``action_masks`` per slot; any other method of the adapter, once per slot."""
        idx = self._indices(indices)
        if method_name == "action_masks":
            m = self.action_masks()
            return [m[i] for i in idx]
        res = getattr(self, method_name)(*method_args, **method_kwargs)
        return [res] * len(idx)

    def env_is_wrapped(self, wrapper_class: type, indices: None | int | Iterable[int] = None):
        """No slot is wrapped."""
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed the next :meth:`reset` (scene ``i``: ``SeedSequence(seed).spawn(B)[i]``)."""
        root = np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(s) for s in root.spawn(self.num_scenes)]
        return [int(root.entropy)] * self.num_envs

    def _indices(self, indices: None | int | Iterable[int]) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)
