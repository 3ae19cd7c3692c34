"""The exact multinomial test of game outcomes against the strategy's exact evaluation: a
brute-force oracle over every sequence of a few games, its level under the null hypothesis, its
power against another strategy, and bad input."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError
from pgm.sim import play

KEYS = ("win", "draw", "loss")
EXACT = {"win": 0.8324, "draw": 0.1536, "loss": 0.0140}


def _brute_force(counts, exact, n):
    """Sum, over all 3**n game sequences, the probability of those whose count vector is no more
    likely than the observed one's."""
    def pmf(c):
        return math.factorial(n) / math.prod(math.factorial(v) for v in c) * math.prod(
            exact[k] ** v for k, v in zip(KEYS, c))

    obs = pmf([counts[k] for k in KEYS])
    total = 0.0
    for seq in itertools.product(range(3), repeat=n):
        c = [seq.count(i) for i in range(3)]
        prob = math.prod(exact[KEYS[i]] for i in seq)
        if pmf(c) <= obs * (1 + 1e-9):
            total += prob
    return total


@pytest.mark.parametrize("exact", [EXACT, {"win": 0.5, "draw": 0.3, "loss": 0.2}, {"win": 0.6, "draw": 0.4, "loss": 0.0}])
def test_exact_test_equals_brute_force_over_all_game_sequences(exact):
    for n in (1, 3, 6):
        for w in range(n + 1):
            for d in range(n + 1 - w):
                counts = {"win": w, "draw": d, "loss": n - w - d}
                want = 0.0 if exact["loss"] == 0 and n - w - d > 0 else _brute_force(counts, exact, n)
                assert play.exact_outcome_test(counts, exact) == pytest.approx(want, abs=1e-9)


def test_exact_test_holds_its_level_and_rejects_another_strategy():
    """Under the null (counts drawn from the exact probabilities, fixed seed) a 5 % test rejects at
    most about 5 % of 400 samples of 100 games; counts of a weaker strategy are rejected."""
    g = torch.Generator().manual_seed(0)
    p = torch.tensor([EXACT[k] for k in KEYS], dtype=torch.float64)
    draws = torch.multinomial(p, 100 * 400, replacement=True, generator=g).reshape(400, 100)
    rejected = 0
    for row in draws:
        c = torch.bincount(row, minlength=3).tolist()
        rejected += play.exact_outcome_test(dict(zip(KEYS, c)), EXACT) < 0.05
    assert rejected / 400 <= 0.05 + 3 * math.sqrt(0.05 * 0.95 / 400)
    weaker = torch.tensor([0.6, 0.3, 0.1], dtype=torch.float64)
    c = torch.bincount(torch.multinomial(weaker, 100, replacement=True, generator=g), minlength=3).tolist()
    assert play.exact_outcome_test(dict(zip(KEYS, c)), EXACT) < 1e-3


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 30), min_size=3, max_size=3))
def test_exact_test_is_a_probability(c):
    p = play.exact_outcome_test(dict(zip(KEYS, c)), EXACT)
    assert 0.0 <= p <= 1.0


@settings(max_examples=30, deadline=None)
@given(st.integers(-5, -1), st.sampled_from(KEYS))
def test_negative_counts_are_rejected(v, key):
    counts = {"win": 3, "draw": 1, "loss": 0, key: v}
    with pytest.raises(DataError, match="negative"):
        play.exact_outcome_test(counts, EXACT)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1.0, 2.0, allow_nan=False), min_size=3, max_size=3).filter(
    lambda q: min(q) < 0 or abs(sum(q) - 1.0) > 1e-3))
def test_probabilities_that_are_not_a_distribution_are_rejected(q):
    with pytest.raises(DataError, match="probabilities"):
        play.exact_outcome_test({"win": 2, "draw": 1, "loss": 0}, dict(zip(KEYS, q)))
