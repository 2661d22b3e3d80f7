"""The import contract of ``src/guardrl`` (see ``docs/architecture.md``).

Every module belongs to a layer; it may import its own layer and the layers below it,
never one above. No import cycle exists between modules, counting imports inside
functions too (a function-local import is still a dependency). The runtime, which a
deployment loads, imports neither torch (outside its reference path and ONNX exporter)
nor any training code.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "guardrl"

LAYERS = (
    ("guardrl.errors", "guardrl.io", "guardrl.seeds", "guardrl.logger", "guardrl._version"),
    ("guardrl.tasks",),
    ("guardrl.runtime",),
    ("guardrl.data",),
    ("guardrl.nominal",),
    ("guardrl.training",),
    ("guardrl.baselines",),
    ("guardrl.evaluation",),
    ("guardrl.experiments",),
    ("guardrl.cli", "guardrl"),
)
"""Bottom to top. ``guardrl`` itself (the package's ``__init__``) is the public facade."""

TORCH_RUNTIME = ("guardrl.runtime.reference", "guardrl.runtime.onnx_export")
"""The two runtime modules that use torch: the autograd reference path and the ONNX
exporter. No other runtime module may import them."""


def module_name(path: Path) -> str:
    parts = ["guardrl", *path.relative_to(SRC).with_suffix("").parts]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in sorted(SRC.rglob("*.py"))}


def layer(module: str) -> int:
    best, rank = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    if rank < 0:
        raise AssertionError(f"{module} is in no layer; add it to LAYERS")
    return rank


def _in_type_checking(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def imports(module: str) -> list[tuple[str, int, bool, bool]]:
    """(imported module, line, module level?, type-checking only?) of every import."""
    tree = ast.parse(MODULES[module].read_text())
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    out = []
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            targets = [node.module]
            for alias in node.names:  # `from guardrl.x import submodule`
                if f"{node.module}.{alias.name}" in MODULES:
                    targets.append(f"{node.module}.{alias.name}")
            if node.module == "guardrl" and len(targets) > 1:
                targets = targets[1:]  # `from guardrl import pkg`: the facade is not used
        top = parents.get(node) is tree
        for t in targets:
            out.append((t, node.lineno, top, _in_type_checking(node, parents)))
    return out


def internal_edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _, _, _ in imports(m):
            if target in MODULES and target != m:
                edges[m].add(target)
    return edges


def test_every_module_has_a_layer() -> None:
    for m in MODULES:
        layer(m)


def test_no_upward_imports() -> None:
    upward = []
    for m in MODULES:
        for target, line, _, _ in imports(m):
            if target in MODULES and layer(target) > layer(m):
                upward.append(f"{MODULES[m].relative_to(SRC.parent)}:{line}: {m} -> {target}")
    assert not upward, "imports from a lower layer up to a higher one:\n" + "\n".join(upward)


def test_no_import_cycles() -> None:
    edges = internal_edges()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_runtime_imports_no_torch_and_no_training() -> None:
    bad = []
    for m in MODULES:
        if not m.startswith("guardrl.runtime") or m in TORCH_RUNTIME:
            continue
        for target, line, top, type_only in imports(m):
            if type_only:
                continue
            if (target == "torch" or target.startswith("torch.")) and top:
                bad.append(f"{m}:{line} imports {target} at module level")
            if target in TORCH_RUNTIME:
                bad.append(f"{m}:{line} imports the torch path {target}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("entry", ["guardrl.load", "guardrl.runtime.wrappers"])
def test_loading_and_deciding_import_no_torch(entry: str) -> None:
    script = f"""
import json, sys
import numpy as np
import guardrl
from guardrl.runtime.wrappers import GuardedEnv
guard = guardrl.load({str(SRC / "artifacts" / "pointmaze-medium" / "guard.guardrl")!r})
guard.decide(np.zeros(guard.feature_dim), np.zeros(guard.action_dim), 0.5, 0.5)
mods = sorted(m for m in sys.modules if m.startswith(("guardrl", "torch")))
print(json.dumps(mods))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=120)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert "torch" not in loaded
    above = [m for m in loaded if m.startswith("guardrl.") and layer(m) > layer("guardrl.runtime")]
    assert not above, f"{entry}: the runtime pulled in {above}"
