"""What ``ProbS()`` and ``pgm segment`` use without options (docs/segmentation-study.md says why):
the larger of the signal and the candidate temperature, which false candidates cannot lower
below the signal value, and G-means' normality test."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

from pgm.errors import DataError
from pgm.inference.gmeans import unimodal_pairs
from pgm.inference.probs import DEFAULT_STARTS, ProbS, auto_temperature, signal_temperature
from pgm.segments import SegmentGraph
from strokes import minimum_jerk_strokes

DT = torch.float64


def _strokes(n=5, L=40):
    # n minimum-jerk strokes of L samples, alternating direction (the speed dips to 0 between them)
    return minimum_jerk_strokes(n, L), L


def test_default_options():
    algo = ProbS()
    assert algo.temperature == "max" and algo.dip_alpha is None
    assert algo.init == "auto" and algo.auto_starts == DEFAULT_STARTS


def test_default_temperature_does_not_move_with_false_candidates():
    x, L = _strokes()
    true = SegmentGraph(x.shape[0], torch.arange(L, x.shape[0] - 1, L))
    # a false candidate in the middle of every stroke: the candidate-based value halves
    noisy = SegmentGraph(x.shape[0], torch.arange(L // 2, x.shape[0] - 1, L // 2))
    assert auto_temperature([noisy]) < 0.6 * auto_temperature([true])
    sparse = SegmentGraph(x.shape[0], torch.arange(2 * L, x.shape[0] - 1, 2 * L))  # every other stroke end
    kappas = [ProbS(n_basis=5, init="prior", max_iter=1).fit([x], [g]).history[0]["temperature"]
              for g in (true, noisy, sparse)]
    assert kappas[0] == kappas[1] == signal_temperature([x]) == pytest.approx(2 * L)
    # candidates sparser than the strokes: the candidate value is the larger one and is kept
    assert kappas[2] == auto_temperature([sparse]) > 1.5 * signal_temperature([x])


def test_pgm_segment_library_entry_uses_the_default_temperature():
    from pgm.inference.tasks import segment

    x, L = _strokes(n=4)
    res, graphs = segment([x], [torch.arange(L // 2, x.shape[0] - 1, L // 2)], n_basis=5, max_iter=1, init="prior")
    assert res.history[0]["temperature"] == max(signal_temperature([x]), auto_temperature(graphs))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 30), extra=st.integers(1, 5), p=st.integers(1, 4))
def test_unimodal_pairs_rejects_labels_of_another_length(n, extra, p):
    x = torch.zeros(n, p, dtype=DT)
    with pytest.raises(DataError, match="labels"):
        unimodal_pairs(x, torch.zeros(n + extra, dtype=torch.long))
    with pytest.raises(DataError, match="labels"):
        unimodal_pairs(x[0], torch.zeros(n, dtype=torch.long))  # points must be (N, P)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        unimodal_pairs(bad, torch.zeros(n, dtype=torch.long))
