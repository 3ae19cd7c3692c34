"""ProbS: learning a primitive library by probabilistic segmentation (thesis §3.3, Algorithm 1).

Model (one θ, two spaces).  A library Θ = {(λ_k, μ_k, Σ_k)} of ProMPs over a segment phase.  The
E-step scores segments in *trajectory space* — every segment ``s`` of every demonstration's
:class:`~pgm.segments.SegmentGraph` gets ``log p(s | θ_k)`` under the per-time-step model of
eq. 3.1–3.2, and the exact forward-backward recursion of
:class:`models.segmentation.SegmentedTrajectory` returns the segment marginals α_s (eq. 3.15),
the MAP segmentation and ``log p(τ | Θ)``.  The M-step fits the same (μ_k, Σ_k) in *weight
space*: all segments are projected once by ridge regression, ``w = v(s)`` (eq. 3.22), and a
weighted EM-GMM with weights α_w (eq. 3.25) updates the mixture, its number of components K and
initial labels coming from G-means (Hamerly & Elkan 2003) on the projections of the segments of
the current MAP segmentation (THESIS-NOTES).  The per-DoF observation noise of each primitive is
the α β-weighted mean squared residual of its segments' ridge fits, so the trajectory-space
likelihood knows how well B basis functions can represent a segment.

Algorithm (``method="probs"``)::

    start:  α = the prior marginals of eq. 3.8 (every segment, short and long, weighted by how
            probable it is before seeing the data); or, with ``init="over-segmentation"``,
            α = 1 on the over-segmentation (every candidate a transition), 0 elsewhere
    M-step: prior start: one primitive fitted to all (W, α); over-segmentation start: G-means
            on W[over-segmentation] → K, labels, then the weighted EM-GMM on (W, α) → Θ
    repeat: E-step α, MAP, log-likelihood under Θ
            M-step: G-means on W[MAP segments], warm-started from the MAP primitive labels
                    (so K changes only when a cluster empties or fails the normality test;
                    a primitive used by fewer than ``min_support`` MAP segments is dropped
                    and its segments join the nearest other cluster),
                    weighted EM-GMM on all W with weights α, initialised from those labels
    until the MAP segmentation is unchanged and the log-likelihood changes by < tol (relative),
    or max_iter.

Multiple starts (default ``init="auto"``).  EM is deterministic given its start, and each
start has tasks where it ends in a poor local optimum: from the prior start a letter can end
up split into two primitives, and on table tennis one primitive swallows whole
demonstrations; from the over-segmentation start most false candidates of the letters stay
active.  The ``"annealed"`` start is the prior start with the E-step temperature lowered from
4κ to κ over the first four E-steps (:data:`ANNEAL`: fewer cuts while the library is still
coarse).  The ``"rests"`` start cuts each demonstration where it (nearly) stops and starts
primitive k from the k-th movement of every demonstration, for tasks whose demonstrations
repeat one sequence of phases: on chair assembly (six demonstrations) every other start locks
into its first labelling, because a ProMP fitted to six segments explains them almost exactly.
``"auto"`` runs all four (:data:`DEFAULT_STARTS`; the rests start only where the demonstrations
have about equally many movements between rests, :func:`_rests_apply`) and returns the one with the highest
*objective* — the tempered evidence Σ_τ log Z_κ(τ), the quantity the tempered EM increases —
as one keeps the best of several EM restarts of a mixture model; where the rests start does
not suit the data its objective is lower and another start wins (docs/segmentation-study.md).

Degenerate primitives.  Like any EM for mixtures, the weighted EM-GMM can let a component
collapse onto one or two segments; such a primitive explains them very well, raises the
objective, and cuts its words wherever those segments fit (measured on letters: K = 7 with four
primitives used by 1–2 segments each, boundary F1 0.90).  ``min_support`` (default 3) removes
primitives that fewer MAP segments use before G-means (K = 3 on the same data, F1 0.94).

Two departures from a literal reading, both measured (docs/deviations.md):

* **Start.**  Started from the over-segmentation alone (THESIS-NOTES' reading), the library
  holds only primitives for the short pieces between candidates; a longer segment then has a
  small likelihood under every primitive and EM keeps many false candidates (letters, seeds
  1–7: boundary F1 0.44–0.79).  The prior start lets the first M-step see every segment with
  its prior weight; ``"auto"`` keeps the literal start as one of its three runs.
* **Tempered E-step.**  The per-time-step likelihood (eq. 3.1) treats the samples of a segment
  as independent, so cutting a smooth movement at any candidate buys a large likelihood gain
  from re-aligned time steps; the segment prior and the mixing weights cannot compete with
  ``n`` counted samples.  The E-step therefore uses ``log p(s | θ_k) / κ`` for α and the MAP
  (a power likelihood), with the temperature κ derived from the data
  (``temperature="max"``, the default: the larger of ``"signal"``, twice the mean number of
  samples per stroke of the speed profile, :func:`signal_temperature`, which false candidates do
  not move, and ``"auto"``, twice the mean number of samples between consecutive candidates,
  :func:`auto_temperature`).  ``temperature=1`` is the untempered thesis E-step.  Reported
  log-likelihoods are always the untempered exact ``log p(τ | Θ)``.  The segment graphs'
  transition prior ``p_c`` matters with tempering; 0.2 (the CLI default) prefers fewer
  transitions (eq. 3.8).

Baselines, same model and data, one changed argument:

* ``method="em-gmm"`` — the thesis' EM-GMM comparison: G-means + EM-GMM on the fixed
  over-segmentation; every candidate stays a transition.
* ``method="svi"`` — MAP of the same Pyro model by stochastic variational inference: the library
  (means, Cholesky factors, mixing weights, noise) are ``pyro.param`` s, each demonstration is
  ``pyro.sample(f"demo_{i}", SegmentedTrajectory(graph, library), obs=x)``, the guide is empty
  (all unknowns are point estimates), and Adam climbs the tempered evidence in phases with
  G-means between them, so K adapts; ``init`` is honoured (:mod:`pgm.inference.probs_svi`).

Translation invariance (``translation_invariant=True``): the E-step integrates a constant
offset per segment out (SD's ``"offset"`` mode); consistently, segments are projected after
subtracting their mean, so the weight-space Gaussians describe shapes, not positions.

Defaults are scale-free: the covariance regularisation is relative to the data's weight-space
variance, the noise floor relative to the data's per-DoF variance, the offset prior follows the
data range; ``n_basis`` and ``ridge`` are dimensionless (normalised RBF features on [0, 1]).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

import torch

from pgm.errors import ConfigError, DataError
from pgm.history import History
from pgm.progress import progress

from .gmeans import gmeans
from .gmm import GaussianMixture, fit_weighted_gmm

METHODS = ("probs", "em-gmm", "svi")
STARTS = ("auto", "prior", "annealed", "over-segmentation", "rests")
#: a merge move is tried for primitives that follow each other in at least this share of their uses
MERGE_COOCCURRENCE = 0.75
#: the data-agnostic starts (``init="auto"`` of ``method="svi"``), in this order
AUTO_STARTS = ("prior", "annealed", "over-segmentation")
#: the starts of ProbS's ``init="auto"``, in this order (the first of equal objectives wins)
DEFAULT_STARTS = (*AUTO_STARTS, "rests")
#: ``init="auto"`` runs the rests start only where the demonstrations' numbers of rest-to-rest
#: movements differ by at most this much (one fixed sequence of phases, an occasional extra pause)
REST_SPREAD = 1
#: the level of G-means' dip test of unimodality the segmentation study uses (ProbS ``dip_alpha``)
DIP_ALPHA = 0.05
#: ProbS ``primitive_charge`` values that name a rule (a number is a fixed charge per primitive)
CHARGES = ("bic", "none")
#: ProbS ``held_out`` values: when ``init="auto"`` picks its run by the held-out evidence
HELD_OUT = ("replays", "always", "never")
#: samples in a window that :func:`_replays` compares between demonstrations
REPLAY_WINDOW = 10
#: the ``"rests"`` start cuts at candidates slower than this fraction of the demo's peak speed
REST_SPEED = 0.1
#: κ factors of the first E-steps of the ``"annealed"`` start (then 1: the target temperature)
ANNEAL = (4.0, 3.0, 2.0, 1.5)
DTYPE = torch.float64
#: library size assumed by :meth:`ProbS.memory_estimate` when ``max_primitives`` is not set
MEMORY_K = 16

Segmentation = list  # list[tuple[int, int, int]]: half-open (start, stop, primitive)


class SegmentationResultMethods:
    """What every segmentation result derives from its ``segmentations``, ``n_primitives`` and
    ``history`` fields (:class:`ProbSResult`, :class:`pgm.inference.bp_ar_hmm.BPARHMMResult`)."""

    def encoding_bits(self) -> list[int]:
        """Bits per demonstration, N_τ = |S_τ|·⌈log2 K⌉ (§3.4.1)."""
        from pgm.metrics import encoding_bits

        return [encoding_bits(s, self.n_primitives) for s in self.segmentations]

    def boundaries(self) -> list[list[int]]:
        """Interior transitions used by each demonstration's segmentation."""
        return [[int(s[0]) for s in seg[1:]] for seg in self.segmentations]

    def __post_init__(self):
        if not isinstance(self.history, History):
            object.__setattr__(self, "history", History(self.history))


