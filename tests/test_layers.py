"""The layer rule: every import of a project module goes down the layer order, and no imports close a cycle.

Imports inside functions count too. The layers, bottom first, are the data flow (see ARCHITECTURE.md).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"worldmodel_audit": ROOT / "src" / "worldmodel_audit", "pytest_plugin": ROOT / "pytest_plugin"}
# Bottom first. The shared helpers (core) sit below every stage; the CLI and the pytest plugin sit on top.
LAYERS = (
    ("core",),
    ("tasks",),
    ("interventions",),
    ("sim",),
    ("dataset",),
    ("models",),
    ("evaluation",),
    ("store",),
    ("search",),
    ("planning",),
    ("engine",),
    ("present",),
    ("api", "starter"),
    ("cli",),
    ("pytest_plugin",),
)
FACADE = "worldmodel_audit"  # the public API re-exports lazily; no library module may import it


def module_name(path: Path) -> str:
    for top, root in PACKAGES.items():
        if path.is_relative_to(root):
            parts = (top, *path.relative_to(root).with_suffix("").parts)
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(path)


def project_sources() -> dict[str, str]:
    """Every project module's source, by dotted name."""
    return {module_name(p): p.read_text() for root in PACKAGES.values() for p in sorted(root.rglob("*.py"))}


def layer(module: str) -> int:
    """The layer index of a module: its stage subpackage, or its own name for top-level modules."""
    parts = module.split(".")
    key = "pytest_plugin" if parts[0] == "pytest_plugin" else parts[1]
    for i, names in enumerate(LAYERS):
        if key in names:
            return i
    raise AssertionError(f"{module} is in no layer: add it to LAYERS in {Path(__file__).name}")


def imported_modules(module: str, source: str, known: set[str]) -> list[tuple[str, int]]:
    """(project module, line) for every import in `source`, at any depth; `from pkg import sub` names `pkg.sub`."""
    found = []
    package = module if f"{module}.__init__" in known else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.append((sub if sub in known else base, node.lineno))
    return [(m, line) for m, line in found if m.split(".")[0] in PACKAGES]


def import_graph(sources: dict[str, str]) -> dict[str, list[tuple[str, int]]]:
    known = set(sources) | {f"{m}.__init__" for m in sources if any(k.startswith(f"{m}.") for k in sources)}
    return {m: imported_modules(m, src, known) for m, src in sources.items()}


def upward_imports(graph: dict[str, list[tuple[str, int]]]) -> list[str]:
    bad = []
    for module, targets in graph.items():
        for target, line in targets:
            if module == FACADE:
                continue
            if target == FACADE:
                bad.append(f"{module}:{line} imports the public facade {FACADE}; import the defining module")
            elif target in graph and layer(target) > layer(module):
                bad.append(f"{module}:{line} imports {target}, a higher layer ({LAYERS[layer(target)][0]} > "
                           f"{LAYERS[layer(module)][0]})")
    return bad


def cycles(graph: dict[str, list[tuple[str, int]]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), i.e. import cycles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w, _ in graph.get(v, ()):
            if w not in graph or w == FACADE:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_every_import_goes_down_the_layers() -> None:
    assert upward_imports(import_graph(project_sources())) == []


def test_no_imports_close_a_cycle() -> None:
    assert cycles(import_graph(project_sources())) == []


def test_every_module_has_a_layer() -> None:
    for module in project_sources():
        if module != FACADE:
            layer(module)


@pytest.mark.parametrize("where, line", [
    ("worldmodel_audit.tasks.base", "from worldmodel_audit.store import corpus"),
    ("worldmodel_audit.dataset.format", "    from worldmodel_audit.models.scoring import score_branches"),
    ("worldmodel_audit.sim.simulator", "from worldmodel_audit import search"),
    ("worldmodel_audit.models.protocol", "from worldmodel_audit import Batch"),
    ("worldmodel_audit.store.corpus", "from worldmodel_audit.search import outcome"),
    ("worldmodel_audit.planning.attack", "    from worldmodel_audit.engine.labeling import mine"),
    ("worldmodel_audit.core.fileio", "from worldmodel_audit.tasks import get_task"),
])
def test_an_upward_import_is_caught(where: str, line: str) -> None:
    sources = project_sources()
    body = line if not line.startswith(" ") else f"def _late():\n{line}\n"
    sources[where] += f"\n{body}\n"
    bad = upward_imports(import_graph(sources))
    assert len(bad) == 1 and bad[0].startswith(f"{where}:")


def test_a_cycle_inside_a_layer_is_caught() -> None:
    sources = project_sources()
    sources["worldmodel_audit.store.counterexample"] += "\nfrom worldmodel_audit.store import folders\n"
    assert ["worldmodel_audit.store.counterexample", "worldmodel_audit.store.folders"] in cycles(import_graph(sources))
