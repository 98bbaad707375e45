"""The ``train.py`` command: run a preset, log to TensorBoard, print a summary."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import datetime as _dt
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

import torch

from . import compiled, tables
from .checkpoints import load_checkpoint, read_checkpoint, save_checkpoint
from .config import PRESETS, SWEEPABLE, TrainConfig, preset_fields
from .files import write_json_atomic
from .runs import RunFolderError, check_resume, new_run_folder, safe_name
from .training import Trainer, run_threads

__all__ = ["main", "build_parser", "config_from_argv"]

CONFIG_OPTIONS = ("trials", "seeds", "seed", "device", "dtype", "eval_every", "plant", "learner", "readout", "robot",
                  "urdf", "end_link", "home", "table")  # fmt: skip
"""The options that set a field of :class:`TrainConfig` of the same name; given, they override the preset's."""

COMMAND_DEFAULTS: dict[str, Any] = {
    "preset": "ballistic",
    "logdir": "runs",
    "name": None,
    "set": (),
    "sweep": (),
    "checkpoint_every": 0,
    "checkpoint_seconds": 60.0,
    "resume": None,
    "save_png": False,
    "no_progress": False,
    "threads": None,
    "cluster": None,
    "chunk": None,
}
"""The values of the options that are not configuration fields, where they are not given."""


class _Parser(argparse.ArgumentParser):
    """Errors are one line on stderr (``train.py: error: …``) and exit 2; ``--help`` shows the usage."""

    def error(self, message: str):  # type: ignore[override]
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _field_default(name: str) -> str:
    """A configuration field's default as ``--help`` shows it: TrainConfig's, and the presets' own."""
    base = getattr(TrainConfig, name)
    own: dict[Any, list[str]] = {}
    for preset, fields in PRESETS.items():
        if name in fields and fields[name] != base:
            own.setdefault(fields[name], []).append(preset)
    by_preset = [f"{value} for preset{'s' * (len(names) > 1)} {' and '.join(names)}" for value, names in own.items()]
    return "; ".join([str(base), *by_preset])


