"""SB3 ``VecEnv`` of ``B`` scenes split over ``W`` worker processes (one torch thread each).

``ProcVecEnv(num_envs=8, num_procs=2, seed=0, scenario="highway", action_type="mode")``
runs two :class:`~ctt_rl.envs.sb3.CTTVecEnv` of four scenes each, every one in its own
process with ``torch.set_num_threads(1)``, so that ``W`` cores step the scenes at once.
It keeps :class:`~ctt_rl.envs.sb3.CTTVecEnv`'s conventions (same-step autoreset,
``infos[i]["terminal_observation"]``, ``"TimeLimit.truncated"``,
``env_method("action_masks")`` for MaskablePPO, :meth:`~ProcVecEnv.seed`,
:meth:`~ProcVecEnv.rng_state` / :meth:`~ProcVecEnv.set_rng_state` over the scenes,
``render_mode="rgb_array"``); observations, rewards, dones and infos come in scene
order. :func:`make_sb3_vec` gives a ``CTTVecEnv`` for one process, else a
``ProcVecEnv``.

Seeding: scene ``i`` draws its episodes from ``SeedSequence(seed).spawn(B)[i]``, as in one
``CTTVecEnv(num_envs=B, seed=seed)``, and every scene's generator advances as it would
there: a batch's CTT generator is seeded at each reset by a draw from the generator of
the first scene reset, and a worker whose reset scenes do not include the first one reset
in *all* workers draws that seed from a copy (:meth:`CTTVecEnv.reset_scenes
<ctt_rl.envs.sb3.CTTVecEnv.reset_scenes>`; the workers reset their finished scenes after
every worker has stepped, so that the first one is known). What is identical to one
process:

* traffic without the CTT (``traffic="idm"``, ``"replay"``) and ``trajectory``,
  ``meta`` or ``control`` actions (``plan_prior`` off): observations, rewards, dones,
  infos and generator states, step by step;
* every scene's first episode start, whatever the traffic and actions.

What is not: the CTT's draws (``traffic="ctt"`` re-plans, ``mode`` decisions and their
priors) come from one generator per batch, drawn for the whole batch; a worker's batch
is a part of the scenes, so those draws (and the episodes after them) differ from one
process's, as they would for another ``num_envs``.

Errors raised in a worker re-raise in the parent with their type and message (a note
names the worker and its traceback). The actions are checked in the parent first
(:func:`~ctt_rl.envs.config.check_actions`, the messages of one env of ``B`` scenes);
``mode`` actions masked by the last observation (``infeasible="raise"``; the default
``"replace"`` plays a feasible one instead) are sent to their worker only, which
rejects them before anything changes, so a rejected step changes no scene and can be
retried. A step that fails otherwise may have stepped the other workers: the env then
refuses to step until :meth:`~ProcVecEnv.reset`.

The workers start with ``multiprocessing``'s ``"forkserver"`` method (``"spawn"`` where
there is none); a script that builds a ``ProcVecEnv`` at import time needs the
``if __name__ == "__main__":`` guard, as for SB3's ``SubprocVecEnv``. :meth:`close` ends
them (also at garbage collection or interpreter exit). Each worker runs
:func:`~ctt_rl.envs.proc_worker.worker`.
"""

from __future__ import annotations

import multiprocessing as mp
import numbers
import warnings
import weakref
from collections.abc import Iterable, Sequence
from multiprocessing.connection import Connection
from typing import Any, NoReturn

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ctt_rl.envs.config import check_actions
from ctt_rl.envs.gym_env import (
    action_space,
    check_render_mode,
    check_single_agent,
    make_config,
    observation_space,
    render_fps,
)
from ctt_rl.envs.proc_worker import worker
from ctt_rl.envs.sb3 import CTTVecEnv

__all__ = ["ProcVecEnv", "default_start_method", "make_sb3_vec"]

_CLOSE_WAIT_S = 10.0  # [s] a worker gets to finish and exit before it is terminated


