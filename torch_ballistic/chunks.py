"""An ensemble split into chunks of members, and their states put back together.

The members of an ensemble are independent and seeded: member k of a sweep is the single run
of its setting and seed, bit for bit (``tests/test_sweeps.py``). So an ensemble can run as
several smaller ones, anywhere, and give the same numbers. A :class:`Chunk` is a contiguous
range of members whose own configuration is an ordinary one:

- the seeds ``a … b-1`` of one setting (the sweep's fields at that setting's values, as
  sweeps of one value each), or
- consecutive settings along the last swept field, with all their seeds.

:func:`split` cuts a configuration into such chunks, :func:`merge_states` puts the chunks'
trainer states (:meth:`Trainer.state_dict <torch_ballistic.training.Trainer.state_dict>`) back
into the state of the whole ensemble, :func:`member_slice` cuts a chunk's state out of the
whole one, and :func:`merge_evaluations` joins the chunks' evaluations of one trial. A merged
state loads into the whole ensemble's trainer as if it had run in one process.

Which entries of a state have a member axis is read from a template: the state of a trainer
of the whole ensemble (for merging) or of the chunk (for slicing). An entry whose leading
size is the ensemble's in the one and the chunk's in the other is per member; a chunk of one
member may hold it without that axis (a single lattice); anything else is shared by the
members and must be the same in every chunk.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from .config import TrainConfig
from .records import Evaluation

__all__ = ["Chunk", "split", "merge_states", "member_slice", "merge_evaluations", "OWN_KEYS"]

OWN_KEYS = ("format", "run_id", "config", "arm", "table")
"""The entries of a trainer state that belong to the trainer as a whole: taken from the template."""


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Members ``start … stop-1`` of an ensemble, and the configuration that runs them alone."""

    start: int
    stop: int
    config: TrainConfig

    @property
    def size(self) -> int:
        return self.stop - self.start


def _pieces(n: int, size: int) -> list[tuple[int, int]]:
    """[0, n) cut into ⌈n / size⌉ consecutive pieces of nearly equal length (each ≤ size)."""
    count = math.ceil(n / size)
    bounds = [round(k * n / count) for k in range(count + 1)]
    return list(itertools.pairwise(bounds))


