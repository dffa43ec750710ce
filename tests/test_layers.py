"""The package's layering, checked on its source: the pipeline never reads truth, and no two
modules import each other (directly or round a loop), counting imports inside functions too."""

from __future__ import annotations

import ast
from pathlib import Path

import geoalign

ROOT = Path(geoalign.__file__).resolve().parent
PIPELINE = (
    "geoalign.io",
    "geoalign.ingest",
    "geoalign.registration",
    "geoalign.graph",
    "geoalign.align",
    "geoalign.localize",
    "geoalign.execution",
    "geoalign.types",
    "geoalign.geometry",
    "geoalign.displacement",
)
TRUTH = ("geoalign.sim", "geoalign.evaluate.truth")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The geoalign modules ``path`` imports, wherever the import statement is."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from pkg import name`: the submodule pkg.name if there is one, else pkg itself
            names = [
                f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module for a in node.names
            ]
        else:
            continue
        out |= {n for n in names if n in modules}
    return out


def import_graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in ROOT.rglob("*.py")}
    return {name: imports_of(path, set(files)) - {name} for name, path in files.items()}


def in_any(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_no_pipeline_module_imports_the_simulator_or_truth_evaluation() -> None:
    graph = import_graph()
    bad = sorted(f"{m} -> {d}" for m, deps in graph.items() if in_any(m, PIPELINE) for d in deps if in_any(d, TRUTH))
    assert not bad, bad
    assert graph["geoalign.evaluate.truth.graph"] & {"geoalign.sim.truth"}  # the check can see such an edge


def test_there_are_no_import_cycles() -> None:
    graph = import_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(path[path.index(d) :] + [d] if d in path else [m, d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles
