"""The RL ego policies the package ships, in ``ctt_rl/policies/``.

One SB3 zip per scenario and planner, described in ``policies/policies.json`` with the
command and budget that trained them: :func:`shipped_policies` lists them and
:func:`load_policy` loads one.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import ctt_rl
from ctt_rl.agents.factory import algo_class
from ctt_rl.envs.config import ROUTE_OBS_REVISIONS, revision_record

__all__ = ["POLICIES_DIR", "load_policy", "shipped_policies"]

POLICIES_DIR = Path(ctt_rl.__file__).parent / "policies"
"""Where the shipped RL policies live (``policies.json`` indexes them)."""


def shipped_policies(root: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The shipped RL policies, ``"SCENARIO/PLANNER" -> metadata``.

    Each entry holds ``file`` (absolute path of the SB3 zip), ``scenario``, ``planner``,
    ``algo``, ``action_type``, ``traffic``, ``decisions`` (decisions trained),
    ``train_wall_s``, ``decisions_to_80`` / ``decisions_to_90``, ``held_out`` (the
    benchmark's final evaluation), ``command`` and ``env``: the
    :class:`~ctt_rl.envs.config.EnvConfig` fields the policy needs (``route_obs=False``
    for one trained before the route observation, :data:`ROUTE_OBS_REVISIONS
    <ctt_rl.envs.config.ROUTE_OBS_REVISIONS>`).
    Empty when nothing is shipped.

    Args:
        root: a policies directory; default :data:`POLICIES_DIR`.

    Raises:
        FileNotFoundError: an index entry whose zip is missing (a broken install).
    """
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
        if meta.get("env_revision", 1) < ROUTE_OBS_REVISIONS[meta["action_type"]]:
            meta["env"] = {**meta.get("env", {}), "route_obs": False}
    return entries


def load_policy(scenario: str, planner: str, root: str | os.PathLike | None = None) -> Any:
    """Load the shipped ``planner`` policy (e.g. ``"mode_ppo"``) of ``scenario`` on CPU.

    Warns if the policy was trained on other revisions of the scenario's starts or of
    its action type than the environment's today
    (:func:`~ctt_rl.envs.config.revision_record`): it still acts, but the results in its
    index entry were measured on other episodes.

    Returns:
        The SB3 / sb3-contrib model (``predict`` works without an environment).

    Raises:
        KeyError: no such shipped policy, listing the shipped ones.
    """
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
