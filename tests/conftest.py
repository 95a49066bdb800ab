"""Shared pytest set-up: headless rendering must be configured before anything imports MuJoCo; the
``load_script`` fixture imports the repository's scripts (``examples/``, ``benchmarks/``) by path."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault(
    "PYOPENGL_PLATFORM", "egl" if os.environ["MUJOCO_GL"] == "egl" else os.environ["MUJOCO_GL"]
)


REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def load_script():
    """``load_script("examples/bc_sorting.py")`` -> the script imported as a module (its ``main`` not run).

    The module is registered in ``sys.modules`` before it runs, because dataclasses look their module up there
    while the class is built."""

    def load(relative_path: str, name: str | None = None):
        path = REPO / relative_path
        name = name or f"script_{path.parent.name}_{path.stem}"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    return load
