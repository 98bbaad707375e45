"""An ensemble split into chunks: their configurations, and their states merged back and sliced
out again equal the whole ensemble's run bit for bit (what a run on a cluster rests on)."""

from __future__ import annotations

import pytest
import torch
from helpers import assert_same

from torch_ballistic import chunks
from torch_ballistic.config import config_for
from torch_ballistic.training import Trainer

SMALL = dict(trials=90, shape=(6, 8), block=64, eval_every=30, figures_at=())


def test_the_chunks_cover_the_members_in_order_and_run_as_their_own_configurations():
    sweep = (("sigma_out_i", (0.5, 2.0)), ("alpha", (0.25, 1.0, 2.0)))
    cfg = config_for("ballistic", sweep=sweep, seeds=3, seed=7)
    labels, seeds = cfg.member_labels(), cfg.member_seeds()
    for size in (1, 2, 3, 4, 7, 18, 100):
        cs = chunks.split(cfg, size)
        assert [c.start for c in cs] == [0, *(c.stop for c in cs[:-1])] and cs[-1].stop == cfg.ensemble
        for c in cs:
            assert 1 <= c.size <= size and c.config.ensemble == c.size
            assert c.config.member_seeds() == seeds[c.start : c.stop]
            for k in range(c.size):  # the member's setting, by its values
                assert c.config.member_values("alpha")[k] == cfg.member_values("alpha")[c.start + k]
                assert c.config.member_values("sigma_out_i")[k] == cfg.member_values("sigma_out_i")[c.start + k]
            assert c.config.member_labels() == labels[c.start : c.stop]
    assert [c.size for c in chunks.split(cfg, 2)] == [2, 1] * 6  # a setting's 3 seeds: 2 + 1
    assert [c.size for c in chunks.split(cfg, 7)] == [6, 3] * 2  # whole settings along alpha: 2 + 1
    assert len(chunks.split(cfg, None, workers=3)) == 6  # about two chunks per worker: ⌈18 / 6⌉ = 3 members
    assert len(chunks.split(config_for("ballistic", seeds=5), 2)) == 3  # no sweep: seed ranges


@pytest.mark.parametrize("size, workers", [(0, 1), (1.5, 1), (True, 1), (2, 0)])
def test_bad_chunk_sizes_are_refused(size, workers):
    with pytest.raises(ValueError, match="must be an int >= 1"):
        chunks.split(config_for("ballistic", seeds=4), size, workers=workers)


CASES = {
    "map, a sweep": ("ballistic", dict(sweep=(("sigma_out_i", (0.5, 2.0)), ("alpha", (0.25, 1.0))), seeds=2)),
    "map on MuJoCo, learning g_r": (
        "gravity",
        dict(sweep=(("sigma_out_i", (0.5, 2.0)),), seeds=3, plant_directions=2, trials=60),
    ),  # fmt: skip
    "mlp": ("ballistic", dict(learner="mlp", seeds=3)),
    "lwr": ("ballistic", dict(learner="lwr", seeds=2, lwr_k=8, lwr_memory=50)),  # the ring wraps
    "linear readout, K swept": ("ballistic", dict(readout="linear", sweep=(("readout_k", (8.0, 12.0)),), seeds=2)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_chunks_merged_sliced_and_continued_equal_the_whole_run(case):
    """Half the run in chunks, merged; each chunk continued from its slice of the merged state;
    merged again: the whole ensemble's run, state and history, bit for bit, for every chunking."""
    preset, kw = CASES[case]
    cfg = config_for(preset, **{**SMALL, **kw})
    half = cfg.trials // 3 * 2 // 2
    whole = Trainer(cfg)
    template = whole.state_dict()
    whole.run()
    for size in (1, 2):  # single members (no member axis), and members of 2 and 1 where seeds=3
        cs = chunks.split(cfg, size)
        used = [Trainer(c.config).run(until=half) for c in cs]
        merged = chunks.merge_states(template, [tr.state_dict() for tr in used], [c.size for c in cs])
        assert merged["run_id"] == template["run_id"] and merged["trial"] == half
        finished = []
        for c, tr in zip(cs, used, strict=True):
            if c.start % 2:  # a trainer that ran on past the state takes it as a new one does
                tr.run(until=half + 7)
            else:
                tr = Trainer(c.config)
            tr.load_state_dict(chunks.member_slice(merged, tr.state_dict(), c.start, c.stop))
            finished.append(tr.run().state_dict())
        final = chunks.merge_states(template, finished, [c.size for c in cs])
        reference = whole.state_dict()
        assert_same(reference, {**final, "run_id": reference["run_id"]})
        Trainer(cfg).load_state_dict(final)  # and the whole ensemble's trainer takes it


def test_evaluations_merge_in_member_order():
    cfg = config_for("ballistic", **{**SMALL, "trials": 30}, seeds=3)
    whole = []
    Trainer(cfg).run(callback=lambda tr, ev: whole.append(ev))
    parts = []
    for c in chunks.split(cfg, 2):
        evs = []
        Trainer(c.config).run(callback=lambda tr, ev, evs=evs: evs.append(ev))
        parts.append(evs)
    for ev, pieces in zip(whole, zip(*parts, strict=True), strict=True):
        merged = chunks.merge_evaluations(pieces)
        assert_same(ev.record(), merged.record())
        assert torch.equal(ev.site_errors, merged.site_errors)
        assert_same(ev.schedule, merged.schedule)


def test_states_that_do_not_fit_together_are_refused():
    cfg = config_for("ballistic", **SMALL, seeds=2)
    template = Trainer(cfg).state_dict()
    a, b = (Trainer(c.config) for c in chunks.split(cfg, 1))
    a.run(until=30)
    b.run(until=60)
    with pytest.raises(ValueError, match="differ in trial|different numbers of evaluations"):
        chunks.merge_states(template, [a.state_dict(), b.state_dict()], [1, 1])
    with pytest.raises(ValueError, match="one size per state"):
        chunks.merge_states(template, [a.state_dict()], [1, 1])
    with pytest.raises(ValueError, match="are not members of an ensemble of 2"):
        chunks.member_slice(template, a.state_dict(), 1, 3)


def test_an_entry_that_grows_with_what_a_member_stored_is_padded_and_trimmed_back():
    """The MLP stores no trial whose reading was skipped, so its memory is as wide as its fullest
    member: chunks differ in width, the merge pads with zeros, a slice loads back as it was."""
    cfg = config_for("ballistic", **{**SMALL, "trials": 60}, learner="mlp", seeds=2)
    template = Trainer(cfg).state_dict()
    cs = chunks.split(cfg, 1)
    states = [Trainer(c.config).run(until=40).state_dict() for c in cs]
    first = states[0]["learner"]  # member 0 as if its last trial had been skipped: one stored trial fewer
    first["seen"], first["memory"] = [first["seen"][0] - 1], first["memory"][:, :-1].clone()
    merged = chunks.merge_states(template, states, [1, 1])
    memory = merged["learner"]["memory"]
    assert memory.shape[1] == states[1]["learner"]["memory"].shape[1] and not memory[0, -1].any()
    assert torch.equal(memory[1], states[1]["learner"]["memory"][0])
    whole = Trainer(cfg)
    whole.load_state_dict(merged)
    assert_same(whole.state_dict()["learner"], merged["learner"])
    for c, state in zip(cs, states, strict=True):
        tr = Trainer(c.config)
        tr.load_state_dict(chunks.member_slice(merged, tr.state_dict(), c.start, c.stop))
        assert_same(tr.state_dict()["learner"], state["learner"])
