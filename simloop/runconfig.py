"""Run config files: ``--config run.toml`` holds a command's options, ``--dump-config`` prints
the options in force as such a file.

A run file is flat TOML, one key per option, named as the option's destination (``--lr`` is
``lr``, ``--seconds-per-scenario`` is ``seconds_per_scenario``)::

    stream = "highway:merge,sumo:roundabout"
    strategy = "dgsm"
    seed = 3
    lr = 0.001
    quiet = true

Its values go through the same checks as typed options (they are put on the command line
before the user's own, so an option typed there overrides the file), and a key that is no
option of the command is an error naming the file and the key.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from collections.abc import Sequence
from pathlib import Path

from simloop.errors import SimloopError, shown

CONFIG_COMMANDS = ("train", "run", "stress", "experiment")
"""The commands that read ``--config`` and answer ``--dump-config``."""
_NOT_OPTIONS = {"help", "config", "dump_config", "command", "which"}
"""Destinations that are not run settings: the command itself, help, these two options."""


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--dump-config`` on one command's parser."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        type=Path,
        help="a TOML run file of this command's options (the command line overrides it)",
    )
    parser.add_argument(
        "--dump-config",
        action="store_true",
        help="print the options in force as a run file and exit",
    )


def _settings(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The command's options by destination (positionals and the config options left out)."""
    return {
        action.dest: action
        for action in parser._actions
        if action.option_strings and action.dest not in _NOT_OPTIONS
    }


def command_parser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    """The sub-parser of ``command``."""
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return commands.choices[command]


def expand(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """``argv`` with the options of its ``--config`` file put right after the command (and the
    ``--config`` option kept, so ``--dump-config`` and the run record name the file)."""
    argv = list(argv)
    if not argv or argv[0] not in CONFIG_COMMANDS:
        return argv
    path = _config_path(argv)
    if path is None:
        return argv
    try:
        text = path.read_bytes().decode("utf-8")
        values = tomllib.loads(text)
    except UnicodeDecodeError as exc:
        raise SimloopError(f"{shown(path)}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SimloopError(f"{shown(path)}: not a run file ({exc})") from None
    settings = _settings(command_parser(parser, argv[0]))
    injected: list[str] = []
    for key, value in values.items():
        action = settings.get(key)
        if action is None:
            raise SimloopError(
                f"{shown(path)}: {key!r} is no option of simloop {argv[0]}; valid: "
                f"{', '.join(sorted(settings))}"
            )
        flag = action.option_strings[0]
        if isinstance(action, argparse._StoreTrueAction | argparse.BooleanOptionalAction):
            if not isinstance(value, bool):
                raise SimloopError(f"{shown(path)}: {key} = {value!r}: want true or false")
            negated = action.option_strings[1:]  # --no-FLAG of a BooleanOptionalAction
            injected += [flag] if value else negated
        elif isinstance(value, dict | list):
            raise SimloopError(f"{shown(path)}: {key}: want a single value, not a table or list")
        else:
            injected += [flag, _text(value)]
    return [argv[0], *injected, *argv[1:]]


def _config_path(argv: list[str]) -> Path | None:
    """The ``--config`` file of a command line, if it names one."""
    for i, arg in enumerate(argv):
        if arg == "--config" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--config="):
            return Path(arg.split("=", 1)[1])
    return None


def _text(value: object) -> str:
    """A TOML value as the command line writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def dump(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The options in force of ``args`` (a command in CONFIG_COMMANDS) as a run file: every
    option with a value, in the order ``--help`` lists them."""
    lines = [f"# simloop {args.command}: the options in force (read back with --config FILE)"]
    for dest, action in _settings(command_parser(parser, args.command)).items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        if isinstance(action, argparse._StoreTrueAction):
            lines.append(f"{dest} = {'true' if value else 'false'}")
        elif isinstance(value, bool | int | float):
            lines.append(f"{dest} = {json.dumps(value)}")
        else:
            lines.append(f"{dest} = {json.dumps(str(value))}")
    return "\n".join(lines)
