"""A trainer's saved state (:meth:`Trainer.state_dict`): what it holds, how it is restored,
and the checks of every field.

A checkpoint is data from a file: :func:`check_trainer_state` checks every field that
:meth:`~torch_ballistic.training.Trainer.load_state_dict` restores, against the trainer's
configuration and against the other fields, so that a damaged or hand-edited state is
refused with a ValueError naming the field, instead of changing the run that continues
from it or crashing it later. What a run can write passes: the checks are exact where the
loop's bookkeeping makes them exact (the history ends with the last evaluation before
``trial``, ``since_count`` counts the trials since then, blocks start at multiples of
``block``), and they allow what a diverging member legitimately holds (non-finite A and g
once it is frozen, or before the evaluation that freezes it).
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping
from typing import Any

import torch

from .arm import Arm, Table
from .config import TrainConfig
from .records import DIVERGED, Block, Evaluation, Statistics
from .trials import TrialStream

__all__ = ["trainer_state", "restore_trainer_state", "check_trainer_state", "check_run_id", "HISTORY_VALUES",
           "STATE_FORMAT", "STATE_KEYS"]  # fmt: skip

STATE_FORMAT = "torch_ballistic.Trainer/4"
"""The format of the states this version writes and continues (a learner's state, not a lattice's)."""
STATE_KEYS = ("format", "run_id", "config", "arm", "table", "trial", "learner", "block_start",
              "stream_at_block_start", "stream_now", "skipped", "since_eval", "since_count", "since_saturated",
              "pending_eval", "history", "diverged")  # fmt: skip
"""The keys of a state."""

HISTORY_VALUES = (*Evaluation.MEASURES, "site_error_mean", "site_error_max", "train_velocity_error", "saturated")
"""The keys of a history entry that hold one number per member (or None where not measured)."""

_RUN_ID = re.compile(r"[0-9a-f]{32}")


def check_run_id(run_id: Any) -> None:
    """A state's run id: 32 lower-case hex digits."""
    if not (isinstance(run_id, str) and _RUN_ID.fullmatch(run_id)):
        raise ValueError(f"the state's run_id must be a string of 32 hex digits; got {_shown(run_id)}")


def check_trainer_state(trainer, state: Mapping[str, Any]) -> None:
    """Refuse (ValueError naming the field) a state that ``trainer`` could not have written.

    ``state`` holds the keys of :data:`STATE_KEYS` and is of the trainer's configuration,
    arm and table (:func:`restore_trainer_state` checks those first)."""
    cfg = trainer.config
    E = cfg.ensemble
    check_run_id(state["run_id"])
    trial = _count(state["trial"], "trial")
    if trial > cfg.trials:
        raise ValueError(f"the state's trial {trial} is outside [0, {cfg.trials}]")
    pending = state["pending_eval"]
    if not isinstance(pending, bool):
        raise ValueError(f"the state's pending_eval must be True or False; got {_shown(pending)}")
    _check_block_start(state["block_start"], trial, cfg.block)
    for key in ("stream_at_block_start", "stream_now"):
        _check_stream(state[key], key, E)
    diverged = state["diverged"]
    if not (isinstance(diverged, torch.Tensor) and diverged.dtype == torch.bool and tuple(diverged.shape) == (E,)):
        raise ValueError(f"the state's diverged must be a bool tensor of shape ({E},); got {_shown(diverged)}")
    diverged = diverged.cpu()

    history = state["history"]
    _check_history(trainer, history)
    last = history[-1]["trial"] if history else 0
    _check_evaluations(trainer, history, trial, pending)
    since_count = _count(state["since_count"], "since_count")
    if since_count != trial - last:
        raise ValueError(
            f"the state's since_count {since_count} is not the {trial - last} trials since its last evaluation "
            f"(at trial {last}; the state is at trial {trial})"
        )
    _check_frozen_in_history(trainer, history, diverged)

    skipped = _member_tensor(state["skipped"], "skipped", E, "int64").cpu()
    if bool((skipped < 0).any()) or bool((skipped > trial).any()):
        raise ValueError(
            f"the state's skipped counts must be in [0, {trial}] (the trials so far); got {_shown(skipped)}"
        )
    if history and bool((skipped < torch.tensor(history[-1]["skipped"])).any()):
        raise ValueError(f"the state's skipped counts are below those of its last evaluation (at trial {last})")

    evaluated = trial == 0 or (bool(history) and last == trial)  # nothing learned, or just measured
    unsound = diverged
    if trainer.lattice is not None:
        unsound = diverged | _check_lattice(trainer, state["learner"], diverged, evaluated)
    since_eval = _member_tensor(state["since_eval"], "since_eval", E, "floating").cpu()
    bad = (since_eval < 0) | (~torch.isfinite(since_eval) & ~unsound)
    if bool(bad.any()):
        k = int(bad.nonzero()[0])
        raise ValueError(
            f"the state's since_eval of {_member(cfg, k)} is {float(since_eval[k])!r}: a sum of errors is finite "
            "and >= 0 (NaN only for a member that diverged)"
        )
    if since_count == 0 and bool((since_eval != 0).any()):
        raise ValueError("the state's since_eval must be 0 when since_count is 0 (no trials since the last evaluation)")

    saturated = state["since_saturated"]
    if not trainer.saturating:
        if saturated is not None:
            raise ValueError(
                f"the state's since_saturated must be None (this trainer's plant has no effort limits); got "
                f"{_shown(saturated)}"
            )
        return
    saturated = _member_tensor(saturated, "since_saturated", E, "floating").cpu()
    if not (bool(torch.isfinite(saturated).all()) and bool((saturated >= 0).all())
            and bool((saturated <= since_count).all())):  # fmt: skip
        raise ValueError(
            f"the state's since_saturated counts must be in [0, {since_count}] (since_count); got {_shown(saturated)}"
        )


