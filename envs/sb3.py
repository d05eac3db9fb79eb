"""stable-baselines3 ``VecEnv`` running ``B`` scenes in one batched core (one process).

``CTTVecEnv(num_envs=8, scenario="merge", action_type="mode")`` follows SB3's conventions:
finished scenes are reset inside :meth:`step_wait`, the last observation of the finished
episode is in ``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]``
marks time-limit ends, and ``env_method("action_masks")`` gives MaskablePPO the
feasible mode actions. ``render_mode="rgb_array"``: :meth:`get_images` draws every scene
(SB3's ``render()`` tiles them).

The scenes share one adapter: :meth:`get_attr` reads its attributes (the same value for
every index), :meth:`set_attr` and :meth:`env_method` (but for the per-scene
``action_masks``) act on all scenes at once and refuse a subset of them.

:class:`~ctt_rl.envs.procs.ProcVecEnv` splits the scenes over worker processes, each a
``CTTVecEnv`` of its share (:meth:`CTTVecEnv.seed_scenes`, :meth:`CTTVecEnv.reset_scenes`
and ``step_wait(autoreset=False)`` are its hooks).
"""

from __future__ import annotations

import copy
import numbers
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import draw_starts
from ctt_rl.envs.gym_env import (
    action_space,
    check_render_mode,
    check_single_agent,
    make_config,
    observation_space,
    render_fps,
)

__all__ = ["CTTVecEnv"]


