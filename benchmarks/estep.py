"""E-step of probabilistic segmentation: vectorised vs a per-segment loop, and cost against |C|.

    python benchmarks/estep.py --json            # about a minute
    python benchmarks/estep.py --json --quick    # smoke test, a few seconds
    python benchmarks/estep.py --json --translation   # adds the translation-invariance study

Cases:

* ``vectorised-vs-loop``: the E-step (all |A| x K segment log-likelihoods, forward-backward,
  segment marginals alpha_s) of :class:`models.segmentation.SegmentedTrajectory` against a
  straightforward implementation: a Python loop over segments and primitives calling
  ``ProMP.step_log_prob`` on each segment, then the forward and backward recursions of
  eq. 3.18-3.21 over segments in plain Python floats.  Both give the same alpha (checked).
* ``scaling``: E-step time against |C| for a fixed trajectory (T = 1000 samples, equally
  spaced candidates), without a maximum span (|C| up to 500: 125 751 segments and 42 million
  (segment, sample) pairs, scored in cache-sized chunks in a few seconds and a few hundred MB;
  sizes above 10 million pairs are timed once, without warm-up) and with ``max_skip=10`` (|C|
  up to 500); the fitted exponent is the least-squares slope of log time against log |C|, also
  for |A| and the number of pairs.  ``dp_s`` times the forward-backward recursion alone on a
  given table.  Reported as extra fields.

Both sides run single-threaded (``torch.set_num_threads(1)``).  "Ours" is a repeated E-step on
the same graph, as in EM (the graph-only index plan is cached on the graph after the first call).
"""

from __future__ import annotations

import argparse
import math
import time

import _common  # noqa: F401  (puts the repository on sys.path)
import torch

from _common import case, emit, median_time
from pgm.models.segmentation import SegmentedTrajectory, segment_marginals
from pgm.promp import Library, ProMP, RBFBasis
from pgm.segments import SegmentGraph

F64 = torch.float64


def random_library(K=3, D=2, B=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    promps = []
    for _ in range(K):
        a = 0.3 * torch.randn(D * B, D * B, dtype=F64, generator=g)
        promps.append(ProMP(RBFBasis(B), torch.randn(D * B, dtype=F64, generator=g),
                            a @ a.T + 0.01 * torch.eye(D * B, dtype=F64), 0.05 * torch.eye(D, dtype=F64)))
    return Library(tuple(promps))


def demo(T, n_cand, seed=0, D=2, random_candidates=True):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, T / 50, T, dtype=F64)
    x = torch.stack([torch.sin(t * (1 + d)) for d in range(D)], -1) + 0.05 * torch.randn(T, D, dtype=F64, generator=g)
    if random_candidates:
        cand = torch.sort(torch.randperm(T - 2, generator=g)[:n_cand] + 1).values
    else:
        cand = torch.linspace(0, T - 1, n_cand + 2).round().to(torch.long)[1:-1]
    return x, cand


def loop_estep(x, graph, library):
    """The straightforward E-step: one segment and one primitive at a time, scalar recursions."""
    lw = [math.log(float(w)) for w in library.weights]
    logf = []
    for s in range(graph.n_segments):
        a, b, e = int(graph.starts[s]), int(graph.stops[s]), int(graph.ends[s])
        z = (torch.arange(a, b, dtype=F64) - a) / (e - a)
        terms = [lw[k] + float(p.step_log_prob(x[a:b], z).sum()) for k, p in enumerate(library.promps)]
        m = max(terms)
        logf.append(float(graph.log_prior[s]) + m + math.log(sum(math.exp(v - m) for v in terms)))
    M = graph.n_boundaries - 1
    si, ei = graph.start_boundary.tolist(), graph.end_boundary.tolist()
    ending = [[] for _ in range(M + 1)]
    starting = [[] for _ in range(M + 1)]
    for s in range(len(logf)):
        ending[ei[s]].append(s)
        starting[si[s]].append(s)

    def lse(vals):
        m = max(vals)
        return m + math.log(sum(math.exp(v - m) for v in vals))

    fwd = [0.0] + [None] * M
    for j in range(1, M + 1):
        fwd[j] = lse([fwd[si[s]] + logf[s] for s in ending[j]])
    bwd = [None] * M + [0.0]
    for i in range(M - 1, -1, -1):
        bwd[i] = lse([bwd[ei[s]] + logf[s] for s in starting[i]])
    return [math.exp(fwd[si[s]] + logf[s] + bwd[ei[s]] - fwd[M]) for s in range(len(logf))]


