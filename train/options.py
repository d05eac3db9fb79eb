"""Command-line options generated from config dataclasses and their field docstrings.

Every field of a config dataclass becomes an option: ``--batch-size`` for
``batch_size``, its help text the field's entry in the ``Attributes:`` section of the
class docstring (:func:`~ctt_rl.argtypes.attribute_docs`), its default the field's.
What argparse needs beyond that lives with the field, in ``metadata["cli"]``
(:func:`option` writes it), or, for a dataclass of a lower layer, in one table passed as
``overrides``:

``flag``
    the option's name (default ``--`` and the field name with dashes); ``None``: the
    field has no option.
``type``
    the value parser, e.g. :func:`~ctt_rl.argtypes.positive_int` (default: the field's
    type, ``int`` / ``float`` / ``str``).
``choices``, ``nargs``, ``metavar``, ``action``, ``required``
    as for ``add_argument``; a ``tuple[X, ...]`` field takes ``nargs="+"``, a field
    without a default is required.
``cli_default``
    the option's default where it differs from the field's (``None``: "not given").
``help``
    the help text where it should differ from the docstring's.
``convert``
    applied to the parsed value on its way into the config (:func:`config_kwargs`).

A boolean field is a flag: ``--x`` sets a ``False`` field to ``True``, ``--no-x`` a
``True`` one to ``False``. A help text ends in ``(default: ...)`` unless it names its
default itself, the default is ``None`` or empty, or the option is a flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ctt_rl.argtypes import attribute_docs

__all__ = ["Given", "add_options", "cli_fields", "config_kwargs", "module_main", "option"]

_ROLE = re.compile(r":\w+:`~?(?:[\w.]*\.)?([^`]+)`")


def option(default: Any = dataclasses.MISSING, **cli: Any) -> Any:
    """A dataclass field with a default and its command-line extras (module doc).

    ``option(3, type=positive_int)`` is ``field(default=3, metadata={"cli": {...}})``.
    """
    return dataclasses.field(default=default, metadata={"cli": cli})


def _plain(text: str) -> str:
    """Docstring text as help text: no reST markup, ``%`` escaped, no final full stop."""
    text = _ROLE.sub(r"\1", text).replace("``", "").replace("%", "%%")
    return text.rstrip(".")


class Given(argparse.Action):
    """Store an option's value and record in ``namespace.given`` that it was given."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        """Set ``values`` and add the option's ``dest`` to ``namespace.given``."""
        setattr(namespace, self.dest, values)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


def cli_fields(
    cls: type,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[tuple[dataclasses.Field, dict[str, Any]]]:
    """The fields of ``cls`` that have options, each with its merged ``cli`` extras.

    Args:
        cls: a dataclass.
        only: these fields (in this order) instead of all of them.
        skip: fields left out.
        overrides: per-field extras over the fields' own ``metadata["cli"]``.
    """
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    names = list(only) if only is not None else list(by_name)
    out = []
    for name in names:
        if name in skip:
            continue
        f = by_name[name]
        extra = {**f.metadata.get("cli", {}), **(overrides or {}).get(name, {})}
        if extra.get("flag", "") is not None:
            out.append((f, extra))
    return out


def _value_type(hint: Any) -> tuple[Any, bool]:
    """``(element type, is a tuple)`` of a field's type hint, ``X | None`` unwrapped."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        return (args[0] if args else str), True
    return hint, False