@dataclass(frozen=True)
class ProbSResult(SegmentationResultMethods):
    """What :meth:`ProbS.fit` returns.

    Attributes:
        library: the fitted :class:`pgm.promp.Library` (K ProMPs, mixing weights λ).
        segmentations: per demonstration ``[(start, stop, k), ...]``, half-open time ranges
            tiling ``[0, T)`` (the last stop is T) with primitive indices into ``library``.
        history: a :class:`pgm.history.History`, one record per iteration: ``iteration``,
            ``n_primitives``, ``log_likelihood``
            (Σ_τ log p(τ | Θ) of the E-step), ``active_transitions`` (mean per demo),
            ``changed`` (whether any MAP segmentation changed).
        log_likelihood: Σ_τ log p(τ | Θ) for the returned library (exact, all segmentations).
        alphas: per demonstration the segment marginals α_s of the last E-step.
        objective: the tempered evidence Σ_τ log Z_κ(τ) of the last E-step (what the tempered
            EM climbs; equals ``log_likelihood`` when κ = 1) — compares runs from different
            starts.
        start: which start the returned run came from (``"prior"``, ``"annealed"``,
            ``"over-segmentation"`` or ``"given"``).
        alternatives: with ``init="auto"``, one dict per run (``start``, ``objective``,
            ``n_primitives``, ``n_iter``, ``converged``).
        objective_trace: ``(name, values)``: the objective this method climbs, one value per
            step — ProbS the tempered evidence per E-step, the EM-GMM baseline its penalised
            weighted log-likelihood in weight space per EM iteration (each method's own
            quantity, so each curve rises; :func:`pgm.plots.plot_segmentation_history`).
        method, converged, n_iter.
    """

    library: object
    segmentations: list
    history: History = field(default_factory=History)
    log_likelihood: float = float("nan")
    alphas: list = field(default_factory=list)
    method: str = "probs"
    converged: bool = False
    n_iter: int = 0
    objective: float = float("nan")
    start: str = ""
    alternatives: tuple = ()
    objective_trace: tuple = ()

    @property
    def n_primitives(self) -> int:
        return len(self.library)



# ---------------------------------------------------------------------------------------------
# weight-space data shared by all iterations


@dataclass(frozen=True)
class _SegmentData:
    W: torch.Tensor  # (N, D*B) projections (mean-centred when translation invariant)
    resid: torch.Tensor  # (N, D) mean squared ridge residual per DoF
    demo: torch.Tensor  # (N,) demonstration of each segment
    offset: torch.Tensor  # (n_demos + 1,) first row of each demo's segments
    over: torch.Tensor  # (N,) bool: segment between adjacent boundaries (over-segmentation)


