"""Checkpoints and atomic files: what a run leaves on disk is always whole.

:func:`write_atomic` is the one way this package writes a file: into a hidden
temporary file in the same folder, flushed to disk, then renamed over the
target in one step, so a reader (or a crash) sees the old file or the new one,
never a part. :func:`save_checkpoint` and :func:`load_checkpoint` store and
restore a :class:`~torch_ballistic.training.Trainer` exactly.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["write_atomic", "write_json_atomic", "save_checkpoint", "load_checkpoint", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = "torch_ballistic.Trainer/3"
"""The ``format`` field of checkpoints written now (/2 added the run id, /3 the plant fields and g)."""

_READABLE_FORMATS = (
    "torch_ballistic.Trainer/1",
    "torch_ballistic.Trainer/2",
    CHECKPOINT_FORMAT,
)  # older: refused by name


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


def save_checkpoint(path: str | os.PathLike, trainer) -> None:
    """Write the trainer's state (:meth:`Trainer.state_dict`) atomically."""
    state = trainer.state_dict()
    write_atomic(path, lambda f: torch.save(state, f))


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The state stored in a checkpoint file, checked to be one of this package's
    (weights only: no code runs on loading). Raises ValueError saying what is wrong."""
    path = os.fspath(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"could not read the checkpoint {path!r}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") not in _READABLE_FORMATS:
        raise ValueError(f"{path!r} is not a torch_ballistic checkpoint")
    from .training import Trainer

    missing = sorted(set(Trainer.STATE_KEYS) - set(state))
    if missing:
        raise ValueError(f"{path!r} is not a whole torch_ballistic checkpoint: it lacks {', '.join(missing)}")
    return state


def load_checkpoint(path: str | os.PathLike, arm=None, table=None):
    """A trainer continued from a checkpoint written by :func:`save_checkpoint`.

    The arm and table are rebuilt from the checkpoint unless given (given ones must
    match the checkpoint's). Raises ValueError for a file that is not a whole
    checkpoint of this package, or one that does not fit the arm or table given.
    """
    from .arm import Arm, Table
    from .config import TrainConfig
    from .training import Trainer

    path = os.fspath(path)
    state = read_checkpoint(path)
    try:
        config = TrainConfig.from_dict(state["config"]).validate()
        dtype = getattr(torch, config.dtype)
        if arm is None:
            spec = state["arm"]
            arm = Arm(
                spec["urdf"],
                spec["end_link"],
                root_link=spec["root_link"],
                lock=spec.get("lock"),
                home=spec.get("home"),
                gravity=spec["gravity"],
                dtype=dtype,
                device=config.device,
                analytic_ik=spec["analytic_ik"],
            )
        if table is None:
            spec = state["table"]
            table = Table(x=tuple(spec["x"]), y=tuple(spec["y"]), z=spec["z"])
        trainer = Trainer(config, arm=arm, table=table)
        trainer.load_state_dict(state)
    except (KeyError, TypeError, IndexError, AttributeError, RuntimeError) as exc:
        raise ValueError(f"{path!r} is not a valid torch_ballistic checkpoint ({type(exc).__name__}: {exc})") from exc
    return trainer