class _Help(argparse.HelpFormatter):
    """Shows the default an option stands for where it is not given: the command's own
    (:data:`COMMAND_DEFAULTS`), or the configuration's (TrainConfig's and the presets'),
    unless the help text says it already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text:
            return text
        if action.dest in COMMAND_DEFAULTS:
            value = COMMAND_DEFAULTS[action.dest]
            shown = None if value is None or value is False or value == () else str(value)
        elif action.dest in CONFIG_OPTIONS:
            shown = _field_default(action.dest) if getattr(TrainConfig, action.dest) not in ("", ()) else None
        else:
            shown = None
        return text if shown is None else f"{text} (default: {shown.replace('%', '%%')})"


def _prog() -> str:
    """The command's name as the user typed it: ``train.py``, ``torch-ballistic`` or ``python -m torch_ballistic``."""
    launched = sys.argv[0] if sys.argv and sys.argv[0] else ""
    if os.path.abspath(launched) == os.path.join(os.path.dirname(os.path.abspath(__file__)), "__main__.py"):
        return "python -m torch_ballistic"
    return "torch-ballistic" if os.path.basename(launched).startswith("torch-ballistic") else "train.py"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=_prog(),
        description=(
            "Learn ballistic movements of the three-link arm with an extended Kohonen map "
            "(Ritter, Martinetz & Schulten, ch. 13) and log the run to TensorBoard. A preset gives the "
            "configuration; the options given change its fields."
        ),
        formatter_class=_Help,
        argument_default=argparse.SUPPRESS,  # an option not given is absent: the preset's value stands
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="ballistic: Figs 13.1-13.8; no-lateral: Fig 13.9 (sigma'=0); "
        "lateral-range: Fig 13.10 (alpha=2, sigma'_i in {0.5, 1, 2}); beyond the chapter, on the MuJoCo arm "
        "with 20 ms pulses under gravity: pulse (no compensation), gravity (learned compensation); compliant: "
        "the torques that press the tip on a handle with a desired force",
    )
    p.add_argument(
        "--plant",
        help="what executes the trials: impulse (the chapter's ideal pulse), pulse (equations of motion in "
        "torch), mujoco (MuJoCo), contact (forces on a handle: compliant motion)",
    )
    p.add_argument(
        "--learner",
        help="what learns: map (the chapter's extended Kohonen map), mlp (a multilayer perceptron on a replay "
        "buffer) or lwr (locally weighted regression on the stored trials); their options: --set mlp_width=..., "
        "lwr_k=..., see docs/science.md section 11",
    )
    p.add_argument(
        "--readout",
        help="the map's command: winner (the chapter's: the winning site's A_s), blend (of the K nearest sites' "
        "A_r) or linear (an affine fit of A_r over them); K: --set readout_k=...",
    )
    p.add_argument(
        "--robot",
        help="a real arm from its own URDF, with its workspace: ur5 or panda (needs the extra: pip install -e "
        '".[robots]"); default: the chapter\'s three-link arm',
    )
    p.add_argument("--urdf", metavar="PATH", help="your own arm: the path of its URDF file")
    p.add_argument("--end-link", metavar="NAME", help="with --urdf: the link whose origin is the tip (default: tip)")
    p.add_argument(
        "--home",
        metavar="Q1,Q2,...",
        help="with --urdf: the home posture [rad], where the inverse kinematics starts and whose tool orientation "
        "it keeps (default: all zeros)",
    )
    p.add_argument(
        "--table",
        metavar="X0,X1,Y0,Y1,Z",
        help="the working area [m] in the arm's base frame: x in [X0, X1], y in [Y0, Y1], at height Z "
        "(default: the arm's)",
    )
    p.add_argument("--trials", type=int, help="number of trial movements t_max")
    p.add_argument("--seeds", type=int, help="seeds per setting, run together as one ensemble")
    p.add_argument("--seed", type=int, help="seed of the first member (members use seed, seed+1, ...)")
    p.add_argument("--logdir", help="folder that holds the run folders")
    p.add_argument("--name", help="run folder name (default: <preset>-<timestamp>)")
    p.add_argument("--device", help="torch device, e.g. cpu or cuda")
    p.add_argument("--dtype", choices=["float32", "float64"], help="floating type")
    p.add_argument("--eval-every", type=int, help="trials between evaluations")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override any configuration field, e.g. --set alpha=0.5 --set shape=10,16; repeatable",
    )
    p.add_argument(
        "--sweep",
        action="append",
        metavar="FIELD=V1,V2,...",
        help="run every value of FIELD as one ensemble (one TensorBoard run per member); repeatable, the values of "
        f"several sweeps are crossed, each setting runs --seeds seeds; FIELD is one of {', '.join(SWEEPABLE)}",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        help="write checkpoint.pt every N trials (0: only at the end and on Ctrl-C)",
    )
    p.add_argument(
        "--checkpoint-seconds",
        type=float,
        help="also write checkpoint.pt whenever this many seconds passed since the last one (0: never by the clock)",
    )
    p.add_argument("--resume", metavar="PATH", help="continue from a checkpoint.pt")
    p.add_argument("--save-png", action="store_true", help="also save the figures as PNG in the run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help='run the ensemble\'s members as Ray tasks (the extra: pip install -e ".[ray]"): ray starts a local '
        "Ray instance with a worker per CPU; auto joins the cluster of RAY_ADDRESS; ray://HOST:PORT (Ray Client) "
        "or HOST:PORT joins a running cluster. The same numbers as without it, bit for bit",
    )
    p.add_argument(
        "--chunk",
        type=int,
        metavar="N",
        help="with --cluster: members per Ray task at most (default: about two tasks per worker)",
    )
    p.add_argument(
        "--threads",
        type=int,
        help="torch's CPU threads for the run (default: 1 for runs of fewer than 16 lattices, whose tensor "
        "operations are small: more threads only wait for each other, and spin when another process "
        "loads the CPU; torch's own default for larger ensembles)",
    )
    return p


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _overrides(parser: argparse.ArgumentParser, items: Sequence[str]) -> dict[str, Any]:
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        if key not in names:
            parser.error(f"--set: unknown configuration key {key!r}; valid keys are: {', '.join(names)}")
        if key == "preset":
            parser.error("--set preset=... would only relabel the run; choose the experiment with --preset")
        v = _parse_value(value.strip())
        if key in ("shape", "figures_at", "home") and isinstance(v, (int, float)):
            v = (v,)
        if key in ("shape", "figures_at", "home", "table") and isinstance(v, list):
            v = tuple(v)
        out[key] = v
    return out


