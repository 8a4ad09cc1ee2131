"""Dependencies point down (DESIGN.md): cli -> jobs / training -> report -> stages -> eviction, io,
datasets -> model. Every `ghost_pipe` import in the package's source, read with `ast` (function-level
imports included), must go to a layer at or below its own."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ghost_pipe"
LAYER = {"model": 0, "weights": 0, "eviction": 1, "io": 1, "datasets": 1, "stages": 2, "report": 3,
         "jobs": 4, "training": 4, "cli": 5}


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
