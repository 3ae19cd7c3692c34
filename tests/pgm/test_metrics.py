"""Segmentation metrics against brute-force definitions."""

import itertools
import random

import pytest
import torch

from pgm.errors import DataError
from pgm.metrics import (active_transitions, adjusted_rand_index, boundaries, boundary_f1, boundary_scores,
                         encoding_bits, leave_one_out, sample_labels)


def test_encoding_bits_is_segments_times_ceil_log2():
    seg = [(0, 10, 0), (10, 20, 1), (20, 35, 2), (35, 40, 0)]
    assert encoding_bits(seg, 6) == 4 * 3
    assert encoding_bits(seg, 8) == 4 * 3
    assert encoding_bits(seg, 9) == 4 * 4
    assert encoding_bits(seg, 2) == 4
    assert encoding_bits(seg, 1) == 0
    assert active_transitions(seg) == 3
    assert boundaries(seg) == [10, 20, 35]
    with pytest.raises(DataError):
        encoding_bits(seg, 0)


def _brute_matching(pred, true, tol):
    """Largest one-to-one matching by trying every assignment of predictions to true boundaries."""
    best = 0
    for r in range(min(len(pred), len(true)), 0, -1):
        for ps in itertools.permutations(pred, r):
            for ts in itertools.combinations(true, r):
                if all(abs(p - t) <= tol for p, t in zip(ps, ts)):
                    return r
    return best


@pytest.mark.parametrize("seed", range(40))
def test_boundary_matching_is_maximal(seed):
    rng = random.Random(seed)
    pred = sorted(rng.sample(range(30), rng.randint(0, 5)))
    true = sorted(rng.sample(range(30), rng.randint(0, 5)))
    tol = rng.choice([0, 1, 2, 4])
    sc = boundary_scores([pred], [true], tol)
    assert sc["tp"] == _brute_matching(pred, true, tol)


def test_boundary_f1_example():
    pred = [[10, 22, 50], [5]]
    true = [[11, 50], [30]]
    sc = boundary_scores(pred, true, tolerance=2)
    assert sc["tp"] == 2 and sc["n_pred"] == 4 and sc["n_true"] == 3
    assert sc["precision"] == pytest.approx(0.5) and sc["recall"] == pytest.approx(2 / 3)
    assert boundary_f1(pred, true, 2) == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    # one prediction cannot match two true boundaries
    assert boundary_scores([[10]], [[9, 11]], 1)["tp"] == 1
    assert boundary_f1([[]], [[]]) == 1.0
    with pytest.raises(DataError):
        boundary_scores([[1]], [[1], [2]])


def _ari_pairs(a, b):
    """Hubert & Arabie's ARI from the four pair counts (an independent formula)."""
    n11 = n10 = n01 = n00 = 0
    for i, j in itertools.combinations(range(len(a)), 2):
        same_a, same_b = a[i] == a[j], b[i] == b[j]
        n11 += same_a and same_b
        n10 += same_a and not same_b
        n01 += same_b and not same_a
        n00 += not same_a and not same_b
    num = 2.0 * (n11 * n00 - n10 * n01)
    den = (n11 + n10) * (n10 + n00) + (n11 + n01) * (n01 + n00)
    return 1.0 if den == 0 else num / den


@pytest.mark.parametrize("seed", range(30))
def test_ari_matches_pair_counting(seed):
    rng = random.Random(seed)
    n = rng.randint(2, 25)
    a = [rng.choice("abc") for _ in range(n)]
    b = [rng.randint(0, rng.randint(0, 4)) for _ in range(n)]
    assert adjusted_rand_index(a, b) == pytest.approx(_ari_pairs(a, b), abs=1e-12)


def test_ari_properties():
    a = ["a", "a", "u", "u", "y", "y", "y"]
    assert adjusted_rand_index(a, [2, 2, 0, 0, 1, 1, 1]) == pytest.approx(1.0)
    assert adjusted_rand_index(a, torch.tensor([2, 2, 0, 0, 1, 1, 1])) == pytest.approx(1.0)
    assert adjusted_rand_index(a, [0, 1, 0, 1, 0, 1, 0]) < 0.2
    with pytest.raises(DataError):
        adjusted_rand_index([1, 2], [1])