def split(config: TrainConfig, size: int | None = None, *, workers: int = 1) -> list[Chunk]:
    """The ensemble of ``config`` as chunks of at most ``size`` members, in member order.

    Args:
        config: the whole run's configuration (a sweep, several seeds, or both).
        size: members per chunk at most; None: about two chunks per worker
            (⌈E / (2 workers)⌉ members each), so that the workers stay busy while
            one chunk waits.
        workers: the workers that will run the chunks (for the default ``size``).

    A chunk never mixes settings with seed ranges: where ``size`` is at most ``config.seeds``,
    each setting's seeds are cut into near-equal pieces; else a chunk holds whole settings,
    consecutive along the last swept field (at most ``size // seeds`` of them).
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    E, seeds = config.ensemble, config.seeds
    if size is None:
        size = max(1, math.ceil(E / (2 * workers)))
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ValueError(f"size (members per chunk) must be an int >= 1 or None, got {size!r}")
    sweeps = config.sweeps()
    chunks = []
    if size <= seeds or not sweeps:
        for index, setting in enumerate(config.settings()):
            sweep = tuple((f, (v,)) for f, v in setting.items())
            for a, b in _pieces(seeds, size):
                sub = dataclasses.replace(config, sweep=sweep, seed=config.seed + a, seeds=b - a)
                chunks.append(Chunk(index * seeds + a, index * seeds + b, sub))
        return chunks
    *outer, (last, values) = sweeps
    for index, fixed in enumerate(itertools.product(*(v for _, v in outer))):
        head = tuple((f, (v,)) for (f, _), v in zip(outer, fixed, strict=True))
        for a, b in _pieces(len(values), size // seeds):
            sub = dataclasses.replace(config, sweep=(*head, (last, tuple(values[a:b]))))
            first = (index * len(values) + a) * seeds
            chunks.append(Chunk(first, first + (b - a) * seeds, sub))
    return chunks


# ------------------------------------------------------------ states


def _same(parts: Sequence[Any], where: str) -> Any:
    first = parts[0]
    for p in parts[1:]:
        equal = torch.equal(p, first) if isinstance(first, torch.Tensor) and isinstance(p, torch.Tensor) else p == first
        if not equal:
            raise ValueError(f"the chunks' states differ in {where}, which the members share")
    return first


def _padded(x: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """x (n, …) with zeros after its own entries up to ``sizes`` in every dimension but the first."""
    if list(x.shape[1:]) == list(sizes):
        return x
    out = x.new_zeros((x.shape[0], *sizes))
    out[(slice(None), *(slice(0, k) for k in x.shape[1:]))] = x
    return out


def _merge(template: Any, parts: Sequence[Any], sizes: Sequence[int], where: str) -> Any:
    E = sum(sizes)
    if isinstance(template, Mapping):
        keys = list(template)
        for p in parts:
            if not isinstance(p, Mapping) or list(p) != keys:
                raise ValueError(f"the chunks' states hold other entries in {where} than the ensemble's")
        return type(template)((k, _merge(template[k], [p[k] for p in parts], sizes, f"{where}.{k}")) for k in keys)
    if isinstance(template, torch.Tensor):
        if not all(isinstance(p, torch.Tensor) for p in parts):
            raise ValueError(f"the chunks' states hold no tensor in {where}")

        def with_axis(p: torch.Tensor, n: int) -> torch.Tensor | None:  # p with the member axis, or None
            if p.dim() == template.dim() and p.shape[0] == n:
                return p
            return p.unsqueeze(0) if n == 1 and p.dim() == template.dim() - 1 else None  # a single member: no axis

        if template.dim() >= 1 and template.shape[0] == E:
            members = [with_axis(p, n) for p, n in zip(parts, sizes, strict=True)]
            if all(m is not None for m in members):
                if len({m.dim() for m in members}) != 1:
                    raise ValueError(f"the chunks' states hold {where} of different shapes")
                widest = [max(m.shape[d] for m in members) for d in range(1, template.dim())]
                # an entry whose size follows what the members stored (the MLP's stored trials: as wide as
                # its ensemble's fullest member, zeros beyond a member's own) is padded with zeros
                return torch.cat([_padded(m, widest) for m in members])
        return _same(parts, where)
    if isinstance(template, (list, tuple)):
        per_member = all(isinstance(p, (list, tuple)) and len(p) == n for p, n in zip(parts, sizes, strict=True))
        if len(template) == E and per_member:
            return type(template)(x for p in parts for x in p)
        if all(isinstance(p, (list, tuple)) and len(p) == len(template) for p in parts):
            return type(template)(
                _merge(t, [p[i] for p in parts], sizes, f"{where}[{i}]") for i, t in enumerate(template)
            )
        return _same(parts, where)
    return _same(parts, where)


def _merge_history(histories: Sequence[list[dict]]) -> list[dict]:
    """The chunks' histories as the ensemble's: in each evaluation, the lists over members
    joined in chunk order; everything else (the trial) the same in every chunk."""
    if len({len(h) for h in histories}) != 1:
        raise ValueError("the chunks' histories hold different numbers of evaluations")
    out = []
    for entries in zip(*histories, strict=True):
        keys = list(entries[0])
        merged = {}
        for key in keys:
            values = [e.get(key) for e in entries]
            if all(isinstance(v, list) for v in values):
                merged[key] = [x for v in values for x in v]
            else:
                merged[key] = _same(values, f"history[{len(out)}].{key}")
        out.append(merged)
    return out


def merge_states(template: Mapping[str, Any], states: Sequence[Mapping[str, Any]],
                 sizes: Sequence[int]) -> dict[str, Any]:  # fmt: skip
    """The state of the whole ensemble from its chunks' states (in member order).

    Args:
        template: a state of the whole ensemble's trainer (any trial: its shapes are read, its
            own entries :data:`OWN_KEYS`, the configuration, arm, table and run id, kept).
        states: the chunks' trainer states, all at the same trial.
        sizes: the chunks' member counts (summing to the ensemble's).

    Raises ValueError where the states do not fit together (another trial, another arm, an
    entry the members share that differs).
    """
    if not states or len(states) != len(sizes):
        raise ValueError(f"merge_states needs one size per state; got {len(states)} states and {len(sizes)} sizes")
    if len(states) == 1:
        return {**states[0], **{k: template[k] for k in OWN_KEYS}}
    for key in ("format", "arm", "table"):
        _same([template[key], *(s[key] for s in states)], key)
    out: dict[str, Any] = {}
    for key in template:
        if key in OWN_KEYS:
            out[key] = template[key]
        elif key == "history":
            out[key] = _merge_history([s[key] for s in states])
        else:
            out[key] = _merge(template[key], [s[key] for s in states], sizes, key)
    return out


def _slice(full: Any, template: Any, start: int, stop: int, E: int) -> Any:
    n = stop - start
    if isinstance(template, Mapping) and isinstance(full, Mapping):
        return type(full)((k, _slice(full[k], template[k], start, stop, E) if k in template else full[k])
                          for k in full)  # fmt: skip
    if isinstance(template, torch.Tensor) and isinstance(full, torch.Tensor):
        if full.dim() >= 1 and full.shape[0] == E:  # the chunk's own shape says which entries are per member
            if template.dim() == full.dim() and template.shape[0] == n:
                return full[start:stop].clone()
            if n == 1 and template.dim() == full.dim() - 1:
                return full[start].clone()
        return full
    if isinstance(template, (list, tuple)) and isinstance(full, (list, tuple)):
        if len(full) == E and len(template) == n:
            return type(full)(full[start:stop])
        if len(full) == len(template):
            return type(full)(_slice(f, t, start, stop, E) for f, t in zip(full, template, strict=True))
    return full


def member_slice(full: Mapping[str, Any], template: Mapping[str, Any], start: int, stop: int) -> dict[str, Any]:
    """Members ``start … stop-1`` of a whole ensemble's state, as the state of the chunk's own
    trainer, whose state ``template`` is (its entries :data:`OWN_KEYS` are kept)."""
    E = TrainConfig.from_dict(full["config"]).ensemble
    if not 0 <= start < stop <= E:
        raise ValueError(f"members {start} … {stop - 1} are not members of an ensemble of {E}")
    out: dict[str, Any] = {}
    for key in full:
        if key in OWN_KEYS:
            out[key] = template[key]
        elif key == "history":
            out[key] = [{k: (v[start:stop] if isinstance(v, list) else v) for k, v in entry.items()}
                        for entry in full[key]]  # fmt: skip
        else:
            out[key] = _slice(full[key], template[key], start, stop, E)
    return out


def merge_evaluations(evaluations: Sequence[Evaluation]) -> Evaluation:
    """The chunks' evaluations of one trial (in member order) as the ensemble's."""
    if not evaluations:
        raise ValueError("merge_evaluations needs at least one evaluation")
    values: dict[str, Any] = {}
    for f in dataclasses.fields(Evaluation):
        parts = [getattr(ev, f.name) for ev in evaluations]
        if f.name == "schedule":
            values[f.name] = {k: torch.cat([p[k].reshape(-1) for p in parts]) for k in parts[0]}
        elif all(p is None for p in parts):
            values[f.name] = None
        elif all(isinstance(p, torch.Tensor) for p in parts):
            values[f.name] = torch.cat(parts)
        else:
            values[f.name] = _same(parts, f"the evaluation's {f.name}")
    return Evaluation(**values)
