"""The member figures drawn by a second process (drawer) are the figures drawn in the run's own;
the run's process imports no matplotlib then; the event records are TensorBoard's."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import events

import torch_ballistic as tb
from torch_ballistic import compiled, dashboard, drawer
from torch_ballistic.dashboard import TensorBoardLogger

pytestmark = pytest.mark.skipif(not drawer.available(), reason="no drawing process here (Linux only)")

CFG = {"trials": 100, "eval_every": 50, "plant_every": 100, "shape": (3, 4), "plant_directions": 2,
       "n_directions": 8, "figures_at": (0,)}  # fmt: skip


def _logged(folder: Path, preset: str, figure_process: bool, kill_after: int | None = None):
    """(images by (tag, step), PNG bytes by name) of a small run logged with or without the process."""
    tr = tb.Trainer(tb.config_for(preset, **CFG))
    log = TensorBoardLogger(str(folder), tr, figure_process=figure_process, png_dir=str(folder / "png"))

    def callback(trainer, ev):
        log(trainer, ev)
        if kill_after is not None and ev.trial == kill_after and log._drawer is not None:
            os.kill(log._drawer._process.pid, signal.SIGKILL)  # the drawing process dies mid-run

    tr.run(callback=callback)
    log.close(tr)
    acc = events(folder)
    images = {(tag, e.step): e.encoded_image_string for tag in acc.Tags()["images"] for e in acc.Images(tag)}
    pngs = {p.name: p.read_bytes() for p in (folder / "png").iterdir()}
    return images, pngs


@pytest.mark.parametrize("preset", ["ballistic", "gravity"])
def test_the_drawing_process_draws_the_same_images(preset, tmp_path, monkeypatch):
    drawn = []
    original = drawer.Drawer.submit
    monkeypatch.setattr(drawer.Drawer, "submit", lambda self, *a: drawn.append(a[1]) or original(self, *a))
    there = _logged(tmp_path / "process", preset, True)
    assert drawn  # the process drew them
    here = _logged(tmp_path / "here", preset, False)
    assert there[0].keys() == here[0].keys() and there[1].keys() == here[1].keys()
    assert {step for _, step in there[0]} == {0, 100}
    assert all(there[0][k] == here[0][k] for k in here[0])  # the same PNG bytes in the event files
    assert all(there[1][k] == here[1][k] for k in here[1])  # and in the PNG files


def test_a_drawing_process_that_dies_leaves_its_figures_to_the_run(tmp_path):
    there = _logged(tmp_path / "process", "ballistic", True, kill_after=50)
    here = _logged(tmp_path / "here", "ballistic", False)
    assert there[0].keys() == here[0].keys() and all(there[0][k] == here[0][k] for k in here[0])


def test_a_png_that_cannot_be_written_fails_the_logger_as_in_the_run(tmp_path):
    blocker = tmp_path / "png"
    blocker.write_text("a file where the PNG folder goes")
    for figure_process in (True, False):
        tr = tb.Trainer(tb.config_for("ballistic", **CFG))
        log = TensorBoardLogger(str(tmp_path / f"run{figure_process}"), tr, figure_process=figure_process,
                                png_dir=str(blocker))  # fmt: skip
        with pytest.raises(OSError):
            tr.run(callback=log)
            log.close(tr)
        assert log.failed is not None and log._drawer is None  # failed once, the process ended
        log.close(tr)  # releases what is left: nothing more written, nothing raised


def test_no_drawing_process_beside_a_ray_driver(monkeypatch):
    """A forked copy of a Ray driver's connections would break its link to the cluster."""
    import types

    monkeypatch.setitem(__import__("sys").modules, "ray", types.SimpleNamespace(is_initialized=lambda: True))
    assert not drawer.available()
    monkeypatch.setitem(__import__("sys").modules, "ray", types.SimpleNamespace(is_initialized=lambda: False))
    assert drawer.available()


def test_the_runs_process_imports_no_matplotlib_beside_a_drawing_process(tmp_path):
    code = f"""
        import sys
        import torch_ballistic as tb
        from torch_ballistic.dashboard import TensorBoardLogger
        tr = tb.Trainer(tb.config_for("ballistic", trials=100, eval_every=50, shape=(3, 4), figures_at=(0,)))
        log = TensorBoardLogger({str(tmp_path)!r}, tr, figure_process=True)
        tr.run(callback=log)
        log.close(tr)
        print(sorted(m for m in sys.modules if m.split(".")[0] in ("matplotlib", "mpl_toolkits")))
    """
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    acc = events(tmp_path)
    assert {(tag, e.step) for tag in acc.Tags()["images"] for e in acc.Images(tag)} == {
        (f"figures/{name}", step) for name in ("test_movements", "lattice_map", "error_surface") for step in (0, 100)
    }  # all drawn, by the other process