# ------------------------------------------------------------------ the fields


def _shown(x: Any) -> str:
    """A short description of a value for a message."""
    if isinstance(x, torch.Tensor):
        if x.numel() <= 8:
            return f"{x.tolist()!r} ({x.dtype})"
        return f"a {x.dtype} tensor of shape {tuple(x.shape)}"
    text = repr(x)
    return text if len(text) <= 80 else f"{text[:77]}..."


def _member(cfg, k: int) -> str:
    return f"member {k} ({cfg.member_labels()[k]})"


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return type(x) is float or (isinstance(x, int) and not isinstance(x, bool))


def _count(x: Any, name: str) -> int:
    if not (_is_int(x) and x >= 0):
        raise ValueError(f"the state's {name} must be an int >= 0; got {_shown(x)}")
    return int(x)


def _member_tensor(x: Any, name: str, E: int, kind: str) -> torch.Tensor:
    """x: a tensor of shape (E,), int64 or floating as ``kind`` says."""
    ok = isinstance(x, torch.Tensor) and tuple(x.shape) == (E,)
    ok = ok and (x.dtype == torch.int64 if kind == "int64" else x.dtype.is_floating_point)
    if not ok:
        what = "an int64" if kind == "int64" else "a floating"
        raise ValueError(f"the state's {name} must be {what} tensor of shape ({E},); got {_shown(x)}")
    return x


def _check_block_start(start: Any, trial: int, block: int) -> None:
    """Blocks of physics start at multiples of ``block``; the state's holds ``trial`` or ends there."""
    if not (_is_int(start) and start >= 0 and start % block == 0 and start <= trial <= start + block):
        raise ValueError(
            f"the state's block_start must be the start of the block of {block} trials that holds trial {trial} "
            f"or ends there (a multiple of {block} in [{max(0, trial - block)}, {trial}]); got {_shown(start)}"
        )


def _check_stream(states: Any, name: str, E: int) -> None:
    """One generator state per member, each a uint8 tensor of the size torch's generators have."""
    size = torch.Generator().get_state().shape
    if not (
        isinstance(states, (list, tuple))
        and len(states) == E
        and all(isinstance(s, torch.Tensor) and s.dtype == torch.uint8 and s.shape == size for s in states)
    ):
        raise ValueError(
            f"the state's {name} must be a list of {E} random generator states (uint8 tensors of shape "
            f"{tuple(size)}); got {_shown(states)}"
        )


