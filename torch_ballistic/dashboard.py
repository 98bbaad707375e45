"""TensorBoard logging of a training run (docs/science.md §5).

One run folder per lattice: a single lattice writes into the run folder
itself, an ensemble writes one sub-folder per member so that TensorBoard
overlays them. A sweep's own run is the sub-folder ``sweep`` (the phase
diagram, every member's error curve), with one run per setting under it,
``sweep/<setting>``: the median, min and max over the setting's seeds of its
measures (:data:`ACROSS_SEEDS`). That folder is a view of few runs, which
TensorBoard's dashboards show without ticking, whatever the number of members
(``tensorboard --logdir <run folder>/sweep``).  Tags:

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
``figures/sweep``, ``figures/velocity_error_curves``  the sweep's run (``sweep``) / the parent run of an ensemble
``across_seeds/<measure>/median`` (``/min``, ``/max``)  a sweep's setting runs: the learner's error (and the plant's
                                                   measures, the zero-force error), over the setting's seeds
compliant task (contact plant): ``eval/force_error`` (for ``eval/velocity_error``), ``eval/zero_force_error``,
``eval/gravity_error``, ``train/force_error``, ``figures/test_forces``, ``figures/compliant_path``,
``figures/force_error_curves``
=================================================  ==========

plus the configuration as hparams (the swept fields, the member and its seed first, marked as
the fields that differ between the runs) and as text.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import statistics
import struct
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensorboard.compat.proto.event_pb2 import Event, SessionLog
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import CRC_TABLE, masked_crc32c
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

try:
    from tensorboard.plugins.hparams import plugin_data_pb2
except ImportError:  # pragma: no cover - a tensorboard without the hparams plugin's protos
    plugin_data_pb2 = None

import numpy as np

from . import canvas, compiled, drawer, figures
from .records import Evaluation

__all__ = ["TensorBoardLogger", "member_folder", "across_seeds", "hparams_dict", "ACROSS_SEEDS", "STATISTICS"]


def member_folder(label: str) -> str:
    """A folder name for a member label ('sigma_out_i=0.5 seed 0' → 'sigma_out_i=0.5-seed0')."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", label.replace("seed ", "seed")).strip("-")


MAX_FIGURE_SETTINGS = 4  # sweeps of more settings draw the member figures of the first setting only

ACROSS_SEEDS = ("gravity_error", "drift", "plant_velocity_error", "zero_force_error")
"""The measures that a sweep's setting runs hold, besides the learner's error (``trainer.error_key``),
where the run takes them: tags ``across_seeds/<measure>/<statistic>``."""

STATISTICS = ("median", "min", "max")
"""Over a setting's seeds, of the members that have not diverged (those of the printed sweep table)."""


def across_seeds(values: Sequence[float], seeds: int) -> list[dict[str, float] | None]:
    """The :data:`STATISTICS` of ``values`` (one per member, ``seeds`` consecutive members per
    setting) for every setting, over its finite values; None for a setting that has none."""
    out: list[dict[str, float] | None] = []
    for j in range(0, len(values), seeds):
        finite = [float(v) for v in values[j : j + seeds] if math.isfinite(float(v))]
        out.append(dict(zip(STATISTICS, (statistics.median(finite), min(finite), max(finite)), strict=True))
                   if finite else None)  # fmt: skip
    return out


_CRC_MASK = 0xA282EAD8
_COMPILED_CRC = 256  # bytes from which a record's checksum is the compiled kernel's (when loaded)
_crc_failed: list[bool] = []  # the kernel failed to compile once: not tried again
_CRC_TABLE = np.asarray(CRC_TABLE, dtype=np.int64)  # TensorBoard's own CRC-32C table, for the kernel


def _masked_crc(data: bytes) -> int:
    """TensorBoard's masked CRC-32C of ``data``: the compiled kernel where the kernels are
    loaded already (the learning rule's), else TensorBoard's own (pure Python)."""
    K = compiled.loaded() if len(data) >= _COMPILED_CRC and not _crc_failed else None
    if K is not None:
        try:
            crc = int(K.crc32c(np.frombuffer(data, dtype=np.uint8), _CRC_TABLE))
        except Exception:  # the kernel cannot compile here: TensorBoard's own, from now on
            _crc_failed.append(True)
        else:
            return (((crc >> 15) | (crc << 17)) + _CRC_MASK) & 0xFFFFFFFF
    return masked_crc32c(data)


