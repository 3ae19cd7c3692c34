"""SegmentGraph: segment enumeration, spans, prior (eq. 3.8), neighbours, limits, validation."""

import itertools
import math

import pytest
import torch

from pgm import SegmentGraph
from pgm.errors import ConfigError, DataError


def brute_segments(T, cands, max_span=None, max_skip=None):
    b = [0, *cands, T - 1]
    out = set()
    for i, j in itertools.combinations(range(len(b)), 2):
        ok = j == i + 1 or ((max_span is None or b[j] - b[i] <= max_span)
                            and (max_skip is None or j - i - 1 <= max_skip))
        if ok:
            out.add((b[i], b[j], j - i - 1))
    return out


@pytest.mark.parametrize("cands", [[], [3], [2, 5, 9, 14], list(range(1, 19))])
def test_all_segments_and_count(cands):
    g = SegmentGraph(20, cands)
    n = len(cands)
    assert g.n_segments == (n + 1) * (n + 2) // 2
    got = {(int(a), int(b), int(c)) for a, b, c in zip(g.starts, g.ends, g.spans)}
    assert got == brute_segments(20, cands)
    # half-open except the last: stops = ends, or T for segments ending at the final boundary
    last = g.ends == 19
    assert torch.equal(g.stops, torch.where(last, torch.full_like(g.ends, 20), g.ends))
    assert torch.equal(g.lengths, g.stops - g.starts)


@pytest.mark.parametrize("max_span, max_skip", [(6, None), (None, 1), (9, 2), (1, None)])
def test_limits(max_span, max_skip):
    cands = [2, 5, 6, 9, 14, 17]
    g = SegmentGraph(20, cands, max_span=max_span, max_skip=max_skip)
    got = {(int(a), int(b), int(c)) for a, b, c in zip(g.starts, g.ends, g.spans)}
    assert got == brute_segments(20, cands, max_span, max_skip)


def test_prior_eq_3_8():
    g = SegmentGraph(30, [4, 9, 15, 22], transition_prob=0.3)
    expected = torch.tensor([(0.7 ** int(c)) * 0.3 for c in g.spans], dtype=torch.float64)
    torch.testing.assert_close(torch.exp(g.log_prior), expected, rtol=1e-12, atol=0)
    assert g.log_prior.dtype == torch.float64
    # normalised Bernoulli prior over the candidates
    for mask in itertools.product([False, True], repeat=4):
        segs = g.segmentation_from_active(torch.tensor(mask))
        k = sum(mask)
        assert math.isclose(float(g.log_prior_of(segs)), k * math.log(0.3) + (4 - k) * math.log(0.7), rel_tol=1e-12)


def test_predecessors_successors_and_index():
    cands = [3, 7, 12]
    g = SegmentGraph(16, cands, max_skip=1)
    b = g.boundaries.tolist()
    assert b == [0, 3, 7, 12, 15]
    for s in range(g.n_segments):
        i, j = int(g.start_boundary[s]), int(g.end_boundary[s])
        assert g.segment_index(i, j) == s
        preds = {int(p) for p in g.predecessors(s)}
        assert preds == {p for p in range(g.n_segments) if int(g.end_boundary[p]) == i}
        succ = {int(q) for q in g.successors(s)}
        assert succ == {q for q in range(g.n_segments) if int(g.start_boundary[q]) == j}
    assert {int(s) for s in g.first_segments} == {s for s in range(g.n_segments) if int(g.starts[s]) == 0}
    assert {int(s) for s in g.last_segments} == {s for s in range(g.n_segments) if int(g.ends[s]) == 15}
    with pytest.raises(KeyError):
        g.segment_index(0, 3)  # skips two candidates


def test_segmentation_round_trip():
    g = SegmentGraph(25, [4, 8, 13, 20])
    for mask in itertools.product([False, True], repeat=4):
        m = torch.tensor(mask)
        segs = g.segmentation_from_active(m)
        assert torch.equal(g.active_from_segments(segs), m)
        assert int(g.starts[segs[0]]) == 0 and int(g.stops[segs[-1]]) == 25
        assert torch.equal(g.starts[segs[1:]], g.ends[segs[:-1]])
    assert g.segmentation_from_active([8, 20]).tolist() == g.segmentation_from_active(
        torch.tensor([False, True, False, True])).tolist()
    with pytest.raises(DataError):
        g.segmentation_from_active([9])


def test_immutable_and_validation():
    g = SegmentGraph(10, [3])
    with pytest.raises(AttributeError):
        g.candidates = torch.tensor([4])
    with pytest.raises(DataError, match="sorted"):
        SegmentGraph(10, [5, 3])
    with pytest.raises(DataError, match="sorted"):
        SegmentGraph(10, [3, 3])
    with pytest.raises(DataError, match="interior"):
        SegmentGraph(10, [0, 4])
    with pytest.raises(DataError, match="interior"):
        SegmentGraph(10, [4, 9])
    with pytest.raises(DataError, match="too short"):
        SegmentGraph(1, [])
    with pytest.raises(DataError, match="integer"):
        SegmentGraph(10, [2.5])
    with pytest.raises(ConfigError):
        SegmentGraph(10, [3], transition_prob=1.0)
    with pytest.raises(ConfigError):
        SegmentGraph(10, [3], max_span=0)