def _check_history(trainer, history: Any) -> None:
    """A list of dicts of the keys the trainer records, with per-member lists of the ensemble's length."""
    if not isinstance(history, list):
        raise ValueError(f"the state's history must be a list of dicts; got {_shown(history)}")
    E = trainer.config.ensemble
    known = {"trial", "skipped", "path_forces", *HISTORY_VALUES}
    needed = [trainer.error_key] + (["site_error_mean", "site_error_max"] if trainer.lattice is not None else [])
    if trainer.contact:
        needed += ["zero_force_error", "gravity_error"]
    previous, skipped = -1, [0] * E
    for i, h in enumerate(history):
        where = f"the state's history entry {i}"
        if not isinstance(h, dict):
            raise ValueError(f"{where} must be a dict; got {_shown(h)}")
        t = h.get("trial")
        if not (_is_int(t) and t > previous):
            raise ValueError(f"{where}: trial must be an int after the previous entry's ({previous}); got {_shown(t)}")
        where = f"the state's history entry {i} (trial {t})"
        unknown = sorted(str(k) for k in set(h) - known)
        if unknown:
            raise ValueError(f"{where} has keys no evaluation records: {', '.join(unknown)}")
        for key in HISTORY_VALUES:
            v = h.get(key)
            if v is None and key not in needed:
                continue
            if not (isinstance(v, list) and len(v) == E and all(_is_number(x) for x in v)):
                raise ValueError(f"{where}: {key} must be a list of {E} numbers (one per member); got {_shown(v)}")
        for together in (("quantization_error", "topographic_error"), ("plant_velocity_error", "gravity_error")):
            if h.get(together[0]) is not None and any(h.get(key) is None for key in together):
                raise ValueError(f"{where}: {' and '.join(together)} are measured together; one is missing")
        if h.get("plant_velocity_error") is not None and h.get("drift") is None:
            raise ValueError(f"{where}: plant_velocity_error and drift are measured together; one is missing")
        v = h.get("skipped")
        if not (isinstance(v, list) and len(v) == E and all(_is_int(x) and 0 <= x <= t for x in v)):
            raise ValueError(f"{where}: skipped must be a list of {E} trial counts in [0, {t}]; got {_shown(v)}")
        if any(x < y for x, y in zip(v, skipped, strict=True)):
            raise ValueError(f"{where}: skipped counts below the previous entry's (they only grow)")
        _check_path_forces(h.get("path_forces"), where, E)
        previous, skipped = t, v


def _check_path_forces(forces: Any, where: str, E: int) -> None:
    """None, or per member the forces along the compliant path: lists of points of 3 numbers."""
    if forces is None:
        return
    ok = isinstance(forces, list) and len(forces) == E
    points = len(forces[0]) if ok and isinstance(forces[0], list) else -1
    ok = ok and points > 0
    for member in forces if ok else ():
        ok = isinstance(member, list) and len(member) == points
        ok = ok and all(isinstance(p, list) and len(p) == 3 and all(_is_number(x) for x in p) for p in member)
        if not ok:
            break
    if not ok:
        raise ValueError(
            f"{where}: path_forces must be None or a list of {E} lists (one per member) of equally many points "
            "of 3 numbers"
        )


def _check_evaluations(trainer, history: list[dict[str, Any]], trial: int, pending: bool) -> None:
    """The history's entries are evaluations up to ``trial``, the first at trial 0, and none is due
    between the last entry and ``trial`` (its trials would go unmeasured); an evaluation is pending
    only where one is due at ``trial`` that the history does not hold."""
    for i, h in enumerate(history):
        t = h["trial"]
        if t > trial:
            raise ValueError(f"the state's history entry {i} is at trial {t}, after the state's trial {trial}")
        if (i == 0) != (t == 0) or not trainer._is_evaluation(t):
            raise ValueError(
                f"the state's history entry {i} is at trial {t}, which is no evaluation of this configuration "
                f"(the first at trial 0, then every {trainer.config.eval_every} trials, at figures_at and at the end)"
            )
    due = trainer._next_evaluation(history[-1]["trial"]) if history else 0
    if due < trial:
        raise ValueError(f"the state's trial {trial} is beyond its history: the evaluation at trial {due} is missing")
    if pending and due != trial:
        raise ValueError(
            f"the state's pending_eval is True, but no evaluation is due at its trial {trial} "
            + ("(it is in the history)" if history and history[-1]["trial"] == trial else f"(the next is at {due})")
        )


