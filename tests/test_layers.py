"""Dependencies point down (DESIGN.md): cli -> experiments -> jobs / training -> report -> stages -> eviction, io,
datasets -> model. Every `ghost_pipe` import in the package's source, read with `ast` (function-level
imports included), must go to a layer at or below its own, and no module may reach itself again through
the imports of others: "no circles, inside a package either (an import inside a function counts)"."""

from __future__ import annotations

import ast
from pathlib import Path

import ghost_pipe

# The package the tests import (the checkout's own, or another's on PYTHONPATH): its source is what is read.
PACKAGE = Path(ghost_pipe.__file__).resolve().parent
LAYER = {"model": 0, "weights": 0, "eviction": 1, "io": 1, "datasets": 1, "stages": 2, "report": 3,
         "jobs": 4, "training": 4, "experiments": 5, "cli": 6}


def imports(path: Path) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.lineno, node.module)]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] == "ghost_pipe"]


def package_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_no_import_runs_up_the_layers():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) == 1 and rel.stem == "__init__":
            continue
        src = rel.parts[0].removesuffix(".py")
        assert src in LAYER, f"{rel}: package {src!r} has no layer in this test (add it, per DESIGN.md)"
        for line, module in imports(path):
            dst = package_of(module)
            if dst is None or dst == src:
                continue
            assert dst in LAYER, f"{rel}:{line} imports {module}: unknown package"
            if LAYER[dst] > LAYER[src]:
                upward.append(f"{rel}:{line} imports {module} ({src} is below {dst})")
    assert not upward, "imports up the layers:\n" + "\n".join(upward)


def test_the_walk_sees_function_level_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from ghost_pipe.eviction import make_policy\n    return make_policy\n")
    assert imports(probe) == [(2, "ghost_pipe.eviction")]


# ---- circles ------------------------------------------------------------------------------------------------
# The layer test above skips imports inside one package, so a circle such as base module -> subclass -> base
# (hidden in a function) passes it; this graph is drawn between modules to see those too.

def module_files(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by its dotted name; a package's __init__ is the package's own module."""
    found = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imported_modules(path: Path, name: str, modules: dict[str, Path]) -> dict[str, int]:
    """The package's modules that `path` (module `name`) imports anywhere in its body, each with the line of
    its first import. `from a.b import c` names module a.b.c when that is a module of its own, else a.b (c is
    a name defined there); relative imports are resolved against the module's package."""
    is_package = path.name == "__init__.py"
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")
                anchor = parts[: len(parts) - node.level + (1 if is_package else 0)]
                base = ".".join([*anchor, *([base] if base else [])])
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        for target in targets:
            if target in modules and target != name:
                found[target] = min(node.lineno, found.get(target, node.lineno))
    return found


def import_graph(package: Path = PACKAGE) -> dict[str, dict[str, int]]:
    modules = module_files(package)
    return {name: imported_modules(path, name, modules) for name, path in modules.items()}


def circles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative), each
    sorted; every module in one reaches every other and itself again."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, successors = work[-1]
            for succ in successors:
                if succ not in index:
                    index[succ] = low[succ] = len(index)
                    stack.append(succ)
                    on_stack.add(succ)
                    work.append((succ, iter(sorted(graph[succ]))))
                    break
                if succ in on_stack:
                    low[node] = min(low[node], index[succ])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return sorted(found)


def describe_circle(component: list[str], graph: dict[str, dict[str, int]], files: dict[str, Path]) -> str:
    """One circle: its files, and the imports that close it (each member's imports inside the circle)."""
    def rel(module: str) -> str:
        return str(files[module].relative_to(files[module].parents[len(module.split(".")) - 1]))
    lines = [f"circle of {len(component)} modules: " + ", ".join(rel(m) for m in component)]
    for member in component:
        inside = sorted((line, target) for target, line in graph[member].items() if target in component)
        lines.append(f"  {rel(member)}: " + ", ".join(f"{line} imports {target}" for line, target in inside))
    return "\n".join(lines)


def test_no_import_circles():
    graph = import_graph()
    files = module_files()
    found = circles(graph)
    assert not found, "import circles (function-level imports count):\n" + "\n".join(
        describe_circle(component, graph, files) for component in found)


def test_the_circle_check_sees_a_circle_through_a_function(tmp_path):
    package = tmp_path / "ghost_pipe"
    (package / "jobs").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "jobs" / "__init__.py").write_text("")
    (package / "jobs" / "base.py").write_text("def make():\n    from ghost_pipe.jobs.sub import Sub\n    return Sub\n")
    (package / "jobs" / "sub.py").write_text("from ghost_pipe.jobs import base\n")
    (package / "jobs" / "leaf.py").write_text("from ghost_pipe.jobs.base import make\n")
    graph = import_graph(package)
    assert graph["ghost_pipe.jobs.base"] == {"ghost_pipe.jobs.sub": 2}  # inside a function
    assert graph["ghost_pipe.jobs.sub"] == {"ghost_pipe.jobs.base": 1}  # `from jobs import base`: the module
    assert graph["ghost_pipe.jobs.leaf"] == {"ghost_pipe.jobs.base": 1}  # `from jobs.base import make`: a name
    assert circles(graph) == [["ghost_pipe.jobs.base", "ghost_pipe.jobs.sub"]]


def test_no_stage_module_imports_another_stage_module():
    """A stage (stages/<stage>.py of the registry, and export) reads what earlier stages wrote through the
    readers beside them (stream_outputs, refine_outputs, inputs, decoded_frames, ...), never by importing
    another stage's module: adding or changing a stage touches its module and its record, nothing in the
    others."""
    from ghost_pipe.stages.registry import STAGE_NAMES
    stage_modules = {f"ghost_pipe.stages.{name}" for name in (*STAGE_NAMES, "export")}
    graph = import_graph()
    assert stage_modules <= set(graph), sorted(stage_modules - set(graph))
    crossing = {module: sorted(set(graph[module]) & stage_modules) for module in sorted(stage_modules)}
    assert not {m: others for m, others in crossing.items() if others}, crossing
