"""ProbS end to end on chair assembly (§3.4.2): the four phases from six demonstrations."""

import pytest
import torch

from pgm.inference.probs import ProbS
from pgm.metrics import adjusted_rand_index, boundary_f1, sample_labels
from pgm.segments import SegmentGraph
from pgm.sim.tasks import load_task


@pytest.mark.slow
def test_probs_finds_the_chair_phases():
    t = load_task("chair", seed=0)
    graphs = [SegmentGraph(x.shape[0], c, transition_prob=0.2) for x, c in zip(t.demos, t.candidates)]
    rests = ProbS("probs", init="rests").fit(t.demos, graphs)
    truth = [b.tolist() for b in t.true_boundaries]
    assert boundary_f1(rests.boundaries(), truth, 3) >= 0.9
    assert rests.n_primitives == 4  # one primitive per phase
    true_segs = [list(zip([0, *b], [*b, x.shape[0]], range(4))) for x, b in zip(t.demos, truth)]
    ari = adjusted_rand_index(torch.cat([sample_labels(s) for s in true_segs]),
                              torch.cat([sample_labels(s) for s in rests.segmentations]))
    assert ari >= 0.9
    assert rests.start == "rests" == t.init  # the task names the start that suits it