def _check_frozen_in_history(trainer, history: list[dict[str, Any]], diverged: torch.Tensor) -> None:
    """A member whose recorded measures are NaN was frozen at that evaluation, and stays frozen."""
    key = trainer.error_key
    for h in history:
        sites = h["site_error_mean"] if h.get("site_error_mean") is not None else h[key]  # another learner: its own
        for k, (e, s) in enumerate(zip(h[key], sites, strict=True)):
            if math.isnan(e) and math.isnan(s) and not bool(diverged[k]):
                raise ValueError(
                    f"the state's diverged says {_member(trainer.config, k)} is not frozen, but its history "
                    f"shows it diverged (its measures are NaN at trial {h['trial']})"
                )


def _check_lattice(trainer, lattice: Any, diverged: torch.Tensor, evaluated: bool) -> torch.Tensor:
    """The lattice's buffers: w finite, joint angles of every member; A and g finite and below the
    divergence size except for members that are frozen, or that may have diverged since the last
    evaluation (``evaluated``: the state is just after one, which freezes them). Returns (E,) the
    members whose A or g is not (the rest is left to the lattice's own state checks)."""
    cfg = trainer.config
    unsound = torch.zeros(cfg.ensemble, dtype=torch.bool)
    if not isinstance(lattice, Mapping):
        return unsound
    single = trainer.lattice.ensemble is None
    for name in ("w", "A", "g"):
        x = lattice.get(name)
        if not isinstance(x, torch.Tensor) or x.shape != getattr(trainer.lattice, name).shape:
            continue  # absent or of another shape: the lattice's own checks say so
        if not x.dtype.is_floating_point:
            raise ValueError(f"the state's lattice {name} must be a floating tensor; got {_shown(x)}")
        x = x.unsqueeze(0) if single else x  # (E, R, ...)
        sound = (x.detach().cpu().abs() < DIVERGED).flatten(1).all(1)  # NaN compares False
        if name == "w":
            bad = ~sound
            why = "joint angles [rad] are finite and below 1e10 for every member, frozen ones too"
        else:
            unsound |= ~sound
            bad = ~sound & ~diverged if evaluated else torch.zeros_like(sound)
            why = "the member is not marked diverged, and the evaluation at this trial would have marked it"
        if bool(bad.any()):
            k = int(bad.nonzero()[0])
            raise ValueError(
                f"the state's lattice {name} of {_member(cfg, k)} holds values that are not finite or of size "
                f">= 1e10: {why}"
            )
    return unsound


# ------------------------------------------------------------ save and restore


def _arm_spec(arm: Arm) -> dict[str, Any]:
    return {
        "urdf": arm.urdf,
        "end_link": arm.end_link,
        "root_link": arm.root_link,
        "lock": dict(arm.lock),
        "home": None if arm.home is None else [float(x) for x in arm.home.tolist()],
        "gravity": [float(g) for g in arm.gravity.tolist()],
        "analytic_ik": arm._ik is not None,
    }


def _table_spec(table: Table) -> dict[str, Any]:
    return {"x": list(table.x), "y": list(table.y), "z": float(table.z)}


def trainer_state(self) -> dict[str, Any]:
    """A trainer's state (``Trainer.state_dict``): configuration, arm and table, the learner's
    state, random stream, statistics, history and the run id."""
    st = self._stats
    return {
        "format": STATE_FORMAT,
        "run_id": self.run_id,
        "config": self.config.to_dict(),
        "arm": _arm_spec(self.arm),
        "table": _table_spec(self.table),
        "trial": self.trial,
        "learner": self.learner.state_dict(),
        "block_start": self._block.start,
        "stream_at_block_start": self._block.stream_state,
        "stream_now": self.stream.state(),
        "skipped": st.skipped.clone(),
        "since_eval": st.since_eval.clone(),
        "since_count": st.since_count,
        "since_saturated": None if st.since_saturated is None else st.since_saturated.clone(),
        "pending_eval": self._pending_eval,
        "history": [dict(h) for h in self.history],
        "diverged": self.diverged.clone(),
    }


def _single_lattice_state(trainer, learner: Any) -> Any:
    """A saved lattice state of a single run as the trainer's single lattice takes it: the states
    of earlier versions hold w, A, g with a member axis of 1, (1, R, ·); they are taken without it."""
    lattice = trainer.lattice
    if lattice is None or lattice.ensemble is not None or not isinstance(learner, Mapping):
        return learner
    shapes = {name: getattr(lattice, name).shape for name in ("w", "A", "g")}
    old = {name: x for name, x in learner.items() if name in shapes and isinstance(x, torch.Tensor)
           and x.shape == (1, *shapes[name])}  # fmt: skip
    return learner if not old else {**learner, **{name: x[0] for name, x in old.items()}}