def test_sample_labels():
    lab = sample_labels([(0, 3, 1), (3, 5, 0), (5, 9, 2)])
    assert lab.tolist() == [1, 1, 1, 0, 0, 2, 2, 2, 2]
    with pytest.raises(DataError):
        sample_labels([(0, 3, 1), (4, 6, 0)])


def test_leave_one_out_averages_held_out_scores():
    data = [1.0, 2.0, 4.0, 9.0]
    fit = lambda train: sum(data[j] for j in train) / len(train)  # noqa: E731
    score = lambda mean, i: -(data[i] - mean) ** 2  # noqa: E731
    expected = sum(-(data[i] - (sum(data) - data[i]) / 3) ** 2 for i in range(4)) / 4
    assert leave_one_out(4, fit, score) == pytest.approx(expected)
    with pytest.raises(DataError):
        leave_one_out(1, fit, score)


# --- scores against a task's ground truth, and of a ProMP ------------------------------------
class _Result:
    def __init__(self, segmentations):
        self.segmentations = segmentations

    def boundaries(self):
        return [boundaries(s) for s in self.segmentations]


class _Task:
    def __init__(self, demos, true_boundaries, true_labels, tolerance=2):
        self.demos, self.true_boundaries, self.true_labels, self.tolerance = demos, true_boundaries, true_labels, tolerance


def _truth():
    demos = [torch.zeros(30, 2), torch.zeros(20, 2)]
    bounds = [torch.tensor([10, 20]), torch.tensor([8])]
    labels = [["a", "b", "a"], ["b", "a"]]
    return _Task(demos, bounds, labels)


def test_ground_truth_scores_of_the_truth_itself_are_perfect():
    from pgm.metrics import ground_truth_scores

    task = _truth()
    exact = _Result([[(0, 10, 3), (10, 20, 5), (20, 30, 3)], [(0, 8, 5), (8, 20, 3)]])
    sc = ground_truth_scores(exact, task)
    assert sc["boundary_f1"] == sc["boundary_precision"] == sc["boundary_recall"] == 1.0
    assert sc["ari"] == pytest.approx(1.0) and sc["boundary_tolerance"] == 2


def test_ground_truth_scores_match_their_definitions():
    from pgm.metrics import ground_truth_scores

    task = _truth()
    # one boundary 3 samples off (outside tolerance 2), one missing, one label swapped
    res = _Result([[(0, 13, 0), (13, 30, 1)], [(0, 8, 1), (8, 20, 1)]])
    sc = ground_truth_scores(res, task)
    ref = boundary_scores([[13], [8]], [[10, 20], [8]], 2)
    assert (sc["boundary_precision"], sc["boundary_recall"], sc["boundary_f1"]) == (
        ref["precision"], ref["recall"], ref["f1"])
    truth = ["a"] * 10 + ["b"] * 10 + ["a"] * 10 + ["b"] * 8 + ["a"] * 12
    pred = [0] * 13 + [1] * 17 + [1] * 20
    assert sc["ari"] == pytest.approx(adjusted_rand_index(truth, pred))
    assert ground_truth_scores(res, task, tolerance=3)["boundary_precision"] == 1.0  # 13 is within 3 of 10
    assert ground_truth_scores(res, None) == {}


def test_promp_scores_tell_forwards_from_reversed():
    from pgm.metrics import promp_scores
    from pgm.promp import ProMP

    g = torch.Generator().manual_seed(0)
    z = torch.linspace(0, 1, 40, dtype=torch.float64)[:, None]
    demos = [torch.cat([z ** 2, torch.sin(3 * z)], 1) + 0.01 * torch.randn(40, 2, generator=g, dtype=torch.float64)
             for _ in range(6)]
    p = ProMP.fit(demos, n_basis=8)
    sc = promp_scores(demos, p, 8)
    assert 0.0 <= sc["coverage_2std"] <= 1.0
    assert sc["loo_loglik_per_sample"] > sc["loo_loglik_per_sample_reversed"]
    assert sc["loo_forward_beats_reverse"] == "6/6"
    with pytest.raises(DataError):
        promp_scores(demos[:1], p, 8)
