"""A user's class named as ``package.module:Class`` on the command line or in a run file: the
module is imported from the installed packages or, as ``python -m`` would, from the current
folder (so ``my_predictor.py`` next to the user's run file is found by the ``simloop`` command).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from dgsm.errors import DgsmError


def named_class(name: str, what: str) -> type:
    """The class ``package.module:Class`` names (imported now); DgsmError naming ``what`` (the
    option: strategy, predictor) and the cause when the module or the class is missing."""
    module_name, _, class_name = name.partition(":")
    if not module_name or not class_name:
        raise DgsmError(f"{what} {name!r}: want package.module:Class")
    try:
        with _current_folder_importable():
            module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DgsmError(f"{what} {name!r}: cannot import {module_name} ({exc})") from None
    found = getattr(module, class_name, None)
    if not isinstance(found, type):
        raise DgsmError(f"{what} {name!r}: {module_name} has no class named {class_name!r}")
    return found


@contextmanager
def _current_folder_importable() -> Iterator[None]:
    """The current folder first on ``sys.path`` for the block, unless it is there already."""
    folder = os.getcwd()
    added = folder not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, folder)
    try:
        yield
    finally:
        if added:
            sys.path.remove(folder)