def restore_trainer_state(self, state: dict[str, Any]) -> None:
    """``Trainer.load_state_dict``: continue from :func:`trainer_state`; refuses a state of
    another format, configuration, arm or table, or one that is incomplete or damaged. Nothing
    changes if it refuses. The lattice of a single run is taken with or without a member axis of
    1 (the shape earlier versions saved)."""
    if not isinstance(state, Mapping):
        raise ValueError(f"not a torch_ballistic trainer state: a {type(state).__name__}")
    if state.get("format") != STATE_FORMAT:
        raise ValueError(
            f"the state is of format {state.get('format')!r}; this version of torch_ballistic continues "
            f"states of format {STATE_FORMAT!r} only: run it again from the start"
        )
    missing = sorted(set(STATE_KEYS) - set(state))
    if missing:
        raise ValueError(f"not a torch_ballistic trainer state: missing {missing}")
    if TrainConfig.from_dict(state["config"]) != self.config:
        raise ValueError("the state was saved with another configuration than this trainer's")
    for what, saved, spec in (("arm", state["arm"], _arm_spec(self.arm)),
                              ("table", state["table"], _table_spec(self.table))):  # fmt: skip
        if saved != spec:
            raise ValueError(f"the state was saved with another {what} than this trainer's")
    state = {**state, "learner": _single_lattice_state(self, state["learner"])}
    check_trainer_state(self, state)  # every field, against the configuration and each other
    trial = int(state["trial"])
    if not 0 <= trial <= self.config.trials:
        raise ValueError(f"the state's trial {trial} is outside [0, {self.config.trials}]")
    E = self.config.ensemble
    for key in ("skipped", "since_eval"):
        x = state[key]
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != (E,):
            raise ValueError(f"the state's {key} must be a tensor of shape ({E},); got {x!r}")
    if not isinstance(state["history"], list) or not all(isinstance(h, dict) for h in state["history"]):
        raise ValueError("the state's history must be a list of dicts")
    # everything that can refuse is tried on copies first, so that a refusal changes nothing
    probe = copy.deepcopy(self.learner)
    try:
        probe.load_state_dict(state["learner"])
    except (RuntimeError, TypeError, KeyError, AttributeError, ValueError) as exc:
        raise ValueError(f"the state's learner does not fit this trainer's: {' '.join(str(exc).split())}") from exc
    stream = TrialStream(self.config.member_seeds(), self.table, self.config.block, self.dtype,
                         noise=self.stream.noise)  # fmt: skip
    try:
        stream.set_state(state["stream_at_block_start"])
        stream.set_state(state["stream_now"])
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"the state's random stream is not one of this trainer's: {exc}") from exc
    self.learner.load_state_dict(state["learner"])
    self.trial = trial
    self.run_id = str(state["run_id"])
    self.history = [dict(h) for h in state["history"]]
    self._stats = Statistics(
        skipped=state["skipped"].to(self.device).clone(),
        since_eval=state["since_eval"].to(self.device, self.dtype).clone(),
        since_count=int(state["since_count"]),
        counted_until=trial,
    )
    if self.saturating:
        self._stats.since_saturated = state["since_saturated"].to(self.device, self.dtype).clone()
    self._pending_eval = bool(state["pending_eval"])
    self.diverged = state["diverged"].to(device=self.device, dtype=torch.bool).clone()
    self._any_diverged = bool(self.diverged.any())
    start = int(state["block_start"])
    self.stream.set_state(state["stream_at_block_start"])
    at_start = self.stream.state()  # (the stream's own copy)
    self.stream.set_state(state["stream_now"])
    if start <= trial < start + self.config.block:
        # in a block: drawn again from the stream state at its start when the run goes on
        # (Trainer._redraw_block): loading computes no physics
        self._block = Block(start=start, stream_state=at_start)
        self._redraw = True
    else:
        # at the end of a block: the next one comes from the stream as it is now
        self._block = Block(start=trial, stream_state=self.stream.state())
        self._redraw = False
    self._stats.counted_until = trial
