"""The package's import graph obeys its layer order (docs/design.md, "Layers").

Read from the source with ``ast``, nothing imported: every ``caps_rl`` import of every module
points to its own layer or one below it, the module graph has no cycle, and an import sits inside
a function only for an optional dependency (one feature uses it and it is slow to import).
Imports under ``if TYPE_CHECKING:`` (annotations only) never run and are not edges. The
checker is run on the package itself and on a copy with a planted upward import and a planted
cycle, which it must name.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# lowest first; a module's layer is its longest listed prefix
LAYERS = (
    (
        "base",
        (
            "caps_rl",
            "caps_rl.checkpoint",
            "caps_rl.device",
            "caps_rl.errors",
            "caps_rl.threads",
            "caps_rl.stops",
            "caps_rl.workers",
        ),
    ),
    ("sim", ("caps_rl.sim",)),
    ("models", ("caps_rl.models",)),
    ("data", ("caps_rl.data",)),
    ("clustering", ("caps_rl.clustering",)),
    ("eval", ("caps_rl.eval",)),
    ("config", ("caps_rl.config",)),
    ("logging", ("caps_rl.logging",)),
    ("run", ("caps_rl.run",)),
    ("train", ("caps_rl.train",)),
    ("experiments", ("caps_rl.experiments", "caps_rl.bench", "caps_rl.cli")),
)
# imported inside the one function that needs them: optional (ray) or slow to import and used by
# one feature (plots, videos, the W&B logger, the probe's regression)
LAZY_OK = {"ray", "wandb", "matplotlib", "PIL", "sklearn"}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> int:
    best = max(
        (
            (len(p), i)
            for i, (_, prefixes) in enumerate(LAYERS)
            for p in prefixes
            if module == p or module.startswith(p + ".")
        ),
        default=None,
    )
    if best is None:
        raise KeyError(f"{module} is in no layer of LAYERS")
    return best[1]


def _imports(tree: ast.Module, modules: set[str]):
    """(imported module, line, inside a function) for each import of the tree; ``from caps_rl.x
    import y`` names module caps_rl.x.y when that is a module."""
    in_function = {
        id(sub)
        for node in ast.walk(tree)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        for sub in ast.walk(node)
    }
    type_only = {
        id(sub)
        for node in tree.body
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for sub in ast.walk(node)
    }
    for node in ast.walk(tree):
        if id(node) in type_only:  # annotations only: never run, no edge of the import graph
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno, id(node) in in_function
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            subs = [f"{node.module}.{a.name}" for a in node.names]
            found = [s for s in subs if s in modules]
            for target in found or [node.module]:
                yield target, node.lineno, id(node) in in_function


def check_layers(root: Path) -> list[str]:
    """Every violation of the layer rules in ``root/caps_rl``, one line each (none: [])."""
    files = {_module_name(p, root): p for p in sorted((root / "caps_rl").rglob("*.py"))}
    modules = set(files)
    problems: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in files.items():
        where = path.relative_to(root)
        for target, line, lazy in _imports(ast.parse(path.read_text()), modules):
            top = target.split(".")[0]
            if top != "caps_rl":
                if lazy and top not in LAZY_OK:
                    problems.append(f"{where}:{line}: {target} imported inside a function")
                continue
            if target not in modules:
                target = max((m for m in modules if target.startswith(m + ".")), key=len)
            if lazy:
                problems.append(f"{where}:{line}: {target} imported inside a function")
            if target == module:
                problems.append(f"{where}:{line}: {module} imports itself")
                continue
            graph[module].add(target)
            # importing a.b.c runs the packages' __init__ first: a.b's is an edge too
            parent = target.rpartition(".")[0]
            while parent and parent in modules and not module.startswith(parent + "."):
                graph[module].add(parent)
                parent = parent.rpartition(".")[0]
            if layer_of(target) > layer_of(module):
                problems.append(
                    f"{where}:{line}: {module} ({LAYERS[layer_of(module)][0]}) imports "
                    f"{target} ({LAYERS[layer_of(target)][0]}), a layer above it"
                )
    problems += [
        f"import cycle: {' -> '.join(_cycle_in(c, graph))} (the modules of the loop: {', '.join(c)})"
        for c in _cycles(graph)
    ]
    return problems


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _cycle_in(comp: list[str], graph: dict[str, set[str]]) -> list[str]:
    """The shortest closed path from the component's first module back to it (breadth first)."""
    members, start = set(comp), comp[0]
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & members):
            if w == start:
                return paths[v] + [start]
            if w not in paths:
                paths[w] = paths[v] + [w]
                queue.append(w)
    raise AssertionError(f"{comp} is not strongly connected")


def test_the_package_obeys_its_layers():
    problems = check_layers(ROOT)
    assert not problems, "\n".join(problems)


def test_every_module_is_in_a_layer():
    for path in (ROOT / "caps_rl").rglob("*.py"):
        layer_of(_module_name(path, ROOT))  # KeyError names a module no layer holds


def test_the_checker_names_a_planted_upward_import_and_cycle(tmp_path):
    shutil.copytree(ROOT / "caps_rl", tmp_path / "caps_rl")
    assert check_layers(tmp_path) == []
    scene = tmp_path / "caps_rl" / "sim" / "scene.py"
    scene.write_text(scene.read_text() + "\nfrom caps_rl.train import stage2  # planted\n")
    lazy = tmp_path / "caps_rl" / "data" / "buffer.py"
    lazy.write_text(lazy.read_text() + "\n\ndef planted():\n    import json\n")
    problems = check_layers(tmp_path)
    assert any(
        p.startswith("caps_rl/sim/scene.py:")
        and "caps_rl.sim.scene (sim) imports caps_rl.train.stage2 (train), a layer above it" in p
        for p in problems
    ), problems
    assert any(
        "caps_rl/data/buffer.py:" in p and "json imported inside a function" in p for p in problems
    ), problems
    # stage2 imports sim.scene (through its imports): the planted edge closes a cycle
    assert any(p.startswith("import cycle:") and "caps_rl.sim.scene" in p for p in problems)
