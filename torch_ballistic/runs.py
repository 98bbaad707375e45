"""Run folders that one live run owns.

A run folder holds one run: ``run.json`` (its run id), ``config.json``,
``checkpoint.pt`` and the TensorBoard events. While a process writes to it,
the folder is locked: ``.lock`` is created exclusively and holds the owner's
pid, host and start time, and is removed when the run ends. A second run (or
a resume) of the same folder is refused while the owner lives; a lock whose
owner is gone (the process was killed) is reported as stale, with how to take
the folder over.

- :func:`safe_name` accepts a run name only as a single path component.
- :func:`new_run_folder` refuses a folder that holds anything already (a run
  that died before its first checkpoint still left files there).
- :func:`check_resume` lets a checkpoint continue in its own folder only when
  that folder belongs to the checkpoint's run (its ``run.json``), or holds
  nothing but the checkpoint (a copy in an empty folder of its own).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import socket

from .files import write_json_atomic

__all__ = ["RunFolderError", "RunLock", "safe_name", "new_run_folder", "check_resume", "LOCK_NAME", "MARKER_NAME"]

LOCK_NAME = ".lock"
MARKER_NAME = "run.json"


class RunFolderError(ValueError):
    """A run folder cannot be used (taken, foreign, or the name is unsafe)."""


MAX_NAME_BYTES = 200
"""The longest run name [bytes]: folder names may have 255, and a run adds suffixes to them."""


def safe_name(name: str) -> str:
    """``name`` if it is a single, safe path component (no separators, not ``.``/``..``,
    not hidden, no control characters), else RunFolderError saying why."""
    bad = None
    if not isinstance(name, str) or not name:
        bad = "it is empty"
    elif name in (".", ".."):
        bad = "it names a folder above or the log folder itself"
    elif "/" in name or "\\" in name or os.sep in name or (os.altsep and os.altsep in name):
        bad = "it contains a path separator"
    elif name.startswith("."):
        bad = "it starts with a dot (hidden)"
    elif any(ord(c) < 32 or ord(c) == 127 for c in name):
        bad = "it contains control characters"
    elif any(0xD800 <= ord(c) <= 0xDFFF for c in name):
        bad = "it is not valid UTF-8 text"
    elif len(name.encode("utf-8")) > MAX_NAME_BYTES:
        bad = f"it is {len(name.encode('utf-8'))} bytes long, more than the {MAX_NAME_BYTES} a folder name may have"
    if bad:
        raise RunFolderError(f"--name must be a single folder name inside the log folder; {name!r} is not: {bad}")
    return name


def _process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (Linux /proc), or None."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _pid_alive(pid: int, start: int | None = None) -> bool:
    """Whether process ``pid`` runs, and (where known) is the one that started at ``start``
    rather than a later process that got the same pid."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        pass
    now = _process_start(pid) if start is not None else None
    return now is None or now == start


class RunLock:
    """The exclusive lock of a run folder (:meth:`release` is idempotent)."""

    def __init__(self, folder: str) -> None:
        self.folder = folder
        self.path = os.path.join(folder, LOCK_NAME)
        self.held = False
        self.info: dict = {}

    def acquire(self) -> RunLock:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": _dt.datetime.now().isoformat(),
                "pid_start": _process_start(os.getpid())}  # fmt: skip
        # the content goes to a private file first and is then linked to .lock in one step, so
        # that another run never reads a half-written lock
        tmp = f"{self.path}.{os.getpid()}.{id(self)}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(info, f)
        try:
            os.link(tmp, self.path)
        except FileExistsError:
            raise RunFolderError(self._taken_message()) from None
        except OSError:  # a file system without hard links: create it exclusively, then write
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                raise RunFolderError(self._taken_message()) from None
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(info, f)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        self.info = info
        self.held = True
        return self

    def _taken_message(self) -> str:
        try:
            with open(self.path, encoding="utf-8") as f:
                owner = json.load(f)
            pid, host, started = int(owner["pid"]), str(owner["host"]), str(owner["started"])
            pid_start = owner.get("pid_start")
        except (OSError, ValueError, KeyError, TypeError):
            return (
                f"run folder {self.folder!r} is locked ({self.path} exists but is unreadable); if no run uses "
                f"the folder, delete {self.path} and try again"
            )
        here = host == socket.gethostname()
        if here and not _pid_alive(pid, pid_start if isinstance(pid_start, int) else None):
            return (
                f"run folder {self.folder!r} has a stale lock: process {pid} (started {started}) is no longer "
                f"running; if no run uses the folder, delete {self.path} and try again"
            )
        where = "" if here else f" on {host}"
        return f"run folder {self.folder!r} is in use by process {pid}{where} (started {started}); wait for it"

    def release(self) -> None:
        """Remove the lock if it is still this one's (not one another run took since)."""
        if self.held:
            self.held = False
            try:
                with open(self.path, encoding="utf-8") as f:
                    mine = json.load(f) == self.info
            except (OSError, ValueError):
                return
            if mine:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)