def add_options(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    dest_prefix: str = "",
    unset: bool = False,
    track_given: bool = False,
) -> None:
    """Add an option for every field of dataclass ``cls`` (module doc) to ``p``.

    Args:
        p: a parser or an argument group.
        cls: the config dataclass.
        only: these fields (in this order) instead of all of them.
        skip: fields left out.
        overrides: per-field extras over the fields' own ``metadata["cli"]``.
        dest_prefix: prefix of the namespace names (``model_`` for a nested config).
        unset: every option defaults to ``None`` (left out: the field's own default,
            named in the help text), boolean flags store ``True`` / ``False``.
        track_given: value options record that they were given (:class:`Given`).
    """
    docs = attribute_docs(cls)
    hints = typing.get_type_hints(cls)
    if track_given and isinstance(p, argparse.ArgumentParser):
        p.set_defaults(given=frozenset())
    for f, extra in cli_fields(cls, only, skip, overrides):
        flag = extra.get("flag") or "--" + f.name.replace("_", "-")
        doc = _plain(extra.get("help") or docs.get(f.name, ""))
        has_default = f.default is not dataclasses.MISSING
        kw: dict[str, Any] = {"dest": dest_prefix + f.name}
        if isinstance(f.default, bool):
            on = not f.default  # a True field's flag (--no-gifs) sets it to False
            if not on and "flag" not in extra:
                flag = "--no-" + f.name.replace("_", "-")
            if not on and "help" not in extra:
                doc = f"sets {f.name}=False; {f.name}: {doc}"
            kw.update(action="store_const", const=on, default=None if unset else f.default)
            p.add_argument(flag, help=doc, **kw)
            continue
        elem, is_tuple = _value_type(hints[f.name])
        default = extra.get("cli_default", f.default if has_default else None)
        if is_tuple and isinstance(default, tuple):
            default = list(default)
        kw.update(
            type=extra.get("type", elem if elem in (int, float, str) else None),
            default=None if unset else default,
            required=extra.get("required", not has_default and "cli_default" not in extra),
        )
        for key in ("choices", "metavar", "nargs", "action"):
            if key in extra:
                kw[key] = extra[key]
        if is_tuple and kw.get("action") != "append":
            kw.setdefault("nargs", "+")
        if unset and "metavar" not in kw and kw["type"] is not None:
            kw["metavar"] = kw["type"].__name__.upper()
        elif "flag" in extra and "metavar" not in kw and "choices" not in kw:
            kw["metavar"] = flag.lstrip("-").replace("-", "_").upper()  # not the field's name
        if kw.get("action") == "append":
            kw.pop("type")
        elif track_given:
            kw["action"] = Given
        if kw.get("type") is None:
            kw.pop("type", None)
        if unset:
            doc += f" (default: {f.default})"
        elif not kw["required"] and default not in (None, (), [], "") and "(default" not in doc:
            doc += " (default: %(default)s)"
        p.add_argument(flag, help=doc, **kw)


def config_kwargs(
    args: argparse.Namespace,
    cls: type,
    *,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    dest_prefix: str = "",
    unset: bool = False,
) -> dict[str, Any]:
    """The fields of ``cls`` that :func:`add_options` parsed, as keyword arguments.

    A ``tuple`` field gets a tuple, a ``str`` field given a path its text, a field with a
    ``convert`` extra the converted value; with ``unset``, options left out are left out.
    """
    hints = typing.get_type_hints(cls)
    out: dict[str, Any] = {}
    for f, extra in cli_fields(cls, only, skip, overrides):
        value = getattr(args, dest_prefix + f.name)
        if unset and value is None:
            continue
        convert: Callable[[Any], Any] | None = extra.get("convert")
        elem, is_tuple = _value_type(hints[f.name])
        if convert is not None:
            value = convert(value)
        elif is_tuple and value is not None:
            value = tuple(value)
        elif elem is str and isinstance(value, Path):
            value = str(value)
        out[f.name] = value
    return out


def module_main(
    argv: Sequence[str] | None,
    description: str | None,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    *,
    prog: str | None = None,
    name: str | None = None,
    raw_description: bool = False,
    errors: tuple[type[BaseException], ...] = (),
) -> int:
    """The ``main`` of a ``python -m ctt_rl.train.X`` module: parse ``argv`` and run.

    Args:
        argv: the arguments (``None``: ``sys.argv[1:]``).
        description: the parser's description (the module docstring, shown as written).
        add_arguments: adds the module's options to a parser.
        run: runs the parsed namespace, returns the exit status.
        prog: the program name in usage lines (default argparse's).
        name: the command's name in error lines (default ``prog``).
        raw_description: show the description as written (default: re-wrapped).
        errors: exceptions that are expected: each prints one line
            ``NAME: error: MESSAGE`` on stderr and the status is 2.
    """
    p = argparse.ArgumentParser(prog=prog, description=description)
    if raw_description:
        p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except errors as e:
        print(f"{name or p.prog}: error: {e}", file=sys.stderr)
        return 2
