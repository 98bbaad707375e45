"""Run configuration: one typed dataclass for everything that defines a run, and the presets.

:class:`TrainConfig` is what ``train.py`` and :class:`~torch_ballistic.training.Trainer`
take; :data:`PRESETS` names the configurations that reproduce the chapter's figures
(see docs/science.md for what they reproduce and how the results are measured).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from dataclasses import dataclass
from typing import Any

import torch

from .lattice import lattice_shape
from .learners import LEARNERS
from .plants import PLANTS
from .schedules import ExponentialSchedule

__all__ = ["TrainConfig", "PRESETS", "config_for", "DEVICE_TYPES", "SWEEPABLE", "READOUTS"]

SWEEPABLE = ("alpha", "eps_i", "eps_f", "eps_out_i", "eps_out_f", "sigma_i", "sigma_f", "sigma_out_i", "sigma_out_f",
             "readout_k")  # fmt: skip
"""The fields that can differ between the members of one ensemble (a sweep): α of (13.8), the
ends of the four schedules (the lattice takes every learning parameter per member) and the K of
the map's readout (K = 1: the winner's)."""
_SWEEPABLE = ", ".join(SWEEPABLE)

MAX_SEED = 2**63 - 1
"""The largest member seed (torch generators take 64-bit seeds)."""
MAX_ALPHA = 1000.0
"""The largest α of (13.8): A_r starts within α ‖A(w_r)‖_F of A(w_r); beyond this it is noise alone."""

READOUTS = ("winner", "blend", "linear")
"""The map's readouts: the winner's A_s (the chapter's), a blend of the K nearest sites' A_r,
or an affine fit of A_r over them (docs/science.md §11)."""

DEVICE_TYPES = ("cpu", "cuda")
"""Devices a run can use."""


@dataclass
class TrainConfig:
    """Everything that defines a run (docs/science.md §3); the presets fill it in.

    ``sweep`` makes a parameter sweep, run as one ensemble: ``((field, (v1, v2, …)),
    …)`` for fields of :data:`SWEEPABLE` (those that can differ between the members of
    one lattice ensemble); the values of several fields are crossed (the first field
    varies slowest), and every setting runs ``seeds`` seeds. Members that share a seed
    share their initial state and trial stream, whatever their setting (as Fig. 13.10
    needs).
    """

    preset: str = "ballistic"  # the preset this configuration started from
    trials: int = 10_000  # t_max: number of trial movements
    shape: tuple[int, ...] = (15, 24)  # lattice shape (R = 360 sites)
    alpha: float = 0.25  # initial error of A_r (13.8)
    eps_i: float = 0.8  # ε: learning rate of w_r (13.6), initial → final
    eps_f: float = 0.02
    eps_out_i: float = 1.0  # ε′: learning rate of A* (13.5)
    eps_out_f: float = 0.5
    sigma_i: float = 3.0  # σ: neighbourhood range of w_r [lattice spacings]
    sigma_f: float = 0.2
    sigma_out_i: float = 3.0  # σ′: range of h′ for A_r (13.7)
    sigma_out_f: float = 0.2
    seed: int = 0  # seed of the first member; member seeds are seed, seed+1, …
    seeds: int = 1  # seeds per setting, run as one ensemble
    eval_every: int = 100  # trials between evaluations
    n_directions: int = 128  # unit directions u in ⟨‖v − u‖⟩ (Fibonacci sphere)
    map_every: int = 1000  # trials between map-quality measurements (also at figures_at and the end)
    learner: str = "map"  # what learns: a name of torch_ballistic.learners.LEARNERS ("map": the extended Kohonen map)
    readout: str = "winner"  # the map's command: "winner" (τ = A_s u, 13.4), "blend" or "linear" (docs/science.md §11)
    readout_k: int = 0  # K nearest sites of the blend or linear readout (0: the readout's default)
    readout_learning: str = "winner"  # the A* of (13.5): from A_s ("winner", the chapter's) or the readout's A(θ)
    mlp_width: int = 32  # --learner mlp: hidden units per layer
    mlp_depth: int = 1  # hidden layers
    mlp_lr: float = 3e-3  # Adam's learning rate
    mlp_batch: int = 128  # trials of the replay buffer per Adam step
    lwr_k: int = 64  # --learner lwr: nearest stored trials of a query (bench/tune_lwr.py chose these four)
    lwr_bandwidth: float = 0.25  # Gaussian weights' width, relative to the k-th neighbour's distance
    lwr_ridge: float = 0.0  # ridge toward the prior's matrix, relative to the weights' total (0: a √ε floor only)
    lwr_memory: int = 10_000  # stored trials per member at most (the oldest is replaced)
    plant: str = "impulse"  # what executes a trial: "impulse" (v = J M⁻¹ τ), "pulse" (torch), "mujoco";
    # "contact": the tip presses on a handle through a force sensor (compliant motion, docs/science.md §8)
    force_max: float = 10.0  # F_max: desired contact forces have magnitudes uniform in [0, F_max] [N]
    pulse_duration: float = 0.02  # Δt of the finite pulse [s] (the simulated plants)
    hold_time: float = 0.02  # T_h: how long the holding torque is read for the drift [s]
    learn_gravity: bool = False  # learn the holding torques g_r (docs/science.md §7)
    sensor_noise: float = 0.0  # std of Gaussian noise on every velocity reading [m/s]
    plant_every: int = 1000  # measure on the plant at evaluations at multiples of this and at the end (9 360 readings)
    plant_directions: int = 26  # unit directions u in the plant's velocity error
    block: int = 1024  # trials whose physics is computed in one batched call (a multiple of 32 keeps
    # ensemble members bit-identical to single runs, float32 too: vectorized math has no tails inside a member)
    dtype: str = "float64"
    device: str = "cpu"
    figures_at: tuple[int, ...] = (0, 500)  # trials at which figures are drawn (and at the end)
    robot: str = ""  # a robot of torch_ballistic.robots ("ur5", "panda") with its workspace; "": the chapter's arm
    urdf: str = ""  # or the path of your own arm's URDF (its text goes into checkpoints)
    end_link: str = ""  # the URDF's link whose origin is the tip (default "tip")
    home: tuple[float, ...] = ()  # your own arm's home posture [rad]: IK starts there, keeps its tool orientation
    table: tuple[float, ...] = ()  # (x_low, x_high, y_low, y_high, z) [m]: the working area (default: the arm's)
    sweep: tuple[tuple[str, tuple[float, ...]], ...] = ()  # ((field, values), …): one member per setting and seed

    def sweeps(self) -> list[tuple[str, tuple[float, ...]]]:
        """The swept fields and their values, in order."""
        return [(str(f), tuple(float(v) for v in values)) for f, values in self.sweep]

    def settings(self) -> list[dict[str, float]]:
        """One dict {field: value} per setting of the sweep (``[{}]`` for an ordinary run)."""
        sweeps = self.sweeps()
        fields = [f for f, _ in sweeps]
        return [dict(zip(fields, combo, strict=True)) for combo in itertools.product(*(v for _, v in sweeps))]

    @property
    def ensemble(self) -> int:
        return math.prod(len(v) for _, v in self.sweeps()) * self.seeds

    def member_settings(self) -> list[dict[str, float]]:
        """The setting of each member (settings in order, ``seeds`` members each)."""
        return [s for s in self.settings() for _ in range(self.seeds)]

    def member_values(self, field: str) -> list[float]:
        """A field's value for every member: its swept value, or the configuration's."""
        if field not in SWEEPABLE:
            raise ValueError(f"{field!r} is the same for every member; the fields that can differ: {_SWEEPABLE}")
        base = getattr(self, field)
        return [float(s.get(field, base)) for s in self.member_settings()]

    @staticmethod
    def setting_label(setting: dict[str, float]) -> str:
        """'sigma_out_i=0.5 alpha=2' for a setting ('' for an ordinary run); values as short
        as they print exactly."""
        return " ".join(f"{f}={_short(v)}" for f, v in setting.items())

    def member_labels(self) -> list[str]:
        """A label per member: 'seed 0', or 'sigma_out_i=0.5 alpha=2 seed 0' in a sweep."""
        return [
            (f"{self.setting_label(s)} " if s else "") + f"seed {self.seed + k}"
            for s in self.settings()
            for k in range(self.seeds)
        ]

    def member_seeds(self) -> list[int]:
        return [self.seed + k for _ in self.settings() for k in range(self.seeds)]

    def validate(self) -> TrainConfig:
        """Check every field; raises ValueError naming the field and its valid range."""

        def need(ok: bool, name: str, valid: str) -> None:
            if not ok:
                raise ValueError(f"{name} must be {valid}, got {getattr(self, name)!r}")

        def pos_int(name: str) -> None:
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v > 0, name, "an int > 0")

        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("trials", "seeds", "eval_every", "n_directions", "block", "map_every", "plant_every",
                     "plant_directions"):  # fmt: skip
            pos_int(name)
        seed_ok = isinstance(self.seed, int) and not isinstance(self.seed, bool)
        need(seed_ok and 0 <= self.seed <= MAX_SEED - self.seeds, "seed",
             f"an int >= 0 and at most {MAX_SEED} - seeds (the members' seeds seed, seed+1, … are 64-bit)")  # fmt: skip
        try:
            ok = isinstance(self.shape, tuple) and lattice_shape(self.shape) == self.shape
        except ValueError:
            ok = False
        need(ok, "shape", "1 to 3 positive ints, e.g. (15, 24)")
        need(math.prod(self.shape) >= 2, "shape", "a lattice of at least 2 sites (a map needs neighbours)")
        self._validate_sweep(number)
        check_memory(self)  # before anything per setting: a huge sweep is refused at once
        # numbers here; their ranges below, as every member sees them (a swept field's own value is no member's)
        for name in ("alpha", "eps_out_i", "eps_out_f", "sigma_i", "sigma_f", "sigma_out_i", "sigma_out_f"):
            need(number(getattr(self, name)), name, "a finite number >= 0")
        for name in ("eps_i", "eps_f"):
            need(number(getattr(self, name)), name, "a number in [0, 1]")
        need(self.plant in PLANTS, "plant", "one of " + ", ".join(repr(p) for p in PLANTS))
        need(self.learner in LEARNERS, "learner", "one of " + ", ".join(repr(p) for p in LEARNERS))
        self._validate_learners(need, number)
        for name in ("pulse_duration", "hold_time"):
            v = getattr(self, name)
            need(number(v) and v > 0, name, "a finite number > 0 [s]")
        need(number(self.sensor_noise) and self.sensor_noise >= 0, "sensor_noise", "a finite number >= 0 [m/s, or N]")
        need(number(self.force_max) and self.force_max > 0, "force_max", "a finite number > 0 [N]")
        need(isinstance(self.learn_gravity, bool), "learn_gravity", "True or False")
        need(self.dtype in ("float32", "float64"), "dtype", "'float32' or 'float64'")
        from .robots import ROBOTS

        names = ", ".join(map(repr, sorted(ROBOTS)))
        need(self.robot == "" or self.robot in ROBOTS, "robot",
             f"one of {names} (lower case; --robot), or '' for the chapter's arm")  # fmt: skip
        need(isinstance(self.urdf, str), "urdf", "the path of a URDF file (a str)")
        need(isinstance(self.end_link, str), "end_link", "a link name (a str)")
        if self.robot and (self.urdf or self.end_link or self.home):
            given = [f for f in ("urdf", "end_link", "home") if getattr(self, f)]
            raise ValueError(
                f"robot {self.robot!r} (--robot) brings its own URDF, end link and home posture: give either it or "
                f"your own arm's {', '.join(given)} (--{', --'.join(g.replace('_', '-') for g in given)}), not both"
            )
        need(not ((self.end_link or self.home) and not self.urdf), "urdf",
             "the path of your arm's URDF file (--urdf) when end_link or home is given")  # fmt: skip
        need(isinstance(self.home, tuple) and all(number(v) for v in self.home), "home",
             "a tuple of finite joint values [rad]")  # fmt: skip
        need(
            isinstance(self.table, tuple)
            and len(self.table) in (0, 5)
            and all(number(v) for v in self.table)
            and (not self.table or (self.table[0] < self.table[1] and self.table[2] < self.table[3])),
            "table",
            "5 finite numbers (x_low, x_high, y_low, y_high, z) [m] with x_low < x_high and y_low < y_high "
            "(--table X0,X1,Y0,Y1,Z)",
        )
        need(
            isinstance(self.figures_at, tuple) and all(isinstance(t, int) and t >= 0 for t in self.figures_at),
            "figures_at",
            "a tuple of trial counts >= 0",
        )
        try:
            device = torch.device(self.device) if isinstance(self.device, str) else None
        except (RuntimeError, TypeError):
            device = None
        need(device is not None, "device", "a torch device such as 'cpu', 'cuda' or 'cuda:1'")
        need(device.type in DEVICE_TYPES, "device", f"one of the device types {', '.join(DEVICE_TYPES)}")
        need(device.type != "cpu" or device.index in (None, 0), "device", "'cpu' (the CPU has no other index)")
        if device.type == "cuda":
            need(torch.cuda.is_available(), "device", "available (CUDA is not, on this machine)")
            count = torch.cuda.device_count()
            need(device.index is None or device.index < count, "device", f"one of the {count} CUDA devices here")
        # every value a member sees, field by field (a sweep's values, else the field's own), and the
        # schedules of every (initial, final) pair: as many checks as values, not as settings
        swept = dict(self.sweeps())

        def values(name: str) -> list[tuple[float, str]]:
            if name in swept:
                return [(v, f" (sweep setting {self.setting_label({name: v})})") for v in swept[name]]
            return [(getattr(self, name), "")]

        for name in ("eps_i", "eps_f"):
            for v, where in values(name):
                if not 0 <= v <= 1:
                    raise ValueError(f"{name} must be a number in [0, 1], got {v!r}{where}")
        for name in ("alpha", "eps_out_i", "eps_out_f", "sigma_i", "sigma_f", "sigma_out_i", "sigma_out_f"):
            top = MAX_ALPHA if name == "alpha" else math.inf
            for v, where in values(name):
                if not 0 <= v <= top:
                    valid = f"in [0, {top:g}]" if name == "alpha" else ">= 0"
                    raise ValueError(f"{name} must be a finite number {valid}, got {v!r}{where}")
        for name in ("eps", "eps_out", "sigma", "sigma_out"):
            for (initial, w_i), (final, w_f) in itertools.product(values(f"{name}_i"), values(f"{name}_f")):
                where = " ".join(w for w in (w_i, w_f) if w).replace(") (sweep setting ", " ")
                try:
                    ExponentialSchedule(initial, final, self.trials)
                except ValueError as exc:
                    raise ValueError(f"{name}_i → {name}_f = {initial!r} → {final!r}{where}: {exc}") from None
        return self

    def _validate_learners(self, need, number) -> None:
        """The readout's and the baselines' fields (docs/science.md §11)."""
        need(self.readout in READOUTS, "readout", "one of " + ", ".join(map(repr, READOUTS)))
        sites = math.prod(self.shape)
        k = self.readout_k
        need(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= sites, "readout_k",
             f"an int in [0, {sites}] (0: the readout's default; at most the lattice's {sites} sites)")  # fmt: skip
        swept = dict(self.sweeps()).get("readout_k", ())
        for v in swept:
            if not (v == int(v) and 0 <= v <= sites):
                raise ValueError(f"sweep: the values of 'readout_k' must be ints in [0, {sites}], got {v!r}")
        if swept and self.readout == "winner":
            raise ValueError("sweep: readout_k is the K of the blend or linear readout; choose one (--readout "
                             "blend or linear; K = 1 is the winner's readout)")  # fmt: skip
        need(self.readout_learning in ("winner", "readout"), "readout_learning", "'winner' or 'readout'")
        if self.readout != "winner" or self.readout_learning != "winner":
            need(LEARNERS.get(self.learner) is LEARNERS["map"], "readout",
                 f"'winner' for learner {self.learner!r} (the readouts are the map's)")  # fmt: skip
        for name in ("mlp_width", "mlp_depth", "mlp_batch", "lwr_k", "lwr_memory"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v > 0, name, "an int > 0")
        need(number(self.mlp_lr) and 0 < self.mlp_lr <= 1, "mlp_lr", "a number in (0, 1]")
        need(number(self.lwr_bandwidth) and self.lwr_bandwidth > 0, "lwr_bandwidth",
             "a finite number > 0 (relative to the k-th neighbour's distance)")  # fmt: skip
        need(number(self.lwr_ridge) and self.lwr_ridge >= 0, "lwr_ridge", "a finite number >= 0")
        need(self.lwr_memory >= self.lwr_k, "lwr_memory", f"an int >= lwr_k ({self.lwr_k})")

    def _validate_sweep(self, number) -> None:
        sweep = self.sweep
        form = "a tuple of (field, (value, …)) pairs, e.g. (('alpha', (0.25, 1.0)),)"
        if not isinstance(sweep, (tuple, list)) or not all(
            isinstance(p, (tuple, list)) and len(p) == 2 and isinstance(p[0], str) for p in sweep
        ):
            raise ValueError(f"sweep must be {form}, got {sweep!r}")
        seen = []
        names = {f.name for f in dataclasses.fields(self)}
        for field, values in sweep:
            if field not in names:
                raise ValueError(
                    f"sweep: unknown configuration field {field!r}; the fields that can be swept: {_SWEEPABLE}"
                )
            if field not in SWEEPABLE:
                raise ValueError(
                    f"sweep: {field!r} cannot differ between the members of one ensemble (it shapes the whole run); "
                    f"the fields that can: {_SWEEPABLE}"
                )
            if field in seen:
                raise ValueError(f"sweep: {field!r} is swept twice; give all its values in one entry")
            seen.append(field)
            if not isinstance(values, (tuple, list)) or not values or not all(number(v) for v in values):
                raise ValueError(
                    f"sweep: the values of {field!r} must be a non-empty tuple of finite numbers, got {values!r}"
                )
            if len(set(float(v) for v in values)) != len(values):
                raise ValueError(f"sweep: the values of {field!r} repeat: {values!r}")
        # normalized, so that a configuration equals itself after a trip through config.json
        self.sweep = tuple((str(f), tuple(float(v) for v in values)) for f, values in sweep)
        # every member gets a TensorBoard folder named after its label: it must fit a file name
        longest = sum(max(len(f"{f}={_short(v)} ") for v in vs) for f, vs in self.sweeps())
        longest += len(f"seed{self.seed + self.seeds - 1}") if isinstance(self.seed, int) else 0
        if longest > 255:
            raise ValueError(
                f"sweep: the members' folder names (e.g. '{self.member_labels()[-1]}') would be up to {longest} "
                "characters long, more than the 255 a file name may have; sweep fewer fields or shorter values"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown configuration keys {unknown}; valid keys are {sorted(names)}")
        d = dict(d)
        for key in ("shape", "figures_at", "home", "table"):
            if isinstance(d.get(key), list):
                d[key] = tuple(d[key])
        if isinstance(d.get("sweep"), list):
            d["sweep"] = tuple(
                (p[0], tuple(p[1]) if isinstance(p[1], list) else p[1]) if isinstance(p, list) and len(p) == 2 else p
                for p in d["sweep"]
            )
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    # Figs 13.1–13.8: the chapter's main simulation
    "ballistic": {},
    # Fig 13.9: no lateral interaction for A_r (h′ = δ_rs)
    "no-lateral": {"sigma_out_i": 0.0, "sigma_out_f": 0.0},
    # Fig 13.10: three initial ranges σ′_i from a badly disordered start (α = 2)
    "lateral-range": {"alpha": 2.0, "sweep": (("sigma_out_i", (0.5, 1.0, 2.0)),)},
    # beyond the chapter (docs/science.md §7): the `ballistic` schedules on the MuJoCo arm
    # with 20 ms pulses under gravity; without compensation the map cannot learn …
    "pulse": {"plant": "mujoco", "pulse_duration": 0.02, "hold_time": 0.02, "learn_gravity": False},
    # … and with the learned holding torques g_r it does
    "gravity": {"plant": "mujoco", "pulse_duration": 0.02, "hold_time": 0.02, "learn_gravity": True},
    # beyond the chapter (docs/science.md §8): torques ↔ contact force, B_r ≈ Jᵀ and g_r
    "compliant": {"plant": "contact", "learn_gravity": True, "force_max": 10.0},
}
"""Named configurations, after the figures they reproduce (docs/science.md §3)."""


def _short(v: float) -> str:
    text = f"{v:g}"
    return text if float(text) == v else repr(float(v))


def preset_fields(preset: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """A preset's fields with ``overrides``: a field given explicitly leaves the preset's own
    sweep (``config_for('lateral-range', sigma_out_i=1.0)`` is one member at σ′_i = 1)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets are {sorted(PRESETS)}")
    fields = {**PRESETS[preset], "preset": preset}
    if "sweep" not in overrides and fields.get("sweep"):
        fields["sweep"] = tuple((f, v) for f, v in fields["sweep"] if f not in overrides)
    return {**fields, **overrides}


def config_for(preset: str, **overrides: Any) -> TrainConfig:
    """The configuration of a preset, with fields overridden: a field given explicitly leaves the
    preset's own sweep (``config_for('lateral-range', sigma_out_i=1.0)`` is one member at σ′_i = 1)."""
    return TrainConfig.from_dict(preset_fields(preset, overrides)).validate()


def memory_estimate(config: TrainConfig, n_joints: int = 3, frames: int = 5) -> dict[str, int]:
    """Bytes that a run of ``config`` allocates at once, by what (a lower bound of its peak):
    the lattices' buffers, a block of trials with its physics, an evaluation's largest
    arrays, and a measurement on a simulated plant (for ``n_joints``, ``frames`` of the arm)."""
    E, R, n, d = config.ensemble, math.prod(config.shape), n_joints, len(config.shape)
    item = 4 if config.dtype == "float32" else 8
    N = config.block
    out = {
        "lattice buffers": E * R * (n + 3 * n + n + d) * item,
        "a block of trials": E * N * (2 + 3 + 1 + (6 if config.sensor_noise > 0 else 0)) * 8
        + E * N * (n + 3 + 3 + 3 * n) * item,
        # A(w_r) of every member, one member's velocities for every direction, the arm at R sites
        "an evaluation": E * R * (3 * n + 2) * item
        + 2 * R * config.n_directions * 3 * item
        + min(R, 16_384) * frames * 16 * 8 * 4,
    }
    if getattr(PLANTS.get(config.plant), "simulated", False):
        out["a measurement on the plant"] = R * config.plant_directions * (2 * n + 6) * 8
    return out


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux: MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(config: TrainConfig, n_joints: int = 3, frames: int = 5) -> None:
    """ValueError, with the estimate, for a configuration that needs more memory than this
    machine has available (:func:`memory_estimate`)."""
    parts = memory_estimate(config, n_joints, frames)
    need = sum(parts.values())
    have = _available_memory()
    if have is not None and need > have:
        gib = 2**30
        biggest = max(parts, key=parts.get)
        raise ValueError(
            f"this configuration needs at least {need / gib:.1f} GiB of memory ({biggest}: "
            f"{parts[biggest] / gib:.1f} GiB; {config.ensemble} lattice(s) of {math.prod(config.shape)} sites, "
            f"blocks of {config.block} trials), more than the {have / gib:.1f} GiB available here"
        )