class CTTVecEnv(VecEnv):
    """``B`` driving scenes as an SB3 ``VecEnv`` (module doc).

    Args:
        num_envs: ``B``.
        seed: base seed (scene ``i``'s episodes come from ``SeedSequence(seed).spawn``).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`get_images`).
        scene_seeds: one seed sequence per scene instead of ``seed`` (scene ``i``'s
            episodes come from ``scene_seeds[i]``; :meth:`seed_scenes`): a
            :class:`~ctt_rl.envs.procs.ProcVecEnv` worker gets its slice of
            ``SeedSequence(seed).spawn(B)`` this way, so that its scenes draw what they
            would in one ``CTTVecEnv`` of all ``B`` scenes.
        **kwargs: :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: an unknown ``render_mode``; ``scene_seeds`` and ``seed`` both given,
            or ``scene_seeds`` not one per scene.
    """

    def __init__(
        self,
        num_envs: int = 1,
        seed: int | None = None,
        render_mode: str | None = None,
        scene_seeds: Sequence[np.random.SeedSequence] | None = None,
        **kwargs: Any,
    ) -> None:
        if scene_seeds is not None and seed is not None:
            raise ValueError("CTTVecEnv: give seed or scene_seeds, not both")
        self.cfg = make_config(**kwargs)
        check_single_agent(self.cfg, "CTTVecEnv")
        check_render_mode(render_mode, ["rgb_array"], "CTTVecEnv")
        self.render_mode = render_mode  # read by VecEnv.__init__ (get_attr)
        self.core = DrivingCore(self.cfg, num_envs)
        super().__init__(num_envs, observation_space(self.cfg), action_space(self.cfg))
        self.metadata["render_fps"] = render_fps(self.cfg)
        self._seed = seed
        self._rngs = self._make_rngs(seed)
        if scene_seeds is not None:
            self.seed_scenes(scene_seeds)
        self._actions: np.ndarray | None = None

    def _make_rngs(self, seed: int | None) -> list[np.random.Generator]:
        return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(self.num_envs)]

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[:, 0].copy() for k, v in obs.items()}

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed the next :meth:`reset` (and the autoresets after it).

        Scene ``i`` draws its episodes from ``SeedSequence(seed).spawn(num_envs)[i]`` (as
        the constructor's ``seed``), so one root seed seeds every scene, each its own
        stream; SB3's ``seed + i`` per scene is not used (it would change the episodes
        a seed gives).

        Args:
            seed: the root seed; ``None`` draws one (fresh entropy).

        Returns:
            The root seed used, once per scene (an int also for ``None``:
            ``seed(returned[0])`` repeats the episodes).
        """
        root = np.random.SeedSequence(seed)
        self._seed = int(root.entropy)
        self._rngs = self._make_rngs(self._seed)
        return [self._seed] * self.num_envs

    def seed_scenes(self, seeds: Sequence[np.random.SeedSequence]) -> None:
        """Seed the next :meth:`reset` with one seed sequence per scene.

        Scene ``i`` draws its episodes from ``default_rng(seeds[i])``; ``seed(s)`` is
        ``seed_scenes(SeedSequence(s).spawn(num_envs))``.

        Args:
            seeds: ``B`` seed sequences (e.g. a slice of a ``spawn`` of more scenes).

        Raises:
            ValueError: not one per scene.
        """
        if len(seeds) != self.num_envs:
            raise ValueError(f"{len(seeds)} seed sequences for {self.num_envs} scenes")
        self._seed = None
        self._rngs = [np.random.default_rng(s) for s in seeds]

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

    def reset_scenes(
        self, indices: Sequence[int], draw_ctt_seed: bool = True
    ) -> dict[str, np.ndarray]:
        """Start new episodes in the scenes ``indices`` (the autoreset of :meth:`step_wait`).

        Every reset scene draws its start from its own generator; the core's CTT generator
        is then seeded by a draw from the first reset scene's generator, as
        :meth:`reset` and the autoresets do.

        Args:
            indices: the scenes to reset (ascending, as the autoresets pass them).
            draw_ctt_seed: ``False``: draw the CTT seed from a *copy* of the first reset
                scene's generator, leaving every generator where its start draw left it.
                A :class:`~ctt_rl.envs.procs.ProcVecEnv` worker whose reset scenes do
                not include the first one reset across all workers passes it, so that
                every scene's generator advances as in one env of all the scenes.

        Returns:
            ``{key: (B, ...)}`` observations of every scene.
        """
        idx = [int(i) for i in indices]
        if not idx:
            return self._obs(self.core.observe())
        rngs = [self._rngs[i] for i in idx]
        starts = draw_starts(self.cfg, rngs)
        if not draw_ctt_seed:
            rngs = [copy.deepcopy(rngs[0]), *rngs[1:]]
        return self._obs(self.core.reset(rngs, idx, starts=starts))

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions of the next :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(
        self, autoreset: bool = True
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict]]:
        """Step every scene; reset finished ones (same-step autoreset).

        Args:
            autoreset: ``False``: leave the finished scenes finished, their
                observations the terminal ones (the caller resets them with
                :meth:`reset_scenes`; :class:`~ctt_rl.envs.procs.ProcVecEnv` does).

        Returns:
            ``(obs {key: (B, ...)}, rewards (B,) float32, dones (B,) bool, infos)``.
        """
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
        if todo.size and autoreset:
            fresh = self.reset_scenes(list(todo))
            for k in out:
                out[k][todo] = fresh[k][todo]
        return out, reward[:, 0].astype(np.float32), done, infos

    def close(self) -> None:
        """Nothing to release."""

    def action_masks(self) -> np.ndarray:
        """``(B, A)`` feasible actions."""
        return self.core.action_masks()[:, 0]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One ``(H, W, 3)`` uint8 frame per scene (``render_mode="rgb_array"``).

        Without that mode: a warning and ``None`` per scene (SB3's ``DummyVecEnv``).
        """
        if self.render_mode != "rgb_array":
            warnings.warn(
                f"The render mode is {self.render_mode}, but get_images() needs "
                "render_mode='rgb_array'",
                stacklevel=2,
            )
            return [None] * self.num_envs
        from ctt_rl.envs.render import render_scene

        return [render_scene(self.core, i) for i in range(self.num_envs)]

    def _indices(self, indices: None | int | Iterable[int]) -> list[int]:
        """The scene indices of SB3's ``indices`` argument.

        Raises:
            IndexError: an index outside ``[0, num_envs)``.
        """
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, numbers.Integral):
            idx = [int(indices)]
        else:
            idx = [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"env indices {bad} outside [0, {self.num_envs})")
        return idx

    def _all_scenes(self, indices: None | int | Iterable[int], what: str) -> list[int]:
        """``indices`` if they cover every scene.

        Raises:
            ValueError: a subset of the scenes (they share one adapter and core).
        """
        idx = self._indices(indices)
        if set(idx) != set(range(self.num_envs)):
            raise ValueError(
                f"{what}: the {self.num_envs} scenes share one adapter, so it applies to all "
                f"of them; got indices {idx} (pass indices=None)"
            )
        return idx

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """The attribute of this adapter, once per index (scenes share the adapter)."""
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(
        self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None
    ) -> None:
        """Set an attribute on the adapter, so for every scene.

        Raises:
            ValueError: ``indices`` a subset of the scenes.
            IndexError: an index outside ``[0, num_envs)``.
        """
        self._all_scenes(indices, f"set_attr({attr_name!r})")
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: None | int | Iterable[int] = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """``action_masks`` per scene; other methods once on the adapter, for all scenes.

        The adapter method's result is repeated once per index.

        Raises:
            ValueError: ``indices`` a subset of the scenes for an adapter method.
            IndexError: an index outside ``[0, num_envs)``.
        """
        idx = self._indices(indices)
        if method_name == "action_masks":
            masks = self.action_masks()
            return [masks[i] for i in idx]
        self._all_scenes(idx, f"env_method({method_name!r})")
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class: type, indices: None | int | Iterable[int] = None):
        """No scene is wrapped."""
        return [False for _ in self._indices(indices)]
