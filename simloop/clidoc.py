"""The command-line reference, ``docs/cli.md``, generated from ``simloop.cli.build_parser()``.

After changing an option or a command, regenerate the file with::

    python -m simloop.clidoc --write

(or ``make docs``; ``python -m simloop.clidoc`` alone prints it).
``tests/test_docs_reference.py`` fails while ``docs/cli.md`` and the parser differ.

The text is the same on every machine: nothing depends on the terminal's width, and a default
that would show this machine is refused unless the option's help states its default as
``(default: ...)``, which is then shown instead (``--interaction-root``: ``$INTERACTION_ROOT``).
A path default inside the project shows relative to it (the demo's pretrained weights).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from simloop.cli import build_parser

PROJECT = Path(__file__).resolve().parents[1]
"""The folder holding the ``simloop`` package (the checkout, or site-packages)."""
REFERENCE = PROJECT / "docs" / "cli.md"
"""Where ``--write`` puts the reference: ``docs/cli.md`` of the checkout."""
REGENERATE = "python -m simloop.clidoc --write"
"""The command that rewrites ``docs/cli.md``."""
_STATED_DEFAULT = re.compile(r"\s*\(default: ([^()]*)\)")
"""A default the help text states itself, e.g. ``(default: $INTERACTION_ROOT)``."""


def cli_reference() -> str:
    """The Markdown reference of every ``simloop`` command: what it does, how it is called,
    each option's value, default and help."""
    parser = build_parser()
    lines = [
        "# Command-line reference",
        "",
        f"Generated from `simloop.cli.build_parser()` by `{REGENERATE}`: do not edit by hand "
        "(`tests/test_docs_reference.py` fails when this file and the parser differ). Every "
        "command also takes `-h`/`--help`; `simloop COMMAND --help` shows the same options.",
    ]
    for prog, summary, command in _commands(parser, parser.prog, None):
        lines += ["", *_section(prog, summary, command)]
    return "\n".join(lines) + "\n"


def _commands(
    parser: argparse.ArgumentParser, prog: str, summary: str | None
) -> Iterator[tuple[str, str | None, argparse.ArgumentParser]]:
    """(``simloop ...`` name, one-line help, parser) of ``parser`` and of every subcommand
    below it, depth first, in the order they were added."""
    yield prog, summary, parser
    for action in _subcommand_actions(parser):
        helps = {choice.dest: choice.help for choice in action._choices_actions}
        for name, child in action.choices.items():
            yield from _commands(child, f"{prog} {name}", helps.get(name))


def _subcommand_actions(parser: argparse.ArgumentParser) -> list[argparse._SubParsersAction]:
    """The subcommand groups of ``parser`` (none for a leaf command)."""
    return [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]