def _residuals(x, starts, ends, W, basis, offsets=None, chunk: int = 1 << 21) -> torch.Tensor:
    """Mean squared residual per DoF of each segment's ridge fit, (N, D); batched in chunks.

    ``offsets`` (N, D): subtracted from each segment's samples first (translation invariance)."""
    from pgm.promp import pair_chunks, pair_phase, segment_pairs

    D = x.shape[1]
    B = basis.n_basis
    lengths = ends - starts + 1
    Wr = W.reshape(-1, D, B)
    out = torch.empty(starts.shape[0], D, dtype=DTYPE)
    if starts.shape[0] == 0:
        return out
    cuts = pair_chunks(lengths, max(1, chunk // (B + D)))
    for a0, a1 in zip(cuts[:-1], cuts[1:]):
        lens = lengths[a0:a1]
        sid, within = segment_pairs(lens)
        phi = basis.basis(pair_phase(within, lens[sid] - 1))  # (n, B)
        fit = torch.einsum("ndb,nb->nd", Wr[a0:a1][sid], phi)
        xs = x[starts[a0:a1][sid] + within]
        if offsets is not None:
            xs = xs - offsets[a0:a1][sid]
        r2 = (xs - fit) ** 2
        out[a0:a1] = torch.zeros(a1 - a0, D, dtype=DTYPE).index_add_(0, sid, r2) / lens[:, None].to(DTYPE)
    return out


def project_graph_segments(x, graph, basis, ridge, translation_invariant=False):
    """Ridge projections (eq. 3.22) of every segment of ``graph`` on ``x``: ``(W, residuals)``.

    Segment ``s`` covers ``x[starts[s]..ends[s]]`` (inclusive end, phase 0..1).  With
    ``translation_invariant`` each segment's mean is subtracted first (by linearity: the
    projection of the constant signal is subtracted, so no per-segment loop).  Returns
    ``W (|A|, D*B)`` and the mean squared residual per DoF ``(|A|, D)``.
    """
    from pgm.promp import project_segments

    starts, ends = graph.starts, graph.ends
    T, D = x.shape
    B = basis.n_basis
    if translation_invariant:
        # one batched projection of [x, 1]: the last B weights project the constant signal
        Wx = project_segments(torch.cat([x, torch.ones(T, 1, dtype=DTYPE)], 1), starts, ends, basis, ridge)
        W, W1 = Wx[:, :D * B], Wx[:, D * B:]
    else:
        W = project_segments(x, starts, ends, basis, ridge)
    if translation_invariant:
        csum = torch.cat([torch.zeros(1, D, dtype=DTYPE), torch.cumsum(x, 0)])
        means = (csum[ends + 1] - csum[starts]) / (ends - starts + 1).to(DTYPE)[:, None]  # (N, D)
        W = W - (means[:, :, None] * W1[:, None, :]).reshape(W.shape[0], -1)
        resid = _residuals(x, starts, ends, W, basis, offsets=means)
    else:
        resid = _residuals(x, starts, ends, W, basis)
    return W, resid


# ---------------------------------------------------------------------------------------------
# library construction


def _noise_floor(demos) -> torch.Tensor:
    """A scale-aware floor for the observation variance: 1e-6 of each DoF's variance within a
    demonstration (averaged over demonstrations, so it does not depend on where they lie)."""
    var = torch.stack([x.var(0) if x.shape[0] > 1 else torch.zeros(x.shape[1], dtype=DTYPE) for x in demos]).mean(0)
    return (var * 1e-6).clamp_min(1e-300)


def _default_offset_scale(demos) -> torch.Tensor:
    """Prior scale of a segment's offset: the largest per-DoF range within one demonstration."""
    return torch.stack([x.max(0).values - x.min(0).values for x in demos]).max(0).values.clamp_min(1e-12)


def library_from_mixture(mix: GaussianMixture, obs_var: torch.Tensor, basis):
    """A :class:`pgm.promp.Library` from a weight-space mixture and per-primitive noise (K, D)."""
    from pgm.promp import Library, ProMP

    promps = tuple(ProMP(basis, mix.means[k], mix.covs[k], torch.diag(obs_var[k])) for k in range(mix.n_components))
    return Library(promps, mix.weights)


def library_from_segments(demos, segmentations, basis, *, ridge=1e-4, cov_reg=1e-3,
                          translation_invariant=False, noise_floor=None, projections=None):
    """Fit one ProMP per primitive label from labelled segmentations (the LOO fit of §3.4.1).

    ``segmentations``: per demo ``[(start, stop, k), ...]`` (half-open).  Labels are renumbered
    0..K'-1 in increasing order; returns ``(library, labels_used)``.  ``projections``: optional
    per demo ``(W, R)`` of :func:`_segment_projections` (the same arguments), computed once
    where many fits share demonstrations (the leave-one-out folds).
    """
    Ws, Rs, labs = [], [], []
    for i, (x, seg) in enumerate(zip(demos, segmentations)):
        W, R = projections[i] if projections is not None else \
            _segment_projections(x, seg, basis, ridge, translation_invariant)
        Ws.append(W)
        Rs.append(R)
        labs.append(torch.tensor([int(s[2]) for s in seg], dtype=torch.long))
    W, R, lab = torch.cat(Ws), torch.cat(Rs), torch.cat(labs)
    used = torch.unique(lab)
    remap = torch.full((int(used.max()) + 1,), -1, dtype=torch.long)
    remap[used] = torch.arange(used.numel())
    lab = remap[lab]
    resp = torch.nn.functional.one_hot(lab, used.numel()).to(DTYPE)
    from .gmm import m_step, regularisation_scale

    rho = cov_reg * regularisation_scale(W)
    mix, keep = m_step(W, torch.ones(W.shape[0], dtype=DTYPE), resp, rho)
    floor = _noise_floor(demos) if noise_floor is None else noise_floor
    obs = (resp.T @ R) / resp.sum(0)[:, None]
    return library_from_mixture(mix, torch.maximum(obs[keep], floor), basis), used[keep].tolist()


def _segment_projections(x, seg, basis, ridge, translation_invariant):
    """``(W, R)`` of :func:`project_graph_segments` for the segments of one labelled segmentation."""
    from pgm.segments import SegmentGraph

    g = SegmentGraph(x.shape[0], [s[0] for s in seg[1:]], max_skip=0)
    return project_graph_segments(x, g, basis, ridge, translation_invariant)


# ---------------------------------------------------------------------------------------------
# ProbS


@dataclass(frozen=True)
class _FitContext:
    """What every start of one :meth:`ProbS.fit` shares: data, projections, noise floor and
    the E-step temperature κ."""

    demos: list
    graphs: list
    basis: object
    floor: torch.Tensor
    offset_scale: object
    data: _SegmentData
    kappa: float


def _check_inputs(demos, graphs):
    from pgm.segments import SegmentGraph

    if len(demos) == 0:
        raise DataError("no demonstrations given")
    if len(demos) != len(graphs):
        raise DataError(f"{len(demos)} demonstrations but {len(graphs)} segment graphs")
    out = []
    D = None
    for i, (x, g) in enumerate(zip(demos, graphs)):
        x = torch.as_tensor(x, dtype=DTYPE)
        if x.ndim != 2:
            raise DataError(f"demonstration {i} must be a (T, D) array, got shape {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise DataError(f"demonstration {i} contains NaN or infinite values")
        if D is None:
            D = x.shape[1]
        elif x.shape[1] != D:
            raise DataError(f"demonstration {i} has {x.shape[1]} DoFs, expected {D}")
        if not isinstance(g, SegmentGraph):
            raise DataError(f"graph {i} is not a pgm.segments.SegmentGraph")
        if g.n_samples != x.shape[0]:
            raise DataError(f"graph {i} is for {g.n_samples} samples but demonstration {i} has {x.shape[0]}")
        out.append(x)
    return out


class ProbS:
    """Probabilistic segmentation (Algorithm 1) and its two alternatives.

    Args:
        method: ``"probs"`` (Algorithm 1), ``"em-gmm"`` (the baseline on the fixed
            over-segmentation) or ``"svi"`` (MAP of the same Pyro model by SVI).
        n_basis: RBF basis functions per DoF and segment (dimensionless; default 15).
        ridge: ridge of the segment projections (eq. 2.3), relative to the features' Gram
            matrix whose diagonal is about ``n_samples / n_basis`` (default 1e-4).
        cov_reg: covariance regularisation of the EM-GMM, relative to the average weight-space
            variance of the data (see :mod:`inference.gmm`).
        translation_invariant: compare segments up to a translation (see module docstring).
        offset_scale: prior scale of that translation (default: the data range).
        gmeans_alpha: significance of G-means' Anderson-Darling test (1e-4 as Hamerly & Elkan).
        max_primitives: optional cap on K.
        temperature: E-step temperature κ ≥ 1, ``"max"`` (default: the larger of the two
            data-derived values below, so false candidates cannot lower it below the signal
            value, and where the candidates are sparser than the strokes the candidate value
            is kept), ``"signal"`` (from the speed profile alone, :func:`signal_temperature`)
            or ``"auto"`` (from the candidates, :func:`auto_temperature`; every false candidate
            lowers it); measured in docs/segmentation-study.md.
        init: ``"auto"`` (default: the best of the ``auto_starts`` runs — ``"prior"``,
            ``"annealed"``, ``"over-segmentation"`` and ``"rests"`` — by the tempered
            evidence), ``"prior"``, ``"annealed"`` (the prior start with the E-step
            temperature lowered from 4κ to κ over the first iterations, :data:`ANNEAL`),
            ``"over-segmentation"`` (the literal start), ``"rests"`` (cut where the movement
            nearly stops, the k-th movement of every demonstration starts as primitive k:
            for demonstrations of one fixed sequence of phases, see the module docstring),
            or labelled segmentations per
            demonstration ``[[(start, stop, k), ...], ...]`` whose cuts are candidates (a warm
            start, e.g. from a previous result).  See the module docstring.
        min_support: a primitive used by fewer MAP segments than this (over all
            demonstrations) is dropped at the next M-step and its segments are re-clustered
            (default 3; 1 keeps every primitive).
        merge_cooccurring: after EM, try joining primitives that always follow each other
            (merge moves, see :meth:`_merge_refine`); default: on with ``init="auto"``, off
            for an explicitly chosen start.  Off for demonstrations of one fixed sequence of
            phases (every pair of phases always follows each other, and at the auto
            temperature joining two phases can score higher — measured on chair assembly).
        dip_alpha: G-means splits a cluster only where its projection is also multimodal by
            Hartigan's dip test at this level (e.g. :data:`DIP_ALPHA`; :func:`pgm.inference.gmeans.gmeans`): a
            continuous variant of one movement (a larger or slower swing) then stays one
            primitive; ``None`` (default): the normality test alone (measured in
            docs/segmentation-study.md: on small clusters with a minority mode the dip test has
            little power, refuses splits the letters need and EM ends in a lower objective).
        auto_starts: the starts ``init="auto"`` runs and chooses among by the objective
            (default :data:`DEFAULT_STARTS`).
        max_iter, tol: ProbS stops when the MAP segmentations repeat and the log-likelihood
            changes by less than ``tol`` relative (default 1e-4), or after ``max_iter`` E-steps.
        prune_starts: with ``init="auto"``, run the starts' EM in lockstep and stop a start
            whose MAP segmentation has settled where another start's already is, or far below
            another start's objective (:mod:`pgm.inference.probs_race`; default on: the same
            segmentation as running every start to the end, in fewer E-steps).
        workers: how many starts of that race (and demonstrations' segment projections) run at
            once, on threads (their tensor operations then use ``torch.get_num_threads() //
            workers`` intra-op threads, restored afterwards; :mod:`pgm.inference.probs_race`).
            ``1`` (default): one after the other, each operation on all of torch's intra-op
            threads; ``None``: one per start, at most ``torch.get_num_threads()`` (2 on two
            cores).  The result does not depend on timing: each start computes exactly what it
            computes in a ``workers=1`` race at that intra-op thread count.  On two quiet cores
            the default is the faster (the letters: 3.9 s against 4.4 s, docs/speed.md); with
            another process competing for the cores, torch's two-thread operations wait for
            each other and ``workers=None`` is several times faster.
        primitive_charge: what ``init="auto"`` charges per primitive when it compares runs (the
            starts and the merge moves): it keeps the run of the highest *score*, the objective
            minus ``K`` times the charge.  ``"bic"`` (default): :func:`primitive_charge`, a
            Schwarz charge of two parameters per DoF on the tempered scale, ``D log n`` for ``n``
            MAP segments of ``D`` DoF, with replayed stretches counted once: the objective and
            ``n`` are scaled by the share of distinct stretches (:func:`_distinct_share`; 1.0
            unless demonstrations repeat each other exactly, about 0.3 on the 27 LASA words,
            whose copies otherwise pay a shape variant), and where that share is below 1 the
            variant merges compare ``K`` with ``K - 1`` (G-means may not split the joined pair
            again); ``"none"``: the objective alone (the old criterion, which
            on LASA words keeps a fourth primitive for a variant of one shape); a number: that
            charge.  With a charge the variant merges try every pair of primitives that G-means
            with the dip test keeps joined, except pairs that every demonstration
            uses both of (phases of one sequence, e.g. the chair's), and a merged run counts
            only where it ends with fewer primitives (measured in
            docs/segmentation-study.md, "Library size").
        held_out: where ``init="auto"`` compares its runs (the starts and the merge moves) by the
            *held-out* evidence instead of the score (:meth:`_held_out_scorer`:
            leave-one-out folds that also leave out the demonstrations replaying a stretch of
            the held-out one, :func:`_replays`).  ``"replays"``: where some demonstrations
            replay others (LASA words copy 7 recordings per shape; there every copy pays a shape
            variant in the tempered evidence, faster than any charge per primitive grows);
            ``"always"``; ``"never"`` (default): the score alone.
        svi_steps, svi_lr: Adam steps per phase (at most) and learning rate of ``method="svi"``
            (:mod:`pgm.inference.probs_svi`; ``max_iter`` bounds its phases).
        seed: seeds k-means++ where it is needed.
    """

    def __init__(self, method: str = "probs", *, n_basis: int = 15, ridge: float = 1e-4, cov_reg: float = 1e-3,
                 translation_invariant=False, offset_scale=None, gmeans_alpha: float = 1e-4,
                 max_primitives: int | None = None, max_iter: int = 30, tol: float = 1e-4,
                 gmm_iter: int = 100, temperature="max", init="auto", min_support: int = 3,
                 merge_cooccurring: bool | None = None, dip_alpha: float | None = None,
                 auto_starts: tuple = DEFAULT_STARTS, svi_steps: int = 150, svi_lr: float = 0.01,
                 prune_starts: bool = True, primitive_charge="bic", held_out="never", seed: int = 0,
                 workers: int | None = 1):
        if method not in METHODS:
            raise ConfigError(f"unknown segmentation method {method!r} (known: {', '.join(METHODS)})")
        if int(n_basis) < 2:
            raise ConfigError("n_basis must be at least 2")
        self.method = method
        self.n_basis = int(n_basis)
        self.ridge = float(ridge)
        self.cov_reg = float(cov_reg)
        self.translation_invariant = translation_invariant
        self.offset_scale = offset_scale
        self.gmeans_alpha = float(gmeans_alpha)
        self.max_primitives = max_primitives
        self.max_iter = int(max_iter)
        if self.max_iter < 1 or self.max_iter != max_iter:
            raise ConfigError(f"max_iter must be a positive integer, got {max_iter!r}")  # 0 gave NaN, no segments
        self.tol = float(tol)
        self.gmm_iter = int(gmm_iter)
        if temperature not in ("auto", "signal", "max"):
            try:
                temperature = float(temperature)
            except (TypeError, ValueError):
                raise ConfigError(f"temperature must be a number >= 1, 'max', 'auto' or 'signal', got {temperature!r}") \
                    from None
            if not temperature >= 1.0:
                raise ConfigError("temperature must be >= 1 or 'auto'")
        self.temperature = temperature
        if isinstance(init, str):
            if init not in STARTS:
                raise ConfigError(f"init must be one of {', '.join(STARTS)} or a list of segmentations, got {init!r}")
        else:
            init = [[(int(a), int(b), int(k)) for a, b, k in seg] for seg in init]
        self.init = init
        if int(min_support) < 1:
            raise ConfigError("min_support must be at least 1")
        self.min_support = int(min_support)
        self.merge_cooccurring = (init == "auto") if merge_cooccurring is None else bool(merge_cooccurring)
        if dip_alpha is not None and (isinstance(dip_alpha, (str, bool)) or not isinstance(dip_alpha, (int, float))
                                      or not 0.0 < float(dip_alpha) < 1.0):
            raise ConfigError(f"dip_alpha must be a number in (0, 1) or None, got {dip_alpha!r}")
        self.dip_alpha = None if dip_alpha is None else float(dip_alpha)
        auto_starts = (auto_starts,) if isinstance(auto_starts, str) else tuple(auto_starts)
        if not auto_starts or any(not isinstance(s, str) or s not in STARTS[1:] for s in auto_starts):
            raise ConfigError(f"auto_starts must name starts among {', '.join(STARTS[1:])}, got {auto_starts!r}")
        self.auto_starts = auto_starts
        self.svi_steps = int(svi_steps)
        self.prune_starts = bool(prune_starts)
        self.svi_lr = float(svi_lr)
        if isinstance(primitive_charge, bool) or not (
                primitive_charge in CHARGES or isinstance(primitive_charge, (int, float))
                and math.isfinite(primitive_charge) and primitive_charge >= 0):
            raise ConfigError(f"primitive_charge must be 'bic', 'none' or a finite number >= 0, got {primitive_charge!r}")
        self.primitive_charge = primitive_charge if isinstance(primitive_charge, str) else float(primitive_charge)
        if not isinstance(held_out, str) or held_out not in HELD_OUT:
            raise ConfigError(f"held_out must be one of {', '.join(HELD_OUT)}, got {held_out!r}")
        self.held_out = held_out
        self.seed = int(seed)
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ConfigError(f"workers must be a positive integer or None, got {workers!r}")
        self.workers = workers

    # ---- pieces -------------------------------------------------------------------------------
    def basis(self):
        from pgm.promp import RBFBasis

        return RBFBasis(self.n_basis)

    def _ti_mode(self):
        return "offset" if self.translation_invariant else False

    def _offset_scale(self, demos):
        if self.offset_scale is not None or not self.translation_invariant:
            return self.offset_scale
        return _default_offset_scale(demos)

    def _segment_data(self, demos, graphs, basis) -> _SegmentData:
        from .probs_race import default_workers, worker_pool

        def project(i):
            return project_graph_segments(demos[i], graphs[i], basis, self.ridge, bool(self.translation_invariant))

        # the demonstrations' projections are independent: on ``workers`` threads, as the race
        workers = default_workers(len(demos)) if self.workers is None else min(self.workers, len(demos))
        with worker_pool(workers) as pool:
            parts = list(pool.map(project, range(len(demos)))) if pool else [project(i) for i in range(len(demos))]
        Ws, Rs, demo_id, over = [], [], [], []
        for i, ((W, R), g) in enumerate(zip(parts, graphs)):
            Ws.append(W)
            Rs.append(R)
            demo_id.append(torch.full((W.shape[0],), i, dtype=torch.long))
            over.append(g.spans == 0)
        counts = torch.tensor([w.shape[0] for w in Ws])
        offset = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)])
        return _SegmentData(torch.cat(Ws), torch.cat(Rs), torch.cat(demo_id), offset, torch.cat(over))

    def _m_step(self, data: _SegmentData, alpha: torch.Tensor, map_rows: torch.Tensor,
                map_labels: torch.Tensor | None, basis, floor, generator):
        """G-means on the MAP segments (warm-started), then the weighted EM-GMM on all segments.

        ``map_rows=None`` (the ``init="prior"`` start, where no segmentation is preferred yet):
        a single primitive is fitted to all segments weighted by α — G-means starts from one
        cluster too — and the following M-steps split it where the MAP segments are not Gaussian.
        """
        w = alpha.clamp_min(0)
        labels = torch.full((data.W.shape[0],), -1, dtype=torch.long)
        if map_rows is None:
            # the prior start: one primitive for all segments; G-means splits it from the next M-step on
            map_rows = torch.nonzero(w > 1e-3 * w.max()).flatten()
            labels[map_rows] = 0
        else:
            if map_labels is not None and self.min_support > 1:
                # a primitive that only a couple of MAP segments use is a mixture component
                # collapsing onto them; its segments are re-clustered with the others
                counts = torch.bincount(map_labels)
                map_labels = torch.where(counts[map_labels] >= self.min_support, map_labels, -1)
            gm = gmeans(data.W[map_rows], alpha=self.gmeans_alpha, init_labels=map_labels,
                        max_k=self.max_primitives, dip_alpha=self.dip_alpha, generator=generator)
            labels[map_rows] = gm.labels
        lab_w = w.clone()
        lab_w[map_rows] = lab_w[map_rows].clamp_min(1e-3)  # MAP segments always seed their cluster
        fit = fit_weighted_gmm(data.W, lab_w, labels=labels, cov_reg=self.cov_reg, max_iter=self.gmm_iter)
        # the EM-GMM proper, on all segments weighted by alpha, from that initial fit
        first = fit
        fit = fit_weighted_gmm(data.W, w, init=fit.mixture, cov_reg=self.cov_reg, max_iter=self.gmm_iter)
        # what the weighted EM-GMM climbed (the EM-GMM baseline's objective trace)
        self._gmm_trace = tuple(h["log_likelihood"] for h in fit.history) or (first.log_likelihood,)
        resp = fit.responsibilities
        ab = w[:, None] * resp
        obs = (ab.T @ data.resid) / ab.sum(0).clamp_min(1e-300)[:, None]
        obs = torch.maximum(obs, floor)
        return library_from_mixture(fit.mixture, obs, basis), fit

    def memory_estimate(self, demos, graphs) -> int:
        """Bytes a fit on these segment graphs needs, roughly: per segment its projection
        (``D·B`` numbers, twice with translation invariance), residuals, marginals and the
        EM-GMM's per-component responsibilities and densities (``K`` from ``max_primitives``,
        else :data:`MEMORY_K`); the per-pair work is chunked and does not grow with the data."""
        n = sum(g.n_segments for g in graphs)
        D = int(torch.as_tensor(demos[0]).shape[-1]) if len(demos) else 1
        P = D * self.n_basis * (2 if self.translation_invariant else 1)
        K = self.max_primitives or MEMORY_K
        return 8 * n * (2 * P + 3 * D + 8 + 6 * K)

    def _check_memory(self, demos, graphs) -> None:
        """Refuse, before allocating, a fit that would exceed the memory budget (pgm.budget)."""
        from pgm.budget import check

        n = sum(g.n_segments for g in graphs)
        worst = max(range(len(graphs)), key=lambda i: graphs[i].n_segments)
        check(self.memory_estimate(demos, graphs),
              f"ProbS on {n} segments (demonstration {worst}: {graphs[worst].n_candidates} candidates, "
              f"{graphs[worst].n_segments} segments)",
              "bound the segments with SegmentGraph(max_span=..., max_skip=...) (pgm segment --max-span / --max-skip)")

    def _e_step(self, demos, graphs, library, offset_scale, kappa):
        """Segment marginals α, MAP segmentation, Σ log p(τ | Θ) and the objective for every
        demonstration.

        With temperature ``kappa`` κ > 1 the marginals and the MAP use the tempered segment
        likelihoods ``log p(s | θ_k) / κ`` (see the class docstring); the reported
        log-likelihood is always the untempered exact ``log p(τ | Θ)``; the objective is the
        tempered evidence ``Σ_τ log Z_κ(τ)`` (equal to the log-likelihood when κ = 1).
        """
        from pgm.likelihood import segment_log_likelihoods
        from pgm.models.segmentation import (log_partition, map_segmentation, segment_log_factors,
                                             segment_marginals)

        log_w = torch.log(library.weights)
        alphas, maps, ll, obj = [], [], 0.0, 0.0
        with torch.no_grad():  # one per-phase table for all demonstrations (pgm.likelihood)
            tables = segment_log_likelihoods(demos, graphs, library, translation_invariant=self._ti_mode(),
                                             offset_scale=offset_scale)
        for g, table in zip(graphs, tables):
            with torch.no_grad():
                logf = segment_log_factors(g, table, log_w)
                if kappa != 1.0:
                    ll += float(log_partition(g, logf)[-1] + g.log_prior_constant)
                    table = table / kappa
                    logf = segment_log_factors(g, table, log_w)
                alpha, log_z = segment_marginals(g, logf)  # log Z of the (tempered) factors too
                obj += float(log_z + g.log_prior_constant)
                segs, _ = map_segmentation(g, logf)
                ks = torch.argmax(table[segs] + log_w, dim=-1)
            alphas.append(alpha)
            maps.append((segs, [(int(g.starts[s]), int(g.stops[s]), int(k))
                                for s, k in zip(segs.tolist(), ks.tolist())]))
        return alphas, maps, (obj if kappa == 1.0 else ll), obj

    # ---- fit ----------------------------------------------------------------------------------
    def fit(self, demos, graphs) -> ProbSResult:
        """Segment ``demos`` (list of (T_i, D) tensors) over their ``graphs`` (SegmentGraphs).

        With ``init="auto"`` (method ``"probs"``) EM runs from each of ``auto_starts`` and
        the run with the highest objective (the tempered evidence Σ_τ log Z_κ(τ) that the
        tempered EM climbs) is returned; ``result.alternatives`` lists all runs.
        """
        demos = _check_inputs(demos, graphs)
        self._check_memory(demos, graphs)
        kappa = auto_temperature(graphs) if self.temperature == "auto" else \
            signal_temperature(demos) if self.temperature == "signal" else \
            max(auto_temperature(graphs), signal_temperature(demos)) if self.temperature == "max" else self.temperature
        basis = self.basis()
        ctx = _FitContext(demos, graphs, basis, _noise_floor(demos), self._offset_scale(demos),
                          self._segment_data(demos, graphs, basis), kappa)
        if self.method == "svi":  # SVI phases with G-means between them, from the given start
            from .probs_svi import fit_svi

            return fit_svi(self, ctx)
        if self.method != "probs":  # the baselines start from the over-segmentation
            return self._fit_from(ctx, "over-segmentation" if isinstance(self.init, str) else self.init)
        pruned = []
        if self.init != "auto":
            runs = [self._fit_from(ctx, self.init)]
        else:
            starts = [s for s in self.auto_starts if s != "rests" or _rests_apply(demos, graphs, self.n_basis)]
            starts = starts or self.auto_starts
            if self.prune_starts and len(starts) > 1:  # lockstep; starts that cannot win stop early
                from .probs_race import default_workers, race

                workers = default_workers(len(starts)) if self.workers is None else self.workers
                runs, pruned = race(self, ctx, starts, workers)
            else:
                runs = [self._fit_from(ctx, start) for start in starts]
        # the share of distinct stretches: the "bic" score's and the variant merges' (one pass)
        share = _distinct_share(demos) if self.primitive_charge == "bic" or self.merge_cooccurring else 1.0
        score = self._scorer(ctx, share)
        held = self._held_out_scorer(ctx) if self.merge_cooccurring and self.init == "auto" and \
            self.held_out != "never" else None    # only the variant merges compare by it
        best = max((r for r in runs if not any(r is p for p in pruned)), key=score)
        if self.merge_cooccurring:
            best, merged = self._merge_refine(ctx, best, score)
            runs += merged
            # with replays: K against K - 1 (by the held-out evidence where it is asked for)
            best, merged = self._merge_variants(ctx, best, held or score, capped=held is not None or share < 1)
            runs += merged
        alternatives = tuple({"start": r.start, "objective": r.objective, "score": score(r),
                              "n_primitives": r.n_primitives, "n_iter": r.n_iter, "converged": r.converged,
                              "pruned": any(r is p for p in pruned),
                              **({"held_out": held.cache[_key(r)]} if held and _key(r) in held.cache else {})}
                             for r in runs)
        return dataclasses.replace(best, alternatives=alternatives if len(runs) > 1 else ())

    def _merge_refine(self, ctx, best, score=None):
        """Merge moves out of over-split local optima: ``(best, tried runs)``.

        A pair of primitives ``(a, b)`` where, in the MAP segmentations, ``a`` is followed by
        ``b`` in at least :data:`MERGE_COOCCURRENCE` of ``a``'s uses *and* ``b`` preceded by
        ``a`` in as many of ``b``'s uses, is most likely one movement cut in two.  EM is
        restarted from the segmentations with those pairs joined (a warm start, the joined
        segments under a new label), and the result is kept if its objective is higher.
        Repeated until no pair qualifies or nothing improves.  Pairs that do not always occur
        together (different letters, different phases) are never tried, so a good solution
        costs nothing extra.  Nor are pairs that meet where the movement (nearly) stops
        (:func:`_joined_at_rest`): two phases with a rest between them are two movements, even
        where the tempered evidence would rather join them (measured on chair assembly: from
        the rests start the merges join true phases, K 4 → 2, F1 0.5).
        """
        def runs(best):
            pairs = _cooccurring_pairs(best.segmentations, MERGE_COOCCURRENCE, self.min_support)
            for pair in pairs:
                if not _joined_at_rest(ctx.demos, best.segmentations, pair):
                    run = self._fit_from(ctx, _join_pairs(best.segmentations, pair))
                    yield dataclasses.replace(run, start=f"merge {pair[0]}+{pair[1]} of {best.start}")

        return _climb(best, runs, score or self._scorer(ctx))

    def _merge_variants(self, ctx, best, score=None, capped=False):
        """Merge moves for variants of one movement: ``(best, tried runs)``.

        The normality test splits a continuously varying movement (a letter written larger and
        smaller) into several primitives.  Every pair of primitives whose MAP segments together
        are unimodal along the line through their means (:func:`pgm.inference.gmeans.unimodal_pairs`,
        the dip test at :data:`DIP_ALPHA`) is joined under one label, and EM is restarted from
        that labelling with G-means' dip test on (so the joined primitive is not split again
        where it has one mode); the run is kept if its tempered evidence is higher, at the same
        temperature.  Repeated until nothing improves.  Two different movements leave a gap
        between them, so no pair of them is tried (on the true segmentations of the letters,
        LASA words, chair and table tennis no pair of true primitives qualifies:
        docs/segmentation-study.md, "Variant merges").  ``capped`` (where demonstrations replay
        each other, :func:`_distinct_share` below 1): every pair is refitted with at most K - 1
        primitives, without the G-means check, and ``score`` decides K against K - 1 (copies of
        one recording are a mode of their own to G-means, which would split the pair again).
        """
        import copy

        from .gmeans import unimodal_pairs

        variant = copy.copy(self)
        variant.dip_alpha = DIP_ALPHA if self.dip_alpha is None else self.dip_alpha

        charged = self.primitive_charge != "none"

        def runs(best):
            if best.n_primitives <= 1:
                return
            rows, labels = _rows_of(ctx.graphs, ctx.data, best.segmentations)
            pairs = itertools.combinations(range(best.n_primitives), 2) if charged else \
                unimodal_pairs(ctx.data.W[rows], labels, DIP_ALPHA, min_size=max(self.min_support, 8))
            smaller = copy.copy(variant)  # capped: K against K - 1, G-means may not split again
            smaller.max_primitives = best.n_primitives - 1 if self.max_primitives is None else \
                min(self.max_primitives, best.n_primitives - 1)
            for a, b in pairs:
                if charged and _both_in_every_demo(best.segmentations, a, b):
                    continue  # both used in every demonstration: two phases of one sequence
                relabelled = [[(s, e, a if k == b else k) for s, e, k in seg] for seg in best.segmentations]
                if capped:
                    run = smaller._fit_from(ctx, relabelled)
                    yield dataclasses.replace(run, start=f"variants {a}+{b} of {best.start}")
                    continue
                if charged and gmeans(ctx.data.W[rows], alpha=self.gmeans_alpha, init_labels=torch.where(
                        labels == b, a, labels), max_k=self.max_primitives, dip_alpha=variant.dip_alpha).k \
                        >= best.n_primitives:
                    continue  # G-means with the dip test splits the joined pair again: no smaller library
                run = variant._fit_from(ctx, relabelled)
                if not charged or run.n_primitives < best.n_primitives:  # with a charge: a smaller library
                    yield dataclasses.replace(run, start=f"variants {a}+{b} of {best.start}")

        return _climb(best, runs, score or self._scorer(ctx))

    def _held_out_scorer(self, ctx):
        """What ``init="auto"`` compares its runs by where ``held_out`` applies (else ``None``):
        the held-out evidence of a run, :func:`leave_one_out_log_likelihood` with
        ``score="evidence"``, Ledoit-Wolf covariances and folds that also leave
        out the demonstrations replaying a stretch of the held-out one (:func:`_replays`); a
        run's MAP segmentations are scored once.  ``None`` with ``held_out="replays"`` where no
        demonstration replays another, or where some demonstration replays all the others (a
        fold with nothing to train on).

        Why held out, and why the replays leave their fold: a replayed recording counts once
        per copy in the tempered evidence, so a primitive for one recording's copies (a shape
        variant) gains with every copy, while a per-primitive charge grows with the number of
        segments only logarithmically (LASA words: 27 words, about 4 copies per recording, kept
        K 4-6 for 3 shapes under the ``D log n`` charge).  A fold that still trains on copies of
        the held-out letters rewards the same memorising; with them left out every held-out
        letter is a recording the library has not seen, which a shape's primitive predicts and
        a variant's does not.  Tempered, because the untempered evidence prefers shorter
        segments (more primitives per movement), which the temperature is there to stop."""
        exclude = _replays(ctx.demos)
        if self.held_out == "replays" and not any(exclude):
            return None
        if any(len(e) >= len(ctx.demos) - 1 for e in exclude):
            return None
        cache = {}

        def held_out(run):
            key = _key(run)
            if key not in cache:
                cache[key] = leave_one_out_log_likelihood(
                    ctx.demos, ctx.graphs, run.segmentations, n_basis=self.n_basis, ridge=self.ridge,
                    cov_reg=self.cov_reg, translation_invariant=bool(self.translation_invariant),
                    offset_scale=self.offset_scale, score="evidence", exclude=exclude, covariance="ledoit-wolf")
            return cache[key]

        held_out.cache = cache
        return held_out

    def _scorer(self, ctx, share=None):
        """The score ``init="auto"`` compares runs by: the objective minus ``K`` times the
        per-primitive charge (``primitive_charge``) of the run's own MAP segmentation; with
        ``"bic"`` the objective and the segment count scaled by :func:`_distinct_share`
        (``s · objective - K · D log(s · n)``, the plain charged score where ``s = 1``;
        ``share``: that share where the caller has it)."""
        dof = ctx.demos[0].shape[1]
        if share is None:
            share = _distinct_share(ctx.demos) if self.primitive_charge == "bic" else 1.0

        def score(run):
            if self.primitive_charge == "none":
                return run.objective
            n = sum(len(seg) for seg in run.segmentations)
            if self.primitive_charge != "bic":
                return run.objective - self.primitive_charge * run.n_primitives
            # replayed stretches counted once: the objective and n scaled by the distinct share
            return share * run.objective - primitive_charge(dof, max(share * n, 1.0)) * run.n_primitives

        return score

    def _first_library(self, ctx, start, generator):
        """The first M-step of a start: ``(library, schedule)`` (schedule: κ factors per E-step)."""
        data, graphs = ctx.data, ctx.graphs
        map_labels = None
        schedule = ANNEAL if start == "annealed" else ()
        if start == "rests":
            # cut where the movement (nearly) stops; the k-th movement of every demo starts as
            # primitive k, G-means splits those that differ
            start = _rest_segmentations(ctx.demos, graphs, self.n_basis)
        if not isinstance(start, str):
            # a warm start from labelled segmentations (given, e.g. a previous result's, or rests)
            map_rows, map_labels = _rows_of(graphs, data, start)
            alpha = torch.zeros(data.W.shape[0], dtype=DTYPE)
            alpha[map_rows] = 1.0
        elif start in ("prior", "annealed"):
            # every segment weighted by its prior marginal (eq. 3.8 alone)
            from pgm.models.segmentation import segment_marginals

            alpha = torch.cat([segment_marginals(g, g.log_prior)[0] for g in graphs])
            map_rows = None
        else:
            # the over-segmentation: every candidate a transition
            alpha = data.over.to(DTYPE)
            map_rows = torch.nonzero(data.over).flatten()
        library, _ = self._m_step(data, alpha, map_rows, map_labels, ctx.basis, ctx.floor, generator)
        return library, schedule

    def _fit_from(self, ctx, start) -> ProbSResult:
        """EM from one start until it converges (or ``max_iter``)."""
        run = self._em_run(ctx, start)
        while True:
            try:
                next(run)
            except StopIteration as done:
                return done.value

    def _em_run(self, ctx, start):
        """EM from one start as a generator (:func:`pgm.inference.probs_race.race` runs several in
        lockstep): after every E-step that does not end the run it yields ``(objective, frozen,
        at_target, map_key)`` — ``frozen``: the MAP segmentation repeated after the start's
        temperature schedule, ``at_target``: the E-step ran at the target temperature κ,
        ``map_key``: :func:`pgm.inference.probs_race.map_key` of the MAP — and, sent ``True``,
        stops and returns the result so far (``converged=False``)."""
        from .probs_race import map_key

        demos, graphs, data = ctx.demos, ctx.graphs, ctx.data
        generator = torch.Generator().manual_seed(self.seed)
        library, schedule = self._first_library(ctx, start, generator)
        name = start if isinstance(start, str) else "given"
        history = []
        if self.method == "em-gmm":
            return self._finish_fixed(demos, graphs, library, data, ctx.offset_scale, history)

        kappa = ctx.kappa
        prev_keys, prev_ll, converged = None, None, False
        alphas, maps, ll, obj = [], [], float("nan"), float("nan")
        it = 0
        bar = progress(range(1, self.max_iter + 1), desc=f"ProbS ({name})")
        for it in bar:
            factor = schedule[it - 1] if it <= len(schedule) else 1.0
            alphas, maps, ll, obj = self._e_step(demos, graphs, library, ctx.offset_scale, kappa * factor)
            keys = [tuple(m[0].tolist()) for m in maps]
            changed = prev_keys is None or keys != prev_keys
            history.append({
                "iteration": it, "n_primitives": len(library), "log_likelihood": ll, "objective": obj,
                "temperature": kappa * factor,
                "active_transitions": sum(len(m[1]) - 1 for m in maps) / len(maps), "changed": changed,
            })
            if (not changed and prev_ll is not None and it > len(schedule) + 1
                    and abs(ll - prev_ll) <= self.tol * max(1.0, abs(ll))):
                converged = True
                break
            prev_keys, prev_ll = keys, ll
            if it == self.max_iter:
                break
            if (yield obj, not changed and it > len(schedule) + 1, it > len(schedule), map_key(m[1] for m in maps)):
                break  # stopped by the race of the starts: this start cannot win
            # M-step
            alpha = torch.cat(alphas)
            rows = torch.cat([data.offset[i] + m[0] for i, m in enumerate(maps)])
            labels = torch.cat([torch.tensor([k for (_, _, k) in m[1]], dtype=torch.long) for m in maps])
            library, _ = self._m_step(data, alpha, rows, labels, ctx.basis, ctx.floor, generator)
        library, segs = _relabel_library(library, [m[1] for m in maps])
        trace = ("tempered evidence Σ log Z_κ(τ)", tuple(h["objective"] for h in history))
        return ProbSResult(library, segs, history, ll, alphas, "probs", converged, it, obj, name,
                           objective_trace=trace)

    def _finish_fixed(self, demos, graphs, library, data, offset_scale, history):
        """The EM-GMM baseline: keep the over-segmentation, label each segment by the GMM."""
        from pgm.models.segmentation import SegmentedTrajectory

        segs, ll, alphas = [], 0.0, []
        for i, (x, g) in enumerate(zip(demos, graphs)):
            dist = SegmentedTrajectory(g, library, translation_invariant=self._ti_mode(), offset_scale=offset_scale)
            post = dist.posterior(x)
            ll += float(post.log_z)
            alphas.append(post.alpha.detach())
            rows = torch.nonzero(g.spans == 0).flatten()
            mix_resp = _mixture_of(library).responsibilities(data.W[data.offset[i] + rows])
            ks = mix_resp.argmax(-1)
            segs.append([(int(g.starts[s]), int(g.stops[s]), int(k)) for s, k in zip(rows.tolist(), ks.tolist())])
        history.append({"iteration": 1, "n_primitives": len(library), "log_likelihood": ll,
                        "active_transitions": sum(len(s) - 1 for s in segs) / len(segs), "changed": True})
        library, segs = _relabel_library(library, segs)
        trace = ("penalised weighted EM-GMM log-likelihood (weight space)", getattr(self, "_gmm_trace", ()))
        return ProbSResult(library, segs, history, ll, alphas, "em-gmm", True, 1, objective_trace=trace)


