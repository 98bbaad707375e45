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
``figures/lattice_map``, ``figures/test_movements``, ``figures/error_surface``  images
=================================================  ==========

plus the configuration as hparams and as text.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any

import torch
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

from . import plots
from .training import Evaluation, Trainer

__all__ = ["TensorBoardLogger", "member_folder", "figure_data"]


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


class TensorBoardLogger:
    """A :meth:`Trainer.run` callback that writes the tags of docs/science.md §5.

    Args:
        logdir: the run folder.
        trainer: the trainer whose evaluations are logged.
        figure_members: members whose figures are drawn (default: the first seed
            of every setting).
        png_dir: if given, figures are also saved there as PNG.
        purge_step: when continuing a run, the first step to (re)write: TensorBoard
            drops events from this step on that an interrupted process left behind.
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
        if E == 1:
            self.writers = [SummaryWriter(logdir, purge_step=purge_step)]
            self.root = self.writers[0]
        else:
            self.writers = [
                SummaryWriter(os.path.join(logdir, member_folder(lab)), purge_step=purge_step) for lab in self.labels
            ]
            self.root = SummaryWriter(logdir, purge_step=purge_step)
        self.figure_members = figure_members if figure_members is not None else list(range(0, E, cfg.seeds))
        self.png_dir = png_dir
        self.figure_at = set(cfg.figures_at) | {cfg.trials}
        config_json = json.dumps(cfg.to_dict(), indent=2)
        if purge_step is None:
            for k, wr in enumerate(self.writers):
                wr.add_text("config", f"member: {self.labels[k]}\n\n```\n{config_json}\n```", 0)

    def __call__(self, trainer: Trainer, ev: Evaluation) -> None:
        t = ev.trial
        se_mean = ev.site_errors.mean(-1)
        se_max = ev.site_errors.amax(-1)
        for k, wr in enumerate(self.writers):
            wr.add_scalar("eval/velocity_error", float(ev.velocity_error[k]), t)
            wr.add_scalar("eval/site_error_mean", float(se_mean[k]), t)
            wr.add_scalar("eval/site_error_max", float(se_max[k]), t)
            wr.add_histogram("eval/site_error", ev.site_errors[k].cpu(), t)
            if ev.train_velocity_error is not None:
                wr.add_scalar("train/velocity_error", float(ev.train_velocity_error[k]), t)
            wr.add_scalar("train/skipped", int(ev.skipped[k]), t)
            for name, values in ev.schedule.items():
                wr.add_scalar(f"schedule/{name}", float(values[k]), t)
            if ev.quantization_error is not None:
                wr.add_scalar("map/quantization_error", float(ev.quantization_error[k]), t)
                wr.add_scalar("map/topographic_error", float(ev.topographic_error[k]), t)
        if t in self.figure_at:
            self.figures(trainer, t, ev.site_errors)

    def figures(self, trainer: Trainer, t: int, site_errors: torch.Tensor | None = None) -> None:
        """Lattice map, test movements and error surface of the figure members at trial t
        (the lattice map and error surface only for 1- and 2-dimensional lattices)."""
        cfg = trainer.config
        for k in self.figure_members:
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
            for name, fig in figs.items():
                self.writers[k].add_image(f"figures/{name}", plots.figure_to_array(fig), t, dataformats="HWC")
                if self.png_dir:
                    suffix = "" if cfg.ensemble == 1 else f"_{member_folder(label)}"
                    plots.save_figure(fig, os.path.join(self.png_dir, f"{name}_{t:05d}{suffix}.png"))

    def curves_figure(self, trainer: Trainer):
        """Fig. 13.10: ⟨‖v − u‖⟩ against trials, one line per member (the whole run's history)."""
        steps = [h["trial"] for h in trainer.history]
        curves = {lab: (steps, [h["velocity_error"][k] for h in trainer.history]) for k, lab in enumerate(self.labels)}
        return plots.velocity_error_curves(curves, title="Velocity error ⟨‖v − u‖⟩ (Fig. 13.10)")

    def close(self, trainer: Trainer) -> None:
        """hparams with the final metrics, the Fig. 13.10 curves, then flush and close."""
        cfg = trainer.config
        if trainer.history and trainer.trial == cfg.trials:  # once, for the finished run
            last = trainer.history[-1]
            flat = hparams_dict(cfg)
            for k, wr in enumerate(self.writers):
                h = dict(flat, member=self.labels[k], member_sigma_out_i=cfg.settings()[k // cfg.seeds])
                metrics = {
                    "eval/velocity_error": last["velocity_error"][k],
                    "eval/site_error_mean": last["site_error_mean"][k],
                    "eval/site_error_max": last["site_error_max"][k],
                }
                if last.get("quantization_error") is not None:
                    metrics["map/quantization_error"] = last["quantization_error"][k]
                    metrics["map/topographic_error"] = last["topographic_error"][k]
                for summary in hparams(h, metrics):
                    wr.file_writer.add_summary(summary)
        if cfg.ensemble > 1 and trainer.history:
            fig = self.curves_figure(trainer)
            self.root.add_image(
                "figures/velocity_error_curves", plots.figure_to_array(fig), trainer.trial, dataformats="HWC"
            )
            if self.png_dir:
                plots.save_figure(fig, os.path.join(self.png_dir, "velocity_error_curves.png"))
        for wr in {id(w): w for w in [*self.writers, self.root]}.values():
            wr.flush()
            wr.close()


def hparams_dict(config: Any) -> dict[str, Any]:
    return {k: (json.dumps(v) if isinstance(v, (list, tuple)) else v) for k, v in config.to_dict().items()}
