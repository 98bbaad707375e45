"""TensorBoard logging of a training run (docs/science.md §5).

One run folder per lattice: a single lattice writes into the run folder
itself, an ensemble writes one sub-folder per member so that TensorBoard
overlays them.  Tags:

=================================================  ==========
``eval/velocity_error``                            scalar ⟨‖v − u‖⟩
``eval/site_error_mean``, ``eval/site_error_max``  scalars
``eval/site_error``                                histogram of e_r
``train/velocity_error``                           running mean of ‖v − u‖ over training trials
``train/skipped``                                  trials skipped by the ‖v‖² ≤ 1e-12 rule
``schedule/eps`` … ``schedule/sigma_out``          scalars
``map/quantization_error``, ``map/topographic_error``  scalars, every ``map_every`` trials
``eval/gravity_error``, ``eval/drift``,            scalars on a simulated plant, every
``eval/plant_velocity_error``                      ``plant_every`` trials (docs/science.md §7)
``figures/lattice_map``, ``figures/test_movements``, ``figures/error_surface``  images
``figures/gravity_error_surface``, ``figures/free_flight``  images on a simulated plant (free flight: at the end of
                                                   a run that learns the compensation)
``figures/sweep``, ``figures/velocity_error_curves``  the parent run of a sweep / an ensemble
compliant task (contact plant): ``eval/force_error`` (for ``eval/velocity_error``), ``eval/zero_force_error``,
``eval/gravity_error``, ``train/force_error``, ``figures/test_forces``, ``figures/compliant_path``,
``figures/force_error_curves``
=================================================  ==========

plus the configuration as hparams and as text.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import warnings
from typing import Any

import torch
from tensorboard.compat.proto.event_pb2 import Event, SessionLog
from tensorboard.summary.writer.record_writer import RecordWriter
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

from . import figures, plots
from .training import Evaluation, Trainer

__all__ = ["TensorBoardLogger", "member_folder"]


def member_folder(label: str) -> str:
    """A folder name for a member label ('sigma_out_i=0.5 seed 0' → 'sigma_out_i=0.5-seed0')."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", label.replace("seed ", "seed")).strip("-")


MAX_FIGURE_SETTINGS = 4  # sweeps of more settings draw the member figures of the first setting only


class _EventFile:
    """The event file of one SummaryWriter, written in the caller's thread.

    TensorBoard's own writer appends every event from a thread of its own, which prints a
    traceback there when a write fails (a full disk, a deleted run folder). Here the events
    are held in memory and appended at :meth:`flush`, so that a failure is an OSError raised
    to the caller, naming the file.
    """

    def __init__(self, file, path: str) -> None:
        self.path = path
        self._file = file  # tensorboard's GFile: write(bytes) appends, close()
        self._buffer = io.BytesIO()
        self._records = RecordWriter(self._buffer)
        self.closed = False

    def write(self, event: bytes) -> None:
        if self.closed:
            raise OSError(f"the event file {self.path!r} is closed")
        self._records.write(event)

    def flush(self) -> None:
        if self.closed:
            return
        data = self._buffer.getvalue()
        if data:
            try:
                self._file.write(data)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror or str(exc), exc.filename or self.path) from exc
            self._buffer = io.BytesIO()
            self._records = RecordWriter(self._buffer)

    def close(self) -> None:
        if not self.closed:
            try:
                self.flush()
            finally:
                self.discard()

    def discard(self) -> None:
        """Close without writing what is held."""
        self.closed = True
        self._buffer = io.BytesIO()
        with contextlib.suppress(Exception):
            self._file.close()


def _summary_writer(logdir: str, purge_step: int | None) -> SummaryWriter:
    """A SummaryWriter whose events are written in the caller's thread (:class:`_EventFile`), where
    this version of tensorboard lets its writer be replaced; with ``purge_step`` as SummaryWriter's own."""
    writer = SummaryWriter(logdir)
    events = getattr(writer.file_writer, "event_writer", None)
    queue = getattr(events, "_async_writer", None)
    file = getattr(getattr(queue, "_writer", None), "_writer", None)
    worker = getattr(queue, "_worker", None)
    if file is not None and callable(getattr(file, "write", None)) and callable(getattr(worker, "stop", None)):
        queue.flush()  # the file's first event, written when it was created
        worker.stop()
        events._async_writer = _EventFile(file, getattr(events, "_file_name", logdir))
    if purge_step is not None:  # what SummaryWriter(logdir, purge_step=...) writes first
        writer.file_writer.add_event(Event(step=purge_step, file_version="brain.Event:2"))
        writer.file_writer.add_event(Event(step=purge_step, session_log=SessionLog(status=SessionLog.START)))
    return writer


