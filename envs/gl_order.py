"""Load Triton's native library before the first software-GL context, so a later ``import torch._dynamo`` works.

Triton (installed with torch on Linux) bundles its own LLVM, and Mesa's llvmpipe (the software OpenGL behind EGL
and OSMesa here) links another. When Triton's library loads after a GL context exists, as happens when a
script renders a task first and then imports tensordict or TorchRL (which import ``torch._dynamo`` and so
Triton), the process dies with a segmentation fault inside that import. Loaded the other way round, both work.
:func:`load_triton_before_gl` does that once, before the first task env is built, when Triton is installed;
this package still does not import torch.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys

__all__ = ["load_triton_before_gl"]

_done = False


def load_triton_before_gl() -> None:
    """Import ``triton`` now if it is installed, not yet imported, and rendering is software GL (egl/osmesa)."""
    global _done
    if _done:
        return
    _done = True
    if os.environ.get("MUJOCO_GL", "egl") not in ("egl", "osmesa") or "triton" in sys.modules:
        return
    if importlib.util.find_spec("triton") is None:
        return
    try:
        importlib.import_module("triton")
    except Exception:  # noqa: BLE001  (a broken Triton install must not stop the tasks; torch copes without it)
        pass
