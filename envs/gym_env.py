"""Gymnasium environments over :class:`~ctt_rl.envs.core.DrivingCore`.

* :class:`DrivingEnv`: one scene, the ego controlled (``gym.make("ctt_rl/Highway-v0")``).
* :class:`DrivingVectorEnv`: ``B`` scenes in one batched core
  (``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``), Gymnasium's
  next-step autoreset.

Keyword arguments are the fields of :class:`~ctt_rl.envs.config.EnvConfig`; an unknown one
is an error that lists the valid ones. ``scenario`` is fixed by the id: passing another one
(``gym.make("ctt_rl/Highway-v0", scenario="merge")``) is an error.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import numbers
import weakref
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ctt_rl.envs.config import META_ACTIONS, REWARD_TERMS, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.observe import AGENT_OBS, LANE_OBS, ego_obs_size
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.envs.scenarios import Start

__all__ = [
    "DrivingEnv",
    "DrivingVectorEnv",
    "ModeActionSpace",
    "ModeVectorActionSpace",
    "action_space",
    "check_render_mode",
    "check_single_agent",
    "make_config",
    "observation_space",
    "render_fps",
]

_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))


def make_config(env_id: str | None = None, **kwargs: Any) -> EnvConfig:
    """An :class:`EnvConfig` from keyword arguments.

    Args:
        env_id: the Gymnasium id the environment is made from (:data:`ENV_IDS`; the
            registered ids pass it): it fixes ``scenario``, which may then be left out or
            repeated but not contradicted. ``None``: ``scenario`` is free.
        **kwargs: :class:`EnvConfig` fields.

    Raises:
        TypeError: naming unknown keywords and listing the valid ones.
        ValueError: an unknown ``env_id``, or a ``scenario`` other than the id's.
    """
    unknown = sorted(set(kwargs) - set(_FIELDS))
    if unknown:
        raise TypeError(
            f"unknown keyword argument(s) {', '.join(unknown)}; valid: {', '.join(_FIELDS)}"
        )
    if env_id is not None:
        if env_id not in ENV_IDS:
            raise ValueError(f"unknown env_id {env_id!r}; valid: {', '.join(ENV_IDS)}")
        fixed = ENV_IDS[env_id]
        scenario = kwargs.setdefault("scenario", fixed)
        if scenario != fixed:
            other = [i for i, s in ENV_IDS.items() if s == scenario]
            hint = f"use {other[0]}" if other else f"ids: {', '.join(ENV_IDS)}"
            raise ValueError(
                f"{env_id} fixes scenario={fixed!r}, got scenario={scenario!r}; {hint}"
            )
    return EnvConfig(**kwargs)


def check_render_mode(render_mode: str | None, modes: Sequence[str], name: str) -> None:
    """Raise unless ``render_mode`` is ``None`` or one of ``modes``.

    Raises:
        ValueError: naming the valid modes.
    """
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"{name}: render_mode {render_mode!r}: choose None or {list(modes)}")


def observation_space(cfg: EnvConfig) -> spaces.Dict:
    """The Dict observation of one controlled agent (:meth:`DrivingCore.observe`)."""
    box = functools.partial(spaces.Box, low=-10.0, high=10.0, dtype=np.float32)
    d = {
        "ego": box(shape=(ego_obs_size(cfg),)),
        "agents": box(shape=(cfg.obs_agents, AGENT_OBS)),
        "lanes": box(shape=(cfg.obs_lanes, cfg.obs_lane_points, LANE_OBS)),
    }
    if cfg.action_type == "mode":
        d["mode_prior"] = spaces.Box(0.0, 1.0, shape=(cfg.num_mode_actions,), dtype=np.float32)
    if cfg.plan_prior:
        d["plan_prior"] = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return spaces.Dict(d)


class _CoreLink:
    """A weak link from a space to the :class:`DrivingCore` whose masks it samples by.

    The link is dropped when the space is pickled (a ``weakref`` does not pickle: SB3's
    ``save``, Gymnasium's async vector envs): an unpickled space samples uniformly, as a
    plain ``Discrete`` / ``MultiDiscrete`` does. ``copy.deepcopy`` keeps the link.
    """

    _core: weakref.ref | None

    def _live_core(self) -> DrivingCore | None:
        """The linked core once it has been reset, else ``None``."""
        core = self._core() if self._core is not None else None
        return core if core is not None and core.state is not None else None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_core": None}

    def __deepcopy__(self, memo: dict[int, Any]) -> Any:
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))  # weakrefs copy as is
        return new


class ModeActionSpace(_CoreLink, spaces.Discrete):
    """The ``mode`` actions; :meth:`sample` without a mask draws a *feasible* one.

    The space holds every mode index (``contains`` is the plain ``Discrete`` test); an
    unmasked ``sample()`` draws among the modes the environment's current decision allows
    (``action_masks()``), so a random rollout that samples after each ``reset`` / ``step``
    never picks a mode the environment would reject. Before the first ``reset``, and in a
    space without a core (an unpickled one, a vector env's ``single_action_space``), it
    draws uniformly. A sample taken before a ``reset`` is feasible for the state before
    it, not necessarily for the new episode's (Gymnasium's ``check_env`` samples its step
    action before resetting: use ``infeasible="replace"`` there).
    """

    def __init__(self, n: int, core: DrivingCore | None = None, agent: int = 0, seed=None):
        super().__init__(n, seed=seed)
        self._core = weakref.ref(core) if core is not None else None
        self._agent = agent

    def sample(self, mask: Any = None, probability: Any = None) -> np.int64:
        """A uniform feasible action (scene 0 of the core), or as ``Discrete.sample``."""
        core = self._live_core()
        if mask is None and probability is None and core is not None:
            mask = core.action_masks()[0, self._agent].astype(np.int8)
        return super().sample(mask=mask, probability=probability)


class ModeVectorActionSpace(_CoreLink, spaces.MultiDiscrete):
    """The batched ``mode`` actions of :class:`DrivingVectorEnv`, ``(B,)``.

    An unmasked :meth:`sample` draws a feasible mode per scene (:class:`ModeActionSpace`'s
    rules, scene by scene); the action of a scene waiting for its autoreset is ignored.
    """

    def __init__(self, num_envs: int, n: int, core: DrivingCore | None = None, seed=None):
        super().__init__(np.full(num_envs, n, dtype=np.int64), seed=seed)
        self._core = weakref.ref(core) if core is not None else None

    def sample(self, mask: Any = None, probability: Any = None) -> np.ndarray:
        """Uniform feasible actions (agent 0 of every scene), or as ``MultiDiscrete``."""
        core = self._live_core()
        if mask is None and probability is None and core is not None:
            mask = tuple(m.astype(np.int8) for m in core.action_masks()[:, 0])
        return super().sample(mask=mask, probability=probability)


def action_space(cfg: EnvConfig, core: DrivingCore | None = None, agent: int = 0) -> spaces.Space:
    """The action space of one controlled agent (``core``: the masks of ``mode``)."""
    if cfg.action_type == "mode":
        return ModeActionSpace(cfg.num_mode_actions, core, agent)
    if cfg.action_type == "meta":
        return spaces.Discrete(len(META_ACTIONS))
    return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def render_fps(cfg: EnvConfig) -> int:
    """Frames per second of one frame per step: ``1 / dt`` (``control``), ``1 / decision_sec``.

    The rate at which the frames of successive steps play in simulated time (as
    ``train/render_env.py`` writes its GIFs).
    """
    if cfg.action_type == "control":
        return round(1 / cfg.dt)
    return max(1, round(1 / cfg.decision_sec))


def check_single_agent(cfg: EnvConfig, name: str) -> None:
    """Raise unless ``cfg`` controls one agent per scene (the Gymnasium / SB3 envs)."""
    if cfg.num_controlled != 1:
        raise ValueError(
            f"{name} controls one agent per scene, got num_controlled={cfg.num_controlled}; "
            "use parallel_env for several"
        )


def _reset_start(options: dict[str, Any] | None) -> Any:
    """The ``start`` of reset ``options`` (``None``: draw one).

    Raises:
        ValueError: on unknown options.
    """
    options = options or {}
    unknown = set(options) - {"start"}
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; valid: start")
    return options.get("start")


def _info(info: dict[str, Any], b: int, c: int = 0) -> dict[str, Any]:
    return {
        "reward_terms": {k: float(v[b, c]) for k, v in info["reward_terms"].items()},
        "metrics": {k: v[b, c].item() for k, v in info["metrics"].items()},
    }


class DrivingEnv(gym.Env):
    """One driving scene with a controlled ego (module doc; settings: :class:`EnvConfig`).

    ``info`` of :meth:`step` holds ``reward_terms`` (every named term, unweighted) and
    ``metrics`` (:meth:`DrivingCore.metrics`); :meth:`action_masks` gives the feasible
    mode actions (sb3-contrib's MaskablePPO calls it).

    Args:
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        env_id: the id ``gym.make`` made it from (the registered ids pass it): it fixes
            ``scenario`` (:func:`make_config`).
        **kwargs: :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: an unknown ``render_mode``, a ``scenario`` the id contradicts.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 5}

    def __init__(
        self, render_mode: str | None = None, env_id: str | None = None, **kwargs: Any
    ) -> None:
        self.cfg = make_config(env_id, **kwargs)
        check_single_agent(self.cfg, "DrivingEnv")
        check_render_mode(render_mode, self.metadata["render_modes"], "DrivingEnv")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": render_fps(self.cfg)}
        self.core = DrivingCore(self.cfg, 1)
        self.observation_space = observation_space(self.cfg)
        self.action_space = action_space(self.cfg, self.core)
        self._viewer: Any = None

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[0, 0] for k, v in obs.items()}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``seed`` seeds the traffic start and the CTT's mode draws.

        ``options={"start": Start}`` starts from a given
        :class:`~ctt_rl.envs.scenarios.Start` (a hand-built scene) instead of a drawn one.
        """
        super().reset(seed=seed)
        start = _reset_start(options)
        obs = self.core.reset([self.np_random], starts=[start] if start is not None else None)
        info = {"metrics": {k: v[0, 0].item() for k, v in self.core.metrics().items()}}
        if self.render_mode == "human":
            self.render()
        return self._obs(obs), info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        """One decision (:meth:`DrivingCore.step`); masked mode actions raise."""
        if self.core.state is None:
            raise RuntimeError("call reset() before step()")
        if bool(self.core.scene_done[0]):
            raise RuntimeError("the episode is over; call reset()")
        a = np.asarray(action)
        a = a.reshape(1, 1) if self.cfg.action_type in ("mode", "meta") else a.reshape(1, 1, 2)
        obs, reward, term, trunc, info = self.core.step(a)
        if self.render_mode == "human":
            self.render()
        return self._obs(obs), float(reward[0, 0]), bool(term[0, 0]), bool(trunc[0]), _info(info, 0)

    def action_masks(self) -> np.ndarray:
        """``(A,)`` bool feasible actions (all true except for masked ``mode`` actions)."""
        return self.core.action_masks()[0, 0]

    def render(self) -> np.ndarray | None:
        """``(H, W, 3)`` uint8 top-down frame (``rgb_array``) or a window (``human``)."""
        from ctt_rl.envs.render import render_scene

        if self.render_mode is None:
            gym.logger.warn("render() without render_mode; pass render_mode='rgb_array'")
            return None
        frame = render_scene(self.core, 0)
        if self.render_mode == "rgb_array":
            return frame
        from ctt_rl.envs.render import HumanViewer

        if self._viewer is None:
            self._viewer = HumanViewer()
        self._viewer.show(frame)
        return None

    def close(self) -> None:
        """Close the ``human`` window, if any."""
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None


class DrivingVectorEnv(gym.vector.VectorEnv):
    """``B`` scenes in one batched :class:`DrivingCore` (next-step autoreset).

    After an episode ends in a scene, the next :meth:`step` resets that scene (its
    action is ignored) and returns the first observation of the new episode with reward
    0, as Gymnasium's ``AutoresetMode.NEXT_STEP`` prescribes. A step whose actions are
    rejected (:class:`~ctt_rl.envs.config.InvalidActionError`) can be retried: the scenes it
    reset are not reset again. ``mode`` actions: ``action_space.sample()`` draws a
    feasible mode per scene (:class:`ModeVectorActionSpace`).

    Args:
        num_envs: ``B``.
        render_mode: ``None`` or ``"rgb_array"``.
        env_id: the id ``gym.make_vec`` made it from (the registered ids pass it): it
            fixes ``scenario`` (:func:`make_config`).
        **kwargs: :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: an unknown ``render_mode``, a ``scenario`` the id contradicts.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": 5,
        "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        env_id: str | None = None,
        **kwargs: Any,
    ) -> None:
        self.cfg = make_config(env_id, **kwargs)
        check_single_agent(self.cfg, "DrivingVectorEnv")
        check_render_mode(render_mode, self.metadata["render_modes"], "DrivingVectorEnv")
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": render_fps(self.cfg)}
        self.core = DrivingCore(self.cfg, num_envs)
        self.single_observation_space = observation_space(self.cfg)
        self.single_action_space = action_space(self.cfg)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        if self.cfg.action_type == "mode":
            self.action_space = ModeVectorActionSpace(
                num_envs, self.cfg.num_mode_actions, self.core
            )
        else:
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._rngs: list[np.random.Generator] = []
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        # scenes of _needs_reset already reset by a step whose actions were rejected
        self._reset_done = np.zeros(num_envs, dtype=bool)

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[:, 0].copy() for k, v in obs.items()}

    def _metrics(self) -> dict[str, np.ndarray]:
        """``{name: (B,)}`` episode-so-far metrics of every scene's ego."""
        return {k: v[:, 0].copy() for k, v in self.core.metrics().items()}

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every scene; ``info["metrics"]`` holds ``{name: (B,)}`` as :meth:`step`'s.

        Args:
            seed: an int is spread over the scenes (``SeedSequence(seed).spawn``), a
                sequence gives one seed per scene; ``None`` goes on with the scenes'
                generators (fresh entropy on the first reset), as Gymnasium does.
            options: ``{"start": start}``: start every scene from a given
                :class:`~ctt_rl.envs.scenarios.Start`, or from ``start[i]`` for a
                sequence of ``B`` starts (later autoresets draw their starts).

        Raises:
            ValueError: on unknown options, or seeds / starts not one per scene.
        """
        start = _reset_start(options)
        starts = None
        if isinstance(start, Start):
            starts = [start] * self.num_envs
        elif start is not None:
            ok = isinstance(start, Sequence) and len(start) == self.num_envs
            if not (ok and all(isinstance(x, Start) for x in start)):
                raise ValueError(
                    f"reset option start: give a Start or a sequence of {self.num_envs} "
                    f"Starts (one per scene), got {type(start).__name__}"
                )
            starts = list(start)
        if seed is None and self._rngs:
            pass  # go on with the scenes' generators
        elif seed is None or isinstance(seed, numbers.Integral):
            root = np.random.SeedSequence(None if seed is None else int(seed))
            self._rngs = [np.random.default_rng(s) for s in root.spawn(self.num_envs)]
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"{len(seed)} seeds for {self.num_envs} environments")
            self._rngs = [np.random.default_rng(np.random.SeedSequence(s)) for s in seed]
        obs = self.core.reset(list(self._rngs), starts=starts)
        self._needs_reset[:] = False
        self._reset_done[:] = False
        return self._obs(obs), {"metrics": self._metrics()}

    def step(
        self, actions: Any
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict]:
        """One decision in every scene (scenes that ended last step are reset instead).

        ``info`` holds ``metrics`` and ``reward_terms`` (every term of
        :data:`~ctt_rl.envs.config.REWARD_TERMS`), ``{name: (B,)}``; a scene being reset
        has reward terms 0.
        """
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        b = self.num_envs
        actions = np.asarray(actions)
        pending = self._needs_reset & ~self._reset_done
        if pending.any():
            idx = np.flatnonzero(pending)
            self.core.reset([self._rngs[i] for i in idx], list(idx))
            self._reset_done |= pending
        todo = np.flatnonzero(self._needs_reset)
        # the scenes reset now start with the next step: frozen (not stepped) for this one
        self.core.mark_done(todo)
        reward = np.zeros(b, dtype=np.float64)
        term = np.zeros(b, dtype=bool)
        trunc = np.zeros(b, dtype=bool)
        live = ~self._needs_reset
        if self.cfg.action_type in ("mode", "meta"):
            a = actions.reshape(b, 1).astype(np.int64)
            if todo.size and self.cfg.action_type == "mode":  # fresh scenes: any feasible
                a[todo, 0] = self.core.action_masks()[todo, 0].argmax(-1)
        else:
            a = actions.reshape(b, 1, 2)
        try:
            if live.any():
                obs, r, te, tr, info = self.core.step(a)
                reward[live] = r[live, 0]
                term[live] = te[live, 0]
                trunc[live] = tr[live]
            else:
                obs = self.core.observe()
                zeros = {t: np.zeros((b, 1), dtype=np.float32) for t in REWARD_TERMS}
                info = {"reward_terms": zeros, "metrics": self.core.metrics()}
        finally:
            self.core.mark_done(todo, False)
        self._needs_reset = term | trunc
        self._reset_done[:] = False
        out = {
            "metrics": {k: v[:, 0].copy() for k, v in info["metrics"].items()},
            "reward_terms": {k: v[:, 0].copy() for k, v in info["reward_terms"].items()},
        }
        return self._obs(obs), reward, term, trunc, out

    def action_masks(self) -> np.ndarray:
        """``(B, A)`` bool."""
        return self.core.action_masks()[:, 0]

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One frame per scene (``rgb_array``)."""
        from ctt_rl.envs.render import render_scene

        if self.render_mode != "rgb_array":
            return None
        return tuple(render_scene(self.core, i) for i in range(self.num_envs))