class TensorBoardLogger:
    """A :meth:`Trainer.run` callback that writes the tags of docs/science.md §5.

    Args:
        logdir: the run folder.
        trainer: the trainer whose evaluations are logged.
        figure_members: members whose figures are drawn (default: the first seed
            of every setting, or of the first setting only in a sweep of more than
            :data:`MAX_FIGURE_SETTINGS` settings: its phase diagram, ``figures/sweep``,
            shows them all).
        png_dir: if given, figures are also saved there as PNG.
        purge_step: when continuing a run, the first step to (re)write: TensorBoard
            drops events from this step on that an interrupted process left behind.

    The events are written in the calling thread, at the end of each call and at
    :meth:`close`. The first write that fails (a full disk, a deleted run folder) raises
    an OSError naming the file; the logger then writes nothing more, and :meth:`close`
    only releases its files.
    """

    def __init__(
        self,
        logdir: str,
        trainer: Trainer,
        *,
        figure_members: list[int] | None = None,
        png_dir: str | None = None,
        purge_step: int | None = None,
    ) -> None:
        cfg = trainer.config
        self.logdir = logdir
        self.labels = cfg.member_labels()
        E = cfg.ensemble
        self.failed: OSError | None = None  # the write that failed; nothing is written after it
        if E == 1:
            self.writers = [_summary_writer(logdir, purge_step)]
            self.root = self.writers[0]
        else:
            folders = [os.path.join(logdir, member_folder(lab)) for lab in self.labels]
            self.writers = [_summary_writer(folder, purge_step) for folder in folders]
            self.root = _summary_writer(logdir, purge_step)
        if figure_members is None:  # the first seed of every setting; of the first setting only in a large sweep
            settings = len(cfg.settings())
            figure_members = list(range(0, E, cfg.seeds)) if settings <= MAX_FIGURE_SETTINGS else [0]
        self.figure_members = figure_members
        self.png_dir = png_dir
        self.figure_at = set(cfg.figures_at) | {cfg.trials}
        config_json = json.dumps(cfg.to_dict(), indent=2)
        with self._writing():
            if purge_step is None:
                for k, wr in enumerate(self.writers):
                    wr.add_text("config", f"member: {self.labels[k]}\n\n```\n{config_json}\n```", 0)
            self._flush()

    def _all_writers(self) -> list[SummaryWriter]:
        return list({id(w): w for w in [*self.writers, self.root]}.values())

    @contextlib.contextmanager
    def _writing(self):
        """An OSError inside is the logger's failure: reported once (raised), the files released."""
        try:
            yield
        except OSError as exc:
            self.failed = exc
            for wr in self._all_writers():
                events = getattr(wr.file_writer, "event_writer", None) if wr.file_writer is not None else None
                own = getattr(events, "_async_writer", None)
                if isinstance(own, _EventFile):
                    own.discard()
                with contextlib.suppress(Exception):
                    wr.close()
            raise

    def _flush(self) -> None:
        for wr in self._all_writers():
            wr.flush()

    def __call__(self, trainer: Trainer, ev: Evaluation) -> None:
        if self.failed is not None:
            return
        with self._writing():
            self._log(trainer, ev)
            self._flush()

    def _log(self, trainer: Trainer, ev: Evaluation) -> None:
        t = ev.trial
        key = trainer.error_key  # velocity_error, force_error on the contact plant, table_velocity_error
        main = getattr(ev, key)
        train_key = "force_error" if trainer.contact else "velocity_error"
        for k, wr in enumerate(self.writers):
            wr.add_scalar(f"eval/{key}", float(main[k]), t)
            if ev.site_errors is not None:  # the lattice's sites
                e = ev.site_errors[k]
                wr.add_scalar("eval/site_error_mean", float(e.mean()), t)
                wr.add_scalar("eval/site_error_max", float(e.amax()), t)
                if bool(torch.isfinite(e).all()) and float(e.abs().max()) < 1e19:  # TensorBoard bins no larger values
                    wr.add_histogram("eval/site_error", e.cpu(), t)
            if ev.table_velocity_error is not None and key != "table_velocity_error":
                wr.add_scalar("eval/table_velocity_error", float(ev.table_velocity_error[k]), t)
            if ev.train_velocity_error is not None:
                wr.add_scalar(f"train/{train_key}", float(ev.train_velocity_error[k]), t)
            wr.add_scalar("train/skipped", int(ev.skipped[k]), t)
            if ev.saturated is not None:
                wr.add_scalar("train/saturated", float(ev.saturated[k]), t)
            for name, values in ev.schedule.items():
                wr.add_scalar(f"schedule/{name}", float(values[k]), t)
            if ev.quantization_error is not None:
                wr.add_scalar("map/quantization_error", float(ev.quantization_error[k]), t)
                wr.add_scalar("map/topographic_error", float(ev.topographic_error[k]), t)
            for name in ("gravity_error", "drift", "plant_velocity_error", "zero_force_error"):
                value = getattr(ev, name)
                if value is not None:
                    wr.add_scalar(f"eval/{name}", float(value[k]), t)
        if t in self.figure_at and trainer.lattice is not None:  # the figures show a lattice
            self._figures(trainer, t, ev.site_errors)

    def figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Lattice map, test movements and error surface of the figure members at trial t
        (the lattice map and error surface only for 1- and 2-dimensional lattices)."""
        if self.failed is not None or trainer.lattice is None:
            return
        with self._writing():
            self._figures(trainer, t, site_errors)
            self._flush()

    def _figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Each figure member's figures (:mod:`torch_ballistic.figures`), from the member alone
        and the evaluation's site errors."""
        cfg = trainer.config
        if trainer.contact and site_errors is None:
            site_errors = trainer.evaluate().site_errors
        for k in self._drawable(trainer):
            with self._skipped_on_failure(k, trainer.trial):
                one = trainer.lattice.member(k)
                errors = None if site_errors is None else site_errors[k]
                what = f"after {t} trials" + (f" ({self.labels[k]})" if cfg.ensemble > 1 else "")
                if trainer.contact:  # the compliant-motion task
                    path_forces = figures.path_forces(trainer.history, k, t)
                    figs = figures.contact_figures(one, trainer.arm, trainer.plant, trainer.table, what, errors,
                                                   cfg.force_max, path_forces)  # fmt: skip
                else:
                    figs = figures.chapter_figures(one, trainer.arm, trainer.table, what, errors)
                    if trainer.plant.simulated:
                        flight = t == cfg.trials and cfg.learn_gravity  # with nothing learned, both paths are one
                        with self._skipped_on_failure(k, trainer.trial):  # the chapter's figures do not depend on it
                            figs.update(figures.gravity_figures(one, trainer.arm, trainer.table, what,
                                                                cfg.pulse_duration, flight=flight))  # fmt: skip
                self._write_figures(figs, k, t)

    @contextlib.contextmanager
    def _skipped_on_failure(self, k: int, t: int):
        """A member's figures that cannot be drawn (e.g. a member on its way to diverging:
        huge values) are skipped with a warning; the run goes on."""
        try:
            yield
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            warnings.warn(f"figures of member {self.labels[k]!r} at trial {t} skipped: {exc}", stacklevel=3)

    def _drawable(self, trainer: Trainer) -> list[int]:
        """The figure members, less those that diverged (nothing finite to draw)."""
        return [k for k in self.figure_members if not bool(trainer.diverged[k])]

    def _write_figures(self, figs: dict[str, Any], k: int, t: int) -> None:
        for name, fig in figs.items():
            self.writers[k].add_image(f"figures/{name}", plots.figure_to_array(fig), t, dataformats="HWC")
            if self.png_dir:
                suffix = "" if len(self.labels) == 1 else f"_{member_folder(self.labels[k])}"
                plots.save_figure(fig, os.path.join(self.png_dir, f"{name}_{t:05d}{suffix}.png"))

    def curves_figure(self, trainer: Trainer):
        """Fig. 13.10: ⟨‖v − u‖⟩ against trials, one line per member (the whole run's history)."""
        return figures.error_curves(trainer.history, self.labels, trainer.error_key, contact=trainer.contact)

    def close(self, trainer: Trainer) -> None:
        """hparams with the final metrics, the Fig. 13.10 curves, then flush and close (after a
        failed write: nothing more is written)."""
        if self.failed is not None:
            return
        with self._writing():
            self._close(trainer)

    def _close(self, trainer: Trainer) -> None:
        cfg = trainer.config
        if trainer.history and trainer.trial == cfg.trials:  # once, for the finished run
            last = trainer.history[-1]
            flat = hparams_dict(cfg)
            for k, wr in enumerate(self.writers):
                h = dict(flat, member=self.labels[k], seed=cfg.member_seeds()[k], **cfg.member_settings()[k])
                metrics = {f"eval/{trainer.error_key}": last[trainer.error_key][k]}
                for name in ("site_error_mean", "site_error_max", "table_velocity_error"):
                    if last.get(name) is not None:
                        metrics[f"eval/{name}"] = last[name][k]
                if last.get("quantization_error") is not None:
                    metrics["map/quantization_error"] = last["quantization_error"][k]
                    metrics["map/topographic_error"] = last["topographic_error"][k]
                for name in ("gravity_error", "drift", "plant_velocity_error", "zero_force_error"):
                    if last.get(name) is not None:
                        metrics[f"eval/{name}"] = last[name][k]
                for summary in hparams(h, metrics):
                    wr.file_writer.add_summary(summary)
        last = trainer.history[-1] if trainer.history else None
        anything = last is not None and any(math.isfinite(x) for x in last[trainer.error_key])
        if cfg.sweeps() and anything and trainer.trial == cfg.trials:
            fig = figures.sweep_figure(cfg, last[trainer.error_key], contact=trainer.contact)
            self.root.add_image("figures/sweep", plots.figure_to_array(fig), trainer.trial, dataformats="HWC")
            if self.png_dir:
                plots.save_figure(fig, os.path.join(self.png_dir, "sweep.png"))
        if cfg.ensemble > 1 and anything:
            fig = self.curves_figure(trainer)
            self.root.add_image(
                f"figures/{trainer.error_key}_curves", plots.figure_to_array(fig), trainer.trial, dataformats="HWC"
            )
            if self.png_dir:
                plots.save_figure(fig, os.path.join(self.png_dir, f"{trainer.error_key}_curves.png"))
        self._flush()
        for wr in self._all_writers():
            wr.close()


def hparams_dict(config: Any) -> dict[str, Any]:
    return {k: (json.dumps(v) if isinstance(v, (list, tuple)) else v) for k, v in config.to_dict().items()}