def _documented(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """The arguments and options shown for ``parser``: neither ``--help``, the subcommands
    nor suppressed ones."""
    return [
        action
        for action in parser._actions
        if not isinstance(action, argparse._HelpAction | argparse._SubParsersAction)
        and action.help != argparse.SUPPRESS
    ]


def _section(prog: str, summary: str | None, parser: argparse.ArgumentParser) -> list[str]:
    """The Markdown section of one command: heading, help, usage, subcommands, options."""
    lines = [f"## {prog}", ""]
    for text in dict.fromkeys(t for t in (summary, parser.description) if t):
        lines += [_sentence(text), ""]
    lines += ["```", _usage(prog, parser), "```"]
    for action in _subcommand_actions(parser):
        helps = {choice.dest: choice.help for choice in action._choices_actions}
        lines += ["", "| command | what it does |", "|---|---|"]
        lines += [
            f"| [`{prog} {name}`](#{_anchor(f'{prog} {name}')}) | {_cell(helps.get(name) or '')} |"
            for name in action.choices
        ]
    actions = _documented(parser)
    if actions:
        lines += ["", "| option | value | default | description |", "|---|---|---|---|"]
        lines += [_row(prog, parser, action) for action in actions]
    return lines


def _sentence(text: str) -> str:
    """``text`` with a capital first letter and a full stop."""
    text = text[0].upper() + text[1:]
    return text if text.endswith((".", "!", "?")) else text + "."


def _anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, spaces as hyphens."""
    return re.sub(r"[^a-z0-9 _-]", "", heading.lower()).replace(" ", "-")


def _usage(prog: str, parser: argparse.ArgumentParser) -> str:
    """A one-line synopsis: the command, its required options and arguments, then
    ``[options]`` where it has optional ones and ``COMMAND ...`` where it has subcommands."""
    words = [prog]
    optional = False
    for action in _documented(parser):
        if not action.option_strings:
            words.append(_value(action))
        elif action.required:
            words.append(f"{action.option_strings[0]} {_value(action)}")
        else:
            optional = True
    if optional:
        words.insert(1, "[options]")
    if _subcommand_actions(parser):
        words.append("COMMAND ...")
    return " ".join(words)


def _value(action: argparse.Action) -> str:
    """What an option takes, as argparse names it: its metavar, its choices, or its
    destination in capitals; empty for a flag."""
    if action.nargs == 0:
        return ""
    if action.metavar is not None:
        return str(action.metavar)
    if action.choices is not None:
        return "{" + ",".join(str(c) for c in action.choices) + "}"
    return action.dest if not action.option_strings else action.dest.upper()


def _row(prog: str, parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The table row of one argument or option."""
    names = action.option_strings or [_value(action)]
    value = _value(action) if action.option_strings else ""
    help_text = _expanded_help(prog, parser, action)
    stated = _STATED_DEFAULT.search(help_text)
    if stated:
        help_text = _STATED_DEFAULT.sub("", help_text, count=1)
    default = _default_text(prog, action, stated.group(1) if stated else None)
    if action.choices is not None and action.metavar is not None:
        help_text += f" (one of {', '.join(str(c) for c in action.choices)})"
    cells = (", ".join(f"`{n}`" for n in names), f"`{value}`" if value else "", default, help_text)
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _expanded_help(prog: str, parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The help text with its ``%(...)s`` fields filled in and ``%%`` as ``%``, as argparse
    shows it."""
    text = action.help or ""
    if "%" not in text:
        return text
    fields = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    fields["default"] = _default_text(prog, action, None).strip("`")
    fields["prog"] = parser.prog
    if action.choices is not None:
        fields["choices"] = ", ".join(str(c) for c in action.choices)
    return text % fields


def _default_text(prog: str, action: argparse.Action, stated: str | None) -> str:
    """The default cell: ``stated`` (what the help says the default is) when given, else
    "required", nothing (unset, a flag off) or the value; a path inside the project relative
    to it. A default naming a place on this machine is refused: the reference would differ
    between machines."""
    if stated is not None:
        return stated
    if action.required:
        return "required"
    value = action.default
    if value is None or value is False or value is argparse.SUPPRESS:
        return ""
    if isinstance(value, str | os.PathLike) and Path(value).is_absolute():
        path = Path(value).resolve()
        if not path.is_relative_to(PROJECT):
            raise ValueError(
                f"{prog} {action.option_strings[0]}: default {value} is a path of this machine; "
                "state the default in its help as (default: ...)"
            )
        value = path.relative_to(PROJECT).as_posix()
    elif isinstance(value, Path):
        value = value.as_posix()
    return f"`{value}`"


def _cell(text: str) -> str:
    """``text`` safe in a Markdown table cell (its pipes escaped)."""
    return text.replace("|", r"\|")


def main(argv: Sequence[str] | None = None) -> int:
    """Print the reference, or with ``--write`` write it to ``docs/cli.md``."""
    parser = argparse.ArgumentParser(
        prog="python -m simloop.clidoc",
        description="Print the command-line reference (Markdown); --write puts it in docs/cli.md.",
    )
    parser.add_argument("--write", action="store_true", help=f"write {REFERENCE}")
    args = parser.parse_args(argv)
    text = cli_reference()
    if not args.write:
        sys.stdout.write(text)
        return 0
    REFERENCE.write_text(text, encoding="utf-8")
    print(f"wrote {REFERENCE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