def _key(run) -> tuple:
    """A run's MAP segmentations as a hashable key."""
    return tuple(tuple(seg) for seg in run.segmentations)


def _rest_speed(x) -> torch.Tensor:
    """Speed of the per-DoF standardised trajectory (T,), the scale of :data:`REST_SPEED`."""
    return (torch.gradient(x, dim=0)[0] / x.std(0).clamp_min(1e-12)).norm(dim=-1)


def _joined_at_rest(demos, segmentations, pair) -> bool:
    """Whether most junctions of primitive ``a`` followed by ``b`` lie at a rest (speed below
    :data:`REST_SPEED` of the demonstration's peak)."""
    at_rest = total = 0
    for x, seg in zip(demos, segmentations):
        speed = None
        for (_, _, a), (cut, _, b) in zip(seg, seg[1:]):  # a handful of segments per demo
            if (a, b) == tuple(pair):
                speed = _rest_speed(x) if speed is None else speed
                at_rest += bool(speed[cut] < REST_SPEED * speed.max())
                total += 1
    return total > 0 and 2 * at_rest > total


def _rests_apply(demos, graphs, min_length: int) -> bool:
    """Whether the rests start's assumption holds: every demonstration has about the same number
    of movements between rests (within :data:`REST_SPREAD`).  Words of letters (4–11 rest-to-rest
    movements for 3 letters) and table tennis (2–4 swings) do not; chair assembly (4 phases, an
    occasional extra pause) and LASA words (3 letters, at rest between them) do."""
    counts = [len(s) for s in _rest_segmentations(demos, graphs, min_length)]
    return max(counts) - min(counts) <= REST_SPREAD


