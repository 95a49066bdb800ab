"""One argument vocabulary for every ``viola-rl`` command and example script.

The same thing has the same flag, kind, default and help everywhere: :data:`COMMON` holds those definitions and
:func:`add_common` adds them to a parser. :func:`command_parser` makes a parser whose help lists every default,
and :func:`dataclass_parser` builds one from a dataclass of settings (the examples' ``Args``): each field's
help comes from ``field(metadata={"help": ...})`` and a ``Literal[...]`` field's choices from its type, so a
script's settings, their defaults and their help live in one place without parsing source code.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

__all__ = ["COMMON", "add_common", "command_parser", "dataclass_parser", "help_field", "parse_dataclass"]

T = TypeVar("T")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults appended to each option's help; descriptions and epilogs keep their line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_ = action.help or ""
        # a switch (store_true / store_false) has no default worth showing; a default of 0 or 0.0 has (identity,
        # not ==, since 0 == False)
        switch = action.nargs == 0 and not isinstance(action, argparse.BooleanOptionalAction)
        if switch or action.default is None or action.default is argparse.SUPPRESS or "default" in help_:
            return help_
        return super()._get_help_string(action)


def command_parser(
    prog: str | None, description: str | None = None, example: str | None = None
) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` for ``prog`` (``None``: the script's name) whose ``--help`` shows every default (and ``example`` at the end)."""
    epilog = f"example:\n  {example}" if example else None
    return argparse.ArgumentParser(
        prog=prog, description=description, epilog=epilog, formatter_class=HelpFormatter
    )


#: name -> (flags, argparse keyword arguments): the shared vocabulary
COMMON: dict[str, tuple[tuple[str, ...], dict[str, Any]]] = {
    "task": (("--task",), dict(choices=("sorting", "stacking", "kitchen"), help="task name")),
    "variant": (
        ("--variant",),
        dict(
            default="canonical",
            choices=("canonical", "placement", "distractor", "camera_jitter"),
            help="evaluation variant of the task",
        ),
    ),  # fmt: skip
    "dataset": (("--dataset",), dict(help="robomimic-layout HDF5 file of demonstrations")),
    "out": (("--out",), dict(help="output path")),
    "workers": (("--workers",), dict(type=int, default=2, help="worker processes (environments)")),
    "threads": (("--threads",), dict(type=int, default=2, help="torch threads of this process")),
    "seed": (("--seed",), dict(type=int, default=0, help="random seed")),
    "device": (
        ("--device",),
        dict(default=None, help="torch device, e.g. cpu or cuda (default: cuda if present)"),
    ),
    "preset": (("--preset",), dict(default="cpu", choices=("paper", "cpu", "quick"), help="training preset")),
    "progress": (("--no-progress",), dict(action="store_true", help="no progress bars")),
}


def add_common(parser: argparse.ArgumentParser, *names: str, **overrides: dict[str, Any]) -> None:
    """Add the shared arguments ``names`` to ``parser``; ``overrides[name]`` changes keyword arguments of one
    (a different default, ``required=True``, a longer help), never its flag or kind."""
    for name in names:
        if name not in COMMON:
            raise KeyError(f"no shared argument {name!r}; known: {', '.join(COMMON)}")
        flags, kwargs = COMMON[name]
        extra = overrides.get(name, {})
        if "type" in extra or "action" in extra:
            raise ValueError(
                f"the kind of --{name} is shared by every command; override only default/help/required"
            )
        parser.add_argument(*flags, **{**kwargs, **extra})


def help_field(default: Any, help: str, **kwargs: Any) -> Any:
    """``dataclasses.field`` with the help text a parser shows (``default`` may be a mutable value)."""
    metadata = {"help": help}
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata, **kwargs)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """(the scalar type, whether None is allowed) of a field annotation such as ``int | None``."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return annotation, False


def dataclass_parser(cls: type, description: str | None = None, example: str | None = None,
                     prog: str | None = None) -> argparse.ArgumentParser:  # fmt: skip
    """A parser with one ``--flag-name`` per field of the dataclass ``cls``; every field needs help metadata."""
    hints = typing.get_type_hints(cls)
    parser = command_parser(prog, description, example)
    for f in dataclasses.fields(cls):
        help_ = f.metadata.get("help")
        if not help_:
            raise TypeError(f"{cls.__name__}.{f.name} has no help: declare it with help_field(default, help)")
        kind, _ = _base_type(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if typing.get_origin(kind) is typing.Literal:  # Literal["a", "b"]: a choice of those values
            choices = typing.get_args(kind)
            parser.add_argument(flag, type=type(choices[0]), choices=choices, default=default, help=help_)
        elif kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif typing.get_origin(kind) in (list, tuple):
            (item,) = set(typing.get_args(kind)) - {Ellipsis}
            parser.add_argument(flag, type=item, nargs="+", default=default, help=help_)
        else:
            parser.add_argument(flag, type=kind, default=default, help=help_)
    return parser


def parse_dataclass(cls: type[T], argv: Sequence[str] | None = None, description: str | None = None,
                    example: str | None = None) -> T:  # fmt: skip
    """Parse ``argv`` (default ``sys.argv[1:]``) into an instance of the dataclass ``cls``."""
    ns = dataclass_parser(cls, description, example).parse_args(argv)
    return cls(**vars(ns))
