"""The project's module structure: no import cycles among its modules (imports inside
functions included), neither the library nor the experiments import the benchmarks, and what
experiments and benchmarks share is in the library (or in experiments/conf.py, the runner's
registry, and benchmarks/report.py, the benchmarks' report I/O), not in one another."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mfsjax", "experiments", "benchmarks")


def import_graph() -> dict[str, set[str]]:
    """module -> the project's modules it imports anywhere in its file (a package's own
    parents, which Python imports first anyway, left out)."""
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = path
    graph = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name and not name.startswith(target + "."):
                    graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state, path, found = {}, [], []

    def visit(module):
        state[module] = "open"
        path.append(module)
        for other in sorted(graph[module]):
            if state.get(other) == "open":
                found.append(path[path.index(other):] + [other])
            elif other not in state:
                visit(other)
        path.pop()
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module)
    return found


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_the_library_and_the_experiments_import_no_benchmark():
    graph = import_graph()
    offending = {name: sorted(t for t in targets if t.startswith("benchmarks"))
                 for name, targets in graph.items() if not name.startswith("benchmarks")}
    assert {name: targets for name, targets in offending.items() if targets} == {}


SHARED = {"experiments": {"experiments.conf"}, "benchmarks": {"benchmarks.report"}}


def test_no_experiment_or_benchmark_imports_another():
    graph = import_graph()
    offending = {}
    for name, targets in graph.items():
        package = name.partition(".")[0]
        if package not in SHARED or name in SHARED[package]:
            continue
        others = {t for t in targets if t.startswith(("experiments", "benchmarks"))}
        others -= SHARED[package]
        if others:
            offending[name] = sorted(others)
    assert offending == {}
