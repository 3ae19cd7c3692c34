"""The segmented-trajectory distribution: exact inference over all segmentations (thesis §3.3.1).

A demonstration ``x`` (``(T, D)``) with a :class:`pgm.segments.SegmentGraph` and a primitive
library (``pgm.promp.Library``: ProMPs ``theta_k`` with mixing weights ``lambda_k``) has the
likelihood (eq. 3.5, with 3.3, 3.4, 3.8)::

    p(x | library) = sum_S p(S) prod_{s in S} sum_k lambda_k p(s | theta_k)
                   = p_c^{-1} sum_S prod_{s in S} f(s),      f(s) = p(c_s) sum_k lambda_k p(s | theta_k)

where ``p(s | theta_k)`` treats time steps as independent given the primitive (eq. 3.1-3.2):
``prod_t N(x_t | Phi_t mu_k, Phi_t Sigma_k Phi_t^T + Sigma_obs)`` with the segment phase
``z_t = (t - b_i) / (b_j - b_i)``.  The sum over the ``2^|C|`` segmentations is a forward
recursion over the boundaries of the graph (eq. 3.18-3.21) in log space; the backward
recursion gives the segment marginals ``alpha_s`` (eq. 3.15), which also equal the gradient of
``log Z`` with respect to the per-segment log-factors.  The max semiring gives the MAP
segmentation and forward-filter backward-sample draws exact posterior samples.  All of them are
passes of the one semiring core, :mod:`pgm.semiring` (the graph compiles to a hypergraph whose
nodes are the boundaries and whose unary edges are the segments).

:class:`SegmentedTrajectory` wraps this as a Pyro ``TorchDistribution`` whose ``log_prob`` is
``log p(x | library)``, differentiable in the library's tensors, so it can be used as
``pyro.sample("demo_0", SegmentedTrajectory(graph, library), obs=x)`` (as Pyro's
``DiscreteHMM`` hides its forward algorithm).

The dynamic-program functions (:func:`log_partition`, :func:`backward_messages`,
:func:`segment_marginals`, :func:`map_segmentation`, :func:`sample_segmentations`) work on any
per-segment log-factor vector ``(|A|,)``; :func:`segment_log_factors` builds it from an
``(|A|, K)`` table of segment log-likelihoods, which :func:`segment_log_likelihood` computes
for a library.

Translation invariance (``translation_invariant``): ``"offset"`` (or ``True``) gives each
segment an unknown constant offset ``o ~ N(0, diag(offset_scale^2))`` added to every sample,
integrated out analytically in the broad-prior limit (a rank-D update per segment, see
:func:`segment_log_likelihood`); it is exactly invariant to shifting a segment and, unlike
subtracting a segment's first sample (``"first-sample"``, kept only for comparison — it
rewards extra cuts, THESIS-NOTES), it has no bias towards over-segmentation.  ``"velocity"``
compares the segments' sample differences instead.
"""

from __future__ import annotations


import torch
from pyro.distributions import TorchDistribution, constraints

from pgm.errors import ConfigError, DataError
from pgm.likelihood import _chol, _library_parts, _translation_mode, segment_log_likelihood
from pgm.segments import SegmentGraph
from pgm.semiring import LOG, MAX, Hypergraph

__all__ = [
    "SegmentedTrajectory",
    "SegmentationPosterior",
    "segment_log_likelihood",
    "segment_log_factors",
    "log_partition",
    "backward_messages",
    "segment_marginals",
    "map_segmentation",
    "sample_segmentations",
]

DTYPE = torch.float64


# --------------------------------------------------------------------------------------------
# the dynamic programs over a segment graph (generic per-segment log-factors)
# --------------------------------------------------------------------------------------------

def _check_factors(graph: SegmentGraph, log_factors: torch.Tensor) -> torch.Tensor:
    log_factors = torch.as_tensor(log_factors)
    if log_factors.shape != (graph.n_segments,):
        raise DataError(f"log_factors must have shape ({graph.n_segments},), got {tuple(log_factors.shape)}")
    return log_factors


