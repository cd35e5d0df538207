"""The keys of a metrics dict against its TypedDict, in depth: what a producer writes and what
its type names must be the same keys, so adding one to either alone fails a test."""

import typing


def key_mismatches(entry: dict, kind: type, where: str = "metrics") -> list[str]:
    """Where ``entry`` and the TypedDict ``kind`` disagree: a required key ``entry`` lacks, or
    a key ``kind`` does not name; nested TypedDicts, and lists and objects of them, included."""
    hints = typing.get_type_hints(kind)
    found = []
    if missing := sorted(kind.__required_keys__ - set(entry)):
        found.append(f"{where} lacks {missing}")
    if extra := sorted(set(entry) - set(hints)):
        found.append(f"{where} holds keys its type does not name: {extra}")
    for key, hint in hints.items():
        if key not in entry:
            continue
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if typing.is_typeddict(hint):
            found += key_mismatches(entry[key], hint, f"{where}.{key}")
        elif origin is list and typing.is_typeddict(args[0]):
            for number, item in enumerate(entry[key]):
                found += key_mismatches(item, args[0], f"{where}.{key}[{number}]")
        elif origin is dict and typing.is_typeddict(args[1]):
            for name, item in entry[key].items():
                found += key_mismatches(item, args[1], f"{where}.{key}[{name!r}]")
    return found
