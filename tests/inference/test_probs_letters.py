"""End to end: ProbS on the letters task and on words of real LASA handwriting (thesis §3.4.1)."""

import json

import numpy as np
import pytest
import torch

from pgm.inference.probs import ProbS, leave_one_out_log_likelihood
from pgm.cli import main
from pgm.metrics import ground_truth_scores
from pgm.metrics import adjusted_rand_index, boundary_f1, sample_labels
from pgm.segments import SegmentGraph
from pgm.sim.letters import WORDS
from pgm.sim.tasks import load_task


def _fit(task, method, pc=0.2, **kw):
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=pc) for x, c in zip(task.demos, task.candidates)]
    return ProbS(method, translation_invariant=task.translation_invariant, **kw).fit(task.demos, graphs), graphs


@pytest.mark.slow
def test_probs_beats_the_em_gmm_baseline_on_letters():
    # half of the words (each letter still in 14 of them) and one start instead of the three
    # of init="auto" and its merge moves: the claim is the method's, not the restarts'
    task = load_task("letters", seed=0, words=WORDS[::2])
    probs, graphs = _fit(task, "probs", init="annealed")
    base, _ = _fit(task, "em-gmm")
    scores = ground_truth_scores(probs, task)
    # the false candidates inside the letters are removed, with a handful of primitives, and
    # the primitives are the letters
    assert scores["boundary_f1"] >= 0.9
    assert scores["ari"] >= 0.9
    assert 3 <= probs.n_primitives <= 8
    # thesis Fig. 3.10 (left): fewer bits per demonstration than the baseline
    bits_probs = sum(probs.encoding_bits()) / len(task.demos)
    bits_base = sum(base.encoding_bits()) / len(task.demos)
    assert bits_probs < 0.5 * bits_base
    # every candidate stays a transition in the baseline
    assert [len(s) - 1 for s in base.segmentations] == [int(c.numel()) for c in task.candidates]
    # thesis Fig. 3.10 (right): a higher leave-one-out likelihood, under the thesis' score
    # (held-out word's own segments) and under its exact evidence
    for score in ("segments", "evidence"):
        loo = {name: leave_one_out_log_likelihood(task.demos, graphs, res.segmentations, translation_invariant=True,
                                                  score=score)
               for name, res in (("probs", probs), ("em-gmm", base))}
        assert loo["probs"] > loo["em-gmm"], (score, loo)


@pytest.mark.slow
def test_probs_on_held_out_style_words_through_the_cli(tmp_path, capsys):
    """A data file as a user brings it: other words, other writer variation, candidates given
    (unsorted, with the ends), no ground truth in the file; scored against the generator's."""
    g = torch.Generator().manual_seed(21)
    words = [WORDS[i] for i in torch.randperm(len(WORDS), generator=g)[:15].tolist()]
    task = load_task("letters", seed=21, words=words)
    cands = [np.concatenate([[x.shape[0] - 1], c.numpy()[::-1], [0]]) for x, c in zip(task.demos, task.candidates)]
    f = tmp_path / "words.npz"
    arrays = {f"demo_{i:03d}": 1e-2 * x.numpy() for i, x in enumerate(task.demos)}  # metres, not cm
    arrays.update({f"candidates_{i:03d}": c for i, c in enumerate(cands)})
    np.savez(f, **arrays)
    assert main(["segment", "--data", str(f), "--translation-invariant", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    found = [[s[0] for s in d["segments"][1:]] for d in res["demos"]]
    truth = [b.tolist() for b in task.true_boundaries]
    assert boundary_f1(found, truth, 3) >= 0.9
    letters = torch.cat([torch.tensor(["auy".index(ch) for ch in w]).repeat_interleave(
        torch.diff(torch.tensor([0, *b, x.shape[0]]))) for w, b, x in zip(words, truth, task.demos)])
    labels = torch.cat([sample_labels([tuple(s) for s in d["segments"]]) for d in res["demos"]])
    assert adjusted_rand_index(letters, labels) >= 0.85


def test_probs_segments_real_lasa_words_up_to_translation():
    task = load_task("lasa", seed=0, n_words=12)
    res, _ = _fit(task, "probs")
    scores = ground_truth_scores(res, task)
    assert scores["boundary_f1"] >= 0.9
    assert scores["ari"] >= 0.8
    assert res.n_primitives <= 6
