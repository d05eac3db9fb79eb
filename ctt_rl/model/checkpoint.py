"""CTT checkpoints: the network's config, data settings and weights, plus training state.

A checkpoint is one ``torch.save`` file, written atomically (temporary file, fsync,
rename), holding::

    format, version     "ctt-rl-checkpoint", 1
    config              CTTConfig.to_dict()
    settings            the data settings the network was built for:
                        lane_points, num_hist, num_fut, dt
    model               the state_dict
    optimizer, scheduler  their state_dicts (or None)
    step                optimisation steps done
    epoch_state         the data position (JSON-like dict)
    rng_state           random generator states (see :func:`capture_rng_state`)
    meta                anything JSON-like (the training config, ...)
    code_version        ctt_rl.__version__ of the writer

It is read with ``weights_only=True`` (tensors and plain containers only), so a file
cannot run code when loaded. Loading weights into a network whose config or data
settings differ from the stored ones is a :class:`CheckpointError` naming the file and
the differing keys, never a silently half-loaded model.
"""

from __future__ import annotations

import io
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import ctt_rl
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.model.base import SceneModel
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.ctt import build_model

__all__ = [
    "FORMAT",
    "VERSION",
    "CheckpointError",
    "capture_rng_state",
    "restore_rng_state",
    "model_settings",
    "checkpoint_bytes",
    "save_checkpoint",
    "load_checkpoint",
    "check_compatible",
    "load_weights",
    "load_into",
    "load_model",
]

FORMAT = "ctt-rl-checkpoint"
VERSION = 1
SETTINGS = ("lane_points", "num_hist", "num_fut", "dt")


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match the network it is loaded into."""


def _unwrap(model: nn.Module) -> SceneModel:
    """The CTT (or no-mode baseline) inside a (DistributedDataParallel / loss) wrapper."""
    while not isinstance(model, SceneModel) and hasattr(model, "module"):
        model = model.module
    if not isinstance(model, SceneModel):
        raise TypeError(f"expected a CTT model, got {type(model).__name__}")
    return model


def model_settings(model: nn.Module) -> dict[str, Any]:
    """The data settings a network was built for: lane_points, num_hist, num_fut, dt."""
    m = _unwrap(model)
    return {
        "lane_points": int(m.lane_points),
        "num_hist": int(m.num_hist),
        "num_fut": int(m.num_fut),
        "dt": float(m.dt),
    }


# ---------------------------------------------------------------------------- RNG state
def capture_rng_state(generators: dict[str, torch.Generator] | None = None) -> dict:
    """The Python, NumPy and torch (CPU and CUDA) global RNG states, plus ``generators``.

    Returns:
        A dict of tensors, ints and lists only (loadable with ``weights_only=True``).
    """
    version, internal, gauss = random.getstate()
    npst = np.random.get_state(legacy=False)
    state: dict[str, Any] = {
        "python": [int(version), [int(x) for x in internal], gauss],
        "numpy": {
            "bit_generator": str(npst["bit_generator"]),
            "key": torch.from_numpy(np.asarray(npst["state"]["key"], dtype=np.int64)),
            "pos": int(npst["state"]["pos"]),
            "has_gauss": int(npst["has_gauss"]),
            "gauss": float(npst["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
    }
    return state


def restore_rng_state(state: dict, generators: dict[str, torch.Generator] | None = None) -> None:
    """Inverse of :func:`capture_rng_state` (``generators`` are restored by name).

    An empty ``state`` (a checkpoint saved without RNG states) changes nothing.
    """
    if not state:
        return
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for k, g in (generators or {}).items():
        if k in state.get("generators", {}):
            g.set_state(state["generators"][k])


# ---------------------------------------------------------------------------- save
def checkpoint_bytes(
    model: nn.Module,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    step: int,
    epoch_state: dict,
    rng_state: dict,
    meta: dict,
) -> bytes:
    """The serialised checkpoint (what :func:`save_checkpoint` writes)."""
    m = _unwrap(model)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": m.cfg.to_dict(),
        "settings": model_settings(m),
        "model": {k: v.detach().cpu() for k, v in m.state_dict().items()},
        "code_version": ctt_rl.__version__,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "epoch_state": dict(epoch_state),
        "rng_state": dict(rng_state),
        "meta": dict(meta),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_checkpoint(
    path: str | os.PathLike,
    model: nn.Module,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    step: int,
    epoch_state: dict,
    rng_state: dict,
    meta: dict,
) -> Path:
    """Write a checkpoint atomically (a crash leaves the old file or the new one).

    Args:
        path: the file.
        model: a CTT or no-mode baseline (or a wrapper of one, e.g. DistributedDataParallel).
        optimizer: its state is stored when given.
        scheduler: an LR scheduler; its state is stored when given.
        step: optimisation steps done.
        epoch_state: the data position.
        rng_state: from :func:`capture_rng_state`.
        meta: JSON-like extras (the training config, metrics, ...).

    Returns:
        ``path``.
    """
    path = Path(path)
    data = checkpoint_bytes(
        model,
        optimizer=optimizer,
        scheduler=scheduler,
        step=step,
        epoch_state=epoch_state,
        rng_state=rng_state,
        meta=meta,
    )
    atomic_write_bytes(path, data)
    return path


# ---------------------------------------------------------------------------- load
def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict:
    """Read and validate a checkpoint file.

    Raises:
        CheckpointError: naming the file, if it is missing, unreadable, corrupt or not a
            ctt-rl checkpoint of this version.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file is missing")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from e
    try:
        payload = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        # torch's own message is pages of weights_only advice; its first line is the gist
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"{path}: not a {FORMAT} checkpoint, or a corrupt one ({first[:200]})"
        ) from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} file")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {payload.get('version')}, this code reads {VERSION}"
        )
    for key in ("config", "settings", "model"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{path}: corrupt checkpoint (no {key!r})")
    return payload


def _differences(stored: dict, current: dict) -> list[str]:
    out = []
    for k in sorted(set(stored) | set(current)):
        a, b = stored.get(k, "<absent>"), current.get(k, "<absent>")
        if isinstance(a, float) and isinstance(b, float):
            same = round(a, 6) == round(b, 6)
        else:
            same = a == b
        if not same:
            out.append(f"{k} (checkpoint {a!r}, model {b!r})")
    return out


def check_compatible(model: nn.Module, payload: dict, path: str | os.PathLike = "<checkpoint>"):
    """Raise :class:`CheckpointError` if ``payload`` was made for another network.

    Compares the model's ``cfg.to_dict()`` and data settings with the stored ones.
    """
    m = _unwrap(model)
    diff = _differences(payload["config"], m.cfg.to_dict())
    diff += _differences(payload["settings"], model_settings(m))
    if diff:
        raise CheckpointError(
            f"{path}: checkpoint does not match the model; differing keys: " + ", ".join(diff)
        )


def load_weights(model: SceneModel, payload: dict, path: str | os.PathLike) -> None:
    """``model.load_state_dict(payload["model"])``, strictly.

    Raises:
        CheckpointError: naming the file and counting the missing, unexpected and
            mis-shaped tensors (a checkpoint of another version of the network code).
    """
    state, own = payload["model"], model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(
        k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape)
    )
    if missing or unexpected or shapes:

        def some(keys: list[str]) -> str:
            return ", ".join(keys[:3]) + (", ..." if len(keys) > 3 else "")

        parts = []
        if missing:
            parts.append(f"{len(missing)} missing ({some(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected ({some(unexpected)})")
        if shapes:
            k = shapes[0]
            parts.append(
                f"{len(shapes)} of another shape ({k}: checkpoint {tuple(state[k].shape)}, "
                f"model {tuple(own[k].shape)})"
            )
        raise CheckpointError(
            f"{path}: the weights do not fit this version of the CTT network (same config, "
            f"other layers): {'; '.join(parts)} parameter tensors. It was written by ctt-rl "
            f"{payload.get('code_version', '?')}; retrain it, or load it with the code that "
            "wrote it"
        )
    model.load_state_dict(state)