def _numbers_attached(argv: list[str]) -> list[str]:
    """``--table -0.25,…`` as ``--table=-0.25,…``: a value of numbers may start with a minus sign."""
    out = []
    for k, item in enumerate(argv):
        if k and argv[k - 1] in ("--home", "--table") and item[:1] == "-" and item[1:2] in "0123456789.":
            out[-1] = f"{argv[k - 1]}={item}"
        else:
            out.append(item)
    return out


def _numbers(parser: argparse.ArgumentParser, option: str, text: str | None, count: int | None = None):
    """A comma-separated option of numbers as a tuple (None if not given)."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        parser.error(f"{option} expects numbers separated by commas, got {text!r}")
    if count is not None and len(values) != count:
        parser.error(f"{option} expects {count} numbers separated by commas, got {len(values)} in {text!r}")
    return values


def _sweeps(parser: argparse.ArgumentParser, items: Sequence[str]) -> tuple[tuple[str, tuple[float, ...]], ...]:
    """--sweep FIELD=V1,V2,… options as TrainConfig.sweep."""
    out = []
    for item in items:
        field, sep, text = item.partition("=")
        field = field.strip().replace("-", "_")
        if not sep or not text.strip():
            parser.error(f"--sweep expects FIELD=V1,V2,..., got {item!r}")
        if field not in {f.name for f in dataclasses.fields(TrainConfig)}:
            parser.error(f"--sweep: unknown configuration field {field!r}; the fields that can be swept: "
                         f"{', '.join(SWEEPABLE)}")  # fmt: skip
        if field not in SWEEPABLE:
            parser.error(
                f"--sweep: {field!r} cannot differ between the members of one ensemble; the fields that can: "
                f"{', '.join(SWEEPABLE)}"
            )
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            parser.error(f"--sweep {field}: the values must be numbers separated by commas, got {text!r}")
        out.append((field, values))
    return tuple(out)


def _process_age() -> float | None:
    """Seconds since this process started (Linux /proc), or None where unknown."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # fields 3 … of proc(5), after the command name
        with open("/proc/uptime", encoding="ascii") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"))  # field 22: start time
    except (OSError, ValueError, IndexError):
        return None


_SIGNAL_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
if hasattr(signal, "SIGHUP"):  # a closed terminal or a lost ssh session: checkpoint like SIGTERM
    _SIGNAL_STATUS[signal.SIGHUP] = 129


def _say(*args: Any, **kwargs: Any) -> None:
    """print, for a reader that may have gone: a closed stdout (``train.py … | head``) is the
    reader's choice, not a failure of the run, so later lines go nowhere."""
    try:
        print(*args, **kwargs)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's last flush must not fail either
        os.close(devnull)


class _Interrupted(BaseException):
    """Raised by the signal handler inside work that can be abandoned (set-up, a block's
    physics, an evaluation), so that a run stops within a second of the signal. Not an
    ``Exception``, like KeyboardInterrupt: no ``except Exception`` on the way swallows it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """The options given, checked, with ``args.given`` the set of those given on the command
    line; the command's own options not given take :data:`COMMAND_DEFAULTS`, the configuration
    options not given stay absent (the preset's values, or TrainConfig's, stand)."""
    args = parser.parse_args(_numbers_attached(list(argv) if argv is not None else sys.argv[1:]))
    args.given = set(vars(args))
    for name, value in COMMAND_DEFAULTS.items():
        if name not in args.given:
            setattr(args, name, list(value) if isinstance(value, tuple) else value)
    for name in ("trials", "seeds", "eval_every"):
        v = getattr(args, name, None)
        if v is not None and v <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if getattr(args, "seed", 0) < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.name is not None:
        try:
            safe_name(args.name)
        except RunFolderError as exc:
            parser.error(str(exc))
    return args


def _config(parser: argparse.ArgumentParser, args: argparse.Namespace) -> TrainConfig:
    """The configuration of a new run: the preset's fields, with the options given over them."""
    fields = {name: getattr(args, name) for name in CONFIG_OPTIONS if name in args.given}
    if "home" in fields:
        fields["home"] = _numbers(parser, "--home", fields["home"])
    if "table" in fields:
        fields["table"] = _numbers(parser, "--table", fields["table"], 5)
    settings = _overrides(parser, args.set)
    over = preset_fields(args.preset, {**fields, **settings})  # a field given leaves the preset's sweep
    if args.sweep:
        given = _sweeps(parser, args.sweep)
        both = [f for f, _ in given if f in settings]
        if both:
            parser.error(f"--set {both[0]}=... and --sweep {both[0]}=... give the same field: choose one")
        kept = tuple((f, v) for f, v in tuple(over.get("sweep", ())) if f not in dict(given))
        over["sweep"] = kept + given  # a --sweep field replaces the preset's sweep of it
    try:
        return TrainConfig.from_dict(over).validate()
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))


