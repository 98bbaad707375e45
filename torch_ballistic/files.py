"""Atomic files: what a run leaves on disk is always whole.

:func:`write_atomic` is the one way this package writes a file: into a hidden
temporary file in the same folder, flushed to disk, then renamed over the
target in one step, so a reader (or a crash) sees the old file or the new one,
never a part. This module imports nothing from the package.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Callable
from typing import Any

__all__ = ["write_atomic", "write_json_atomic"]


def write_atomic(path: str | os.PathLike, write: Callable[[Any], None], binary: bool = True) -> None:
    """Write the file ``path`` atomically with ``write(f)``.

    The data goes to a hidden temporary file in the same folder (created with the
    usual permissions, the umask applied), is flushed to disk, and then replaces
    ``path`` in one rename. On any failure (a full disk, an exception in ``write``,
    Ctrl-C) the temporary file is removed, the error is raised, and an existing
    ``path`` is left untouched. Missing parent folders are created.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as f:
            fd = -1  # the file object owns it now
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_folder(folder)
    except BaseException:
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _fsync_folder(folder: str) -> None:
    """Flush the folder's entry of the renamed file to disk (where the platform allows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    """JSON (indented) to ``path`` with :func:`write_atomic`."""
    write_atomic(path, lambda f: json.dump(data, f, indent=2), binary=False)