def _rest_segmentations(demos, graphs, min_length: int):
    """The ``"rests"`` start: per demo, cut at the candidates where the speed of the per-DoF
    standardised trajectory is below :data:`REST_SPEED` of its peak (the movement nearly stops),
    keeping segments of at least ``min_length`` samples; segment k of a demo is labelled k."""
    out = []
    for x, g in zip(demos, graphs):
        T = x.shape[0]
        speed = _rest_speed(x)
        cuts = []
        for c in g.candidates.tolist():  # a handful of candidates per demo, not a hot path
            if speed[c] < REST_SPEED * speed.max() and c - (cuts[-1] if cuts else 0) >= min_length \
                    and T - c >= min_length:
                cuts.append(int(c))
        out.append([(a, b, k) for k, (a, b) in enumerate(zip([0, *cuts], [*cuts, T]))])
    return out


def primitive_charge(dof: int, n_segments: int) -> float:
    """The default per-primitive charge of ``init="auto"`` (ProbS ``primitive_charge="bic"``):
    Schwarz's ``(p / 2) log n`` with ``p = 2 D`` parameters per primitive and ``n`` the MAP
    segments, i.e. ``D log n``.

    Why two per DoF: the objective is tempered, each segment's log-likelihood divided by κ
    (about twice a stroke's length in samples), so a segment weighs about as much as one
    observation per DoF, and at that resolution a primitive is a mean and a spread per DoF;
    its weight-space detail (``D·B`` means and their covariance) is not resolved, and
    charging for it (the plain parameter count) joins the true phases of the 7-DoF chair.
    """
    if int(dof) < 1 or int(n_segments) < 1:
        raise DataError(f"primitive_charge needs at least one DoF and one segment, got {dof} and {n_segments}")
    return float(dof) * math.log(n_segments)


