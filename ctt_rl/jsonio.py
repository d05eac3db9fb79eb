"""Strict JSON for every ``--json`` output, log line and summary of ``ctt-rl``.

JSON has no NaN or infinity (``json.dumps`` writes them as ``NaN`` / ``Infinity``, which
strict parsers reject); these helpers write them as ``null``.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["jsonable", "strict_json"]


def jsonable(x: Any) -> Any:
    """``x`` with every NaN / infinite float (in nested dicts, lists, tuples) as ``None``.

    JSON has no NaN or infinity (``json.dumps`` writes them as ``NaN`` / ``Infinity``,
    which strict parsers reject).
    """
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


def strict_json(obj: Any) -> str:
    """``obj`` as one line of strict JSON (what every ``--json`` / JSON summary prints).

    NaN and infinities become ``null``; other values JSON cannot hold (NumPy or torch
    scalars) are converted with ``float``.
    """
    plain = json.loads(json.dumps(obj, default=float))  # NumPy / torch scalars: numbers
    return json.dumps(jsonable(plain), allow_nan=False)