def config_from_argv(argv: Sequence[str]) -> TrainConfig:
    """The configuration that ``train.py`` with the options ``argv`` would run (a new run, not
    ``--resume``), without running it; bad options exit as the command does (SystemExit 2)."""
    parser = build_parser()
    return _config(parser, _parse(parser, argv))


def main(argv: Sequence[str] | None = None, *, started: float | None = None) -> int:
    """Run the command; returns the exit status: 0 done, 1 a failed write, 2 bad options or
    a run folder that cannot be used, 130 stopped by Ctrl-C (SIGINT), 143 by SIGTERM.

    ``started``: ``time.perf_counter()`` at the first line of the calling script, so
    that the printed time breakdown covers the imports before ``main`` too.

    User errors are one line on stderr, never a traceback. While it runs, the command
    holds its run folder's lock and handles SIGINT and SIGTERM: it finishes the current
    stretch of trials, writes a checkpoint and exits (the handlers are restored after).
    """
    t_main = time.perf_counter()
    age = _process_age()
    startup = None if age is None or started is None else max(0.0, age - (t_main - started))
    if startup is not None and startup > 1.0:  # the process ran something else before Python (an exec)
        startup = None
    parser = build_parser()
    args = _parse(parser, argv)
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if not (math.isfinite(args.checkpoint_seconds) and args.checkpoint_seconds >= 0):
        parser.error(f"--checkpoint-seconds must be a finite number >= 0, got {args.checkpoint_seconds}")
    most = 4 * (os.cpu_count() or 1)
    if args.threads is not None and not 0 < args.threads <= most:
        parser.error(f"--threads must be in 1 … {most} (4 per CPU of this machine), got {args.threads}")
    if not args.logdir.strip():
        parser.error("--logdir needs a folder, got an empty path")
    if args.chunk is not None and args.cluster is None:
        parser.error("--chunk sets the members of a Ray task: it needs --cluster")
    if args.chunk is not None and args.chunk < 1:
        parser.error(f"--chunk must be >= 1 (members per task), got {args.chunk}")
    if args.cluster is not None and not args.cluster.strip():
        parser.error("--cluster needs an address: ray, auto, ray://HOST:PORT or HOST:PORT")
    try:
        return _run(parser, args, t_main, startup, started)
    except RunFolderError as exc:
        parser.error(str(exc))
    except OSError as exc:
        where = f" {exc.filename!r}" if getattr(exc, "filename", None) else ""
        print(f"{parser.prog}: error: could not read or write{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 2  # not reached: parser.error exits


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace, t_main: float, startup, started) -> int:
    from tqdm.auto import tqdm

    from . import drawer
    from .dashboard import TensorBoardLogger

    # SIGINT, SIGTERM and SIGHUP are recorded from before a run folder is taken until after it
    # is released: the run stops at the next stretch (or before its first), checkpoints, exits.
    # Work that can be abandoned unchanged (set-up, a block's physics, an evaluation that is
    # not the last) is abandoned at once, so that the run stops within about a second.
    received: list[int] = []
    phase: dict[str, Any] = {"setup": True, "trainer": None}

    def on_signal(signum, frame):
        received.append(signum)
        tr = phase["trainer"]
        if phase["setup"] or (tr is not None and tr.interruptible and tr.trial < tr.config.trials):
            raise _Interrupted(signum)

    old = {sig: signal.signal(sig, on_signal) for sig in _SIGNAL_STATUS}
    try:
        try:
            # the drawing process forked first: it imports matplotlib while the run sets up
            phase["drawer"] = drawer.Drawer() if args.cluster is None and drawer.available() else None
            if args.cluster is not None:
                if args.resume is None and _config(parser, args).device != "cpu":  # bad options: before Ray starts
                    parser.error("--cluster runs the members on the cluster's CPUs; it takes no --device cuda")
                from . import cluster

                t_ray = time.perf_counter()
                try:
                    phase["ray_started"] = cluster.connect(args.cluster)
                except cluster.ClusterError as exc:
                    print(f"{parser.prog}: error: {exc}", file=sys.stderr)
                    return 2
                except SystemExit as exc:  # SIGTERM while ray.init ran its own handler, which exits
                    if exc.code != signal.SIGTERM:
                        raise
                    _say("interrupted (SIGTERM) during set-up, before the first trial; nothing was written", flush=True)
                    return _SIGNAL_STATUS[signal.SIGTERM]
                for sig in _SIGNAL_STATUS:  # ray.init installs a SIGTERM handler of its own
                    signal.signal(sig, on_signal)
                args.ray_seconds = time.perf_counter() - t_ray
            trainer, run_dir = _start(parser, args, phase)
        except _Interrupted as exc:
            name = signal.Signals(exc.signum).name
            _say(f"interrupted ({name}) during set-up, before the first trial; nothing was written", flush=True)
            return _SIGNAL_STATUS[exc.signum]
        finally:
            phase["setup"] = False
        phase["trainer"] = trainer
        if args.cluster is not None:
            from .cluster import ClusterError, RayRunner

            try:
                phase["runner"] = RayRunner(trainer, chunk=args.chunk)
            except ClusterError as exc:  # a trainer the workers would not rebuild (e.g. a CUDA checkpoint)
                print(f"{parser.prog}: error: {exc}", file=sys.stderr)
                return 2
        return _train(args, trainer, run_dir, received, t_main, phase["t_imported"], startup, started, tqdm,
                      TensorBoardLogger, phase.get("runner"), phase.get("drawer"))  # fmt: skip
    finally:
        if phase.get("drawer") is not None:  # (once the logger's, closed there already: closing again is nothing)
            phase["drawer"].close()
        if phase.get("runner") is not None:
            phase["runner"].close()
        if "ray_started" in phase:
            from . import cluster

            cluster.disconnect(phase["ray_started"])
        if phase.get("lock") is not None:  # the run folder's, taken in _start
            phase["lock"].release()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if "threads_before" in phase:
            torch.set_num_threads(phase["threads_before"])