def _climb(best, runs, score=lambda r: r.objective):
    """Greedy rounds of moves: ``runs(best)`` yields the fitted runs of one round's moves; the
    highest ``score`` (default: the objective) above ``best``'s (by more than 1e-9 relative)
    becomes the next ``best``, until a round improves nothing.  The score rises strictly every
    round, so no state is visited twice.  Returns ``(best, every run tried)``."""
    tried = []
    while True:
        improved = None
        for run in runs(best):
            tried.append(run)
            if score(run) > score(best) + 1e-9 * abs(score(best)) and (
                    improved is None or score(run) > score(improved)):
                improved = run
        if improved is None:
            return best, tried
        best = improved


def _both_in_every_demo(segmentations, a: int, b: int) -> bool:
    """Whether primitives ``a`` and ``b`` are both used in every demonstration (phases of one
    fixed sequence; a variant of a movement replaces its twin in some demonstrations)."""
    return all({a, b} <= {k for _, _, k in seg} for seg in segmentations)


def _cooccurring_pairs(segmentations, fraction: float, min_count: int) -> list:
    """Primitive pairs ``(a, b)`` that follow each other in at least ``fraction`` of the uses of
    both (and at least ``min_count`` times), most frequent first."""
    from collections import Counter

    uses, pairs = Counter(), Counter()
    for seg in segmentations:
        labels = [k for _, _, k in seg]
        uses.update(labels)
        pairs.update(zip(labels, labels[1:]))
    out = [(n, p) for p, n in pairs.items()
           if n >= min_count and n >= fraction * uses[p[0]] and n >= fraction * uses[p[1]]]
    return [p for n, p in sorted(out, key=lambda t: (-t[0], t[1]))]