def ours_estep(x, graph, library):
    return SegmentedTrajectory(graph, library).marginals(x)[0]


def slope(ns, ts):
    lx = [math.log(n) for n in ns]
    ly = [math.log(t) for t in ts]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def scaling(sizes, T, max_skip, lib, repeats):
    out = []
    for n in sizes:
        x, cand = demo(T, n, random_candidates=False)
        graph = SegmentGraph(T, cand, max_skip=max_skip)
        dist = SegmentedTrajectory(graph, lib)
        logf = torch.randn(graph.n_segments, dtype=F64)
        huge = int(graph.lengths.sum()) > 10_000_000  # seconds per E-step: one timed run
        full = median_time(lambda: dist.marginals(x), repeats=1 if huge else repeats, warmup=0 if huge else 1)
        dp = median_time(lambda: segment_marginals(graph, logf), repeats=5, warmup=1)
        out.append({"n_candidates": n, "n_segments": graph.n_segments,
                    "pairs": int(graph.lengths.sum()), "estep_s": full, "dp_s": dp})
    ns = [o["n_candidates"] for o in out]
    big = [i for i, n in enumerate(ns) if n >= 50] or list(range(len(ns)))
    return {"sizes": out,
            "exponent_estep": slope(ns, [o["estep_s"] for o in out]),
            "exponent_estep_C_ge_50": slope([ns[i] for i in big], [out[i]["estep_s"] for i in big]),
            "exponent_pairs": slope(ns, [o["pairs"] for o in out]),
            "exponent_segments": slope(ns, [o["n_segments"] for o in out]),
            "exponent_dp": slope(ns, [o["dp_s"] for o in out])}


# ---- translation-invariance study -----------------------------------------------------------

def _shape(name, u, scale):
    if name == "line":
        c = torch.stack([u, 0.2 * u], -1)
    elif name == "drop":
        c = torch.stack([u, -0.5 * u], -1)
    elif name == "arc":
        c = 0.5 * torch.stack([torch.sin(math.pi * u), 1 - torch.cos(math.pi * u)], -1)
    else:  # "wave"
        c = torch.stack([0.3 * torch.sin(2 * math.pi * u), u], -1)
    c = c * scale
    return c - c[0]


def _scale(name, g, lo=0.8, hi=1.5):
    if name == "line":  # lines come in many lengths, so half a line is also a line
        return float(torch.empty(1, dtype=F64).uniform_(lo, hi, generator=g))
    return (1 + 0.08 * torch.randn(2, dtype=F64, generator=g))


def _study_library(shapes, centre, g, noise):
    promps = []
    for name in shapes:
        trajs = []
        for _ in range(30):
            n = int(torch.randint(20 if name == "line" else 40, 71, (1,), generator=g))
            u = torch.arange(n + 1, dtype=F64) / n
            c = _shape(name, u, _scale(name, g, 0.3, 1.5)) + noise * torch.randn(n + 1, 2, dtype=F64, generator=g)
            if centre == "mean":
                c = c - c.mean(0)
            elif centre == "first":
                c = c - c[0]
            else:  # absolute positions, anywhere on the board
                c = c + 10 * torch.rand(2, dtype=F64, generator=g) - 5
            trajs.append(c)
        promps.append(ProMP.fit(trajs, n_basis=8, cov_reg=1e-6))
    return Library(tuple(promps))


