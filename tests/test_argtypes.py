"""The shared argparse checkers and the flag help built from a dataclass's docstring."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from ctt_rl.argtypes import (
    attribute_docs,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
)
from ctt_rl.model.config import CTTConfig


def test_counts_and_lengths() -> None:
    assert positive_int("3") == 3 and nonnegative_int("0") == 0
    assert positive_float("0.5") == 0.5 and nonnegative_float("0") == 0.0
    for fn, text in (
        (positive_int, "0"),
        (positive_int, "-2"),
        (positive_int, "1.5"),
        (nonnegative_int, "-1"),
        (positive_float, "0"),
        (positive_float, "inf"),
        (positive_float, "nan"),
        (nonnegative_float, "-0.1"),
        (nonnegative_float, "x"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=repr(text)):
            fn(text)


def test_attribute_docs_cover_every_network_field_and_join_continued_lines() -> None:
    docs = attribute_docs(CTTConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(CTTConfig)}
    assert (
        docs["w_a2l"] == docs["w_con"] == "weights of the mode and consistency terms (reference 5)."
    )
    assert docs["dec_stride"].endswith("1 = a token per frame).")
    assert attribute_docs(int) == {}


@pytest.mark.parametrize(
    "bad", [{"heads": 0}, {"d_model": -4}, {"d_model": 30}, {"w_sm": -1.0}, {"dropout": 1.0}]
)
def test_network_config_rejects_impossible_settings(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad)) if "d_model" not in bad else "d_model"):
        CTTConfig(**bad)