def new_run_folder(logdir: str, name: str, run_id: str) -> tuple[str, RunLock]:
    """Create and lock the folder of a new run; returns (folder, held lock).

    Refused (RunFolderError) when the name is unsafe, ``logdir`` is not a folder, or the
    run folder exists and holds anything: a finished run, a run that died before its
    first checkpoint, or one that is running now. OSError for a failed write.
    """
    safe_name(name)
    if os.path.islink(logdir) and not os.path.exists(logdir):
        raise RunFolderError(f"--logdir {logdir!r} is a link to nothing ({os.readlink(logdir)!r} does not exist)")
    if os.path.exists(logdir) and not os.path.isdir(logdir):
        raise RunFolderError(f"--logdir {logdir!r} is a file, not a folder")
    folder = os.path.join(logdir, name)
    if os.path.islink(folder) and not os.path.exists(folder):
        raise RunFolderError(f"run folder {folder!r} is a link to nothing ({os.readlink(folder)!r} does not exist)")
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise RunFolderError(f"run folder {folder!r} is a file")
    os.makedirs(folder, exist_ok=True)
    lock = RunLock(folder).acquire()
    try:
        others = sorted(e for e in os.listdir(folder) if e != LOCK_NAME)
        if others:
            shown = ", ".join(others[:4]) + (", …" if len(others) > 4 else "")
            ckpt = os.path.join(folder, "checkpoint.pt")
            then = (
                f"pick another --name, or continue it with --resume {ckpt}"
                if os.path.exists(ckpt)
                else "it has no checkpoint to continue from (it stopped before its first): pick another --name, "
                "or delete the folder"
            )
            raise RunFolderError(f"run folder {folder!r} already holds a run ({shown}); {then}")
        write_json_atomic(os.path.join(folder, MARKER_NAME), {"run_id": run_id})
    except BaseException:
        lock.release()
        raise
    return folder, lock


def _folder_run_id(folder: str) -> str | None:
    """The run id recorded in a run folder, or None (no readable marker)."""
    try:
        with open(os.path.join(folder, MARKER_NAME), encoding="utf-8") as f:
            run_id = json.load(f)["run_id"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return None if run_id is None else str(run_id)


def check_resume(checkpoint: str, run_id: str) -> tuple[str, RunLock]:
    """Lock the folder of ``checkpoint`` to continue its run there; returns (folder, lock).

    Allowed when the folder's recorded run (``run.json``) is the checkpoint's run, or when
    the folder has no record and holds nothing but the checkpoint (a copy in an empty
    folder of its own, which becomes the run's). Otherwise the folder holds another run,
    or files of no run, which continuing there would overwrite and splice: RunFolderError
    says so and what to do instead.
    """
    folder = os.path.dirname(os.path.abspath(checkpoint))
    lock = RunLock(folder).acquire()
    try:
        owner = _folder_run_id(folder)
        if owner is not None and owner != run_id:
            raise RunFolderError(
                f"--resume {checkpoint!r}: its folder {folder!r} holds another run (run {owner}, the checkpoint is "
                f"of run {run_id}); continuing there would overwrite that run's checkpoint and mix the curves. "
                f"Copy the checkpoint into an empty folder of its own and resume it there"
            )
        if owner is None:
            mine = os.path.basename(checkpoint)
            others = sorted(e for e in os.listdir(folder) if e != mine and not e.startswith("."))
            if others:
                shown = ", ".join(others[:4]) + (", …" if len(others) > 4 else "")
                raise RunFolderError(
                    f"--resume {checkpoint!r}: its folder {folder!r} holds files ({shown}) but no {MARKER_NAME}, "
                    f"so no run of this version owns it; copy the checkpoint into an empty folder of its own and "
                    f"resume it there"
                )
            write_json_atomic(os.path.join(folder, MARKER_NAME), {"run_id": run_id})
    except BaseException:
        lock.release()
        raise
    return folder, lock
