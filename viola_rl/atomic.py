"""Atomic file writes: a temporary file in the target's folder, then ``os.replace``.

Every writer in the project goes through :func:`atomic_path` (or the two text/JSON helpers built on it), so an
interrupted write (an exception, Ctrl-C, a SIGKILL) leaves the old file or the new one, never a partial file.
``os.replace`` is atomic when source and target are on the same file system, hence the temporary file beside
the target rather than in ``/tmp``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "atomic_torch_save", "atomic_write_image", "atomic_write_json", "atomic_write_text"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; ``os.replace`` it onto ``path`` when the block ends.

    The temporary file is ``.{stem}.tmp{pid}{suffix}`` in ``path``'s folder (created if missing): hidden, unique
    per process, and with the real suffix, so writers that pick the format from the name (``cv2.imwrite``,
    ``cv2.VideoWriter``, ``np.savez``, which would otherwise append ``.npz``) still work. When the block raises,
    the temporary file is removed (if it was created) and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def atomic_write_json(path: str | os.PathLike, obj: Any, **json_kwargs: Any) -> Path:
    """Write ``json.dumps(obj, **json_kwargs)`` (``indent=2`` unless given) to ``path`` atomically; returns it.

    No trailing newline is added (pass the text to :func:`atomic_write_text` for other layouts).
    """
    json_kwargs.setdefault("indent", 2)
    return atomic_write_text(path, json.dumps(obj, **json_kwargs))


def atomic_write_image(path: str | os.PathLike, image: Any) -> Path:
    """``cv2.imwrite`` a BGR (or grey) uint8 array to ``path`` atomically, the format from ``path``'s suffix.

    ``cv2.imwrite`` reports some failures by returning False and others (an unknown suffix) as a terse
    ``cv2.error``; both become one ``RuntimeError`` that names the file, and ``path`` is left as it was.
    Returns ``path``.
    """
    import cv2  # here, so that importing viola_rl.atomic does not load OpenCV

    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            ok = cv2.imwrite(str(tmp), image)
        except cv2.error as e:
            ok, why = False, str(e).strip().splitlines()[-1]
        else:
            why = "imwrite returned False"
        if not ok:
            raise RuntimeError(
                f"OpenCV could not write the image {path} (array shape {getattr(image, 'shape', None)}: {why}); "
                "the suffix must name a format OpenCV writes (.png, .jpg, ...) and the array must be uint8 "
                "HxW or HxWx3"
            )
    return path


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (no half-written checkpoints); returns ``path``."""
    import torch  # here, so that the text and JSON writers do not import torch

    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path