def _start(parser: argparse.ArgumentParser, args: argparse.Namespace, phase: dict):
    """The trainer and its run folder, a new run's or a resumed one's, taken and locked (the lock
    in ``phase["lock"]`` as soon as it is held, so that it is released whatever comes next)."""
    phase["t_imported"] = time.perf_counter()
    if args.resume is not None:
        run_options = ("preset", *CONFIG_OPTIONS, "logdir", "name", "set", "sweep")
        given = [f"--{k.replace('_', '-')}" for k in run_options if k in args.given]
        if not args.resume.strip():
            parser.error("--resume needs the path of a checkpoint.pt, got an empty path")
        if not os.path.isfile(args.resume):
            parser.error(f"--resume: no such checkpoint file {args.resume!r}")
        if given:
            parser.error(f"--resume continues a run with its own configuration; it takes no {', '.join(given)}")
        try:
            state = read_checkpoint(args.resume)
            _set_threads(args, TrainConfig.from_dict(state["config"]), phase)
        except (ValueError, TypeError) as exc:
            parser.error(f"--resume: {exc}")
        phase["setup"] = False  # taking the folder's lock is not abandoned half-way
        run_dir, phase["lock"] = check_resume(args.resume, state["run_id"])
        phase["setup"] = True
        try:
            trainer = load_checkpoint(args.resume, threads=args.threads)
        except ValueError as exc:
            parser.error(f"--resume: {exc}")
    else:
        config = _config(parser, args)
        label = args.preset + (f"-{config.robot}" if config.robot else "")
        _set_threads(args, config, phase)
        if config.ensemble >= 256:  # set-up takes a while: say so
            _say(f"torch_ballistic: setting up {config.ensemble} lattices of {config.shape} …", flush=True)
        try:
            trainer = Trainer(config, threads=args.threads)
        except (ValueError, ImportError) as exc:  # a bad URDF, an unreachable table, a missing extra
            parser.error(" ".join(str(exc).split()))
        phase["setup"] = False  # taking the folder is not abandoned half-way
        if args.name:
            run_dir, phase["lock"] = new_run_folder(args.logdir, args.name, trainer.run_id)
        else:
            run_dir, phase["lock"] = _new_auto_folder(args.logdir, label, trainer.run_id)
    return trainer, run_dir