def _join_pairs(segmentations, pair) -> list:
    """Segmentations with every consecutive ``(a, b)`` joined into one segment (new label)."""
    new = 1 + max(k for seg in segmentations for _, _, k in seg)
    out = []
    for seg in segmentations:
        joined, i = [], 0
        while i < len(seg):
            if i + 1 < len(seg) and (seg[i][2], seg[i + 1][2]) == tuple(pair):
                joined.append((seg[i][0], seg[i + 1][1], new))
                i += 2
            else:
                joined.append(seg[i])
                i += 1
        out.append(joined)
    return out


def _rows_of(graphs, data, segmentations):
    """Row indices (into the stacked segment data) and labels of given labelled segmentations."""
    if len(segmentations) != len(graphs):
        raise DataError(f"init has {len(segmentations)} segmentations for {len(graphs)} demonstrations")
    rows, labels = [], []
    for i, (g, seg) in enumerate(zip(graphs, segmentations)):
        if not seg or seg[0][0] != 0 or seg[-1][1] != g.n_samples:
            raise DataError(f"init segmentation {i} must tile [0, {g.n_samples})")
        cuts = [a for a, _, _ in seg[1:]]
        try:
            idx = g.segmentation_from_active(torch.tensor(cuts, dtype=torch.long))
        except DataError as e:
            raise DataError(f"init segmentation {i}: {e}") from None
        rows.append(data.offset[i] + idx)
        labels.extend(k for _, _, k in seg)
    lab = torch.tensor(labels, dtype=torch.long)
    _, lab = torch.unique(lab, return_inverse=True)
    return torch.cat(rows), lab


def auto_temperature(graphs) -> float:
    """The data-derived E-step temperature: twice the mean number of samples between
    consecutive candidates (the mean over-segmentation segment length), at least 1.

    The per-time-step likelihood (eq. 3.1) counts every sample as independent evidence, but the
    samples of a smooth movement between two candidate points are strongly correlated; dividing
    the segment log-likelihoods by this length counts every other inter-candidate stretch about
    once, which keeps the segment priors and mixing weights from being swamped.  (Factor 2:
    measured on the letters and LASA words, 1× still leaves a letter split in two, 2–2.5× finds
    the letters on both; see docs/segmentation.md.)
    """
    lengths = [g.n_samples / (g.n_candidates + 1) for g in graphs]
    return max(1.0, 2.0 * sum(lengths) / len(lengths))


#: a speed minimum counts as a stroke boundary when it is below this fraction of the lower of its
#: two neighbouring speed maxima (and those are above :data:`SIGNAL_FLOOR` of the peak speed)
SIGNAL_DIP = 0.5
SIGNAL_FLOOR = 0.05


def signal_temperature(demos, smooth: float = 2.0) -> float:
    """An E-step temperature from the demonstrations alone (``temperature="signal"``): twice the
    mean number of samples per stroke, a stroke being what lies between two clear dips of the
    speed (a local minimum below :data:`SIGNAL_DIP` of both neighbouring maxima; the speed of
    the per-DoF standardised, Gaussian-smoothed trajectory, ``smooth`` samples).

    Unlike :func:`auto_temperature` it does not depend on the candidates, so adding false
    candidates does not lower it (on the letters it is close to the candidate-based value;
    docs/segmentation-study.md measures both)."""
    from pgm.segments import _local_extrema, _smooth

    spans = []
    for x in demos:
        x = torch.as_tensor(x, dtype=DTYPE)
        v = torch.gradient(_smooth(x, smooth, 1.0), dim=0)[0] / x.std(0).clamp_min(1e-12)
        speed = v.norm(dim=-1)
        mx, mn = _local_extrema(speed, "max"), _local_extrema(speed, "min")
        n = 0
        if mx.numel() >= 2 and mn.numel():
            pos = torch.searchsorted(mx, mn)
            inner = (pos > 0) & (pos < mx.numel())
            m, left, right = mn[inner], mx[pos[inner] - 1], mx[pos[inner].clamp(max=mx.numel() - 1)]
            lo = torch.minimum(speed[left], speed[right])
            n = int(((lo > SIGNAL_FLOOR * speed.max()) & (speed[m] < SIGNAL_DIP * lo)).sum())
        spans.append(x.shape[0] / (n + 1))
    return max(1.0, 2.0 * sum(spans) / len(spans))


def _mixture_of(library) -> GaussianMixture:
    return GaussianMixture(library.weights, torch.stack([p.mean_w for p in library.promps]),
                           torch.stack([p.cov_w for p in library.promps]))


def _relabel_library(library, segmentations):
    """Drop primitives no segmentation uses and number the rest by first use."""
    from pgm.promp import Library

    order = []
    for seg in segmentations:
        for _, _, k in seg:
            if k not in order:
                order.append(k)
    if not order:
        return library, segmentations
    remap = {k: i for i, k in enumerate(order)}
    lib = Library(tuple(library.promps[k] for k in order), library.weights[torch.tensor(order)])
    segs = [[(s, e, remap[k]) for s, e, k in seg] for seg in segmentations]
    return lib, segs


# ---------------------------------------------------------------------------------------------
# leave-one-out (§3.4.1)


