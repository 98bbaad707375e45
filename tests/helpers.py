"""Shared checks of the command line and of runs: TensorBoard events, refused options, resume, states
equal bit for bit."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train
from torch_ballistic.checkpoints import load_checkpoint, save_checkpoint
from torch_ballistic.training import Trainer


def events(folder: Path) -> EventAccumulator:
    """All events of a run folder (no sampling)."""
    acc = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0, "histograms": 0, "tensors": 0})
    acc.Reload()
    return acc


def assert_refused(argv: list[str], message: str, capsys, logdir: Path) -> None:
    """train.py refuses ``argv`` with exit status 2 and a line containing (or matching) ``message``,
    and writes nothing into ``logdir``."""
    with pytest.raises(SystemExit) as exc:
        train.main([*argv, "--logdir", str(logdir)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message.replace("\\", "") in err or re.search(message, err), err
    assert not any(logdir.iterdir())  # nothing written


def run_and_resume(cfg, until: int, path: Path) -> tuple[Trainer, Trainer]:
    """(the uninterrupted run, the run checkpointed at ``until`` and continued from the file)."""
    full = Trainer(cfg).run()
    save_checkpoint(path, Trainer(cfg).run(until=until))
    return full, load_checkpoint(path).run()


def assert_same(a, b, where="state"):
    """Equal bit for bit, NaN equal to NaN: tensors (NaN in the same places), lists, dicts (keys in
    the same order) and numbers."""
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b) or (
            torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num())
        ), where
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert a == b, (where, a, b)
