"""The layering of the top-level packages, read from the source with `ast` (nothing is imported).

sensordata <- synth, model; index; model + index + sensordata <- service <- evaluation, tools; client
(HTTP only) <- evaluation, tools. See the README's layout table.
A test names the rule; the failure message lists the offending file and import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sensordata", "synth", "model", "index", "service", "client", "onboard", "evaluation", "tools")

# package -> the project packages it must not import
FORBIDDEN: dict[str, set[str]] = {
    "sensordata": set(PACKAGES) - {"sensordata"},
    "model": {"synth", "evaluation", "service", "index", "client", "onboard", "tools"},
    "index": {"synth", "evaluation", "model", "service", "client", "onboard", "tools"},
    "service": {"synth", "evaluation", "client", "onboard", "tools"},
    "synth": {"model", "index", "service", "client", "onboard", "evaluation", "tools"},
    # the vehicle side: the data layer and the model's torch-free preprocessing, nothing of the server
    "onboard": {"synth", "index", "service", "client", "evaluation", "tools"},
    "client": set(PACKAGES) - {"client"},  # what an outside user installs: HTTP only
}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level project package, line) of every absolute import in ``path``, lazy imports included."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {(name.split(".")[0], node.lineno) for name in names if name.split(".")[0] in PACKAGES}
    return found


def package_imports() -> dict[str, dict[str, list[str]]]:
    """package -> imported package -> ["file:line", ...] (imports of itself left out)."""
    graph: dict[str, dict[str, list[str]]] = {}
    for package in PACKAGES:
        edges: dict[str, list[str]] = {}
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            for target, line in imported_packages(path):
                if target != package:
                    edges.setdefault(target, []).append(f"{path.relative_to(REPO_ROOT)}:{line}")
        graph[package] = edges
    return graph


GRAPH = package_imports()


def test_every_package_is_present():
    assert all((REPO_ROOT / package / "__init__.py").is_file() for package in PACKAGES)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_layer_imports_nothing_above_it(package):
    violations = {target: GRAPH[package][target] for target in FORBIDDEN[package] if target in GRAPH[package]}
    assert not violations, f"{package}/ imports {violations}"


def test_no_cycle_between_packages():
    def cycle_from(start: str, node: str, seen: tuple[str, ...]) -> tuple[str, ...] | None:
        for target in GRAPH.get(node, {}):
            if target == start:
                return (*seen, target)
            if target not in seen:
                found = cycle_from(start, target, (*seen, target))
                if found:
                    return found
        return None

    for package in PACKAGES:
        cycle = cycle_from(package, package, (package,))
        assert cycle is None, " -> ".join(cycle) + f"; first edge at {GRAPH[cycle[0]][cycle[1]][:3]}"
