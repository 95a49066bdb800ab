"""Atomic file writes: a temporary file in the target's folder, then ``os.replace``.

Every writer in the project goes through :func:`atomic_path` (or the two text/JSON helpers built on it), so an
interrupted write (an exception, Ctrl-C, a SIGKILL) leaves the old file or the new one, never a partial file.
``os.replace`` is atomic when source and target are on the same file system, hence the temporary file beside
the target rather than in ``/tmp``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "OutputError",
    "OutputLock",
    "OutputLockedError",
    "as_output_error",
    "atomic_path",
    "atomic_torch_save",
    "atomic_write_image",
    "atomic_write_json",
    "atomic_write_text",
    "remove_stale_temporaries",
]

#: errors of the output's file system (not of the program): reported as one line naming the file
OUTPUT_ERRNOS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EFBIG: "the file is larger than this process may write (ulimit -f)",
    errno.EROFS: "the folder is on a read-only file system",
    errno.EACCES: "no permission to write there",
    errno.EPERM: "no permission to write there",
}


class OutputError(OSError):
    """Writing an output failed because of its file system (full, read-only, no permission); the message is one
    line that names the file, says what happened and that nothing was left under the final name."""


class OutputLockedError(RuntimeError):
    """Another live process holds the advisory lock of an output (see :class:`OutputLock`)."""


def _errno_of(exc: BaseException) -> int | None:
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:  # torch.save's RuntimeError has the OSError as its context
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno is not None:
            return e.errno
        # h5py reports HDF5's failed writes as OSError without errno: "... errno = 28, error message = ..."
        m = re.search(r"errno = (\d+)", str(e))
        if m:
            return int(m.group(1))
        e = e.__cause__ or e.__context__
    return None


def as_output_error(exc: BaseException, path: str | os.PathLike) -> OutputError | None:
    """``exc`` as an :class:`OutputError` about ``path`` when it is a file-system failure of the output (disk
    full, read-only, no permission, file-size limit), else None (a bug or bad data: let it propagate)."""
    if isinstance(exc, OutputError):
        return exc
    code = _errno_of(exc)
    if code not in OUTPUT_ERRNOS:
        return None
    return OutputError(
        code,
        f"could not write {path}: {OUTPUT_ERRNOS[code]} ({os.strerror(code)}); nothing was left under that "
        "name: free space or fix the folder's permissions, or write to another folder, then run again",
    )


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files :func:`atomic_path` left beside ``path`` when a process was killed mid-write
    (``.{stem}.tmp<pid>{suffix}`` of processes that no longer run); returns what was removed."""
    path = Path(path)
    removed = []
    pattern = re.compile(rf"\.{re.escape(path.stem)}\.tmp(\d+){re.escape(path.suffix)}")
    for p in path.parent.glob(f".{path.stem}.tmp*"):
        m = pattern.fullmatch(p.name)
        if m is None or _alive(int(m.group(1))):
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process is not writing it now (a new write would reuse the name)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; ``os.replace`` it onto ``path`` when the block ends.

    A failure of the file system (disk full, read-only folder, ...) becomes an :class:`OutputError` with a
    one-line message naming ``path``.

    The temporary file is ``.{stem}.tmp{pid}{suffix}`` in ``path``'s folder (created if missing): hidden, unique
    per process, and with the real suffix, so writers that pick the format from the name (``cv2.imwrite``,
    ``cv2.VideoWriter``, ``np.savez``, which would otherwise append ``.npz``) still work. When the block raises,
    the temporary file is removed (if it was created) and ``path`` is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise (as_output_error(e, path) or e) from e
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):  # not created, or a read-only folder that cannot hold it anyway
            tmp.unlink()
        err = as_output_error(e, path)
        if err is not None and err is not e:
            raise err from e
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
    # through a Python file: torch's own C++ stream reports a full disk without errno, Python's write with it
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)
    return path


# ---------------------------------------------------------------------------- advisory locks
_HELD: dict[str, tuple[int, int]] = {}  # lock file -> (fd, holders in this process)


class OutputLock:
    """An exclusive advisory lock (``fcntl.flock``) on ``<output>.lock``, beside an output that one process at a
    time may write (a results file two evaluations would append to, a dataset two collectors would assemble).

    Acquiring it when another live process holds it raises :class:`OutputLockedError` naming that process
    (its pid and command, which the holder writes into the lock file) and what to do; the lock goes with its
    process, so a killed holder never blocks a resume (its lock file stays until the next holder releases).
    Released, the lock file is removed. Re-entrant within a process. Use as a context manager,
    or :meth:`acquire` and keep the object (or call :meth:`release`).
    """

    def __init__(self, output: str | os.PathLike, what: str = "another process") -> None:
        self.output = Path(output)
        self.path = Path(f"{self.output}.lock")
        self.what = what
        self.held = False

    def acquire(self) -> OutputLock:
        if self.held:
            return self
        key = str(self.path.resolve())
        if key in _HELD:
            fd, n = _HELD[key]
            _HELD[key] = (fd, n + 1)
            self.held = True
            return self
        while True:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise (as_output_error(e, self.path) or e) from e
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown process"
                os.close(fd)
                raise OutputLockedError(
                    f"{self.output} is being written by {self.what} ({holder}; lock {self.path}); wait for it "
                    "to finish, or write to another path"
                ) from None
            try:  # the holder we waited on may have removed the file: a lock on an unlinked file is no lock
                if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        note = f"pid {os.getpid()}: {' '.join(sys.argv)[:300]}, since {time.strftime('%Y-%m-%d %H:%M:%S')}"
        os.ftruncate(fd, 0)
        os.pwrite(fd, note.encode(), 0)
        _HELD[key] = (fd, 1)
        self.held = True
        return self

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        key = str(self.path.resolve())
        fd, n = _HELD[key]
        if n > 1:
            _HELD[key] = (fd, n - 1)
            return
        del _HELD[key]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)  # before unlocking: a process that opened it re-checks the inode (acquire)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.release()