# The dynamic programs are the semiring core's passes over the graph's hypergraph
# (pgm.semiring.Hypergraph.from_segment_graph: boundaries are nodes, segment s_ij the unary edge
# j <- i weighted by log f(s_ij)); these functions are thin wrappers naming the thesis' messages.


def _graph(graph: SegmentGraph) -> Hypergraph:
    return Hypergraph.from_segment_graph(graph)


def log_partition(graph: SegmentGraph, log_factors: torch.Tensor, semiring: str = "log") -> torch.Tensor:
    """Forward messages over the boundaries (eq. 3.20-3.21), log space.

    ``beta[j] = log sum_{S in D_{->j}} prod_{s in S} f(s)`` over all segmentations of the part
    before boundary ``j`` (``beta[0] = 0``), i.e. ``beta[j] = logsumexp_i (beta[i] + log
    f(s_ij))``: the LOG semiring pass of :mod:`pgm.semiring`; ``beta[M]`` is ``log Z``
    (eq. 3.14, without the prior constant).  ``semiring="max"`` gives Viterbi scores instead.
    Differentiable in ``log_factors``.

    Returns:
        ``beta`` of shape ``(M + 1,)``.
    """
    logf = _check_factors(graph, log_factors)
    if semiring not in ("log", "max"):
        raise ConfigError(f"semiring must be 'log' or 'max', got {semiring!r}")
    if semiring == "max":
        return _graph(graph).forward(MAX, logf)[0]
    return _graph(graph).forward(LOG, logf)


def backward_messages(graph: SegmentGraph, log_factors: torch.Tensor) -> torch.Tensor:
    """Backward messages (eq. 3.18-3.19): ``gamma[i] = log sum_{S in D_{i->}} prod f(s)``.

    ``gamma[M] = 0`` and ``gamma[0] = log Z``: the outside values of the core's LOG pass
    (no gradient).

    Returns:
        ``gamma`` of shape ``(M + 1,)``.
    """
    logf = _check_factors(graph, log_factors).detach().to(DTYPE).numpy()
    hg = _graph(graph)
    ins = hg.inside(logf)
    gamma = hg.outside(logf, ins)
    gamma[0] = ins[-1]
    return torch.from_numpy(gamma)


