"""Tests of :func:`ctt_rl.jsonio.strict_json`: NaN and infinities become ``null``."""

from __future__ import annotations

import json
import math

import numpy as np
import torch

from ctt_rl.jsonio import strict_json


def strict_loads(text: str) -> dict:
    """``json.loads`` that rejects NaN / Infinity (as strict parsers do)."""

    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_strict_json_turns_nan_and_inf_into_null() -> None:
    obj = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float32("nan")}
    obj |= {"d": np.float64(2.0), "e": (np.int64(3),), "f": {"g": torch.tensor(float("inf"))}}
    text = strict_json(obj)
    assert strict_loads(text) == {
        "a": None,
        "b": [None, None, 1.5],
        "c": None,
        "d": 2.0,
        "e": [3],
        "f": {"g": None},
    }
    assert "\n" not in text
