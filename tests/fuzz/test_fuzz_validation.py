"""One property per bad-input class fixed for issue 16 (validation gaps, seeds, the budget):
a valid value works, an invalid one raises a pgm.errors class -- never a raw exception, NaN or
a silently changed value."""

from __future__ import annotations

import argparse
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgm.errors import BudgetError, ConfigError, DataError, GrammarError, PgmError

from fuzzing import LOADER

F64 = torch.float64
_X = torch.linspace(0, 1, 12, dtype=F64)
DEMOS = [torch.stack([torch.sin(3 * _X + k), torch.cos(2 * _X + k)], 1) for k in range(4)]


def _promp():
    from pgm.promp import ProMP

    return ProMP.fit(DEMOS, 4)


P = _promp()


@LOADER
@given(st.floats(-3, 3, allow_nan=False) | st.sampled_from([math.nan, math.inf, -0.0, 1.0, 0.0]))
def test_step_log_prob_phases(z):
    zt = torch.tensor([z], dtype=F64)
    if 0.0 <= z <= 1.0:
        assert bool(torch.isfinite(P.step_log_prob(torch.zeros(1, 2, dtype=F64), zt)).all())
    else:
        with pytest.raises(DataError):
            P.step_log_prob(torch.zeros(1, 2, dtype=F64), zt)


@LOADER
@given(st.floats(-1e300, 1e300, allow_nan=False))
def test_log_prob_is_finite_or_refused(scale):
    x = torch.full((12, 2), scale, dtype=F64)
    try:
        lp = P.log_prob(x)
    except DataError:
        assert abs(scale) > 1e150
        return
    assert bool(torch.isfinite(lp))  # never NaN


@LOADER
@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2))
def test_obs_noise_must_be_positive_definite(a, b, c):
    from pgm.promp import ProMP

    m = torch.tensor([[a, b], [b, c]], dtype=F64)
    pd = int(torch.linalg.cholesky_ex(m)[1]) == 0
    try:
        ProMP.fit(DEMOS, 4, obs_noise=m)
    except DataError:
        assert not pd
        return
    assert pd


@pytest.mark.parametrize("dtype", [torch.complex64, torch.complex128])
def test_complex_input_is_refused(dtype):
    from pgm.promp import ProMP

    with pytest.raises(DataError, match="complex"):
        P.log_prob(DEMOS[0].to(dtype))
    with pytest.raises(DataError, match="complex"):
        ProMP.fit([d.to(dtype) for d in DEMOS], 4)


@LOADER
@given(st.integers(-5, 5) | st.floats(-3, 3) | st.booleans())
def test_sample_counts(n):
    from pgm.models.segmentation import sample_segmentations
    from pgm.segments import SegmentGraph

    g = SegmentGraph(8, [2, 5])
    ok = isinstance(n, int) and not isinstance(n, bool) and n >= 0
    for fn in (lambda: P.sample(n, 5), lambda: sample_segmentations(g, torch.zeros(g.n_segments, dtype=F64), n)):
        if ok:
            assert fn().shape[0] == n
        else:
            with pytest.raises(DataError):
                fn()


@LOADER
@given(st.text(max_size=6) | st.floats(allow_nan=True) | st.none())
def test_grammar_probability_values(value):
    from pgm.grammar import Grammar

    try:
        g = Grammar([("S", "a", value)], normalize=True)
    except GrammarError:
        return
    assert g.prob("S", ("a",)) == 1.0


@LOADER
@given(st.floats(-5, 50) | st.integers(-3, 50) | st.booleans())
def test_segment_graph_sizes(n):
    from pgm.segments import SegmentGraph

    try:
        g = SegmentGraph(n, [])
    except DataError:
        assert isinstance(n, bool) or n != int(n) or n < 2
        return
    assert g.n_samples == n  # never truncated


@LOADER
@given(st.integers(-3, 4) | st.floats(-1, 3) | st.booleans())
def test_kbest_and_probs_counts(k):
    from pgm.grammar import Grammar
    from pgm.inference.probs import ProbS
    from pgm.parse import earley

    forest = earley(Grammar.from_text("S -> S S [0.3] | a [0.7]"), ["a", "a", "a"])
    valid = isinstance(k, int) and not isinstance(k, bool)
    if valid and k >= 0:
        trees = forest.kbest(k)
        assert len(trees) == min(k, 2)
    else:
        with pytest.raises(ConfigError):
            forest.kbest(k)
    if k >= 1 and k == int(k):  # an integral value (1.0, True) is that many iterations
        assert ProbS(max_iter=k).max_iter == k
    else:
        with pytest.raises((ConfigError, TypeError)):
            ProbS(max_iter=k)


@LOADER
@given(st.integers(-2 ** 70, 2 ** 70))
def test_one_seed_rule(seed):
    from pgm.cli import SEED_MAX, seed_value

    if 0 <= seed <= SEED_MAX:
        assert seed_value(str(seed)) == seed
    else:
        with pytest.raises(argparse.ArgumentTypeError):
            seed_value(str(seed))


@LOADER
@given(st.integers(0, 2 ** 50), st.sampled_from(["", "K", "M", "G", "k", "m"]), st.integers(0, 2 ** 62))
def test_budget_sizes_and_checks(n, unit, request):
    from pgm.budget import budget_setting, check, parse_size

    text = f"{n}{unit}"
    if n == 0:
        with pytest.raises(ConfigError):
            parse_size(text)
        return
    size = parse_size(text)
    assert size == n * {"": 1, "K": 1024, "M": 1024 ** 2, "G": 1024 ** 3}[unit.upper()]
    with budget_setting(size):
        if request <= size:
            check(request, "x")
        else:
            with pytest.raises(BudgetError):
                check(request, "x")


@LOADER
@given(st.text(alphabet="abc=0123456789-+,", max_size=14), st.integers(1, 12))
def test_category_specs(spec, n_dof):
    from pgm.cli.induce import _parse_categories

    try:
        cats = _parse_categories(spec, n_dof)
    except PgmError:
        return
    assert all(0 <= d < n_dof for dofs in cats.values() for d in dofs)
