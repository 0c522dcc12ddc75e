"""Imports run one way: sitl_fixtures -> adapters -> gcs.  gcs (the pure core) imports neither
adapters nor sitl_fixtures; adapters never imports sitl_fixtures (the simulator is a separate
process, the demo's data is adapters' own package data).  Checked on the source, every import
statement anywhere in a module (also inside functions and ``TYPE_CHECKING`` blocks) and every
``importlib.import_module`` / ``__import__`` of a literal name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"gcs": ("adapters", "sitl_fixtures"), "adapters": ("sitl_fixtures",)}


def imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, a module of ``package``."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the module's own package
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                found.append((node.lineno, f"{base}.{node.module}" if node.module else base))
            elif node.module is not None:
                found.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("__import__", "import_module")))):
            found.append((node.lineno, node.args[0].value))
    return found


def offending(top: str) -> list[str]:
    banned = FORBIDDEN[top]
    out = []
    for path in sorted((ROOT / top).rglob("*.py")):
        package = ".".join(path.relative_to(ROOT).parent.parts)
        for line, name in imported_modules(path.read_text(encoding="utf-8"), package):
            if name.split(".")[0] in banned:
                out.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return out


@pytest.mark.parametrize("top", sorted(FORBIDDEN))
def test_imports_run_one_way(top: str) -> None:
    assert len(list((ROOT / top).rglob("*.py"))) > 5  # the tree is where we look
    assert offending(top) == []


def test_the_checker_sees_every_kind_of_import() -> None:
    """The check can fail: every form of import it must catch."""
    source = ("import os, sitl_fixtures.sim\nfrom sitl_fixtures import wire\n"
              "def f():\n    from sitl_fixtures.scenario import load_scenario\n"
              "    importlib.import_module('sitl_fixtures.truth')\n    __import__('sitl_fixtures')\n"
              "from . import output\nfrom ..gcs import events\n"
              "if TYPE_CHECKING:\n    import adapters.links\n")
    names = sorted(name for _, name in imported_modules(source, "adapters.demo"))
    assert names == sorted(["os", "sitl_fixtures.sim", "sitl_fixtures", "sitl_fixtures.scenario",
                            "sitl_fixtures.truth", "sitl_fixtures", "adapters.demo", "adapters.gcs",
                            "adapters.links"])
    assert [n for _, n in imported_modules("from .. import x\n", "gcs.resolver")] == ["gcs"]