def load_into(model: nn.Module, path: str | os.PathLike, map_location: Any = "cpu") -> dict:
    """Load a checkpoint's weights into ``model`` after checking config and data settings.

    Returns:
        The whole checkpoint (optimizer, scheduler, step, ... for resuming).

    Raises:
        CheckpointError: naming the file and the differing keys, or a bad file.
    """
    payload = load_checkpoint(path, map_location=map_location)
    check_compatible(model, payload, path)
    load_weights(_unwrap(model), payload, path)
    return payload


def load_model(path: str | os.PathLike, map_location: Any = "cpu") -> SceneModel:
    """Build the network a checkpoint describes and load its weights (in eval mode).

    Raises:
        CheckpointError: naming the file, for a missing, corrupt or inconsistent file.
    """
    payload = load_checkpoint(path, map_location=map_location)
    try:
        cfg = CTTConfig.from_dict(payload["config"])
        s = payload["settings"]
        model = build_model(
            cfg, int(s["lane_points"]), int(s["num_hist"]), int(s["num_fut"]), s["dt"]
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: checkpoint config cannot build a CTT ({e})") from e
    load_weights(model, payload, path)
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    return model.eval()


def export_weights(
    src: str | os.PathLike, dst: str | os.PathLike, meta: dict | None = None
) -> Path:
    """Write a weights-only copy of a training checkpoint (what the package ships).

    The optimizer, scheduler, data position and RNG states are dropped; the step and
    ``meta`` (merged over the source's) are kept.

    Raises:
        CheckpointError: naming ``src`` if it cannot be read.
    """
    payload = load_checkpoint(src)
    model = load_model(src)
    merged = {**payload.get("meta", {}), **(meta or {}), "exported_from": os.fspath(src)}
    return save_checkpoint(
        dst, model, step=int(payload.get("step", 0)), epoch_state={}, rng_state={}, meta=merged
    )
