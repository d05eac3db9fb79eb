"""The worker process of :class:`~ctt_rl.envs.procs.ProcVecEnv`: its entry and command loop.

:func:`worker` is the ``multiprocessing.Process`` target (a top-level function, so that
the ``"forkserver"`` and ``"spawn"`` start methods can import it): it builds the worker's
:class:`~ctt_rl.envs.sb3.CTTVecEnv` of its slice of the scenes, then answers the parent's
requests over its end of the pipe until ``"close"`` or the parent's end closing.

Every request is ``(method, args, kwargs, masks)``; the reply is ``("ok", result,
action_masks() if masks else None)``, or ``("error", exception, traceback text)``, the
exception replaced by a ``RuntimeError`` naming it where it does not pickle. The parent
side (sending, re-raising the errors, shutting down) is :mod:`ctt_rl.envs.procs`.
"""

from __future__ import annotations

import signal
import traceback
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from ctt_rl.envs.sb3 import CTTVecEnv

__all__ = ["worker"]


def _step(env: CTTVecEnv, actions: np.ndarray) -> tuple[Any, ...]:
    """The worker's step: no autoreset (the parent has the workers reset after it)."""
    env.step_async(actions)
    return env.step_wait(autoreset=False)


_COMMANDS = {"step": _step}
"""Worker requests that are not a method of its env: ``name -> f(env, *args)``."""


def worker(
    conn: Connection,
    kwargs: dict[str, Any],
    scene_seeds: Sequence[np.random.SeedSequence],
    threads: int,
) -> None:
    """A worker's loop: build its :class:`CTTVecEnv`, then run the parent's calls.

    Every request is ``(method, args, kwargs, masks)``: call ``method`` of the env and
    reply ``("ok", result, action_masks() if masks else None)``, or ``("error",
    exception, traceback text)``. ``"close"`` (or the parent's end closing) ends it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process (a fork of one that used it)
        pass
    env: CTTVecEnv | None = None
    try:
        env = CTTVecEnv(scene_seeds=scene_seeds, **kwargs)
        conn.send(("ok", None, None))
    except Exception as e:  # the parent re-raises it
        _send_error(conn, e)
    while env is not None:
        try:
            method, args, kw, masks = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            break
        if method == "close":
            conn.send(("ok", None, None))
            break
        try:
            if method in _COMMANDS:
                result = _COMMANDS[method](env, *args, **kw)
            else:
                result = getattr(env, method)(*args, **kw)
            conn.send(("ok", result, env.action_masks() if masks else None))
        except Exception as e:
            _send_error(conn, e)
    conn.close()


def _send_error(conn: Connection, e: Exception) -> None:
    """Send ``e`` (or, if it does not pickle, a ``RuntimeError`` naming it) and its trace."""
    tb = traceback.format_exc()
    try:
        conn.send(("error", e, tb))
    except Exception:  # e.g. an exception holding an unpicklable object
        conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}"), tb))