@pytest.mark.parametrize("kernels", [True, False])
def test_event_records_are_tensorboards(kernels, monkeypatch):
    """The records the logger writes (its checksums compiled where the kernels are loaded) are the
    bytes of TensorBoard's own record writer, whatever the length."""
    from tensorboard.summary.writer.record_writer import RecordWriter

    if kernels and not compiled.available():
        pytest.skip("no compiled kernels here")
    if kernels:
        compiled.kernels()
        K = compiled.loaded()
        assert K is not None and K.crc32c(np.frombuffer(b"123456789", np.uint8), dashboard._CRC_TABLE) == 0xE3069283
    else:
        monkeypatch.setattr(compiled, "loaded", lambda: None)
    rng = np.random.default_rng(7)
    for n in (0, 1, 8, 255, 256, 257, 4099, 200_003):
        event = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        theirs = io.BytesIO()
        RecordWriter(theirs).write(event)
        assert dashboard._record(event) == theirs.getvalue(), n


def test_a_logger_given_a_drawing_process_uses_it_and_closes_it(tmp_path):
    """train.py forks the process before it sets the run up and hands it to the logger."""
    given = drawer.Drawer()
    tr = tb.Trainer(tb.config_for("ballistic", **CFG))
    log = TensorBoardLogger(str(tmp_path / "run"), tr, figure_process=given)
    assert log._drawer is given
    tr.run(callback=log)
    log.close(tr)
    assert not given._process.is_alive() and log._drawer is None
    assert {e.step for e in events(tmp_path / "run").Images("figures/lattice_map")} == {0, 100}
    unused = drawer.Drawer()
    TensorBoardLogger(str(tmp_path / "none"), tr, figure_process=unused, figure_members=[])
    assert not unused._process.is_alive()  # nothing to draw: closed at once
    given.close()  # closing again does nothing


def test_the_drawing_process_leaves_sigterm_and_sighup_to_the_run():
    """A signal sent to the whole process group (a closed terminal, a batch system) is the run's to handle."""
    import time

    d = drawer.Drawer()
    try:
        time.sleep(0.3)  # its handlers set
        for sig in (signal.SIGTERM, signal.SIGHUP):
            os.kill(d._process.pid, sig)
        time.sleep(0.3)
        assert d._process.is_alive()
    finally:
        d.close()
    assert not d._process.is_alive()


@pytest.mark.parametrize("processes", [1, 2])
def test_one_or_two_drawing_processes_draw_the_same_images(processes, tmp_path, monkeypatch):
    """Two processes (the default on two CPUs: the second forked by the first) share the figures."""
    monkeypatch.setattr(drawer.fastphysics, "cores", lambda: processes)
    pipes, drawn = [], []
    submit, results = drawer.Drawer.submit, drawer.Drawer.results
    monkeypatch.setattr(drawer.Drawer, "submit", lambda self, *a: submit(self, *a) or pipes.append(dict(self._where)))
    monkeypatch.setattr(drawer.Drawer, "results", lambda self, wait: drawn.extend(results(self, wait)) or drawn[-0:])
    there = _logged(tmp_path / "process", "ballistic", True)
    here = _logged(tmp_path / "here", "ballistic", False)
    assert there[0].keys() == here[0].keys() and all(there[0][k] == here[0][k] for k in here[0])
    assert {i for where in pipes for i in where.values()} == set(range(processes))  # each was given some
    assert len(drawn) == 6 and all(d.summary is not None for d in drawn)  # and drew them (none left to the run)


@pytest.mark.parametrize("processes", [1, 2])
def test_a_drawing_process_that_raises_leaves_the_rest_to_the_run(processes, monkeypatch):
    """An exception that the first process does not catch ends it (its pipe closed first), and
    the run gets its figures back undrawn instead of waiting for them."""
    import threading

    monkeypatch.setattr(drawer.figures, "draw", lambda recipe: "a figure")
    monkeypatch.setattr(drawer.canvas, "figure_to_array", lambda fig: np.zeros((4, 4, 3), np.uint8))
    monkeypatch.setattr(drawer.canvas, "save_figure", lambda fig, png: (_ for _ in ()).throw(ValueError("no")))
    d = drawer.Drawer(processes=processes)
    d.submit("what", "figures/x", None, "x.png")  # to the first process
    out: list = []
    waiting = threading.Thread(target=lambda: out.append(d.results(wait=True)), daemon=True)
    waiting.start()
    waiting.join(30)
    try:
        assert not waiting.is_alive(), "the run still waits for the figure"
        assert d.failed and [(r.what, r.summary) for r in out[0]] == [("what", None)]
    finally:
        d.close()
    assert not d._process.is_alive()


def test_the_second_drawing_process_ends_with_the_first():
    import time

    d = drawer.Drawer(processes=2)
    first = d._process.pid
    children = Path(f"/proc/{first}/task/{first}/children")
    if not children.exists():
        d.close()
        pytest.skip("this kernel does not list a process's children")
    for _ in range(100):  # the first forks the second once matplotlib is imported
        second = children.read_text().split()
        if second:
            break
        time.sleep(0.05)
    assert len(second) == 1
    d.close()
    assert not d._process.is_alive() and not Path(f"/proc/{second[0]}").exists()
    with pytest.raises(ValueError, match="processes must be 1 or 2, got 3"):
        drawer.Drawer(processes=3)
