"""The box stays lean: nothing in appliance/ imports the workstation's stack."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HEAVY = {"offline_tools", "librosa", "scipy", "numba", "matplotlib", "tqdm"}
# pickle runs code from the file it reads: nothing a user loads may go through it.
FORBIDDEN = HEAVY | {"pickle"}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_no_appliance_module_imports_the_workstation_stack():
    offenders = {}
    for path in sorted((REPO / "appliance").rglob("*.py")):
        bad = imported_modules(path) & FORBIDDEN
        if bad:
            offenders[str(path.relative_to(REPO))] = sorted(bad)
    assert not offenders, f"appliance/ must stay lean, but imports: {offenders}"


def test_importing_every_appliance_module_pulls_in_nothing_heavy():
    code = (
        "import importlib, pkgutil, sys, appliance\n"
        "for m in pkgutil.walk_packages(appliance.__path__, 'appliance.'):\n"
        "    m.name.endswith('__main__') or importlib.import_module(m.name)\n"
        "heavy = sorted(n for n in sys.modules if n.split('.')[0] in "
        f"{sorted(HEAVY)!r})\n"
        "print(','.join(heavy))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"importing appliance loaded: {result.stdout.strip()}"
