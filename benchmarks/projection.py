"""Batched ridge projection (eq. 2.3) of many segments of mixed lengths vs a per-segment loop.

Cases (both sides measured in this process, median of a few repeats):

* ``project_segments`` of 10,000 segments (lengths 10..200, D = 7, B = 10) of one long
  trajectory, against a Python loop that projects one segment at a time (features + solve),
  and against a stronger loop that caches the projection matrix of each distinct length;
* the exact marginal ``ProMP.log_prob`` (Woodbury) of a T = 300, D = 3 trajectory against a
  dense ``torch.distributions.MultivariateNormal`` over the 900-dimensional vec(tau), the two
  sides timed alternately (:func:`_interleaved`).

Both sides run on one thread.  ``python benchmarks/projection.py --json`` (``--quick``: 1,000
segments, smaller T).
"""

from __future__ import annotations

import statistics
import time

from _common import case, emit, median_time, parse_args

import torch

from pgm.promp import ProMP, RBFBasis, project_segments

F64 = torch.float64


def _interleaved(slow, fast, rounds: int, inner: int) -> tuple[float, float]:
    """Median times of ``slow()`` and ``fast()``, measured alternately (``rounds`` rounds; in each,
    one ``slow()`` and the mean of ``inner`` back-to-back ``fast()`` calls), so that a change of
    the machine's load hits both sides alike.  The fast side is far below a millisecond: timed
    one call at a time, a single scheduler tick or page fault moved its median by several times
    (the ratio was 6.6x-53x between runs)."""
    slow(), fast()
    ts, tf = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        slow()
        t1 = time.perf_counter()
        for _ in range(inner):
            fast()
        t2 = time.perf_counter()
        ts.append(t1 - t0)
        tf.append((t2 - t1) / inner)
    return statistics.median(ts), statistics.median(tf)


def main():
    args = parse_args(__doc__.splitlines()[0])
    torch.set_num_threads(1)  # both sides on one thread: stable, laptop-like, no oversubscription
    n_seg = 1000 if args.quick else 10000
    d, b = 7, 10
    g = torch.Generator().manual_seed(0)
    x = torch.cumsum(torch.randn(50000, d, dtype=F64, generator=g), 0) * 0.1
    lengths = torch.randint(10, 201, (n_seg,), generator=g)
    starts = (torch.rand(n_seg, generator=g, dtype=F64) * (x.shape[0] - lengths).to(F64)).long()
    ends = starts + lengths - 1
    basis = RBFBasis(b)
    eye = torch.eye(b, dtype=F64)
    s_list, e_list = starts.tolist(), ends.tolist()

    def ours():
        return project_segments(x, starts, ends, basis)

    def loop():
        out = []
        for s, e in zip(s_list, e_list):
            phi = basis.basis(torch.linspace(0, 1, e - s + 1, dtype=F64))
            out.append(torch.linalg.solve(phi.T @ phi + 1e-6 * eye, phi.T @ x[s:e + 1]).T.reshape(-1))
        return torch.stack(out)

    def loop_cached():
        cache = {}
        out = []
        for s, e in zip(s_list, e_list):
            n = e - s + 1
            P = cache.get(n)
            if P is None:
                phi = basis.basis(torch.linspace(0, 1, n, dtype=F64))
                P = cache[n] = torch.linalg.solve(phi.T @ phi + 1e-6 * eye, phi.T)
            out.append((P @ x[s:e + 1]).T.reshape(-1))
        return torch.stack(out)

    ref = loop()
    got = ours()
    max_abs_err = float((ref - got).abs().max() / ref.abs().max())
    repeats = 3
    t_ours = median_time(ours, repeats=repeats)
    t_loop = median_time(loop, repeats=repeats, warmup=0)
    t_cached = median_time(loop_cached, repeats=repeats, warmup=0)
    cases = [
        case(f"project_segments, {n_seg} segments, lengths 10-200, D={d}, B={b}", "per-segment loop", t_loop,
             "batched project_segments", t_ours, max_rel_diff=max_abs_err),
        case(f"project_segments, {n_seg} segments (stronger baseline)", "loop with per-length cached solve",
             t_cached, "batched project_segments", t_ours),
    ]

    # exact joint marginal: Woodbury vs dense MVN
    T = 120 if args.quick else 300
    dd, bb = 3, 12
    basis2 = RBFBasis(bb)
    a = torch.randn(dd * bb, dd * bb, dtype=F64, generator=g)
    p = ProMP(basis2, torch.randn(dd * bb, dtype=F64, generator=g), a @ a.T / (dd * bb), 0.01 * torch.eye(dd, dtype=F64))
    traj = p.sample(1, T, generator=g)[0]

    def dense():
        phi = basis2.basis(torch.linspace(0, 1, T, dtype=F64))
        H = torch.einsum("de,tb->tdeb", torch.eye(dd, dtype=F64), phi).reshape(T * dd, dd * bb)
        cov = H @ p.cov_w @ H.T + torch.kron(torch.eye(T, dtype=F64), p.obs_cov)
        return torch.distributions.MultivariateNormal(H @ p.mean_w, covariance_matrix=cov).log_prob(traj.reshape(-1))

    lp_err = abs(float(dense()) - float(p.log_prob(traj)))
    t_dense, t_wood = _interleaved(dense, lambda: p.log_prob(traj), rounds=7, inner=20)
    cases.append(case(f"ProMP.log_prob, T={T}, D={dd}, B={bb} (TD={T * dd})", "dense MultivariateNormal",
                      t_dense, "Woodbury log_prob", t_wood, abs_diff=lp_err))
    emit("projection", "seconds", cases, args, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
