"""The pipeline's glue: naming learned primitives, sequences up to names, languages, refits."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError
from pgm.grammar import Grammar
from pgm.inference.pipeline import (check_sequences, equal_up_to_names, generic_names, language_equals,
                                    majority_names, refit_library)
from pgm.promp import Library, ProMP
from pgm.sim.demos import TICTACTOE_GRAMMAR, TICTACTOE_TURNS

F64 = torch.float64


def test_majority_names_vote_over_samples():
    # two demos of 10 samples; truth a|b at 5 in both; learned: primitive 1 covers [0,6), 0 covers [6,10)
    segs = [[(0, 6, 1), (6, 10, 0)], [(0, 4, 1), (4, 10, 0)]]
    names = majority_names(segs, [10, 10], [[5], [5]], [["a", "b"], ["a", "b"]], 3)
    # primitive 1: 6 + 4 samples, 9 of them 'a'; primitive 0: 4 + 6 samples, 9 'b'; primitive 2 unused
    assert names == ("b", "a", "unused_2")


def test_majority_names_disambiguate_a_shared_majority():
    segs = [[(0, 5, 0), (5, 10, 1)]]
    names = majority_names(segs, [10], [[8]], [["a", "b"]], 2)
    # both primitives are mostly 'a'; the one with more 'a' samples keeps the name
    assert names == ("a", "a_2")


def test_generic_names_follow_first_use():
    assert generic_names([[(0, 3, 2), (3, 5, 0)], [(0, 5, 2)]], 3) == ("p1", "p2", "p0")


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.sampled_from("abcd"), min_size=1, max_size=5), min_size=1, max_size=5),
       st.permutations(list("wxyz")))
def test_equal_up_to_names_is_renaming(seqs, perm):
    rename = dict(zip("abcd", perm))
    renamed = [[rename[s] for s in q] for q in seqs]
    assert equal_up_to_names(seqs, renamed)
    # merging two symbols that occur is not a renaming
    used = sorted({s for q in seqs for s in q})
    if len(used) >= 2:
        merged = [[used[0] if s == used[1] else s for s in q] for q in seqs]
        assert not equal_up_to_names(seqs, merged)


def test_language_equals_gr47_is_the_four_turns():
    g = Grammar.from_text(TICTACTOE_GRAMMAR)
    four = [t for t, _ in TICTACTOE_TURNS]
    assert language_equals(g, four)
    assert not language_equals(g, four[:3])  # GR 4.7 produces a fourth turn too
    assert not language_equals(g, four + [("home",)])  # and not this one
    two = Grammar.from_text("START -> pick_far close place_left open home [0.5] | pick_near close place_right open home [0.5]")
    assert not language_equals(two, four)


@settings(max_examples=25, deadline=None)
@given(st.text(alphabet="abcxyz_", min_size=1, max_size=6))
def test_check_sequences_names_the_unknown_primitive(name):
    lib = _library()
    if name in lib.names:
        check_sequences([(name,)], lib)
        return
    with pytest.raises(DataError, match=f"names primitive {name!r}, which is not in the library"):
        check_sequences([("up", name)], lib, "S.txt")


def _library():
    s = torch.linspace(0, 1, 20, dtype=F64).unsqueeze(-1)
    return Library((ProMP.fit([s, s * 1.1], n_basis=4), ProMP.fit([1 - s, 0.9 * (1 - s)], n_basis=4)), names=("up", "down"))


class _Result:
    def __init__(self, library, segmentations):
        self.library, self.segmentations, self.n_primitives = library, segmentations, len(library)


def test_refit_library_fits_absolute_segments():
    # segments at an offset: the refitted ProMP's mean lies at that offset (a shape-only fit would not)
    t = torch.linspace(0, 1, 21, dtype=F64).unsqueeze(-1)
    x = torch.cat([5 + t, 6 - t[1:]])  # up from 5 to 6, then down to 5
    res = _Result(_library(), [[(0, 20, 0), (20, 41, 1)]] * 3)
    lib = refit_library([x, x + 0.01, x - 0.01], res, ("up", "down"), n_basis=4)
    assert lib.names == ("up", "down")
    assert torch.allclose(lib["up"].mean(21)[:, 0], (5 + t)[:, 0], atol=0.02)
    assert torch.allclose(lib["down"].mean(21)[[0, -1], 0], torch.tensor([6.0, 5.0], dtype=F64), atol=0.05)


def test_demo_tasks_name_a_heuristic_that_finds_the_rests(tmp_path):
    from pgm.sim.demos import make_demos
    from pgm.sim.tasks import load_task_npz, save_task_npz

    task = make_demos("tictactoe", seed=2, n=6).with_candidates()
    hits = [int(((c[:, None] - b[None, :]).abs().min(0).values <= 3).sum()) for c, b in
            zip(task.candidates, task.true_boundaries)]
    assert sum(hits) >= 0.95 * sum(len(b) for b in task.true_boundaries)
    task = make_demos("tictactoe", seed=2, n=3, columns="board")
    save_task_npz(task, tmp_path / "d.npz")
    back = load_task_npz(tmp_path / "d.npz", find_candidates=True)
    assert back.true_labels == task.true_labels and back.heuristic == task.heuristic
    assert back.meta["probs"] == task.meta["probs"] and back.translation_invariant
    assert all(torch.equal(a, b) for a, b in zip(back.true_boundaries, task.true_boundaries))
    assert back.candidates is not None and len(back.candidates) == 3
    fields = [t["field"] % 3 for t in task.meta["turns"]]
    assert all((f in (0, 1)) if t["sequence"] in (2, 3) else (f in (1, 2)) for f, t in zip(fields, task.meta["turns"]))
