"""Tests of :mod:`ctt_rl.train.options`: options generated from a config dataclass."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from ctt_rl.argtypes import positive_int
from ctt_rl.train.options import add_options, config_kwargs, option


@dataclass(frozen=True)
class Toy:
    """A config made up for the tests.

    Attributes:
        data: input directories.
        steps: optimisation steps in ``total``.
        rate: a 50% rate.
        mode: how to run.
        gifs: write GIFs.
        dry_run: do nothing.
        hidden: not an option.
        threads: torch threads (0: torch's default).
    """

    data: tuple[str, ...]
    steps: int = option(10, type=positive_int)
    rate: float = 0.5
    mode: str = option("fast", choices=("fast", "slow"))
    gifs: bool = option(True, flag="--no-gifs", help="write no GIFs")
    dry_run: bool = False
    hidden: int = option(3, flag=None)
    threads: int | None = option(None, flag="--threads", convert=lambda v: v or None)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="toy")
    add_options(p, Toy)
    return p


def test_a_field_gets_its_option_with_its_docstring_as_help() -> None:
    text = parser().format_help()
    assert "--steps STEPS" in text and "optimisation steps in total (default: 10)" in text
    assert "a 50% rate (default: 0.5)" in text  # '%' survives argparse's formatting
    assert "--no-gifs" in text and "write no GIFs" in text
    assert "--dry-run" in text and "do nothing" in text
    assert "--hidden" not in text
    assert "--threads THREADS" in text


def test_a_bad_value_is_a_one_line_error_naming_the_option(capsys) -> None:
    for argv, option_name in (
        (["--data", "d", "--steps", "0"], "--steps"),
        (["--data", "d", "--mode", "odd"], "--mode"),
        (["--steps", "2"], "--data"),  # required: the field has no default
    ):
        with pytest.raises(SystemExit) as e:
            parser().parse_args(argv)
        assert e.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert last.startswith("toy: error: ") and option_name in last


def test_the_namespace_round_trips_into_the_config() -> None:
    args = parser().parse_args(["--data", "a", "b", "--no-gifs", "--rate", "2", "--threads", "0"])
    cfg = Toy(**config_kwargs(args, Toy))
    assert cfg == Toy(data=("a", "b"), gifs=False, rate=2.0, threads=None)
    assert Toy(**config_kwargs(parser().parse_args(["--data", "a"]), Toy)) == Toy(data=("a",))


def test_unset_options_keep_the_fields_defaults() -> None:
    p = argparse.ArgumentParser()
    add_options(p, Toy, skip=("data",), dest_prefix="toy_", unset=True)
    assert "(default: 10)" in p.format_help()
    args = p.parse_args(["--steps", "4", "--dry-run"])
    got = config_kwargs(args, Toy, skip=("data",), dest_prefix="toy_", unset=True)
    assert got == {"steps": 4, "dry_run": True}
