"""End to end: ProbS on the letters task and on words of real LASA handwriting (thesis §3.4.1)."""

import pytest
import torch

from inference.probs import ProbS
from pgm.cli.segment import ground_truth_scores
from pgm.segments import SegmentGraph
from sim.tasks import load_task


def _fit(task, method, pc=0.2):
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=pc) for x, c in zip(task.demos, task.candidates)]
    return ProbS(method, translation_invariant=task.translation_invariant).fit(task.demos, graphs), graphs


@pytest.mark.slow
def test_probs_beats_the_em_gmm_baseline_on_letters():
    task = load_task("letters", seed=0)
    probs, _ = _fit(task, "probs")
    base, _ = _fit(task, "em-gmm")
    scores = ground_truth_scores(probs, task)
    # the false candidates inside the letters are removed, with a handful of primitives
    assert scores["boundary_f1"] >= 0.9
    assert 3 <= probs.n_primitives <= 8
    # thesis Fig. 3.10 (left): fewer bits per demonstration than the baseline
    bits_probs = sum(probs.encoding_bits()) / len(task.demos)
    bits_base = sum(base.encoding_bits()) / len(task.demos)
    assert bits_probs < 0.5 * bits_base
    # every candidate stays a transition in the baseline
    assert [len(s) - 1 for s in base.segmentations] == [int(c.numel()) for c in task.candidates]


def test_probs_segments_real_lasa_words_up_to_translation():
    task = load_task("lasa", seed=0, n_words=12)
    res, _ = _fit(task, "probs")
    scores = ground_truth_scores(res, task)
    assert scores["boundary_f1"] >= 0.9
    assert scores["ari"] >= 0.8
    assert res.n_primitives <= 6
