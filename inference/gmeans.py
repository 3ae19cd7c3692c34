"""G-means (Hamerly & Elkan 2003): k-means that learns k by testing clusters for normality.

Starting from one centre (or from warm-start labels), every cluster is tentatively split in two
along its principal direction (children ``c ± s·sqrt(2λ/π)``, refined by 2-means on the
cluster).  The cluster's points are projected on the line joining the two children and the
projection is tested for normality with the Anderson-Darling statistic, corrected for the
estimated mean and variance as Hamerly & Elkan do, ``A*² = A²(1 + 4/n − 25/n²)``.  A cluster
whose projection is not Gaussian at significance ``alpha`` (their choice: 1e-4, critical value
≈ 1.8692) is replaced by its two children; then k-means runs on all points, and the process
repeats until no cluster splits.  ProbS uses it to choose the library size K and the initial
labels of the weighted EM-GMM (Algorithm 1, M-step 2).

Per-sample weights.  In ProbS, G-means runs on the segments of the current most probable
segmentation (THESIS-NOTES), i.e. with unit weights, so the standard test applies.  When
weights are given anyway (e.g. posterior segment probabilities α_s), we use

* weighted means for the k-means centres and the principal direction (the M-step of weighted
  k-means, the same statistics as the weighted EM-GMM of eq. 3.25), and
* the Anderson-Darling statistic of the *weighted* empirical CDF,
  ``A² = n_eff ∫ (F_w(x) − Φ(x))² / (Φ(x)(1 − Φ(x))) dΦ(x)``, integrated exactly between the
  sorted sample points, with ``n_eff = (Σ w)² / Σ w²`` (Kish's effective sample size) in the
  statistic and in the small-sample correction.

Why: ``F_w`` is the natural estimate of the distribution when samples count in proportion to
their weights, and the integral is exactly the classical A² when all weights are equal (the
tests check it against :func:`scipy.stats.anderson`).  Using ``Σ w`` as the sample size would
let many barely-probable segments (α ≈ 0.01 each) pass for strong evidence, or a few highly
weighted ones for much more evidence than they are; ``n_eff`` is the number of equally weighted
samples carrying the same information about a mean, so the test's power — and its false-split
rate at ``alpha`` — matches the unweighted test on that many points.  Weighted data with
``n_eff`` below ``min_size`` is never split.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from pgm.errors import DataError
from pgm.history import History


# ---------------------------------------------------------------------------------------------
# k-means


def _weighted_centres(x, w, labels, k, old=None):
    one_hot = torch.nn.functional.one_hot(labels, k).to(x.dtype) * w[:, None]  # (N, K)
    mass = one_hot.sum(0)
    centres = (one_hot.T @ x) / mass.clamp_min(1e-300)[:, None]
    if old is not None:
        empty = mass <= 0
        centres[empty] = old[empty]
    return centres, mass


def _kmeanspp(x, w, k, generator):
    n = x.shape[0]
    first = int(torch.multinomial(w / w.sum(), 1, generator=generator))
    centres = [x[first]]
    d2 = ((x - centres[0]) ** 2).sum(-1)
    for _ in range(1, k):
        p = w * d2
        if float(p.sum()) <= 0:
            break
        idx = int(torch.multinomial(p / p.sum(), 1, generator=generator))
        centres.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(-1))
    return torch.stack(centres)


def kmeans(x: torch.Tensor, k: int | torch.Tensor, *, sample_weight: torch.Tensor | None = None,
           max_iter: int = 100, generator: torch.Generator | None = None):
    """Weighted Lloyd k-means.

    ``k`` is the number of clusters (k-means++ seeding with ``generator``; ``None``: a fresh
    generator seeded 0, so the result never depends on torch's global random state) or a
    (K, P) tensor of initial centres.  Returns ``(centres (K, P), labels (N,))``; a centre
    that loses all its points keeps its position.
    """
    x = torch.as_tensor(x, dtype=torch.float64)
    w = torch.ones(x.shape[0], dtype=torch.float64) if sample_weight is None else \
        torch.as_tensor(sample_weight, dtype=torch.float64)
    if isinstance(k, torch.Tensor):
        centres = k.to(torch.float64).clone()
    else:
        if k < 1:
            raise DataError("k-means needs k >= 1")
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        centres = _kmeanspp(x, w, min(int(k), x.shape[0]), generator)
    labels = None
    for _ in range(max_iter):
        d2 = torch.cdist(x, centres) ** 2
        new = d2.argmin(-1)
        if labels is not None and bool((new == labels).all()):
            break
        labels = new
        centres, _ = _weighted_centres(x, w, labels, centres.shape[0], old=centres)
    if labels is None:  # max_iter == 0
        labels = (torch.cdist(x, centres) ** 2).argmin(-1)
    return centres, labels


# ---------------------------------------------------------------------------------------------
# Anderson-Darling


def effective_sample_size(w: torch.Tensor) -> float:
    """Kish's effective sample size ``(Σ w)² / Σ w²``."""
    w = torch.as_tensor(w, dtype=torch.float64)
    return float(w.sum() ** 2 / (w * w).sum())


def anderson_darling(z: torch.Tensor, sample_weight: torch.Tensor | None = None,
                     standardize: bool = True) -> float:
    """Anderson-Darling statistic A² of samples z (N,) against the standard normal.

    With ``standardize`` the samples are first centred and scaled by their (weighted) mean and
    standard deviation (``ddof = 1``, or its Kish analogue with weights), as in the composite
    test of normality.  With weights, the statistic of the weighted empirical CDF scaled by the
    effective sample size (see the module docstring); equal weights give the classical A².
    """
    z = torch.as_tensor(z, dtype=torch.float64).flatten()
    n = z.shape[0]
    w = torch.ones(n, dtype=torch.float64) if sample_weight is None else \
        torch.as_tensor(sample_weight, dtype=torch.float64).flatten()
    keep = w > 0
    z, w = z[keep], w[keep]
    if z.shape[0] < 2:
        raise DataError("the Anderson-Darling test needs at least two weighted samples")
    n_eff = effective_sample_size(w)
    p = w / w.sum()
    if standardize:
        mean = (p * z).sum()
        var = (p * (z - mean) ** 2).sum() * n_eff / (n_eff - 1.0)
        if float(var) <= 0:
            return math.inf
        z = (z - mean) / var.sqrt()
    order = torch.argsort(z)
    z, p = z[order], p[order]
    log_u = torch.special.log_ndtr(z)  # log Φ(z_i)
    log_1mu = torch.special.log_ndtr(-z)  # log (1 - Φ(z_i))
    u = torch.exp(log_u)
    c = torch.cumsum(p, 0)[:-1]  # ECDF value on (z_i, z_{i+1})
    # ∫ (c-u)²/(u(1-u)) du = c² ln u - (1-c)² ln(1-u) - u  between consecutive points
    mid = c * c * (log_u[1:] - log_u[:-1]) - (1 - c) ** 2 * (log_1mu[1:] - log_1mu[:-1]) - (u[1:] - u[:-1])
    first = -log_1mu[0] - u[0]  # ∫_0^{u_1} u/(1-u) du
    last = -log_u[-1] - (1 - u[-1])  # ∫_{u_n}^1 (1-u)/u du
    return float(n_eff * (first + mid.sum() + last))


def ad_corrected(a2: float, n: float) -> float:
    """Hamerly & Elkan's small-sample correction ``A*² = A²(1 + 4/n − 25/n²)``."""
    return a2 * (1.0 + 4.0 / n - 25.0 / (n * n))


def ad_pvalue(a_star: float) -> float:
    """Approximate p-value of the corrected statistic for the composite normal test
    (mean and variance estimated; D'Agostino & Stephens 1986, Table 4.9)."""
    a = a_star
    if a >= 0.6:
        return math.exp(1.2937 - 5.709 * a + 0.0186 * a * a)
    if a >= 0.34:
        return math.exp(0.9177 - 4.279 * a - 1.38 * a * a)
    if a >= 0.2:
        return 1.0 - math.exp(-8.318 + 42.796 * a - 59.938 * a * a)
    return 1.0 - math.exp(-13.436 + 101.14 * a - 223.73 * a * a)


# Hamerly & Elkan's tabulated critical value for their alpha; other levels invert ad_pvalue.
_TABLE = {1e-4: 1.8692}


def ad_critical_value(alpha: float) -> float:
    """The corrected statistic above which normality is rejected at level ``alpha``:
    Hamerly & Elkan's 1.8692 for α = 1e-4, else the root of :func:`ad_pvalue` (which gives
    ≈ 1.851 at 1e-4: the approximation is within 1 % of the table)."""
    if not 0.0 < alpha < 0.5:
        raise DataError("alpha must lie in (0, 0.5)")
    if alpha in _TABLE:
        return _TABLE[alpha]
    lo, hi = 0.2, 50.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if ad_pvalue(mid) > alpha:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def dip_pvalue(z: torch.Tensor) -> float:
    """p-value of Hartigan & Hartigan's dip test of unimodality for samples z (N,) (the
    ``diptest`` package's tabulated null distribution of the uniform, the least favourable
    unimodal case); small values mean more than one mode."""
    import diptest

    z = torch.as_tensor(z, dtype=torch.float64).flatten()
    if z.shape[0] < 4:
        return 1.0
    return float(diptest.diptest(z.numpy())[1])


# ---------------------------------------------------------------------------------------------
# G-means


@dataclass(frozen=True)
class GMeansResult:
    """``centres (K, P)``, ``labels (N,)``, ``k``; ``history``: a :class:`pgm.history.History`
    with ``round`` and ``n_components`` (K after that round of split tests); ``split_tests``: one
    dict per split test (``round``, cluster size ``n``, ``n_eff``, the corrected statistic ``stat``
    of its least Gaussian direction and the critical value ``crit``, ``dip_p`` (the dip test's
    p-value of that direction, where the dip test ran), ``minority`` (points of the smaller child)
    and ``split``), for studies of why a cluster did or did not split."""

    centres: torch.Tensor
    labels: torch.Tensor
    history: History = field(default_factory=History)
    split_tests: tuple = ()

    @property
    def k(self) -> int:
        return int(self.centres.shape[0])


def _split_test(x, w, centre, alpha, min_size, n_directions, dip_alpha=None, record=None):
    """Try to split one cluster; return the two children or None if it looks Gaussian.
    ``record`` (a dict), if given, receives what the test saw (see :class:`GMeansResult`).

    Hamerly & Elkan initialise the two children along the principal direction only.  When the
    dominant variance of a cluster is a continuous one (e.g. the size of handwritten strokes)
    and the bimodality lies in a minor direction, that test never fires.  We therefore try the
    ``n_directions`` leading principal directions (those with at least 1 % of the top
    variance), keep the one whose projection is least Gaussian, and control the family-wise
    false-split rate with a Bonferroni correction (each test at ``alpha / m``).  With
    ``n_directions=1`` this is exactly Hamerly & Elkan's test.

    ``dip_alpha`` (the variant-invariant split, "dip-means" after Kalogeratos & Likas 2012):
    a direction also has to be *multimodal*, by Hartigan's dip test of unimodality at
    ``dip_alpha / m`` on the (unweighted) projection.  A continuous variation of one movement
    (a larger or slower swing, a wider letter) spreads the projection into a non-Gaussian but
    unimodal shape, which the normality test alone splits into variants; two different
    movements leave a gap between them, which both tests see.
    """
    n_eff = effective_sample_size(w)
    if x.shape[0] < 3 or n_eff < min_size:
        return None
    p = w / w.sum()
    diff = x - centre
    cov = (p[:, None] * diff).T @ diff
    evals, evecs = torch.linalg.eigh(cov)
    evals, evecs = evals.flip(0), evecs.flip(1)
    if float(evals[0]) <= 1e-300:
        return None
    m = max(1, min(int(n_directions), int((evals >= 0.01 * evals[0]).sum())))
    crit = ad_critical_value(alpha / m)
    best, best_stat = None, -math.inf
    seen = {"stat": -math.inf, "crit": crit, "dip_p": None, "minority": 0}
    for i in range(m):
        step = evecs[:, i] * torch.sqrt(2.0 * evals[i].clamp_min(0) / math.pi)
        children, lab = kmeans(x, torch.stack([centre + step, centre - step]), sample_weight=w)
        if int(lab.min()) == int(lab.max()):
            continue
        v = children[0] - children[1]
        vv = float(v @ v)
        if vv <= 0:
            continue
        proj = (x @ v) / vv
        a2 = anderson_darling(proj, w)
        stat = ad_corrected(a2, n_eff) if math.isfinite(a2) else math.inf
        dip_p = dip_pvalue(proj) if dip_alpha is not None and stat > crit else None
        if stat > seen["stat"]:
            seen.update(stat=stat, dip_p=dip_p, minority=int(torch.bincount(lab, minlength=2).min()))
        if dip_p is not None and dip_p >= dip_alpha / m:
            continue  # not Gaussian, but one mode: a continuous variant, not two clusters
        if stat > best_stat:
            best, best_stat = children, stat
    if record is not None:
        record.update(n=int(x.shape[0]), n_eff=n_eff, **seen, split=best is not None and best_stat > crit)
    if best is not None and best_stat > crit:
        return best
    return None


def gmeans(x: torch.Tensor, sample_weight: torch.Tensor | None = None, *, alpha: float = 1e-4,
           init_labels: torch.Tensor | None = None, max_k: int | None = None, min_size: float = 8.0,
           n_directions: int = 1, dip_alpha: float | None = None,
           max_rounds: int = 50, generator: torch.Generator | None = None) -> GMeansResult:
    """G-means clustering of x (N, P) with optional weights (N,).

    ``init_labels`` (N,) warm-starts from existing clusters (labels < 0 ignored; empty labels
    dropped) instead of a single centre, which keeps K stable when ProbS calls it again after a
    small change of the data.  ``max_k`` caps the number of clusters.  ``dip_alpha``: a cluster splits only where its
    projection is also multimodal by the dip test at that level (:func:`_split_test`; ``None``:
    Hamerly & Elkan's normality test alone).  Returns a
    :class:`GMeansResult` with labels 0..K-1.  Deterministic: every split starts its two
    children along the cluster's principal direction, so ``generator`` (accepted for a common
    signature with :func:`kmeans`) draws nothing.
    """
    x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise DataError(f"G-means expects a non-empty (N, P) array, got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise DataError("G-means input contains NaN or infinite values")
    w = torch.ones(x.shape[0], dtype=torch.float64) if sample_weight is None else \
        torch.as_tensor(sample_weight, dtype=torch.float64)
    max_k = x.shape[0] if max_k is None else int(max_k)
    if init_labels is not None:
        lab = torch.as_tensor(init_labels, dtype=torch.long)
        used = torch.unique(lab[lab >= 0])
        if used.numel() == 0:
            centres = ((w[:, None] * x).sum(0) / w.sum())[None]
        else:
            remap = torch.full((int(lab.max()) + 1,), -1, dtype=torch.long)
            remap[used] = torch.arange(used.numel())
            valid = lab >= 0
            centres, _ = _weighted_centres(x[valid], w[valid], remap[lab[valid]], used.numel())
    else:
        centres = ((w[:, None] * x).sum(0) / w.sum())[None]
    history, tests = [], []
    centres, labels = kmeans(x, centres, sample_weight=w)
    for _ in range(max_rounds):
        new_centres = []
        split = False
        for j in range(centres.shape[0]):  # loop over clusters (few), not samples
            members = labels == j
            if not bool(members.any()):
                continue
            children = None
            if len(new_centres) + (centres.shape[0] - j) < max_k:
                record = {"round": len(history) + 1}
                children = _split_test(x[members], w[members], centres[j], alpha, min_size, n_directions,
                                       dip_alpha, record)
                if len(record) > 1:  # the test ran (the cluster was large enough)
                    tests.append(record)
            if children is None:
                new_centres.append(centres[j])
            else:
                new_centres.extend([children[0], children[1]])
                split = True
        centres, labels = kmeans(x, torch.stack(new_centres), sample_weight=w)
        # drop centres that ended up empty and relabel 0..K-1
        used = torch.unique(labels)
        remap = torch.full((centres.shape[0],), -1, dtype=torch.long)
        remap[used] = torch.arange(used.numel())
        centres, labels = centres[used], remap[labels]
        history.append({"round": len(history) + 1, "n_components": int(centres.shape[0])})
        if not split:
            break
    return GMeansResult(centres, labels, History(history), tuple(tests))


def unimodal_pairs(x: torch.Tensor, labels: torch.Tensor, alpha: float = 0.05, min_size: int = 8) -> list:
    """Pairs ``(a, b)`` (a < b) of clusters whose points together look like *one* mode: their
    union, projected on the line through the two cluster means, is unimodal by the dip test at
    level ``alpha`` (p-value ≥ alpha; :func:`dip_pvalue`).  Two variants of one movement (a
    larger and a smaller letter, which the normality test split) qualify; two different
    movements leave a gap between them and do not.  Clusters with fewer than ``min_size`` points
    are left out (the dip test has no power there).  Most unimodal (highest p-value) first."""
    x = torch.as_tensor(x, dtype=torch.float64)
    labels = torch.as_tensor(labels, dtype=torch.long)
    if x.ndim != 2 or labels.shape != (x.shape[0],):
        raise DataError(f"unimodal_pairs expects points (N, P) and labels (N,), got shapes {tuple(x.shape)} "
                        f"and {tuple(labels.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise DataError("unimodal_pairs: the points contain NaN or infinite values")
    ks = [int(k) for k in torch.unique(labels) if int((labels == k).sum()) >= min_size]
    means = {k: x[labels == k].mean(0) for k in ks}
    out = []
    for i, a in enumerate(ks):  # K is small: a loop over pairs of clusters, not points
        for b in ks[i + 1:]:
            v = means[a] - means[b]
            if float(v @ v) <= 0:
                continue
            both = (labels == a) | (labels == b)
            p = dip_pvalue(x[both] @ v)
            if p >= alpha:
                out.append((p, a, b))
    return [(a, b) for p, a, b in sorted(out, key=lambda t: -t[0])]
