"""Command-line plumbing shared by the commands.

`run_cli` turns typed errors into one `prog: error: ...` line and exit code 2, not a traceback (Ctrl-C: one line, 130);
`add_dataclass_args` / `parse_config` build argparse options from a config dataclass (help text and defaults
read from the class), so a default is never repeated on the command line side.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
from typing import Any, Callable, NoReturn, Sequence, Type, TypeVar

import gymnasium.error

from meco_envs.errors import MecoEnvError
from meco_policy.errors import ConfigError, MecoPolicyError

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
"""The shell's code for a command ended by Ctrl-C (128 + SIGINT)."""
USER_ERRORS: tuple[type[BaseException], ...] = (MecoPolicyError, MecoEnvError, gymnasium.error.Error, FileNotFoundError)
"""Exceptions that describe bad input or a missing resource (bugs keep their traceback)."""

T = TypeVar("T")


def run_cli(prog: str, main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None) -> NoReturn:
    """Run `main(argv)` and exit 0, or print a one-line error and exit 2 on a user error (130 on Ctrl-C)."""
    try:
        main(argv)
    except USER_ERRORS as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    except KeyboardInterrupt:  # whatever the command saved before it is kept; a traceback would only bury that
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(0)


def field_docs(cls: Type) -> dict[str, str]:
    """Field name -> description, read from the ``Attributes:`` section of `cls`'s docstring (lines joined)."""
    docs: dict[str, str] = {}
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    if "Attributes:" not in lines:
        return docs
    name = None
    for line in lines[lines.index("Attributes:") + 1:]:
        if line and not line.startswith(" "):
            break  # the next section
        head = re.match(r"^    (\w+): ?(.*)$", line)
        if head:
            name, docs[head.group(1)] = head.group(1), head.group(2).strip()
        elif name is not None and line.strip():
            docs[name] += " " + line.strip()
    return docs


def add_dataclass_args(parser: argparse.ArgumentParser, cls: Type, skip: tuple[str, ...] = ()) -> None:
    """Add one `--field-name` option per dataclass field, with the dataclass default.

    Each option's help is the field's description from the class docstring plus its default, so
    ``--help`` lists what every flag does, its unit and its default without repeating either here.
    """
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        doc = docs.get(f.name, "").replace("%", "%%")
        help_text = f"{doc} (default: %(default)s)" if doc else "(default: %(default)s)"
        if kind == "bool":
            parser.add_argument(flag, action="store_true", default=default, help=help_text)
        elif kind.startswith("bool"):  # bool | None: an explicit true / false, or none for "keep"
            parser.add_argument(flag, type=_boolean, default=default, metavar="{true,false,none}", help=help_text)
        elif kind.startswith("int"):
            parser.add_argument(flag, type=_number(int, "None" in kind), default=default, help=help_text)
        elif kind.startswith("float"):
            parser.add_argument(flag, type=_number(float, "None" in kind), default=default, help=help_text)
        else:
            parser.add_argument(flag, type=str, default=default, help=help_text)


def _boolean(text: str) -> bool | None:
    """An argparse type for an optional bool: true / false (also 1 / 0, yes / no) or none."""
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False, "none": None}.get(text.lower())
    if value is None and text.lower() != "none":
        raise argparse.ArgumentTypeError(f"expected true, false or none, got {text!r}")
    return value


def _number(conv, optional: bool):
    """An argparse type: `conv`, and "none" -> None when the field is optional."""
    def parse(text: str):
        return None if optional and text.lower() == "none" else conv(text)
    parse.__name__ = conv.__name__
    return parse


def parse_config(parser: argparse.ArgumentParser, cls: Type[T], argv: Sequence[str] | None = None,
                 **extra: Any) -> T:
    """Parse `argv` into a `cls` config; an invalid value exits with one ``prog: error: ...`` line, code 2."""
    ns = parser.parse_args(argv)
    try:
        return from_namespace(cls, ns, **extra)
    except ConfigError as exc:
        exit_with_error(parser, str(exc))


def exit_with_error(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    """Print ``prog: error: message`` (one line, without argparse's usage block) and exit with code 2."""
    parser.exit(EXIT_ERROR, f"{parser.prog}: error: {message}\n")


def from_namespace(cls: Type[T], ns: argparse.Namespace, **extra: Any) -> T:
    """Build a config dataclass from parsed args (fields not present keep their defaults)."""
    kwargs = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    kwargs.update(extra)
    return cls(**kwargs)

