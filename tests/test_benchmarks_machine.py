"""Every benchmark that writes a JSON results file records the machine it ran on, the same way.

Read from the source (nothing is imported or run): a script in ``benchmarks/`` writes JSON when it calls
``atomic_write_json`` or ``json.dump``, or serialises with ``json.dumps`` and writes text (``atomic_write_text``,
``Path.write_text``). Such a script must call :func:`viola_rl.hardware.machine_info` and keep it under the key
``"machine"``; one that also writes Markdown names the machine there with :func:`viola_rl.hardware.machine_line`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


def _called(tree: ast.AST) -> set[str]:
    """Names of everything called in ``tree``: ``f(...)`` gives ``f``, ``a.b.f(...)`` gives ``f`` and ``b.f``."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name):
                names.add(func.id)
            elif isinstance(func, ast.Attribute):
                names.add(func.attr)
                if isinstance(func.value, ast.Name):
                    names.add(f"{func.value.id}.{func.attr}")
    return names


def _strings(tree: ast.AST) -> list[str]:
    return [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def writes_json(tree: ast.AST) -> bool:
    called = _called(tree)
    if {"atomic_write_json", "json.dump"} & called:
        return True
    return "json.dumps" in called and bool({"atomic_write_text", "write_text"} & called)


def _keeps_machine_key(tree: ast.AST) -> bool:
    """``"machine"`` as a dict key, a subscript or a ``machine=`` keyword somewhere in the script."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict) and any(
            isinstance(k, ast.Constant) and k.value == "machine" for k in node.keys
        ):
            return True
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
            if node.slice.value == "machine":
                return True
        if isinstance(node, ast.keyword) and node.arg == "machine":
            return True
    return False


WRITERS = [p for p in BENCHMARKS if writes_json(ast.parse(p.read_text(), str(p)))]


def test_the_detection_finds_the_benchmarks_that_write_results():
    names = {p.name for p in WRITERS}
    # one per way of writing: atomic_write_json, json.dumps + atomic_write_text, json.dumps + Path.write_text
    assert {"render_speed.py", "env_speed.py", "collect_demos.py"} <= names
    assert len(names) >= 20, sorted(names)


@pytest.mark.parametrize("path", WRITERS, ids=lambda p: p.name)
def test_results_record_the_machine_info_under_machine(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    assert "machine_info" in _called(tree), (
        f"{path.name} writes a JSON results file without viola_rl.hardware.machine_info(device, precision): "
        "record it under the key 'machine'"
    )
    assert _keeps_machine_key(tree), f"{path.name} calls machine_info but keeps no 'machine' key"
    if any(".md" in s for s in _strings(tree)):
        assert "machine_line" in _called(tree), (
            f"{path.name} writes Markdown: name the machine there with viola_rl.hardware.machine_line(info)"
        )