def _study_word(shapes, g, noise, midpoints):
    """A continuous pen path of 4 strokes at a random place; candidates = true boundaries plus
    either 2 random false ones per stroke or each stroke's midpoint."""
    pos = 10 * torch.rand(2, dtype=F64, generator=g) - 5
    parts, bounds, cands, t = [], [], set(), 0
    for i in range(4):
        name = shapes[int(torch.randint(0, len(shapes), (1,), generator=g))]
        n = int(torch.randint(50, 71, (1,), generator=g))
        u = torch.arange(n + 1, dtype=F64) / n
        c = _shape(name, u, _scale(name, g))
        parts.append((c if i == 3 else c[:-1]) + pos)
        pos = pos + c[-1]
        if i:
            bounds.append(t)
            cands.add(t)
        if midpoints:
            cands.add(t + n // 2)
        else:
            for _ in range(2):
                cands.add(t + int(torch.randint(8, n - 8, (1,), generator=g)))
        t += n
    x = torch.cat(parts)
    return x + noise * torch.randn(x.shape, dtype=F64, generator=g), bounds, sorted(cands)


def _f1(pred, true):
    tp = len(set(pred) & set(true))
    if tp == 0:
        return 0.0
    p, r = tp / len(pred), tp / len(true)
    return 2 * p * r / (p + r)


def translation_study(n_demos=12, seed=0):
    """MAP boundary F1 and active transitions on synthetic pen paths at random places, for the
    offset-integrated likelihood, sample differences ("velocity"), naive first-sample
    subtraction and absolute positions, each with a library fitted to correctly segmented
    strokes centred the way the mode expects."""
    scenarios = {
        "distinct-strokes": (("drop", "arc", "wave"), False),
        "lines-and-arcs-midpoint-candidates": (("line", "arc"), True),
    }
    out = {}
    for sname, (shapes, mid) in scenarios.items():
        for noise in (0.001, 0.005, 0.02):
            g = torch.Generator().manual_seed(seed)
            libs = {"offset": _study_library(shapes, "mean", g, noise),
                    "first-sample": _study_library(shapes, "first", g, noise),
                    "absolute": _study_library(shapes, "abs", g, noise)}
            libs["velocity"] = libs["offset"]  # differences ignore the centring
            words = [_study_word(shapes, g, noise, mid) for _ in range(n_demos)]
            row = {"true_transitions": 3.0,
                   "candidates": sum(len(w[2]) for w in words) / n_demos}
            for mode, lib in libs.items():
                f1s, act = [], []
                for x, bounds, cands in words:
                    d = SegmentedTrajectory(SegmentGraph(x.shape[0], cands), lib,
                                            translation_invariant=False if mode == "absolute" else mode,
                                            offset_scale=5.0)
                    pred = [s[0] for s in d.map(x)[1:]]
                    f1s.append(_f1(pred, bounds))
                    act.append(len(pred))
                row[mode] = {"boundary_f1": sum(f1s) / n_demos, "active_transitions": sum(act) / n_demos}
            out[f"{sname} noise={noise}"] = row
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="smaller sizes (smoke test)")
    p.add_argument("--translation", action="store_true", help="add the translation-invariance study")
    args = p.parse_args()
    torch.set_num_threads(1)  # both sides single-threaded: stable figures on a shared machine
    lib = random_library()
    cases = []
    configs = [(150, 8)] if args.quick else [(400, 20), (600, 40)]
    for T, n in configs:
        x, cand = demo(T, n)
        graph = SegmentGraph(T, cand)
        a_loop = torch.tensor(loop_estep(x, graph, lib), dtype=F64)
        a_ours = ours_estep(x, graph, lib)
        err = float((a_loop - a_ours).abs().max())
        t_loop = median_time(lambda: loop_estep(x, graph, lib), repeats=1 if args.quick else 3, warmup=0)
        t_ours = median_time(lambda: ours_estep(x, graph, lib), repeats=10, warmup=1)  # ms each: more repeats
        cases.append(case(f"vectorised-vs-loop T={T} |C|={n} |A|={graph.n_segments} K=3", "per-segment loop",
                          t_loop, "vectorised", t_ours, max_abs_alpha_difference=err))
    T = 200 if args.quick else 1000
    no_span = [10, 20, 40] if args.quick else [10, 20, 50, 100, 200, 500]
    with_span = [10, 20, 40] if args.quick else [10, 20, 50, 100, 200, 500]
    rep = 1 if args.quick else 3
    extra = {"scaling_T": T,
             "scaling_no_max_span": scaling(no_span, T, None, lib, rep),
             "scaling_max_skip_10": scaling(with_span, T, 10, lib, rep),
             "device": "cpu", "threads": torch.get_num_threads()}
    if args.translation:
        extra["translation_study"] = translation_study()
    emit("estep", "seconds", cases, args, **extra)


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