def _shutdown(procs: list[Any], conns: list[Connection]) -> None:
    """Ask every worker to exit, wait for it, terminate the ones that do not."""
    for conn in conns:
        try:
            conn.send(("close", (), {}, False))
        except (OSError, ValueError):  # already closed, or the worker is gone
            pass
    for conn in conns:
        try:
            if conn.poll(_CLOSE_WAIT_S):
                conn.recv()
        except (EOFError, OSError, ValueError):
            pass
    for p in procs:
        p.join(_CLOSE_WAIT_S)
        if p.is_alive():
            p.terminate()
            p.join()
    for conn in conns:
        conn.close()


def default_start_method() -> str:
    """``"forkserver"`` where the platform has it, else ``"spawn"``."""
    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


class ProcVecEnv(VecEnv):
    """``B`` driving scenes in ``W`` worker processes as an SB3 ``VecEnv`` (module doc).

    Worker ``w`` holds the consecutive scenes ``offsets[w]:offsets[w + 1]`` (``B`` split as
    evenly as possible, the first workers one more).

    :meth:`get_attr` reads an attribute the parent holds (``cfg``, ``render_mode``,
    ``metadata``, the spaces, its methods) there and others (``core``, attributes set with
    :meth:`set_attr`) in the worker of each index; :meth:`set_attr` sets it in every
    worker (and in the parent where it holds it) and, like :meth:`env_method`, refuses
    a subset of the scenes as ``CTTVecEnv`` does. :meth:`env_method`: ``action_masks``
    per scene (from the last step, no round trip); a method of ``ProcVecEnv`` (``seed``,
    ``rng_state``, ...) runs once in the parent, its result repeated per index; any other
    runs on every worker's ``CTTVecEnv``, each index getting its worker's result.

    Args:
        num_envs: ``B``.
        num_procs: ``W`` worker processes, ``1 <= W <= B``.
        seed: base seed (scene ``i``'s episodes come from ``SeedSequence(seed).spawn(B)[i]``).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`get_images`).
        start_method: ``multiprocessing`` start method (default
            :func:`default_start_method`); ``"fork"`` is refused (torch and fork).
        threads: torch intra-op threads per worker.
        **kwargs: :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Raises:
        ValueError: ``num_procs`` outside ``[1, num_envs]``, an unknown ``render_mode``
            or start method; whatever building the env raises (in the parent, or in
            a worker with its type and message).
    """

    def __init__(
        self,
        num_envs: int = 2,
        num_procs: int = 2,
        seed: int | None = None,
        render_mode: str | None = None,
        start_method: str | None = None,
        threads: int = 1,
        **kwargs: Any,
    ) -> None:
        self._procs: list[Any] = []
        self._conns: list[Connection] = []
        self._closed = True
        if not 1 <= num_procs <= num_envs:
            raise ValueError(f"num_procs must be in [1, num_envs={num_envs}], got {num_procs}")
        method = start_method or default_start_method()
        if method == "fork" or method not in mp.get_all_start_methods():
            raise ValueError(
                f"start_method {method!r}: choose one of "
                f"{[m for m in mp.get_all_start_methods() if m != 'fork']}"
            )
        self.cfg = make_config(**kwargs)
        check_single_agent(self.cfg, "ProcVecEnv")
        check_render_mode(render_mode, ["rgb_array"], "ProcVecEnv")
        self.render_mode = render_mode  # read by VecEnv.__init__ (get_attr)
        self.num_envs = num_envs
        self.num_procs = num_procs
        self.start_method = method
        sizes = [len(a) for a in np.array_split(np.arange(num_envs), num_procs)]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int).tolist()
        """Worker ``w`` holds scenes ``offsets[w]:offsets[w + 1]``."""
        self._owner = np.repeat(np.arange(num_procs), sizes)
        super().__init__(num_envs, observation_space(self.cfg), action_space(self.cfg))
        self.metadata["render_fps"] = render_fps(self.cfg)
        self._masks: np.ndarray | None = None
        self._broken: str | None = None
        self._pending = False
        self._waiting = [False] * num_procs
        seqs, self._seed = self._scene_seeds(seed)
        self._start(method, {"render_mode": render_mode, **kwargs}, seqs, threads)

    @property
    def processes(self) -> list[Any]:
        """The worker processes (``multiprocessing.Process``), worker ``w`` at ``w``."""
        return list(self._procs)

    # -- workers -------------------------------------------------------------------------

    def _start(
        self,
        method: str,
        kwargs: dict[str, Any],
        seqs: list[np.random.SeedSequence],
        threads: int,
    ) -> None:
        """Start the workers and wait until each has built its env."""
        ctx = mp.get_context(method)
        if method == "forkserver":  # the server imports these once; workers fork from it
            ctx.set_forkserver_preload(["ctt_rl.envs.procs"])
        for w in range(self.num_procs):
            parent, child = ctx.Pipe()
            lo, hi = self.offsets[w], self.offsets[w + 1]
            args = (child, {**kwargs, "num_envs": hi - lo}, seqs[lo:hi], threads)
            p = ctx.Process(target=worker, args=args, daemon=True, name=f"ProcVecEnv-{w}")
            p.start()
            child.close()  # the worker's end: a dead worker reads as EOF here
            self._procs.append(p)
            self._conns.append(parent)
        self._closed = False
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        try:
            self._gather(range(self.num_procs))
        except BaseException:
            self.close()
            raise

    def _send(self, w: int, method: str, *args: Any, masks: bool = False, **kw: Any) -> None:
        """Ask worker ``w`` to call ``method``; :meth:`_recv` reads its reply."""
        if self._closed:
            raise RuntimeError("ProcVecEnv is closed")
        if self._pending:  # its replies come first
            raise RuntimeError("ProcVecEnv: a step is pending; step_wait() first")
        try:
            self._conns[w].send((method, args, kw, masks))
        except OSError:  # a broken pipe: the worker is gone
            self._died(w)
        self._waiting[w] = True

    def _died(self, w: int) -> NoReturn:
        p = self._procs[w]
        p.join(1.0)
        self._broken = f"worker {w} died"
        raise RuntimeError(f"ProcVecEnv worker {w} (pid {p.pid}) died (exit code {p.exitcode})")

    def _recv(self, w: int) -> tuple[Any, np.ndarray | None]:
        """Worker ``w``'s reply: ``(result, masks)``; its error re-raised."""
        self._waiting[w] = False
        try:
            status, result, extra = self._conns[w].recv()
        except (EOFError, OSError):
            self._died(w)
        if status == "error":
            lo, hi = self.offsets[w], self.offsets[w + 1]
            if hasattr(result, "add_note"):  # Python >= 3.11
                result.add_note(
                    f"raised in ProcVecEnv worker {w}, which holds scenes {lo}..{hi - 1} "
                    f"(its scene indices count from {lo}); its traceback:\n{extra}"
                )
            raise result
        return result, extra

    def _gather(self, workers: Iterable[int]) -> list[tuple[Any, np.ndarray | None]]:
        """The replies of ``workers`` (all read before the first error re-raises)."""
        out, error = [], None
        for w in workers:
            try:
                out.append(self._recv(w))
            except Exception as e:
                error = error or e
                out.append((None, None))
        if error is not None:
            raise error
        return out

    def _call_all(self, method: str, *args: Any, masks: bool = False, **kw: Any) -> list[Any]:
        """Call ``method`` on every worker's env; their results in worker order."""
        for w in range(self.num_procs):
            self._send(w, method, *args, masks=masks, **kw)
        replies = self._gather(range(self.num_procs))
        if masks:
            self._masks = np.concatenate([m for _, m in replies])
        return [r for r, _ in replies]

    def _split(self, values: Sequence[Any]) -> list[Sequence[Any]]:
        """``B`` per-scene values as one slice per worker."""
        return [values[self.offsets[w] : self.offsets[w + 1]] for w in range(self.num_procs)]

    # -- seeding -------------------------------------------------------------------------

    def _scene_seeds(self, seed: int | None) -> tuple[list[np.random.SeedSequence], int]:
        """``(SeedSequence(seed).spawn(B), the root's entropy)`` (``None``: fresh)."""
        root = np.random.SeedSequence(seed)
        return root.spawn(self.num_envs), int(root.entropy)

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed the next :meth:`reset` as :meth:`CTTVecEnv.seed <ctt_rl.envs.sb3.CTTVecEnv.seed>`.

        Args:
            seed: the root seed; ``None`` draws one (fresh entropy).

        Returns:
            The root seed used, once per scene.
        """
        seqs, self._seed = self._scene_seeds(seed)
        self._call_all_split("seed_scenes", seqs)
        return [self._seed] * self.num_envs

    def _call_all_split(self, method: str, values: Sequence[Any]) -> None:
        """Call ``method`` with every worker's slice of the per-scene ``values``."""
        for w, part in enumerate(self._split(values)):
            self._send(w, method, list(part))
        self._gather(range(self.num_procs))

    def rng_state(self) -> list[dict[str, Any]]:
        """The state of every scene's episode-start generator, in scene order."""
        return [s for part in self._call_all("rng_state") for s in part]

    def set_rng_state(self, state: Sequence[dict[str, Any]]) -> None:
        """Continue every scene's episode starts from :meth:`rng_state`'s ``state``.

        Raises:
            ValueError: ``state`` of another number of scenes.
        """
        if len(state) != self.num_envs:
            raise ValueError(f"{len(state)} generator states for {self.num_envs} scenes")
        self._call_all_split("set_rng_state", state)

    # -- reset and step ------------------------------------------------------------------

    def _concat(self, parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every scene; ``{key: (B, ...)}`` observations."""
        self._drain()
        for w in range(self.num_procs):
            n = self.offsets[w + 1] - self.offsets[w]
            self._send(w, "reset_scenes", list(range(n)), w == 0, masks=True)
        replies = self._gather(range(self.num_procs))
        self._masks = np.concatenate([m for _, m in replies])
        self._broken = None
        return self._concat([r for r, _ in replies])

    def step_async(self, actions: np.ndarray) -> None:
        """Check the ``(B,)`` / ``(B, 2)`` actions and send every worker its part.

        Raises:
            InvalidActionError: actions outside the space; a masked ``mode`` action (its
                worker's error, nothing stepped).
            RuntimeError: a step pending, or a failed step not followed by a reset.
        """
        if self._broken is not None:
            raise RuntimeError(f"ProcVecEnv: {self._broken}; reset() first")
        if self._pending:
            raise RuntimeError("ProcVecEnv: step_wait() the pending step first")
        b = self.num_envs
        a = check_actions(self.cfg, b, actions)  # (B, 1) or (B, 1, 2)
        a = a.reshape(b) if a.ndim == 2 else a.reshape(b, 2)
        parts = self._split(a)
        if self.cfg.action_type == "mode" and self.cfg.infeasible == "raise":
            masks = self.action_masks()
            ok = masks[np.arange(b), a.astype(np.int64)]
            if not ok.all():  # the worker of the first masked action rejects it
                w = int(self._owner[np.flatnonzero(~ok)[0]])
                self._send(w, "step", parts[w])
                self._recv(w)
                self._broken = f"worker {w} stepped alone (its mask was out of date)"
                raise RuntimeError(f"ProcVecEnv: {self._broken}; reset() first")
        try:
            for w, part in enumerate(parts):
                self._send(w, "step", part, masks=True)
        except Exception:
            self._drain()  # the workers that got the step have stepped
            self._broken = self._broken or "a step failed"
            raise
        self._pending = True

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict]]:
        """Wait for the workers' steps; reset the finished scenes (same-step autoreset).

        Returns:
            ``(obs {key: (B, ...)}, rewards (B,) float32, dones (B,) bool, infos)``.
        """
        if not self._pending:
            raise RuntimeError("step_async first")
        self._pending = False
        try:
            replies = self._gather(range(self.num_procs))
        except Exception as e:
            self._broken = f"a step failed ({type(e).__name__})"
            raise
        self._masks = np.concatenate([m for _, m in replies])
        obs = [r[0] for r, _ in replies]
        done = np.concatenate([r[2] for r, _ in replies])
        todo = np.flatnonzero(done)
        if todo.size:  # the workers reset their finished scenes, seeding as one env
            first = int(self._owner[todo[0]])
            resetting = sorted({int(self._owner[i]) for i in todo})
            for w in resetting:
                local = np.flatnonzero(replies[w][0][2]).tolist()
                self._send(w, "reset_scenes", local, w == first, masks=True)
            try:
                fresh = self._gather(resetting)
            except Exception as e:
                self._broken = f"an autoreset failed ({type(e).__name__})"
                raise
            for w, (o, m) in zip(resetting, fresh, strict=True):
                local = np.flatnonzero(replies[w][0][2])
                for k in o:
                    obs[w][k][local] = o[k][local]
                lo, hi = self.offsets[w], self.offsets[w + 1]
                self._masks[lo:hi] = m
        rewards = np.concatenate([r[1] for r, _ in replies])
        infos = [d for r, _ in replies for d in r[3]]
        return self._concat(obs), rewards, done, infos

    def _drain(self) -> None:
        """Read the replies not read yet (a step sent but not waited for, a failed one)."""
        self._pending = False
        for w in np.flatnonzero(self._waiting):
            try:
                self._recv(int(w))
            except Exception:
                self._broken = self._broken or "a step failed"

    def _idle(self) -> None:
        """Raise while a step is pending (its replies come first), else read leftovers.

        Raises:
            RuntimeError: :meth:`step_async` not followed by :meth:`step_wait`.
        """
        if self._pending:
            raise RuntimeError("ProcVecEnv: a step is pending; step_wait() first")
        self._drain()

    def action_masks(self) -> np.ndarray:
        """``(B, A)`` feasible actions (kept from the last reset or step)."""
        if self._masks is None:
            self._idle()
            self._masks = np.concatenate(self._call_all("action_masks"))
        return self._masks.copy()

    # -- rendering -----------------------------------------------------------------------

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One ``(H, W, 3)`` uint8 frame per scene (``render_mode="rgb_array"``).

        Without that mode: a warning and ``None`` per scene (as ``CTTVecEnv``).
        """
        if self.render_mode != "rgb_array":
            warnings.warn(
                f"The render mode is {self.render_mode}, but get_images() needs "
                "render_mode='rgb_array'",
                stacklevel=2,
            )
            return [None] * self.num_envs
        self._idle()
        return [f for part in self._call_all("get_images") for f in part]

    # -- attributes and methods ----------------------------------------------------------

    def _indices(self, indices: None | int | Iterable[int]) -> list[int]:
        """The scene indices of SB3's ``indices`` argument.

        Raises:
            IndexError: an index outside ``[0, num_envs)``.
        """
        if indices is None:
            return list(range(self.num_envs))
        idx = [int(indices)] if isinstance(indices, numbers.Integral) else [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"env indices {bad} outside [0, {self.num_envs})")
        return idx

    def _all_scenes(self, indices: None | int | Iterable[int], what: str) -> list[int]:
        """``indices`` if they cover every scene.

        Raises:
            ValueError: a subset of the scenes (as ``CTTVecEnv``, whose scenes share one
                adapter: the workers' envs act on all their scenes at once).
        """
        idx = self._indices(indices)
        if set(idx) != set(range(self.num_envs)):
            raise ValueError(
                f"{what}: the {self.num_envs} scenes share one adapter, so it applies to all "
                f"of them; got indices {idx} (pass indices=None)"
            )
        return idx

    def get_attr(self, attr_name: str, indices: None | int | Iterable[int] = None) -> list[Any]:
        """The attribute, once per index: the parent's where it holds it, else the workers'.

        Raises:
            AttributeError: the workers' envs lack it.
            IndexError: an index outside ``[0, num_envs)``.
        """
        idx = self._indices(indices)
        if hasattr(self, attr_name):
            return [getattr(self, attr_name) for _ in idx]
        self._idle()
        workers = sorted({int(self._owner[i]) for i in idx})
        for w in workers:
            self._send(w, "get_attr", attr_name, 0)
        got = dict(zip(workers, (r[0] for r, _ in self._gather(workers)), strict=True))
        return [got[int(self._owner[i])] for i in idx]

    def set_attr(
        self, attr_name: str, value: Any, indices: None | int | Iterable[int] = None
    ) -> None:
        """Set an attribute in every worker's env (and in the parent where it holds it).

        Raises:
            ValueError: ``indices`` a subset of the scenes.
            IndexError: an index outside ``[0, num_envs)``.
        """
        self._all_scenes(indices, f"set_attr({attr_name!r})")
        self._idle()
        self._call_all("set_attr", attr_name, value)
        self._masks = None
        if hasattr(self, attr_name):
            setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: None | int | Iterable[int] = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """``action_masks`` per scene; other methods for all scenes (class doc).

        Raises:
            ValueError: ``indices`` a subset of the scenes for a method other than
                ``action_masks``.
            IndexError: an index outside ``[0, num_envs)``.
        """
        idx = self._indices(indices)
        if method_name == "action_masks":
            masks = self.action_masks()
            return [masks[i] for i in idx]
        self._all_scenes(idx, f"env_method({method_name!r})")
        if callable(getattr(type(self), method_name, None)):
            result = getattr(self, method_name)(*method_args, **method_kwargs)
            return [result for _ in idx]
        self._idle()
        results = self._call_all(method_name, *method_args, **method_kwargs)
        self._masks = None  # the method may have changed the scenes
        return [results[int(self._owner[i])] for i in idx]

    def env_is_wrapped(
        self, wrapper_class: type, indices: None | int | Iterable[int] = None
    ) -> list[bool]:
        """No scene is wrapped."""
        return [False for _ in self._indices(indices)]

    # -- closing -------------------------------------------------------------------------

    def close(self) -> None:
        """End the workers (each exits, or is terminated after a wait); twice is fine."""
        if self._closed:
            return
        self._closed = True
        self._finalizer()  # _shutdown, once


def make_sb3_vec(
    num_envs: int = 1,
    num_procs: int = 1,
    seed: int | None = None,
    render_mode: str | None = None,
    **kwargs: Any,
) -> CTTVecEnv | ProcVecEnv:
    """An SB3 ``VecEnv`` of ``num_envs`` scenes in ``num_procs`` processes.

    Args:
        num_envs: ``B``.
        num_procs: ``1``: a :class:`~ctt_rl.envs.sb3.CTTVecEnv` in this process; more: a
            :class:`ProcVecEnv` of that many workers (at most ``num_envs``).
        seed: base seed (the same episodes per scene either way; module doc).
        render_mode: ``None`` or ``"rgb_array"``.
        **kwargs: :class:`~ctt_rl.envs.config.EnvConfig` fields (and ``ProcVecEnv``'s
            ``start_method`` / ``threads`` when ``num_procs > 1``).

    Raises:
        ValueError: ``num_procs`` outside ``[1, num_envs]``.
    """
    if num_procs == 1:
        for key in ("start_method", "threads"):
            kwargs.pop(key, None)
        return CTTVecEnv(num_envs=num_envs, seed=seed, render_mode=render_mode, **kwargs)
    return ProcVecEnv(
        num_envs=num_envs, num_procs=num_procs, seed=seed, render_mode=render_mode, **kwargs
    )
