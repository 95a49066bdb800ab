"""The import layering of the two packages, read from the source (no import is executed).

Every ``import`` counts, at module level or inside a function (a lazy import is still a dependency); only
``if TYPE_CHECKING:`` blocks are left out, as they never run. The rules:

* ``viola_envs`` (folder ``envs/``, the tasks) imports neither torch, TorchRL, tensordict nor ``viola_rl``: it
  is numpy + MuJoCo + robosuite, usable without the learning stack.
* ``viola_rl.modules`` (networks) never imports ``agents``, ``evaluation`` or ``commands``;
  ``viola_rl.evaluation`` never imports ``agents`` or ``commands`` (it acts through any object with
  ``predict``; loading a saved agent for evaluation is the command line's job, ``viola_rl.commands``);
  ``agents`` never imports ``commands``.
* No import cycle between modules of either package.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"viola_rl": REPO / "viola_rl", "viola_envs": REPO / "envs"}
FORBIDDEN = {
    "viola_envs": ("torch", "torchrl", "tensordict", "torchvision", "viola_rl"),
    "viola_rl.modules": ("viola_rl.agents", "viola_rl.evaluation", "viola_rl.commands"),
    "viola_rl.evaluation": ("viola_rl.agents", "viola_rl.commands"),
    "viola_rl.agents": ("viola_rl.commands",),
    "viola_rl.data": ("viola_rl.agents", "viola_rl.evaluation", "viola_rl.commands", "viola_rl.modules"),
    "viola_rl.proposals": ("viola_rl.agents", "viola_rl.evaluation", "viola_rl.commands"),
    "viola_rl.objectives": ("viola_rl.agents", "viola_rl.evaluation", "viola_rl.commands"),
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, base in PACKAGES.items():
        for f in sorted(base.rglob("*.py")):
            parts = [pkg, *f.relative_to(base).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, module: str) -> list[tuple[str, int]]:
    """Every imported name (absolute, ``a.b.c`` and ``a.b.c.name`` for ``from a.b.c import name``)."""
    found: list[tuple[str, int]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.extend((a.name, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import: resolve against this module's package
                pkg = (
                    module.split(".")[: -node.level] if not module.endswith("__init__") else module.split(".")
                )
                base = ".".join([*pkg, base] if base else pkg)
            found.append((base, node.lineno))
            found.extend((f"{base}.{a.name}", node.lineno) for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _graph() -> tuple[dict[str, set[str]], dict[str, list[tuple[str, int]]]]:
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    raw: dict[str, list[tuple[str, int]]] = {}
    for name, path in mods.items():
        imported = _imports(ast.parse(path.read_text(), str(path)), name)
        raw[name] = imported
        for target, _ in imported:
            t = target
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):  # a package's own __init__ is not an edge
                edges[name].add(t)
    return edges, raw


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_each_layer_imports_only_the_layers_below_it():
    _, raw = _graph()
    problems = []
    for module, imported in raw.items():
        for layer, banned in FORBIDDEN.items():
            if not _under(module, layer):
                continue
            for target, line in imported:
                bad = [b for b in banned if _under(target, b)]
                if bad:
                    problems.append(
                        f"{module} (line {line}) imports {target}: {layer} must not import {bad[0]}"
                    )
    assert not problems, "\n".join(sorted(set(problems)))


def test_no_import_cycles():
    edges, _ = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def connect(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                connect(w)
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
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_checker_sees_lazy_imports_and_skips_type_checking_blocks():
    src = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from viola_rl.agents import VIOLA\n"
        "def f():\n    from viola_rl.evaluation.rollout import evaluate_policy\n"
    )
    names = [n for n, _ in _imports(ast.parse(src), "viola_rl.modules.x")]
    assert "viola_rl.evaluation.rollout" in names
    assert not any(n.startswith("viola_rl.agents") for n in names)


def test_the_library_reads_the_observation_keys_the_tasks_write():
    """``viola_rl.keys`` (strings only, no MuJoCo import) names what ``viola_envs`` delivers."""
    from viola_envs.core import IMAGE_KEYS, PROPRIO_KEYS
    from viola_rl import keys

    assert keys.IMAGE_KEYS == IMAGE_KEYS and set(keys.PROPRIO_KEYS) <= set(PROPRIO_KEYS)
    assert keys.OBS_KEYS == (*keys.IMAGE_KEYS, *keys.PROPRIO_KEYS)
