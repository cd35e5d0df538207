"""The three-package layout: ``scenarios`` and ``dgsm`` never import each other or ``simloop``;
``simloop`` is the only glue. Every import statement counts, also those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"scenarios": ("dgsm", "simloop"), "dgsm": ("scenarios", "simloop")}


def imported_modules(root: Path, path: Path, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file ``path`` of ``package``
    under ``root``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    parts = [package, *path.relative_to(root / package).with_suffix("").parts]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts[: len(parts) - node.level]
                found.append(
                    (node.lineno, ".".join([*base, *([node.module] if node.module else [])]))
                )
            else:
                found.append((node.lineno, node.module or ""))
    return sorted(found)


def layering_violations(root: Path, package: str, banned: tuple[str, ...]) -> list[str]:
    """``file:line: module`` of each import in ``root/package`` of a package in ``banned``."""
    return [
        f"{path.relative_to(root).as_posix()}:{line}: {module}"
        for path in sorted((root / package).rglob("*.py"))
        for line, module in imported_modules(root, path, package)
        if module.split(".")[0] in banned
    ]


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_package_imports_no_other_layer(package):
    assert layering_violations(ROOT, package, LAYERS[package]) == []


def test_violations_are_found_in_functions_and_relative_imports(tmp_path):
    (tmp_path / "dgsm" / "sub").mkdir(parents=True)
    (tmp_path / "dgsm" / "sub" / "mod.py").write_text(
        "import numpy\n\ndef f():\n    from simloop.loop import run_online\n\n"
        "from .. import model\nimport scenarios.tracks as t\n",
        encoding="utf-8",
    )
    assert imported_modules(tmp_path, tmp_path / "dgsm" / "sub" / "mod.py", "dgsm")[2] == (
        6,
        "dgsm",
    )
    assert layering_violations(tmp_path, "dgsm", LAYERS["dgsm"]) == [
        "dgsm/sub/mod.py:4: simloop.loop",
        "dgsm/sub/mod.py:7: scenarios.tracks",
    ]
