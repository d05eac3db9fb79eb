"""What the package ships: the CTT checkpoint and the trained RL ego policies.

* :func:`load_pretrained` loads the default CTT (``checkpoints/ctt_default.pt``, see its
  ``MODEL_CARD.md``).
* :func:`shipped_policies` lists the RL policies in ``policies/`` (one SB3 zip per
  scenario and planner, described in ``policies/policies.json`` with the command and
  budget that trained them); :func:`load_policy` loads one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = [
    "POLICIES_DIR",
    "PRETRAINED_PATH",
    "load_policy",
    "load_pretrained",
    "shipped_policies",
]

PRETRAINED_PATH = Path(__file__).parent / "checkpoints" / "ctt_default.pt"
"""Where the package's default checkpoint lives."""

POLICIES_DIR = Path(__file__).parent / "policies"
"""Where the shipped RL policies live (``policies.json`` indexes them)."""


def load_pretrained(path: str | os.PathLike | None = None, map_location: Any = "cpu"):
    """Load the shipped checkpoint (or ``path``) as a :class:`~ctt_rl.model.ctt.CTT`.

    Args:
        path: a checkpoint file; default :data:`PRETRAINED_PATH`.
        map_location: where to put the weights (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a
            ``torch.device``, or anything ``torch.load`` takes).

    Returns:
        The network, in eval mode.

    Raises:
        FileNotFoundError: no checkpoint shipped (saying how to make one), or ``path``
            does not exist.
        IsADirectoryError: ``path`` is a directory.
        ValueError: ``map_location`` names a CUDA device this machine does not have.
        CheckpointError: if it exists but is corrupt or inconsistent.
    """
    from ctt_rl.model.checkpoint import load_model

    if path is None:
        target = PRETRAINED_PATH
        if not target.is_file():
            raise FileNotFoundError(
                f"no shipped checkpoint at {target}; train one with "
                "`ctt-rl train-ctt --data DIR [DIR ...] --val DIR --out OUT --steps N` and "
                f"pass --ckpt OUT/ckpt_last.pt (or copy it to {target})"
            )
    else:
        target = Path(path)
        if target.is_dir():
            inside = target / "ckpt_last.pt"
            hint = f" (a training run's: {inside})" if inside.is_file() else ""
            raise IsADirectoryError(
                f"{target}: is a directory, not a checkpoint file; pass a .pt file{hint}"
            )
        if not target.is_file():
            raise FileNotFoundError(f"{target}: checkpoint file is missing (no such file)")
    _check_device(map_location)
    return load_model(target, map_location=map_location)


def _check_device(map_location: Any) -> None:
    """``ValueError`` if ``map_location`` names a CUDA device this machine does not have."""
    import torch

    if not isinstance(map_location, (str, torch.device)):
        return  # a dict or a function: torch.load's business
    try:
        device = torch.device(map_location)
    except RuntimeError as e:
        raise ValueError(f"map_location {map_location!r}: not a device ({e})") from e
    if device.type != "cuda":
        return
    if not torch.cuda.is_available():
        raise ValueError(
            f"map_location {str(map_location)!r}: CUDA is not available on this machine; "
            "load the checkpoint with map_location='cpu'"
        )
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(
            f"map_location {str(map_location)!r}: this machine has "
            f"{torch.cuda.device_count()} CUDA device(s)"
        )


def shipped_policies(root: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The shipped RL policies, ``"SCENARIO/PLANNER" -> metadata``.

    Each entry holds ``file`` (absolute path of the SB3 zip), ``scenario``, ``planner``,
    ``algo``, ``action_type``, ``traffic``, ``decisions`` (decisions trained),
    ``train_wall_s``, ``decisions_to_80`` / ``decisions_to_90``, ``held_out`` (the
    benchmark's final evaluation) and ``command``.
    Empty when nothing is shipped.

    Args:
        root: a policies directory; default :data:`POLICIES_DIR`.

    Raises:
        FileNotFoundError: an index entry whose zip is missing (a broken install).
    """
    import json

    base = Path(root) if root is not None else POLICIES_DIR
    index = base / "policies.json"
    if not index.is_file():
        return {}
    entries = json.loads(index.read_text())
    for key, meta in entries.items():
        path = base / meta["file"]
        if not path.is_file():
            raise FileNotFoundError(f"{index} lists {key} but {path} is missing")
        meta["file"] = str(path)
    return entries


def load_policy(scenario: str, planner: str, root: str | os.PathLike | None = None) -> Any:
    """Load the shipped ``planner`` policy (e.g. ``"mode_ppo"``) of ``scenario`` on CPU.

    Warns if the policy was trained on other revisions of the scenario's starts or of
    its action type than the environment's today
    (:func:`~ctt_rl.envs.core.revision_record`): it still acts, but the results in its
    index entry were measured on other episodes.

    Returns:
        The SB3 / sb3-contrib model (``predict`` works without an environment).

    Raises:
        KeyError: no such shipped policy, listing the shipped ones.
    """
    import warnings

    from ctt_rl.agents.factory import algo_class
    from ctt_rl.envs.core import revision_record

    policies = shipped_policies(root)
    key = f"{scenario}/{planner}"
    if key not in policies:
        have = ", ".join(sorted(policies)) or "none"
        raise KeyError(f"no shipped policy {key!r}; shipped: {have}")
    meta = policies[key]
    today = revision_record(scenario, meta["action_type"])
    trained = {k: meta.get(k, 1) for k in today}  # not recorded: revision 1
    if trained != today:
        warnings.warn(
            f"shipped policy {key} was trained on revision {trained['scenario_revision']} "
            f"of the {scenario} starts and revision {trained['env_revision']} of "
            f"{meta['action_type']!r} actions; the environment is at "
            f"{today['scenario_revision']} and {today['env_revision']}, so its recorded "
            "results do not apply (re-ship it with `ctt-rl benchmark ... --ship`)",
            stacklevel=2,
        )
    return algo_class(meta["algo"]).load(meta["file"], device="cpu")