def segment_marginals(graph: SegmentGraph, log_factors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior probability ``alpha_s`` that each segment is part of the segmentation (eq. 3.15).

    ``alpha_s = exp(beta[i] + log f(s) + gamma[j] - log Z)``, which is also the gradient of
    ``log Z`` with respect to ``log f(s)`` (:meth:`pgm.semiring.Hypergraph.marginals`:
    autograd when ``log_factors`` requires grad — then ``alpha`` is differentiable too —, the
    outside pass otherwise).

    Returns:
        ``(alpha (|A|,), log Z)``.
    """
    logf = _check_factors(graph, log_factors)
    alpha, log_z = _graph(graph).marginals(logf, return_log_z=True)
    return alpha, log_z[0]


def map_segmentation(graph: SegmentGraph, log_factors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Most probable segmentation: the core's MAX pass with back pointers.

    Returns:
        ``(segments, score)``: the segment indices of the MAP segmentation in time order (long)
        and its ``sum log f(s)``.
    """
    logf = _check_factors(graph, log_factors).detach()
    best, arg = _graph(graph).forward(MAX, logf)
    arg = arg.tolist()
    start = graph.start_boundary.tolist()
    segs = []
    j = graph.n_boundaries - 1
    while j > 0:
        s = arg[j]
        segs.append(s)
        j = start[s]
    return torch.tensor(segs[::-1], dtype=torch.long), best[-1]


def sample_segmentations(graph: SegmentGraph, log_factors: torch.Tensor, n: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
    """Exact posterior samples of segmentations (forward-filter backward-sample): the core's
    SAMPLE semiring, drawing from the last boundary backwards the segment that ends there
    (predecessor ``i`` of boundary ``j`` with probability ``exp(beta[i] + log f(s_ij) -
    beta[j])``); all ``n`` samples move together.

    Returns:
        Bool tensor ``(n, |C|)``: which candidates are transitions in each sample.
    """
    if isinstance(n, bool) or not hasattr(n, "__index__") or int(n) < 0:
        raise DataError(f"n must be an integer >= 0, got {n!r}")  # n=-1 was a raw RuntimeError
    logf = _check_factors(graph, log_factors).detach()
    M = graph.n_boundaries - 1
    choice = _graph(graph).sample(logf, n, generator, root=M)
    return choice[:, 1:M] >= 0


def segment_log_factors(graph: SegmentGraph, seg_ll: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
    """``log f(s) = log p(c_s) + logsumexp_k (log lambda_k + log p(s | theta_k))`` (eq. 3.3, 3.14).

    Args:
        seg_ll: ``(|A|, K)`` segment log-likelihoods; log_weights: ``(K,)`` log mixing weights.
    """
    if seg_ll.shape[0] != graph.n_segments:
        raise DataError(f"segment table has {seg_ll.shape[0]} rows for {graph.n_segments} segments")
    return graph.log_prior.to(seg_ll.dtype) + torch.logsumexp(seg_ll + log_weights, dim=-1)


# --------------------------------------------------------------------------------------------
# posterior and distribution objects
# --------------------------------------------------------------------------------------------

class SegmentationPosterior:
    """Everything the E-step knows about one demonstration, computed once (immutable).

    Attributes:
        graph: the :class:`SegmentGraph`.
        segment_ll: ``(|A|, K)`` segment log-likelihoods ``log p(s | theta_k)``.
        log_weights: ``(K,)`` ``log lambda_k``.
        log_factors: ``(|A|,)`` ``log f(s)``.
        log_z: ``log p(x | library)`` — ``log Z`` of eq. 3.14 plus the prior constant
            ``-log p_c`` (see :class:`SegmentGraph`), a scalar tensor.
    """

    def __init__(self, graph: SegmentGraph, segment_ll: torch.Tensor, log_weights: torch.Tensor):
        self.graph = graph
        self.segment_ll = segment_ll
        self.log_weights = log_weights
        self.log_factors = segment_log_factors(graph, segment_ll, log_weights)
        self._alpha = None
        self._log_z = None

    def _ensure(self):
        if self._alpha is None:
            with torch.no_grad():
                self._alpha, self._log_z = segment_marginals(self.graph, self.log_factors.detach())

    @property
    def log_z(self) -> torch.Tensor:
        self._ensure()
        return self._log_z + self.graph.log_prior_constant

    @property
    def alpha(self) -> torch.Tensor:
        """``(|A|,)`` segment marginals ``alpha_s`` (eq. 3.15)."""
        self._ensure()
        return self._alpha

    @property
    def responsibilities(self) -> torch.Tensor:
        """``(|A|, K)``: ``p(k | s) = lambda_k p(s | theta_k) / sum_k' ...`` given s is a segment."""
        return torch.softmax((self.segment_ll + self.log_weights).detach(), dim=-1)

    def map(self) -> list[tuple[int, int, int]]:
        """MAP segmentation as ``[(start, stop, k), ...]``: half-open time ranges ``[start, stop)``
        (the last stop is ``T``) and the most responsible primitive of each segment."""
        segs, _ = map_segmentation(self.graph, self.log_factors)
        return self._describe(segs, torch.argmax(self.responsibilities[segs], dim=-1))

    def map_segments(self) -> torch.Tensor:
        """Segment indices of the MAP segmentation."""
        return map_segmentation(self.graph, self.log_factors)[0]

    def sample_active(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, |C|)`` bool: exact posterior samples of which candidates are transitions."""
        return sample_segmentations(self.graph, self.log_factors, n, generator)

    def sample(self, n: int, generator: torch.Generator | None = None) -> list[list[tuple[int, int, int]]]:
        """``n`` posterior samples of (segmentation, primitive per segment), each as in :meth:`map`."""
        active = self.sample_active(n, generator)
        resp = self.responsibilities
        out = []
        for a in active:
            segs = self.graph.segmentation_from_active(a)
            ks = torch.multinomial(resp[segs], 1, generator=generator).flatten()
            out.append(self._describe(segs, ks))
        return out

    def _describe(self, segs, ks):
        g = self.graph
        return [(int(g.starts[s]), int(g.stops[s]), int(k)) for s, k in zip(segs.tolist(), ks.tolist())]


class SegmentedTrajectory(TorchDistribution):
    """A whole demonstration as a mixture over all segmentations and primitives (eq. 3.5).

    ``SegmentedTrajectory(graph, library)`` is a distribution over ``(T, D)`` trajectories with
    ``T = graph.n_samples``.  ``log_prob(x)`` is the exact ``log p(x | library)`` summed over
    every segmentation of the graph and every primitive of each segment, differentiable in the
    library's tensors (so SVI/MAP over the library works)::

        def model(demos, graphs):
            library = ...  # built from pyro.param / pyro.sample tensors
            for i, (x, g) in enumerate(zip(demos, graphs)):
                pyro.sample(f"demo_{i}", SegmentedTrajectory(g, library), obs=x)

    Args:
        graph: a :class:`pgm.segments.SegmentGraph` (prior ``p_c`` and maximum span included).
        library: a ``pgm.promp.Library`` (ProMPs and mixing weights) with ``D`` DoFs.
        translation_invariant: ``False``, ``True``/``"offset"`` (offset integrated out),
            ``"velocity"`` (sample differences) or ``"first-sample"`` (naive, for comparison) —
            see :func:`segment_log_likelihood`.
        offset_scale: prior scale of the offset in data units (see there).
        temperature: κ ≥ 1; ``log_prob`` is then the tempered evidence ``log Z_κ`` with every
            segment log-likelihood divided by κ (a power likelihood, unnormalised for κ > 1: the
            objective of ProbS's tempered E-step, which ``ProbS("svi")`` climbs).  Default 1.

    ``sample()`` draws a segmentation from the prior, a primitive per segment from
    ``lambda`` and independent samples per time step (the generative model of eq. 3.1-3.5).
    """

    arg_constraints = {}
    support = constraints.independent(constraints.real, 2)
    has_rsample = False

    def __init__(self, graph: SegmentGraph, library, translation_invariant=False, offset_scale=None,
                 validate_args=None, temperature: float = 1.0):
        if not isinstance(graph, SegmentGraph):
            raise ConfigError("graph must be a pgm.segments.SegmentGraph")
        self.graph = graph
        self.library = library
        self.translation_invariant = _translation_mode(translation_invariant)
        self.offset_scale = offset_scale
        if not float(temperature) >= 1.0:
            raise ConfigError(f"temperature must be >= 1, got {temperature!r}")
        self.temperature = float(temperature)
        promps, weights = _library_parts(library)
        if not all(hasattr(p, "n_dof") and hasattr(p, "basis") for p in promps):
            raise ConfigError("library must be a pgm.promp.Library or a sequence of ProMPs")  # [1, 2]: AttributeError
        self._promps = promps
        self.n_dof = promps[0].n_dof
        self._log_weights = torch.log(weights)
        super().__init__(batch_shape=torch.Size(), event_shape=torch.Size((graph.n_samples, self.n_dof)),
                         validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        if torch.Size(batch_shape) == torch.Size():
            return self
        return super().expand(batch_shape, _instance)

    # ---- exact inference ---------------------------------------------------------------------
    def segment_log_likelihood(self, x) -> torch.Tensor:
        """``(|A|, K)`` table of ``log p(s | theta_k)`` (eq. 3.1-3.2)."""
        return segment_log_likelihood(x, self.graph, self.library,
                                      translation_invariant=self.translation_invariant,
                                      offset_scale=self.offset_scale)

    def posterior(self, x) -> SegmentationPosterior:
        """The E-step for ``x``: segment table, factors, marginals, MAP, samples (computed lazily)."""
        return SegmentationPosterior(self.graph, self.segment_log_likelihood(x), self._log_weights)

    def log_prob(self, x) -> torch.Tensor:
        """``log p(x | library)`` (eq. 3.5 with the normalised prior); differentiable.

        ``x`` is ``(T, D)``; extra leading dimensions are scored one trajectory at a time.
        """
        x = torch.as_tensor(x)
        if x.dim() > 2:
            flat = x.reshape(-1, *x.shape[-2:])
            return torch.stack([self.log_prob(xi) for xi in flat]).reshape(x.shape[:-2])
        table = self.segment_log_likelihood(x)
        if self.temperature != 1.0:
            table = table / self.temperature
        logf = segment_log_factors(self.graph, table, self._log_weights)
        return log_partition(self.graph, logf)[-1] + self.graph.log_prior_constant

    def marginals(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """``(alpha (|A|,), responsibilities (|A|, K))`` — segment marginals (eq. 3.15) and
        per-segment component posteriors."""
        post = self.posterior(x)
        return post.alpha, post.responsibilities

    def map(self, x) -> list[tuple[int, int, int]]:
        """MAP segmentation ``[(start, stop, k), ...]`` (half-open ``[start, stop)``, last stop ``T``)."""
        return self.posterior(x).map()

    def sample_segmentations(self, x, n: int, generator: torch.Generator | None = None):
        """``n`` exact posterior samples ``[(start, stop, k), ...]`` of segmentation and primitives."""
        return self.posterior(x).sample(n, generator)

    # ---- generative sampling -----------------------------------------------------------------
    def sample(self, sample_shape=torch.Size(), generator: torch.Generator | None = None) -> torch.Tensor:
        """Trajectories from the generative model (prior segmentation, ``k ~ lambda``, per-step noise)."""
        shape = torch.Size(sample_shape)
        n = int(torch.tensor(shape).prod()) if len(shape) else 1
        g = self.graph
        with torch.no_grad():
            active = sample_segmentations(g, g.log_prior, n, generator)
            weights = torch.exp(self._log_weights.detach())
            out = torch.empty(n, g.n_samples, self.n_dof, dtype=DTYPE)
            for i in range(n):  # one trajectory at a time; segments vectorised
                segs = g.segmentation_from_active(active[i])
                ks = torch.multinomial(weights, segs.numel(), replacement=True, generator=generator)
                lens = g.lengths[segs]
                sid = torch.repeat_interleave(torch.arange(segs.numel()), lens)
                t = torch.arange(g.n_samples)
                z = (t - g.starts[segs][sid]).to(DTYPE) / (g.ends - g.starts)[segs][sid].to(DTYPE)
                kk = ks[sid]
                for k in torch.unique(kk).tolist():
                    sel = kk == k
                    p = self._promps[k]
                    Lk = _chol(p.cov_at(z[sel]).detach())
                    eps = torch.randn(int(sel.sum()), self.n_dof, dtype=DTYPE, generator=generator)
                    out[i, sel] = p.mean_at(z[sel]).detach() + (Lk @ eps[..., None]).squeeze(-1)
                if self.translation_invariant == "offset":
                    scale = torch.ones(self.n_dof, dtype=DTYPE) if self.offset_scale is None else \
                        torch.as_tensor(self.offset_scale, dtype=DTYPE).expand(self.n_dof)
                    off = scale * torch.randn(segs.numel(), self.n_dof, dtype=DTYPE, generator=generator)
                    out[i] += off[sid]
        return out.reshape(shape + (g.n_samples, self.n_dof))
