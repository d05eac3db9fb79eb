"""argparse ``type=`` checkers shared by every ``ctt-rl`` subcommand.

A count or a length that makes no sense (``--steps -5``, ``--episodes 0``) is a usage
error naming the option, before any work starts or any folder is written, instead of a
traceback deep in the run or a run that "succeeds" with nothing done.
"""

from __future__ import annotations

import argparse
import math

__all__ = [
    "attribute_docs",
    "nonnegative_float",
    "nonnegative_int",
    "positive_float",
    "probability",
    "positive_int",
]


def _int(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= {minimum}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1.

    Raises:
        argparse.ArgumentTypeError: otherwise.
    """
    return _int(text, 1)


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0.

    Raises:
        argparse.ArgumentTypeError: otherwise.
    """
    value = _float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def nonnegative_float(text: str) -> float:
    """A finite number >= 0.

    Raises:
        argparse.ArgumentTypeError: otherwise.
    """
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def probability(text: str) -> float:
    """A number in ``(0, 1)``.

    Raises:
        argparse.ArgumentTypeError: otherwise.
    """
    value = _float(text)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be in (0, 1)")
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0.

    Raises:
        argparse.ArgumentTypeError: otherwise.
    """
    return _int(text, 0)


def attribute_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` section of a Google-style class docstring, by attribute name.

    ``a, b: text`` gives both names the text; continuation lines are joined. Used to give
    command-line flags built from a dataclass's fields the fields' own descriptions.
    """
    out: dict[str, str] = {}
    inside, names = False, []
    for raw in (cls.__doc__ or "").splitlines():
        line = raw.strip()
        if line == "Attributes:":
            inside = True
            continue
        if not inside:
            continue
        if not line:
            break
        head, sep, text = line.partition(": ")
        keys = [k.strip() for k in head.split(",")]
        if sep and all(k.isidentifier() for k in keys):
            names = keys
            for k in names:
                out[k] = text
        else:
            for k in names:
                out[k] += " " + line
    return out
