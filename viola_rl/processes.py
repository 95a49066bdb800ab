"""Checks before starting worker processes.

The library's worker pools (demo collection, parallel evaluation, multi-worker collectors) start their
processes with ``spawn``, as MuJoCo's rendering contexts need. A spawned process imports the script that
started it again. When that script calls the library at module level, without an
``if __name__ == "__main__":`` guard, every worker re-runs the call, multiprocessing refuses it inside the
worker, and the parent sees only a ``BrokenProcessPool`` or a dead worker. :func:`require_main_guard` finds that
case before any process starts and says what to change.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from types import FrameType

__all__ = ["MissingMainGuard", "require_main_guard"]


class MissingMainGuard(RuntimeError):
    """Worker processes were asked for from a script's top level, outside ``if __name__ == "__main__":``."""


def _is_main_test(node: ast.expr) -> bool:
    """``__name__ == "__main__"`` (either side)."""
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1 and isinstance(node.ops[0], ast.Eq)):
        return False
    sides = [node.left, node.comparators[0]]
    names = [s for s in sides if isinstance(s, ast.Name) and s.id == "__name__"]
    consts = [s for s in sides if isinstance(s, ast.Constant) and s.value == "__main__"]
    return len(names) == 1 and len(consts) == 1


def _guarded_lines(source: str) -> list[tuple[int, int]]:
    """Line spans (first, last) of the bodies of top-level ``if __name__ == "__main__":`` blocks."""
    spans = []
    for node in ast.parse(source).body:
        if isinstance(node, ast.If) and _is_main_test(node.test) and node.body:
            spans.append((node.body[0].lineno, max(n.end_lineno or n.lineno for n in node.body)))
    return spans


def _main_module_frame() -> FrameType | None:
    main = sys.modules.get("__main__")
    if main is None:
        return None
    frame = sys._getframe(1)
    found = None
    while frame is not None:
        if frame.f_globals is vars(main) and frame.f_code.co_name == "<module>":
            found = frame
        frame = frame.f_back
    return found


def require_main_guard(what: str) -> None:
    """Raise :class:`MissingMainGuard` if ``what`` (e.g. "collect_demos(workers=2)") is being started from the
    top level of a script file outside its main guard. Interactive sessions, ``python -c``, packages run as
    ``python -m pkg`` (their ``__main__`` is not re-imported by spawned workers) and any script whose source
    cannot be read pass unchecked."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    spec = getattr(main, "__spec__", None)
    if path is None or (spec is not None and spec.name.endswith("__main__")):
        return
    frame = _main_module_frame()
    if frame is None:
        return
    try:
        spans = _guarded_lines(Path(path).read_text())
    except (OSError, SyntaxError, UnicodeDecodeError, ValueError):
        return
    line = frame.f_lineno
    if not any(first <= line <= last for first, last in spans):
        raise MissingMainGuard(
            f"{what} starts worker processes, and {Path(path).name} calls it at line {line} outside "
            f'`if __name__ == "__main__":`; the workers would run the script again. Put the script\'s top-level '
            f"code under that guard."
        )
