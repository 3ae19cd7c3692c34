"""§3.5 first-order transition tables over primitives, and continuity by conditioning."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pgm.errors import DataError
from pgm.models.transitions import STOP, TransitionTable, continuous_trajectory, mean_durations
from pgm.promp import Library, ProMP
from pgm.testing import assert_discrete_gof

F64 = torch.float64
DEMOS = [("a", "b"), ("a", "b", "a", "b"), ("b", "a", "b"), ("a", "b")]


def _brute_force(table, max_len):
    """Probability of every sequence up to ``max_len`` by the chain rule on raw counts."""
    out = {}
    C = table.counts
    idx = {n: i + 1 for i, n in enumerate(table.names)}
    for L in range(1, max_len + 1):
        for seq in itertools.product(table.names, repeat=L):
            ids = [0] + [idx[s] for s in seq] + [0]
            p = 1.0
            for a, b in zip(ids[:-1], ids[1:]):
                row = float(C[a].sum())
                p *= float(C[a, b]) / row if row else 0.0
            if p > 0:
                out[seq] = p
    return out


def test_counts_are_the_demonstrated_transitions():
    t = TransitionTable.fit(DEMOS)
    assert t.names == ("a", "b")
    # start: a three times, b once; a -> b always; b -> stop 4 of 6, b -> a 2 of 6
    assert t.counts.tolist() == [[0, 3, 1], [0, 0, 5], [4, 2, 0]]
    assert t.successors("a") == {"b": 1.0}
    assert t.successors("b") == pytest.approx({STOP: 4 / 6, "a": 2 / 6})


def test_log_prob_matches_brute_force_and_sums_to_one():
    t = TransitionTable.fit(DEMOS)
    exact = _brute_force(t, 9)
    for seq, p in exact.items():
        assert math.isclose(t.log_prob(seq), math.log(p), rel_tol=1e-12)
    assert t.log_prob(("b", "b")) == float("-inf")
    # the geometric tail beyond length 9 is small: the listed mass is almost all of it
    assert 0.97 < sum(exact.values()) <= 1.0 + 1e-12


def test_samples_follow_the_chain_and_include_new_orders():
    t = TransitionTable.fit(DEMOS)
    samples = t.sample(4000, torch.Generator().manual_seed(0))
    assert_discrete_gof(samples, _brute_force(t, 9))
    new = {s for s in samples} - set(DEMOS)
    assert ("b", "a", "b", "a", "b") in new  # never demonstrated, but the table allows it


@settings(max_examples=25, deadline=None)
@given(st.lists(st.lists(st.sampled_from("xyz"), min_size=1, max_size=5), min_size=1, max_size=6))
def test_rows_are_distributions(seqs):
    t = TransitionTable.fit(seqs)
    P = t.probs
    seen = t.counts.sum(1) > 0
    assert torch.allclose(P[seen].sum(1), torch.ones(int(seen.sum()), dtype=F64))
    for s in seqs:  # every demonstrated sequence is possible
        assert t.log_prob(s) > float("-inf")


@settings(max_examples=25, deadline=None)
@given(st.text(alphabet="xyz#", min_size=1, max_size=4))
def test_unknown_primitives_are_refused_by_name(name):
    t = TransitionTable.fit([("a", "b")])
    with pytest.raises(DataError, match="not a primitive"):
        t.log_prob((name,))
    with pytest.raises(DataError, match="not a primitive"):
        TransitionTable.fit([("a", name)], names=("a", "b"))


def _library():
    """Two primitives whose demonstrations start anywhere near their mean start and blend in."""
    g = torch.Generator().manual_seed(1)
    s = torch.linspace(0, 1, 40, dtype=F64).unsqueeze(-1)

    def demo(base):
        offset = 0.3 * torch.randn(1, 2, generator=g, dtype=F64)
        return base + offset * (1 - s) ** 2 + 0.005 * torch.randn(40, 2, generator=g, dtype=F64)

    up = [demo(torch.cat([s, s ** 2], 1)) for _ in range(20)]
    down = [demo(torch.cat([1 - s, 0.4 + 0.6 * (1 - s)], 1)) for _ in range(20)]  # ends 0.4 above up's start
    return Library((ProMP.fit(up, n_basis=6), ProMP.fit(down, n_basis=6)), names=("up", "down"))


def test_continuous_trajectory_has_no_jumps():
    lib = _library()
    seq = ("up", "down", "up")
    start = lib["up"].mean(30)[0] + torch.tensor([0.01, -0.01], dtype=F64)
    x, b = continuous_trajectory(lib, seq, 30, start=start)
    assert x.shape == (3 * 29 + 1, 2) and b.tolist() == [29, 58]
    assert torch.allclose(x[0], start, atol=1e-4)
    step = (x[1:] - x[:-1]).norm(dim=-1)
    # the largest step anywhere is that of a smooth movement, not a jump at a boundary ...
    assert float(step.max()) < 0.15
    # ... while the unconditioned means jump where "down" ends and "up" begins
    assert float((lib["down"].mean(30)[-1] - lib["up"].mean(30)[0]).norm()) > 0.15


def test_continuous_trajectory_refuses_unknown_names():
    with pytest.raises(DataError, match="'left' is not in the library"):
        continuous_trajectory(_library(), ("up", "left"), 10)


def test_sample_unseen_is_new_and_allowed_by_the_table():
    t = TransitionTable.fit(DEMOS)
    for seed in range(5):
        s = t.sample_unseen(DEMOS, torch.Generator().manual_seed(seed), length=5)
        assert s not in DEMOS and len(s) == 5 and t.log_prob(s) > float("-inf")
    # a table that can only repeat its one demonstration has nothing new to offer
    with pytest.raises(DataError, match="none of 64 sampled sequences is new"):
        TransitionTable.fit([("a", "b")]).sample_unseen([("a", "b")], torch.Generator().manual_seed(0), draws=64)


def test_mean_durations_are_the_segment_lengths_plus_the_shared_sample():
    segs = [[(0, 10, 0), (10, 30, 1)], [(0, 20, 0), (20, 25, 1)], [(0, 6, 1)]]
    assert mean_durations(segs, ("a", "b", "c")) == {"a": 16, "b": round((20 + 5 + 6) / 3) + 1}


def _partial_conditioning_oracle(promp, start, end, given):
    """Brute-force Gaussian conditioning of the weights on the start (all DoFs, phase 0) and on
    the DoFs ``given`` of the end (phase 1): the observation rows are built one DoF at a time."""
    D, B = promp.n_dof, promp.n_basis
    rows, ys = [], []
    for z, y, dofs in ((0.0, start, range(D)), (1.0, end, given)):
        phi = promp.basis.basis(torch.tensor([z], dtype=F64)).reshape(-1)
        for d in dofs:
            h = torch.zeros(D * B, dtype=F64)
            h[d * B:(d + 1) * B] = phi
            rows.append(h)
            ys.append(float(y[d]))
    H, y = torch.stack(rows), torch.tensor(ys, dtype=F64)
    S = H @ promp.cov_w @ H.T + 1e-10 * torch.eye(len(ys), dtype=F64)
    mean = promp.mean_w + promp.cov_w @ H.T @ torch.linalg.solve(S, y - H @ promp.mean_w)
    phi_all = promp.basis.basis(torch.linspace(0, 1, 25, dtype=F64))
    return torch.stack([phi_all @ mean[d * B:(d + 1) * B] for d in range(D)], -1)


def test_end_targets_condition_only_the_given_entries():
    """A target whose second entry is NaN fixes the first DoF's end and leaves the second to the
    primitive: the trajectory equals exact conditioning on the start and the first DoF's end only
    (brute force), the first DoF ends on the target and the second does not."""
    lib = _library()
    start = lib["up"].mean(25)[0] + torch.tensor([0.02, -0.01], dtype=F64)
    end = torch.tensor([0.7, float("nan")], dtype=F64)
    x, _ = continuous_trajectory(lib, ("up",), 25, start=start, targets=[end])
    oracle = _partial_conditioning_oracle(lib["up"], start, end, [0])
    assert torch.allclose(x, oracle, atol=1e-5)
    assert abs(float(x[-1, 0]) - 0.7) < 1e-5 and abs(float(x[-1, 1]) - 0.7) > 0.05
    # all-NaN and None are the same as no target; the next primitive starts at the target
    none, _ = continuous_trajectory(lib, ("up", "down"), 25, start=start)
    nan, _ = continuous_trajectory(lib, ("up", "down"), 25, start=start,
                                   targets=[torch.full((2,), float("nan")), None])
    assert torch.allclose(none, nan)
    two, b = continuous_trajectory(lib, ("up", "down"), 25, start=start, targets=[end, None])
    assert torch.allclose(two[int(b[0])], x[-1])


def test_cov_scale_widens_before_conditioning():
    """Scaling the weight covariance leaves the unconditioned mean alone and cancels under exact
    constraints; under a noisy end target (``target_var``) widening by ``c`` is the same as a ``c``
    times smaller target variance, so the primitive ends nearer the target."""
    lib = _library()
    plain = lib["up"].mean(25)
    x1, _ = continuous_trajectory(lib, ("up",), 25, cov_scale=4.0)
    assert torch.allclose(x1, plain)
    start = plain[0] + torch.tensor([0.1, 0.1], dtype=F64)
    a, _ = continuous_trajectory(lib, ("up",), 25, start=start)
    b, _ = continuous_trajectory(lib, ("up",), 25, start=start, cov_scale=9.0)
    assert torch.allclose(a, b, atol=1e-6)
    end = torch.tensor([0.6, 0.2], dtype=F64)
    wide, _ = continuous_trajectory(lib, ("up",), 25, start=start, targets=[end], target_var=1e-3, cov_scale=100.0)
    narrow, _ = continuous_trajectory(lib, ("up",), 25, start=start, targets=[end], target_var=1e-3)
    # Σ Hᵀ (H Σ Hᵀ + R)⁻¹ is unchanged by (cΣ, cR): widening by 100 = a 100 times surer target
    sure, _ = continuous_trajectory(lib, ("up",), 25, start=start, targets=[end], target_var=1e-5)
    assert torch.allclose(wide, sure, atol=1e-8)
    assert float((wide[-1] - end).norm()) < float((narrow[-1] - end).norm())


@given(st.sampled_from(["short", "long", "inf"]), st.floats(allow_nan=True, allow_infinity=True))
@settings(max_examples=25, deadline=None)
def test_bad_end_targets_and_scales_are_refused(kind, scale):
    lib = _library()
    bad = {"short": torch.zeros(1, dtype=F64), "long": torch.zeros(3, dtype=F64),
           "inf": torch.tensor([float("inf"), 0.0], dtype=F64)}[kind]
    with pytest.raises(DataError, match="end target 0"):
        continuous_trajectory(lib, ("up",), 10, targets=[bad])
    with pytest.raises(DataError, match="1 end targets for a sequence of 2"):
        continuous_trajectory(lib, ("up", "down"), 10, targets=[None])
    if not (math.isfinite(scale) and scale > 0):
        from pgm.errors import ConfigError

        with pytest.raises(ConfigError, match="cov_scale"):
            continuous_trajectory(lib, ("up",), 10, cov_scale=scale)