def _new_auto_folder(logdir: str, label: str, run_id: str):
    """A new run folder named ``<label>-<timestamp>``, with a suffix -2, -3, … when a run
    started in the same second already took that name."""
    base = f"{label}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    for k in range(1, 1000):
        name = base if k == 1 else f"{base}-{k}"
        if os.path.lexists(os.path.join(logdir, name)):
            continue
        try:
            return new_run_folder(logdir, name, run_id)
        except RunFolderError:
            if not os.path.isdir(os.path.join(logdir, name)):
                raise  # not a name taken meanwhile: say what is wrong
    raise RunFolderError(f"--logdir {logdir!r} already holds 999 runs named {base}-…; pick a --name")


def _set_threads(args, config: TrainConfig, phase: dict) -> None:
    """torch's CPU threads from the set-up on (restored at the end): those the Trainer's run takes too."""
    threads = run_threads(config, args.threads)
    if threads is not None:
        phase.setdefault("threads_before", torch.get_num_threads())
        torch.set_num_threads(threads)


def _train(args, trainer, run_dir, received, t_main, t_imported, startup, started, tqdm, TensorBoardLogger,
           runner=None, figures=None) -> int:  # fmt: skip
    t_ready = time.perf_counter()
    config = trainer.config
    if trainer.trial >= config.trials and not trainer._pending_eval:
        save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), trainer)  # the same state, under this run's id
        _say(f"the run in {run_dir} is complete ({trainer.trial} of {config.trials} trials); nothing to do")
        return 0
    write_json_atomic(os.path.join(run_dir, "config.json"), config.to_dict())
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    logger = TensorBoardLogger(  # before the kernels: its drawing process imports matplotlib meanwhile
        run_dir,
        trainer,
        png_dir=os.path.join(run_dir, "figures") if args.save_png else None,
        purge_step=trainer.trial + 1 if args.resume else None,
        figure_process=figures or False,  # forked in _run where it can be (not beside Ray's threads in a driver)
    )
    what = f"lattice(s) of {config.shape}" if trainer.lattice is not None else f"learner(s) {config.learner!r}"
    readout = f", readout {config.readout!r}" if config.readout != "winner" else ""
    _say(
        f"torch_ballistic: preset {config.preset!r}, {config.ensemble} {what}{readout}, "
        f"{config.trials} trials, {config.dtype} on {config.device}\nrun folder: {run_dir}",
        flush=True,
    )
    if runner is not None:
        tasks, most = len(runner.chunks), max(runner.sizes)
        _say(f"on Ray: {tasks} task{'s' * (tasks != 1)} of up to {most} member{'s' * (most != 1)} at a time, on "
             f"{runner.workers} CPU{'s' * (runner.workers != 1)}", flush=True)  # fmt: skip
    scale = 1 if runner is None else config.ensemble  # the bar counts member-trials on a cluster
    bar = tqdm(
        total=config.trials * scale,
        initial=trainer.trial * scale,
        unit="trial" if runner is None else "member-trial",
        disable=args.no_progress or None,
        dynamic_ncols=True,
    )
    closed, kernels_s = False, 0.0
    try:
        if runner is None and config.device == "cpu" and getattr(trainer.lattice, "compiled", False) is not False:
            trainer.interruptible = True  # loading (or compiling) the kernels may be abandoned: nothing ran yet
            try:
                kernels_s = compiled.warm_up(config.dtype, ensemble=config.ensemble > 1, per_trial=not trainer.linear)
            except _Interrupted:
                pass  # the signal is recorded: the run checkpoints at trial 0 below
            finally:
                trainer.interruptible = False
        every, seconds = args.checkpoint_every, args.checkpoint_seconds
        last = [time.monotonic(), trainer.trial]  # the last checkpoint: when, at which trial

        def clock_due() -> bool:  # a checkpoint due by the clock (after some progress since the last)
            return seconds > 0 and trainer.trial > last[1] and time.monotonic() - last[0] >= seconds

        def should_stop() -> bool:  # a signal, or a checkpoint due
            return bool(received) or clock_due()

        while trainer.trial < config.trials and not received:
            until = config.trials if not every else min(config.trials, (trainer.trial // every + 1) * every)
            try:
                (runner or trainer).run(until=until, callback=logger, progress=bar, should_stop=should_stop)
            except _Interrupted:
                break  # physics or an evaluation abandoned, the trainer unchanged: checkpoint below
            except Exception as exc:
                from .cluster import ClusterError  # (no Ray import)

                if runner is None or not isinstance(exc, ClusterError):
                    raise
                bar.close()
                save_checkpoint(ckpt, trainer)  # every member at the last evaluation all of them passed
                closed = True
                logger.close(trainer)
                print(f"{_prog()}: error: {exc}; checkpoint of trial {trainer.trial} written to {ckpt} (continue "
                      f"with: python train.py --resume {ckpt} --cluster {args.cluster})", file=sys.stderr)  # fmt: skip
                return 1
            due = clock_due()
            if (every and trainer.trial % every == 0 or due) and trainer.trial < config.trials and not received:
                save_checkpoint(ckpt, trainer)
                last[:] = [time.monotonic(), trainer.trial]
        bar.close()
        save_checkpoint(ckpt, trainer)
        if received and trainer.trial < config.trials:
            closed = True  # once, even if it fails
            logger.close(trainer)
            name = signal.Signals(received[0]).name
            _say(
                f"interrupted ({name}) at trial {trainer.trial}; checkpoint written to {ckpt}\n"
                f"continue with: python train.py --resume {ckpt}"
                + (f" --cluster {args.cluster} (or without --cluster, in one process)" if runner is not None else "")
            )
            return _SIGNAL_STATUS[received[0]]
        t_fig = time.perf_counter()
        closed = True
        logger.close(trainer)
        trainer.timing.logging += time.perf_counter() - t_fig
    finally:
        bar.close()
        if not closed:
            logger.close(trainer)

    _say(tables.summary(trainer))
    tm = trainer.timing
    now = time.perf_counter()
    parts = [
        ("Python start-up", startup),
        ("imports", (t_main - started if started is not None else 0.0) + (t_imported - t_main)),
        ("set-up", t_ready - t_imported),
        ("compiled kernels", kernels_s),
        ("learning loop", tm.loop),
        ("physics", tm.physics),
        ("evaluation", tm.evaluation - tm.plant_evaluation),
        ("evaluation on the plant", tm.plant_evaluation if trainer.plant.simulated else None),
        ("logging and figures", tm.logging),
    ]
    if runner is not None:  # the driver: Ray's start and the set-up, waiting for the workers, merging their states
        ray_s = getattr(args, "ray_seconds", 0.0)
        parts = [*parts[:1], ("imports", parts[1][1] - ray_s), ("Ray start-up", ray_s), parts[2],
                 ("waiting for the workers", runner.waiting), ("merging states", runner.merging),
                 parts[-1]]  # fmt: skip
    parts = [(name, x) for name, x in parts if x is not None]
    total = (now - started if started is not None else now - t_main) + (startup or 0.0)
    parts.append(("other", max(0.0, total - sum(x for _, x in parts))))
    scope = (
        "whole process"
        if started is not None and startup is not None
        else "since train.py started"
        if started is not None
        else "since main() started"
    )
    _say(tables.wrap(f"wall time {total:.1f} s ({scope}): " + ", ".join(f"{name} {x:.2f} s" for name, x in parts)))
    _say(f"TensorBoard: tensorboard --logdir {args.logdir if not args.resume else os.path.dirname(run_dir)}")
    if config.sweeps():
        sweep = os.path.join(run_dir, TensorBoardLogger.settings_folder)
        what = "the sweep alone (per setting: median, min, max over the seeds)"
        _say(tables.wrap(f"  {what}: tensorboard --logdir {sweep}"))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