def _record(event: bytes) -> bytes:
    """One record of a TensorBoard event file (TFRecord framing): the length (8 bytes,
    little-endian), its masked CRC-32C, the event, the event's masked CRC-32C."""
    header = struct.pack("<Q", len(event))
    return b"".join((header, struct.pack("<I", _masked_crc(header)), event, struct.pack("<I", _masked_crc(event))))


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
        self.closed = False

    def write(self, event: bytes) -> None:
        if self.closed:
            raise OSError(f"the event file {self.path!r} is closed")
        self._buffer.write(_record(event))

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
            ``MAX_FIGURE_SETTINGS`` settings: its phase diagram, ``figures/sweep``,
            shows them all).
        png_dir: if given, figures are also saved there as PNG.
        purge_step: when continuing a run, the first step to (re)write: TensorBoard
            drops events from this step on that an interrupted process left behind.
        figure_process: draw the member figures in a second process while the run goes on
            (:mod:`torch_ballistic.drawer`; Linux; what ``train.py`` does), each image written
            as it comes back and the last ones waited for at :meth:`close`; a
            :class:`~torch_ballistic.drawer.Drawer` started already: that one (the logger
            closes it).

    A sweep's logger writes its own images into the sub-folder :attr:`settings_folder` and one run
    per setting under it, with the tags ``across_seeds/<measure>/<statistic>`` (:data:`ACROSS_SEEDS`,
    :data:`STATISTICS`).

    ``trainer.run(logdir=folder)`` builds one with the defaults and closes it at the end of the
    run. Built directly, for its options::

        logger = TensorBoardLogger(folder, trainer, png_dir="figures")
        trainer.run(callback=logger)  # in as many calls as wanted
        logger.close(trainer)

    The events are written in the calling thread, at the end of each call and at
    :meth:`close`. The first write that fails (a full disk, a deleted run folder) raises
    an OSError naming the file; the logger then writes nothing more, and :meth:`close`
    only releases its files.
    """

    settings_folder = "sweep"
    """The sub-folder of a sweep's run folder that holds its own run and its setting runs."""
    settings_tags = "across_seeds"
    """The tag group of the setting runs."""

    def __init__(
        self,
        logdir: str,
        trainer: Any,
        *,
        figure_members: list[int] | None = None,
        png_dir: str | None = None,
        purge_step: int | None = None,
        figure_process: bool | drawer.Drawer = False,
    ) -> None:
        cfg = trainer.config
        given = figure_process if isinstance(figure_process, drawer.Drawer) else None
        self._drawer: drawer.Drawer | None = given  # the drawing process
        fork = given is None and bool(figure_process) and drawer.available()
        self.logdir = logdir
        self.labels = cfg.member_labels()
        E = cfg.ensemble
        self.failed: OSError | None = None  # the write that failed; nothing is written after it
        folders = [logdir] if E == 1 else [os.path.join(logdir, member_folder(lab)) for lab in self.labels]
        self.writers = [_summary_writer(folder, purge_step) for folder in folders]
        self.setting_writers: list[SummaryWriter] = []
        if cfg.sweeps():  # the sweep's own run and its setting runs, in a folder of their own
            sweep = os.path.join(logdir, self.settings_folder)
            self.root = _summary_writer(sweep, purge_step)
            names = [member_folder(cfg.setting_label(s)) for s in cfg.settings()]
            self.setting_writers = [_summary_writer(os.path.join(sweep, name), purge_step) for name in names]
        else:
            self.root = self.writers[0] if E == 1 else _summary_writer(logdir, purge_step)
        if figure_members is None:  # the first seed of every setting; of the first setting only in a large sweep
            settings = len(cfg.settings())
            figure_members = list(range(0, E, cfg.seeds)) if settings <= MAX_FIGURE_SETTINGS else [0]
        self.figure_members = figure_members
        self.png_dir = png_dir
        self.figure_at = set(cfg.figures_at) | {cfg.trials}
        if not self.figure_members:
            self._stop_drawer()
        elif fork:  # forked now: it imports matplotlib while the run sets up
            self._drawer = drawer.Drawer()
        config_json = json.dumps(cfg.to_dict(), indent=2)
        with self._writing():
            if purge_step is None:
                for k, wr in enumerate(self.writers):
                    wr.add_text("config", f"member: {self.labels[k]}\n\n```\n{config_json}\n```", 0)
            self._flush()

    def _all_writers(self) -> list[SummaryWriter]:
        return list({id(w): w for w in [*self.writers, self.root, *self.setting_writers]}.values())

    @contextlib.contextmanager
    def _writing(self):
        """An OSError inside is the logger's failure: reported once (raised), the files released."""
        try:
            yield
        except OSError as exc:
            self.failed = exc
            with contextlib.suppress(Exception):
                self._stop_drawer()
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

    def __call__(self, trainer: Any, ev: Evaluation) -> None:
        if self.failed is not None:
            return
        with self._writing():
            self._collect(wait=False)
            self._log(trainer, ev)
            self._flush()

    def _log(self, trainer: Any, ev: Evaluation) -> None:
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
        self._log_settings(trainer, ev)
        if t in self.figure_at and trainer.lattice is not None:  # the figures show a lattice
            self._figures(trainer, t, ev.site_errors)

    def _log_settings(self, trainer: Any, ev: Evaluation) -> None:
        """A sweep's setting runs: the statistics over each setting's seeds of the learner's error
        and of the :data:`ACROSS_SEEDS` measures taken at this evaluation."""
        if not self.setting_writers:
            return
        for name in dict.fromkeys([trainer.error_key, *ACROSS_SEEDS]):
            values = getattr(ev, name)
            if values is None:
                continue
            stats = across_seeds(values.tolist(), trainer.config.seeds)
            for wr, setting in zip(self.setting_writers, stats, strict=True):
                for stat, x in (setting or {}).items():
                    wr.add_scalar(f"{self.settings_tags}/{name}/{stat}", x, ev.trial)

    def figures(self, trainer: Any, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Lattice map, test movements and error surface of the figure members at trial t
        (the lattice map and error surface only for 1- and 2-dimensional lattices)."""
        if self.failed is not None or trainer.lattice is None:
            return
        with self._writing():
            self._figures(trainer, t, site_errors)
            self._flush()

    def _figures(self, trainer: Any, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Each figure member's figures (:mod:`torch_ballistic.figures`), from the member alone
        and the evaluation's site errors."""
        cfg = trainer.config
        if trainer.contact and site_errors is None:
            site_errors = trainer.evaluate().site_errors
        for k in self._drawable(trainer):
            deferred = figures.deferred() if self._drawer is not None else contextlib.nullcontext()
            with self._skipped_on_failure(k, trainer.trial), deferred:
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

    def _drawable(self, trainer: Any) -> list[int]:
        """The figure members, less those that diverged (nothing finite to draw)."""
        return [k for k in self.figure_members if not bool(trainer.diverged[k])]

    def _write_figures(self, figs: dict[str, Any], k: int, t: int) -> None:
        for name, fig in figs.items():
            png = None
            if self.png_dir:
                suffix = "" if len(self.labels) == 1 else f"_{member_folder(self.labels[k])}"
                png = os.path.join(self.png_dir, f"{name}_{t:05d}{suffix}.png")
            if isinstance(fig, figures.Recipe):  # drawn by the drawing process
                self._drawer.submit((k, t), f"figures/{name}", fig, png)
                continue
            self.writers[k].add_image(f"figures/{name}", canvas.figure_to_array(fig), t, dataformats="HWC")
            if png:
                canvas.save_figure(fig, png)

    def _collect(self, wait: bool) -> None:
        """Write the images the drawing process has drawn (with ``wait``: all it was given); the
        figures it could not draw are skipped with a warning, those it left undrawn drawn here."""
        if self._drawer is None:
            return
        for done in self._drawer.results(wait):
            k, t = done.what
            if done.summary is not None and done.error is None:
                self.writers[k].file_writer.add_summary(Summary.FromString(done.summary), global_step=t)
            elif done.error is not None:
                raise OSError(*done.error)
            else:  # drawn here: what fails, fails (or warns) as it always did
                with self._skipped_on_failure(k, t):
                    self._write_figures({done.tag.removeprefix("figures/"): figures.draw(done.recipe)}, k, t)

    def _stop_drawer(self) -> None:
        if self._drawer is not None:
            self._drawer.close()
            self._drawer = None

    def curves_figure(self, trainer: Any):
        """Fig. 13.10: ⟨‖v − u‖⟩ against trials, one line per member (the whole run's history)."""
        return figures.error_curves(trainer.history, self.labels, trainer.error_key, contact=trainer.contact)

    def close(self, trainer: Any) -> None:
        """hparams with the final metrics, the Fig. 13.10 curves, then flush and close (after a
        failed write: nothing more is written)."""
        if self.failed is not None:
            self._stop_drawer()
            return
        with self._writing():
            try:
                self._collect(wait=True)
            finally:
                self._stop_drawer()
            self._close(trainer)

    def _close(self, trainer: Any) -> None:
        cfg = trainer.config
        if trainer.history and trainer.trial == cfg.trials:  # once, for the finished run
            last = trainer.history[-1]
            differ = [f for f, _ in cfg.sweeps()] + ["member"] * (cfg.ensemble > 1) + ["seed"] * (cfg.seeds > 1)
            for k, wr in enumerate(self.writers):
                h = hparams_dict(cfg, k)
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
                experiment, *session = hparams(h, metrics)
                for summary in (_differing(experiment, differ), *session):
                    wr.file_writer.add_summary(summary)
        last = trainer.history[-1] if trainer.history else None
        anything = last is not None and any(math.isfinite(x) for x in last[trainer.error_key])
        if cfg.sweeps() and anything and trainer.trial == cfg.trials:
            fig = figures.sweep_figure(cfg, last[trainer.error_key], contact=trainer.contact)
            self.root.add_image("figures/sweep", canvas.figure_to_array(fig), trainer.trial, dataformats="HWC")
            if self.png_dir:
                canvas.save_figure(fig, os.path.join(self.png_dir, "sweep.png"))
        if cfg.ensemble > 1 and anything:
            fig = self.curves_figure(trainer)
            self.root.add_image(
                f"figures/{trainer.error_key}_curves", canvas.figure_to_array(fig), trainer.trial, dataformats="HWC"
            )
            if self.png_dir:
                canvas.save_figure(fig, os.path.join(self.png_dir, f"{trainer.error_key}_curves.png"))
        self._flush()
        for wr in self._all_writers():
            wr.close()


def hparams_dict(config: Any, member: int | None = None) -> dict[str, Any]:
    """The configuration as hparams: the swept fields first, then (for ``member`` k) the member's
    label and seed, then every other field; the swept fields with member k's values."""
    flat = {k: (json.dumps(v) if isinstance(v, (list, tuple)) else v) for k, v in config.to_dict().items()}
    first = {f: flat[f] for f, _ in config.sweeps()}
    if member is not None:
        first.update(config.member_settings()[member])
        first.update(member=config.member_labels()[member], seed=config.member_seeds()[member])
    return {**first, **{k: v for k, v in flat.items() if k not in first}}


def _differing(experiment, names: Sequence[str]):
    """The hparams experiment summary with ``names`` marked as the fields that differ between the
    runs: TensorBoard lists those first and shows them without ticking."""
    if plugin_data_pb2 is None or not names:
        return experiment
    value = experiment.value[0]
    data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
    infos = data.experiment.hparam_infos
    if infos and not hasattr(infos[0], "differs"):  # pragma: no cover - an older tensorboard
        return experiment
    for info in infos:
        if info.name in names:
            info.differs = True
    value.metadata.plugin_data.content = data.SerializeToString()
    return experiment
