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

from . import plots
from .plants import noiseless
from .training import Evaluation, Trainer

__all__ = ["TensorBoardLogger", "member_folder", "figure_data", "sweep_figure", "free_flight_paths"]


def member_folder(label: str) -> str:
    """A folder name for a member label ('sigma_out_i=0.5 seed 0' → 'sigma_out_i=0.5-seed0')."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", label.replace("seed ", "seed")).strip("-")


@torch.no_grad()
def figure_data(trainer: Trainer, member: int, errors: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """What the chapter's figures show for one member: tip positions q(w_r),
    the velocities produced for desired +x and +y, and the site errors (R,)
    (computed unless given)."""
    from .metrics import site_errors

    lat, arm = trainer.lattice, trainer.arm
    w, A = lat.w[member], lat.A[member]  # (R, n), (R, n, 3)
    tips = arm.forward_kinematics(w)
    ex = torch.zeros(3, dtype=w.dtype, device=w.device)
    ex[0] = 1.0
    ey = ex.roll(1)
    v_x = arm.pulse_response(w, A @ ex)
    v_y = arm.pulse_response(w, A @ ey)
    if errors is None:
        errors = site_errors(lat, arm)[member]
    return {"tips": tips.cpu(), "v_x": v_x.cpu(), "v_y": v_y.cpu(), "errors": errors.cpu()}


MAX_FIGURE_SETTINGS = 4  # sweeps of more settings draw the member figures of the first setting only
FLIGHT_TIME = 0.3  # [s] of free flight in figures/free_flight
FLIGHT_SPEED = 0.5  # [m/s] desired tip speed of its pulses
FLIGHT_SITES = (4, 6)  # the grid of sites whose paths it draws (every n-th along each lattice axis)


def member_lattice(trainer: Trainer, member: int):
    """A single-lattice copy of one member (w, A, g)."""
    from .lattice import ExtendedKohonenMap

    lat = trainer.lattice
    one = ExtendedKohonenMap(lat.shape, lat.in_features, lat.out_features, velocity_features=lat.velocity_features,
                             dtype=lat.dtype, device=lat.device)  # fmt: skip
    for name in ("w", "A", "g"):
        getattr(one, name).copy_(getattr(lat, name)[member])
    return one


@torch.no_grad()
def free_flight_paths(trainer: Trainer, member: int) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """figures/free_flight's data: for desired +y and +z velocities of FLIGHT_SPEED at a
    grid of sites, tip paths (S, T, 3) with the learned compensation and without."""
    from .plants import free_flight

    lat = member_lattice(trainer, member)
    d = len(lat.shape)
    wanted = (*(1,) * max(0, d - 2), *FLIGHT_SITES)[-d:]  # sites per axis
    keep = torch.ones(lat.n_sites, dtype=torch.bool, device=lat.grid.device)
    for axis, (n, k) in enumerate(zip(lat.shape, wanted, strict=True)):
        step = max(1, -(-n // k))
        keep &= lat.grid[:, axis] % step == step // 2
    theta = lat.w[keep.nonzero().reshape(-1).to(lat.w.device)]
    S = theta.shape[0]
    # one batch: (+y, compensated), (+y, none), (+z, compensated), (+z, none)
    u = torch.zeros(4, S, 3, dtype=theta.dtype, device=theta.device)
    u[:2, :, 1] = FLIGHT_SPEED
    u[2:, :, 2] = FLIGHT_SPEED
    compensate = torch.tensor([True, False, True, False], device=theta.device).repeat_interleave(S)
    tips = free_flight(lat, trainer.arm, theta.repeat(4, 1), u.reshape(-1, 3), flight_time=FLIGHT_TIME,
                       pulse_duration=trainer.config.pulse_duration, compensate=compensate)  # fmt: skip
    paths = tips.transpose(0, 1).reshape(4, S, -1, 3).cpu()  # (4, S, T, 3)
    return {"+y": (paths[0], paths[1]), "+z": (paths[2], paths[3])}


def gravity_figures(
    trainer: Trainer, member: int, tips: torch.Tensor, what: str, flight: bool = True
) -> dict[str, Any]:
    """figures/gravity_error_surface and (with ``flight``; the logger draws it at the end of
    the run) figures/free_flight of one member."""
    cfg, lat = trainer.config, trainer.lattice
    figs: dict[str, Any] = {}
    if len(cfg.shape) <= 2:
        w = lat.w[member]
        errors = (lat.g[member] - trainer.arm.gravity_torque(w)).norm(dim=-1).cpu()
        figs["gravity_error_surface"] = plots.error_surface(
            tips, errors, cfg.shape, trainer.table, title=f"Gravity error {what}",
            label=r"$\|g_r - g(w_r)\|$ [N·m]",
        )  # fmt: skip
    if not flight:
        return figs
    figs["free_flight"] = plots.free_flight(
        free_flight_paths(trainer, member), trainer.table,
        title=f"Free flight ({FLIGHT_TIME:g} s) {what}",
    )  # fmt: skip
    return figs


def sweep_figure(trainer: Trainer):
    """The phase diagram of a sweep: the final error against the swept values (figures/sweep)."""
    cfg, last = trainer.config, trainer.history[-1]
    errors = torch.tensor(last[trainer.error_key], dtype=torch.float64).reshape(len(cfg.settings()), cfg.seeds)
    kw = {"quantity": r"final $\langle\|f - f_d\|\rangle / F_{max}$"} if trainer.contact else {}
    title = f"{cfg.preset}: {cfg.trials} trials, {cfg.seeds} seed(s) per setting"
    return plots.sweep_figure(cfg.sweeps(), errors, title=title, **kw)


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
        se_mean = ev.site_errors.mean(-1)
        se_max = ev.site_errors.amax(-1)
        key = trainer.error_key  # velocity_error, or force_error on the contact plant
        main = ev.velocity_error if ev.velocity_error is not None else ev.force_error
        for k, wr in enumerate(self.writers):
            wr.add_scalar(f"eval/{key}", float(main[k]), t)
            wr.add_scalar("eval/site_error_mean", float(se_mean[k]), t)
            wr.add_scalar("eval/site_error_max", float(se_max[k]), t)
            e = ev.site_errors[k]
            if bool(torch.isfinite(e).all()) and float(e.abs().max()) < 1e19:  # TensorBoard bins no larger values
                wr.add_histogram("eval/site_error", ev.site_errors[k].cpu(), t)
            if ev.train_velocity_error is not None:
                wr.add_scalar(f"train/{key}", float(ev.train_velocity_error[k]), t)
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
        if t in self.figure_at:
            self._figures(trainer, t, ev.site_errors)

    def figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Lattice map, test movements and error surface of the figure members at trial t
        (the lattice map and error surface only for 1- and 2-dimensional lattices)."""
        if self.failed is not None:
            return
        with self._writing():
            self._figures(trainer, t, site_errors)
            self._flush()

    def _figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None = None) -> None:
        cfg = trainer.config
        if trainer.contact:
            self._contact_figures(trainer, t, site_errors)
            return
        for k in self._drawable(trainer):
            with self._skipped_on_failure(k, trainer.trial):
                d = figure_data(trainer, k, None if site_errors is None else site_errors[k])
                label = self.labels[k]
                what = f"after {t} trials" + (f" ({label})" if cfg.ensemble > 1 else "")
                figs = {
                    "test_movements": plots.test_movements(
                        d["tips"], d["v_x"], d["v_y"], trainer.table, title=f"Test movements {what}"
                    )
                }
                if len(cfg.shape) <= 2:
                    figs["lattice_map"] = plots.lattice_map(
                        d["tips"], cfg.shape, trainer.table, title=f"Lattice map {what}"
                    )
                    figs["error_surface"] = plots.error_surface(
                        d["tips"], d["errors"], cfg.shape, trainer.table, title=f"Error surface {what}"
                    )
                if cfg.plant != "impulse":
                    flight = t == cfg.trials and cfg.learn_gravity  # with nothing learned, both paths are one
                    with self._skipped_on_failure(k, trainer.trial):  # the chapter's figures do not depend on it
                        figs.update(gravity_figures(trainer, k, d["tips"], what, flight=flight))
                self._write_figures(figs, k, t)

    def _contact_figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None) -> None:
        """The compliant-motion task's figures: lattice map, error surface of ‖B_r − Jᵀ(w_r)‖_F,
        test forces and the forces along the compliant path."""
        from .metrics import COMPLIANT_FORCE, COMPLIANT_PATH, COMPLIANT_POINTS

        cfg, lat, arm = trainer.config, trainer.lattice, trainer.arm
        if site_errors is None:
            site_errors = trainer.evaluate().site_errors
        paths = [h for h in trainer.history if h.get("path_forces") is not None and h["trial"] <= t]
        (x0, y0), (x1, y1) = COMPLIANT_PATH
        positions = torch.linspace(0.0, ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5, COMPLIANT_POINTS)
        force = 0.5 * cfg.force_max
        for k in self._drawable(trainer):
            with self._skipped_on_failure(k, trainer.trial):
                w, B, g = lat.w[k], lat.A[k], lat.g[k]
                tips = arm.forward_kinematics(w)
                fd = torch.zeros(2, 3, dtype=w.dtype, device=w.device)
                fd[0, 0], fd[1, 2] = force, -force
                f = noiseless(trainer.plant.contact, w[:, None, :], g[:, None, :] + torch.einsum("rij,dj->rdi", B, fd))
                label = self.labels[k]
                what = f"after {t} trials" + (f" ({label})" if cfg.ensemble > 1 else "")
                figs = {
                    "test_forces": plots.test_forces(
                        tips.cpu(), f[:, 0].cpu(), f[:, 1].cpu(), force, trainer.table, title=f"Test forces {what}"
                    ),  # fmt: skip
                    "compliant_path": plots.compliant_path(
                        positions,
                        COMPLIANT_FORCE,
                        {f"after {h['trial']} trials": h["path_forces"][k] for h in paths},
                        title=f"Pressing f_d = {COMPLIANT_FORCE} N along a line across the table",
                    ),  # fmt: skip
                }
                if len(cfg.shape) <= 2:
                    figs["lattice_map"] = plots.lattice_map(
                        tips.cpu(), cfg.shape, trainer.table, title=f"Lattice map {what}"
                    )
                    figs["error_surface"] = plots.error_surface(
                        tips.cpu(), site_errors[k].cpu(), cfg.shape, trainer.table, title=f"Error surface {what}",
                        label=r"$\|B_r - J^T(w_r)\|_F$",
                    )  # fmt: skip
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
        steps = [h["trial"] for h in trainer.history]
        key = trainer.error_key
        curves = {}
        for k, lab in enumerate(self.labels):  # the finite points (a member that diverged ends early)
            points = [(t, h[key][k]) for t, h in zip(steps, trainer.history, strict=True) if math.isfinite(h[key][k])]
            if points:
                curves[lab] = ([p[0] for p in points], [p[1] for p in points])
        title = "Force error ⟨‖f − f_d‖⟩ / F_max" if trainer.contact else "Velocity error ⟨‖v − u‖⟩ (Fig. 13.10)"
        return plots.velocity_error_curves(curves, title=title)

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
                metrics = {
                    f"eval/{trainer.error_key}": last[trainer.error_key][k],
                    "eval/site_error_mean": last["site_error_mean"][k],
                    "eval/site_error_max": last["site_error_max"][k],
                }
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
            fig = sweep_figure(trainer)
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
