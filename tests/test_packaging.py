"""Every third-party module the package and the tests import is a declared dependency.

A fresh virtual environment has only what ``pyproject.toml`` asks for: a package installed by hand
on a developer's machine (pandas, once) must not be what makes the suite pass. The package itself
may import only its dependencies and its optional extras (lazily); the tests only the dependencies
and the ``dev`` extra, which is what the README's test command installs.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _requirement_names(reqs: list[str]) -> set[str]:
    return {_canonical(re.split(r"[\s<>=!~\[;]", r, maxsplit=1)[0]) for r in reqs}


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_top_level(folder: Path) -> dict[str, str]:
    """Top-level module name -> first file importing it, over every ``.py`` file in ``folder``."""
    found: dict[str, str] = {}
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split(".")[0], str(path.relative_to(folder)))
    return found


def _third_party(found: dict[str, str], local: set[str]) -> dict[str, str]:
    return {m: f for m, f in found.items()
            if m not in sys.stdlib_module_names and m not in local and not m.startswith("_")}


def _distributions(module: str) -> set[str]:
    return {_canonical(d) for d in packages_distributions().get(module, [module])}


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]


def test_tests_import_only_dependencies_and_the_dev_extra():
    project = _project()
    allowed = _requirement_names(project["dependencies"] + project["optional-dependencies"]["dev"])
    local = {"oyster", "conftest"} | {p.stem for p in (ROOT / "tests").glob("*.py")}
    missing = {m: f for m, f in _third_party(_imported_top_level(ROOT / "tests"), local).items()
               if not _distributions(m) & allowed}
    assert not missing, f"tests import packages the dev extra does not install: {missing}"


def test_package_imports_only_dependencies_and_extras():
    project = _project()
    extras = [r for reqs in project["optional-dependencies"].values() for r in reqs]
    allowed = _requirement_names(project["dependencies"] + extras)
    found = _third_party(_imported_top_level(ROOT / "src" / "oyster"), {"oyster"})
    missing = {m: f for m, f in found.items() if not _distributions(m) & allowed}
    assert not missing, f"oyster imports undeclared packages: {missing}"


def test_the_checker_sees_a_missing_dependency(tmp_path):
    # The check itself: a module importing an undeclared package is reported.
    (tmp_path / "t.py").write_text("import numpy\nimport not_a_declared_package\n")
    found = _third_party(_imported_top_level(tmp_path), set())
    allowed = _requirement_names(_project()["dependencies"])
    assert {m for m in found if not _distributions(m) & allowed} == {"not_a_declared_package"}