def leave_one_out_log_likelihood(demos, graphs, segmentations, *, n_basis: int = 15, ridge: float = 1e-4,
                                 cov_reg: float = 1e-3, translation_invariant=False, offset_scale=None,
                                 score: str = "segments", exclude=None, covariance: str = "ridge",
                                 temperature: float = 1.0) -> float:
    """Average held-out log-likelihood of learned segmentations (§3.4.1).

    For each demonstration τ, one ProMP per primitive label is fitted to the labelled segments of
    all *other* demonstrations (mixing weights from their counts), and τ is scored:

    * ``score="segments"`` (the thesis' ℓ̄): Σ_{s ∈ S_τ} log Σ_k λ_k p(s | θ_k) over τ's own
      learned segments;
    * ``score="evidence"``: the exact ``log p(τ | Θ)`` summed over all segmentations of τ's graph;
    * ``score="tempered"``: the tempered evidence ``log Z_κ(τ)`` that ProbS climbs, each
      segment log-likelihood divided by ``temperature`` κ (equal to ``"evidence"`` at κ = 1);
      ``leave_one_out_log_likelihood(..., score="tempered")`` of a fit at its own κ;
    * a tuple of these names: a tuple of the scores, from one fit per fold.

    Nothing fitted sees τ: the noise floor and (translation-invariant, ``offset_scale=None``)
    the offset prior's scale are computed from the other demonstrations of each fold too.
    ``exclude`` (default ``None``: the thesis' folds) gives per demonstration τ the indices of
    further demonstrations left out of τ's fold, e.g. those that replay a recording τ also
    contains: with copies of τ's pieces in the training folds the score rewards a library that
    memorises recordings (one primitive per copy) rather than one that generalises.
    ``covariance``: how each label's weight covariance is estimated from the fold's segments:
    ``"ridge"`` (default, :func:`library_from_segments`: the sample covariance plus
    ``cov_reg`` times the average variance, over the label's segment count) or
    ``"ledoit-wolf"`` (:func:`_ledoit_wolf`, shrunk towards a multiple of the identity by the
    data-chosen Ledoit-Wolf intensity, plus the same ridge).  With fewer segments than weight
    dimensions (chair: 5 segments per phase in 105 dimensions) the ridge estimate is nearly
    singular and a held-out segment pays for every direction the few training segments did not
    span, so the score then ranks libraries by segments per label rather than by fit.
    Returns the average over demonstrations.
    """
    from pgm.metrics import leave_one_out
    from pgm.promp import RBFBasis
    from pgm.segments import SegmentGraph

    from pgm.models.segmentation import SegmentedTrajectory, segment_log_likelihood

    names = (score,) if isinstance(score, str) else tuple(score)
    for name in names:
        if name not in ("segments", "evidence", "tempered"):
            raise ConfigError(f"score must be 'segments', 'evidence' or 'tempered', got {name!r}")
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or not temperature >= 1.0 \
            or not math.isfinite(temperature):
        raise ConfigError(f"temperature must be a finite number >= 1, got {temperature!r}")
    if covariance not in ("ridge", "ledoit-wolf"):
        raise ConfigError(f"covariance must be 'ridge' or 'ledoit-wolf', got {covariance!r}")
    demos = _check_inputs(demos, graphs)
    basis = RBFBasis(int(n_basis))
    ti = "offset" if translation_invariant else False

    projections = {}

    def projected(j):  # every demonstration's segment projections, once for all folds
        if j not in projections:
            projections[j] = _segment_projections(demos[j], segmentations[j], basis, ridge,
                                                  bool(translation_invariant))
        return projections[j]

    def fit(train):
        # everything the held-out demonstration is scored with -- primitives, noise floor and
        # the offset prior's scale -- comes from the other demonstrations only
        others = [demos[j] for j in train]
        proj = [projected(j) for j in train]
        lib, _ = library_from_segments(others, [segmentations[j] for j in train], basis,
                                       ridge=ridge, cov_reg=cov_reg,
                                       translation_invariant=bool(translation_invariant),
                                       noise_floor=_noise_floor(others), projections=proj)
        if covariance == "ledoit-wolf":
            lib = _shrunk_library(lib, others, [segmentations[j] for j in train], basis, ridge, cov_reg,
                                  bool(translation_invariant), projections=proj)
        scale = offset_scale
        if translation_invariant and scale is None:
            scale = _default_offset_scale(others)
        return lib, scale

    def scorer(fitted, i, score=names[0]):
        lib, scale = fitted
        x = demos[i]
        if score == "evidence":
            return float(SegmentedTrajectory(graphs[i], lib, translation_invariant=ti,
                                             offset_scale=scale).log_prob(x))
        if score == "tempered":
            from pgm.likelihood import segment_log_likelihoods
            from pgm.models.segmentation import segment_log_factors, segment_marginals

            g = graphs[i]
            with torch.no_grad():
                table = segment_log_likelihoods([x], [g], lib, translation_invariant=ti, offset_scale=scale)[0]
                logf = segment_log_factors(g, table / float(temperature), torch.log(lib.weights))
                return float(segment_marginals(g, logf)[1] + g.log_prior_constant)
        seg = segmentations[i]
        g = SegmentGraph(x.shape[0], [s[0] for s in seg[1:]], max_skip=0)
        ll = segment_log_likelihood(x, g, lib, translation_invariant=ti, offset_scale=scale)
        return float(torch.logsumexp(ll + torch.log(lib.weights), -1).sum())

    if isinstance(score, str) and exclude is None:
        return leave_one_out(len(demos), fit, scorer)
    n = len(demos)
    totals = [0.0] * len(names)
    for i, train in enumerate(_loo_folds(n, [()] * n if exclude is None else exclude)):
        fitted = fit(train)  # one fit per fold for all the scores asked for
        for j, name in enumerate(names):
            totals[j] += float(scorer(fitted, i, name))
    return totals[0] / n if isinstance(score, str) else tuple(t / n for t in totals)


def _ledoit_wolf(x: torch.Tensor) -> torch.Tensor:
    """Ledoit-Wolf (2004) estimate of the covariance of the rows of ``x`` (N, P): the sample
    covariance (1/N) shrunk towards μI, μ its mean eigenvalue, with the intensity that minimises
    the estimated expected Frobenius loss (scikit-learn's ``ledoit_wolf``; zeros for one row)."""
    from sklearn.covariance import ledoit_wolf

    if x.shape[0] < 2:
        return torch.zeros(x.shape[1], x.shape[1], dtype=x.dtype)
    cov, _ = ledoit_wolf(x.detach().cpu().numpy())
    return torch.from_numpy(cov).to(x.dtype)


def _shrunk_library(lib, demos, segmentations, basis, ridge, cov_reg, translation_invariant, projections=None):
    """``lib`` (from :func:`library_from_segments` on the same segments) with each label's
    weight covariance the Ledoit-Wolf estimate of its segments' projections plus the ridge fit's
    ``ρ / n_k`` (ρ = ``cov_reg`` times the average variance); means, noise and weights kept.
    ``projections``: as in :func:`library_from_segments`."""
    from pgm.promp import Library, ProMP

    from .gmm import regularisation_scale

    Ws, labs = [], []
    for i, (x, seg) in enumerate(zip(demos, segmentations)):
        Ws.append((projections[i] if projections is not None else
                   _segment_projections(x, seg, basis, ridge, translation_invariant))[0])
        labs += [int(s[2]) for s in seg]
    W, lab = torch.cat(Ws), torch.tensor(labs, dtype=torch.long)
    rho = cov_reg * regularisation_scale(W)
    eye = torch.eye(W.shape[1], dtype=W.dtype)
    labels = torch.unique(lab).tolist()  # library_from_segments' label order
    if len(labels) != len(lib):
        raise DataError(f"{len(labels)} labels in the segmentations but {len(lib)} primitives in the library")
    promps = []
    for p, k in zip(lib.promps, labels):
        rows = W[lab == k]
        promps.append(ProMP(p.basis, p.mean_w, _ledoit_wolf(rows) + rho / rows.shape[0] * eye, p.obs_cov))
    return Library(tuple(promps), lib.weights)


def _window_codes(demos, window: int = REPLAY_WINDOW):
    """Per demonstration the integer codes of its moving windows, ``None`` where no
    demonstration moves: every ``window`` consecutive samples less the first (equal codes:
    equal up to a translation, to 1e-9 of the data range) whose displacement reaches 1 % of the
    range (so shared rests do not count)."""
    scale = max(float((x.max(0).values - x.min(0).values).max()) for x in demos)
    if not scale > 0:
        return None
    step = 1e-9 * scale
    out = []
    for x in demos:
        if x.shape[0] < window:
            out.append([])
            continue
        w = x.unfold(0, window, 1)  # (T - window + 1, D, window)
        w = w - w[..., :1]
        w = w[w.abs().amax(dim=(1, 2)) >= 1e-2 * scale]
        out.append(list(map(tuple, torch.round(w / step).to(torch.long).flatten(1).tolist())))
    return out


def _replays(demos, window: int = REPLAY_WINDOW) -> list[list[int]]:
    """Per demonstration the other demonstrations that replay a stretch of it: a moving window
    with the same code (:func:`_window_codes`).  Recorded or simulated demonstrations with their
    own noise never share one; LASA words do (each letter is one of 7 recordings, translated),
    and for them this equals the recordings the words share
    (``benchmarks/segmentation_compare.py``'s ``shared_recordings``)."""
    codes = _window_codes(demos, window)
    if codes is None:
        return [[] for _ in demos]
    owners: dict = {}
    for i, cs in enumerate(codes):
        for code in cs:
            owners.setdefault(code, set()).add(i)
    shared = [set() for _ in demos]
    for group in owners.values():
        if len(group) > 1:
            for i in group:
                shared[i] |= group - {i}
    return [sorted(g) for g in shared]


def _distinct_share(demos, window: int = REPLAY_WINDOW) -> float:
    """The share of distinct stretches among the moving windows of all demonstrations
    (:func:`_window_codes`, within and across demonstrations): 1.0 exactly where nothing is
    replayed; for LASA words about the number of distinct letter recordings over the number of
    letters (27 words: 0.2-0.3, each recording about four times)."""
    codes = _window_codes(demos, window)
    if codes is None:
        return 1.0
    total = sum(len(cs) for cs in codes)
    distinct = len(set().union(*codes))
    return 1.0 if total == 0 or distinct == total else distinct / total


def _loo_folds(n: int, exclude) -> list[list[int]]:
    """The training demonstrations of each fold: all but i and ``exclude[i]`` (checked before
    any fit; a fold left with no training demonstration is an error)."""
    if len(exclude) != n:
        raise DataError(f"exclude must name one set of demonstrations per demonstration ({n}), got {len(exclude)}")
    folds = []
    for i in range(n):
        drop = {int(j) for j in exclude[i]}
        if not drop <= set(range(n)):
            raise DataError(f"exclude[{i}] names demonstrations outside 0..{n - 1}: {sorted(drop - set(range(n)))}")
        folds.append([j for j in range(n) if j != i and j not in drop])
        if not folds[-1]:
            raise DataError(f"exclude[{i}] leaves demonstration {i}'s fold with no training demonstration")
    return folds
