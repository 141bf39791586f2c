"""The package layout: layers import downward only, and no two modules import each other in a
loop (modules split where the design splits, not at a line count).

Every import counts, module-level, inside a function or under ``if TYPE_CHECKING:`` (a type-only
import back up is still a back edge). A loop is a strongly connected set of modules in that graph.
"""
from __future__ import annotations

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("groundret", "groundviz")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


# groundret's layers, lowest first: a module may import its own layer's and lower layers' modules.
# The top-level modules (errors, io, cache, formats, metrics, ranking, settings, stages, ...) are
# below them all; groundviz is above groundret.
LAYERS = ("data", "geometry", "models", "nn", "retrieval", "training", "localization", "evaluation", "cli")


def layer_of(module: str) -> int:
    """A module's layer: -1 for groundret's top-level shared modules, len(LAYERS) for groundviz."""
    parts = module.split(".")
    if parts[0] == "groundviz":
        return len(LAYERS)
    if len(parts) == 1:
        return -1
    name = parts[1]
    return LAYERS.index(name) if name in LAYERS else -1


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (resolved to modules, not packages, where they are)."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_loop_detector_finds_a_function_level_loop():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert strongly_connected(graph) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []


def test_import_graph_sees_imports_inside_functions():
    graph = import_graph()
    # groundret.cli imports the package version inside run_verbs()
    assert "groundret" in graph["groundret.cli"]
    assert graph["groundviz.cli"] >= {"groundret.cli"}


def test_no_import_loops():
    loops = strongly_connected(import_graph())
    assert not loops, f"import loops: {loops}"


def test_groundviz_uses_no_private_groundret_names():
    for name, path in _modules().items():
        if not name.startswith("groundviz"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("groundret"):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.endswith("__")]
                assert not private, f"{name} imports private {private} from {node.module}"


def test_layers_import_downward_only():
    """data < geometry < models < nn < retrieval < training < localization < evaluation < cli, the
    shared top-level modules below them all, groundviz above: no module imports a higher layer,
    not even under TYPE_CHECKING (``groundret.__main__`` only runs the command line)."""
    upward = [f"{m} -> {t}" for m, targets in import_graph().items() if m != "groundret.__main__"
              for t in sorted(targets) if layer_of(t) > layer_of(m)]
    assert not upward, f"imports up the layers: {upward}"


def test_the_layer_order_is_what_the_check_reads():
    assert layer_of("groundret.io") == -1 and layer_of("groundret.data.dataset") == 0
    assert layer_of("groundret.retrieval.methods.dml") < layer_of("groundret.training.dense") < layer_of("groundret.cli")
    assert layer_of("groundviz.viewer.core") > layer_of("groundret.cli")
