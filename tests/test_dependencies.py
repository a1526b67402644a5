"""Every third-party module the code imports is declared in pyproject.toml.

A clean virtual environment has only what pyproject.toml declares, so an import that some other
package happens to bring (or that the developer's machine has) breaks both README commands for a
new user. This reads the imports of the source tree (at any depth: inside functions too), maps each
top-level module to the distribution that installs it, and checks that distribution is declared:
the shipped packages' imports in `dependencies` or an extra, the tests' in `dependencies` or `test`.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ["nmpc_lbf", "robot_agent", "world_server", "logging/nmpc_log", "deploy", "evaluation", "benchmarks"]
OWN_MODULES = {"nmpc_lbf", "robot_agent", "world_server", "nmpc_log", "nmpc_lbf_deploy", "evaluation", "benchmarks"}


def normalized(name: str) -> str:
    """PEP 503 name: lower case, runs of -_. as one -."""
    return re.sub(r"[-_.]+", "-", name).lower()


def declared() -> tuple[set[str], dict[str, set[str]]]:
    """(core dependencies, extra -> its dependencies), as normalized distribution names."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(requirements: list[str]) -> set[str]:
        found = set()
        for requirement in requirements:
            name, extras = re.match(r"([A-Za-z0-9._-]+)(?:\[([^\]]*)\])?", requirement).groups()
            found.add(normalized(name))
            for extra in (extras or "").split(","):
                found |= extra_distributions(name, extra.strip())
        return found

    extras = {extra: names(reqs) for extra, reqs in project.get("optional-dependencies", {}).items()}
    return names(project["dependencies"]), extras


def extra_distributions(distribution: str, extra: str) -> set[str]:
    """What `distribution[extra]` installs besides itself (dask[distributed] brings distributed)."""
    if not extra:
        return set()
    marker = re.compile(rf"extra\s*==\s*['\"]{re.escape(extra)}['\"]")
    requires = importlib.metadata.requires(distribution) or []
    return {normalized(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in requires if marker.search(r)}


def imported_modules(folders: list[Path]) -> dict[str, set[str]]:
    """Top-level module name -> the files importing it, for every absolute import in the folders."""
    found: dict[str, set[str]] = {}
    for folder in folders:
        for path in folder.rglob("*.py"):
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    modules = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    modules = [node.module]
                else:
                    continue
                for module in modules:
                    found.setdefault(module.split(".")[0], set()).add(str(path.relative_to(ROOT)))
    return found


def local_test_modules() -> set[str]:
    """The tests' helper modules, importable because tests/ is on pytest's pythonpath."""
    return {path.stem for path in (ROOT / "tests").glob("*.py")}


def undeclared(folders: list[Path], allowed: set[str], local: set[str] = frozenset()) -> dict[str, str]:
    """Imported top-level modules whose distribution is not in `allowed`: module -> why."""
    providers = importlib.metadata.packages_distributions()
    problems: dict[str, str] = {}
    for module, files in sorted(imported_modules(folders).items()):
        if module in sys.stdlib_module_names or module in OWN_MODULES or module in local:
            continue
        distributions = {normalized(d) for d in providers.get(module, [])}
        if not distributions:
            problems[module] = f"no installed distribution provides it (imported by {sorted(files)[:3]})"
        elif not distributions & allowed:
            problems[module] = f"{sorted(distributions)} is not declared (imported by {sorted(files)[:3]})"
    return problems


def test_the_shipped_packages_import_only_declared_distributions():
    core, extras = declared()
    allowed = core.union(*(names for extra, names in extras.items() if extra != "test"))
    assert undeclared([ROOT / folder for folder in SHIPPED], allowed) == {}


def test_the_tests_import_only_core_and_test_distributions():
    core, extras = declared()
    allowed = core | extras["test"]
    assert undeclared([ROOT / "tests", ROOT / "scripts"], allowed, local_test_modules()) == {}


def test_a_dependency_removed_from_the_declaration_is_found():
    """The check itself can fail: without scipy declared, the local planner's import is reported."""
    core, extras = declared()
    assert "scipy" in core
    problems = undeclared([ROOT / "robot_agent"], core - {"scipy"})
    assert "scipy" in problems and "local_planner.py" in problems["scipy"]
