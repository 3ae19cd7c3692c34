"""Running a task end to end: the library side of ``pgm segment``, ``pgm induce`` and ``pgm learn``.

Each entry point takes the task's data or model objects (never a task name: the registry of
built-in tasks is :mod:`pgm.sim.tasks`, which this package does not import) and the algorithm's
settings, and returns the fitted result:

* :func:`segment` — ProbS (or a baseline) on demonstrations with candidate transitions;
* :func:`induce` — MH over grammar space (or beam search) on an induction task's sequences;
  :func:`posterior_traces` gives the traversed grammars' posteriors under every prior
  (Figures 4.6 / 4.9, drawn by :func:`pgm.plots.plot_induction`);
* :func:`learn` — NPG or REINFORCE on a reward task (one model or a curriculum of stages), with
  the learned policy evaluated against the task's exact reference; :func:`learner` builds the
  algorithm from a task's settings;
* :func:`recover_probabilities` — inside-outside from a random start on sentences sampled from
  a known grammar (the grammar stage of ``pgm demo``);
* :func:`sample_trees` — sentences and trees drawn from a grammar by the vectorised sampler or the
  Pyro program (``pgm sample``).

The objects a task provides are duck-typed: a segmentation or induction task needs only the
attributes named in each docstring (:class:`pgm.sim.tasks.InductionTask` and
:class:`pgm.sim.tasks.RLTask` have them).
"""

from __future__ import annotations

import contextlib
import math

import torch

from pgm.errors import ConfigError

INDUCTION_METHODS = ("mh", "beam", "search", "mcts")
INDUCTION_INITS = ("lgg", "beam")
LEARN_METHODS = ("npg", "reinforce")


# ---------------------------------------------------------------------------------------------
# segmentation
# ---------------------------------------------------------------------------------------------
def segment(demos, candidates, *, method="probs", translation_invariant=False, seed=0, n_basis=None,
            temperature=None, transition_prob=0.2, max_iter=30, init="auto", max_span=None, max_skip=None,
            svi_steps=None, sweeps=None):
    """Run ProbS (``method="probs"``) or a baseline (``"em-gmm"``, ``"svi"``, ``"bp-ar-hmm"``) on
    demonstrations (``(T_i, D)`` tensors) with their candidate transition points; returns ``(result, graphs)``:
    the :class:`~pgm.inference.probs.ProbS` result and the :class:`pgm.SegmentGraph` per demo
    (``transition_prob`` is eq. 3.8's p_c; ``max_span`` samples / ``max_skip`` candidates bound
    the segments, see :class:`pgm.SegmentGraph`).  ``n_basis`` and ``temperature`` default to
    ProbS's.  ``svi_steps``: Adam steps per SVI phase (:mod:`pgm.inference.probs_svi`).
    ``"bp-ar-hmm"`` (:mod:`pgm.inference.bp_ar_hmm`, result a ``BPARHMMResult``) uses no
    candidates and no ``init``; ``sweeps`` Gibbs sweeps (default 100); it models the velocities
    with AR order 2 when ``translation_invariant``, else the positions with order 1 (the
    settings thesis §3.4 found best).  The global torch generator is seeded with ``seed`` inside
    the fit and restored after it."""
    from pgm.segments import SegmentGraph

    from .probs import ProbS

    graphs = [SegmentGraph(x.shape[0], c, transition_prob=transition_prob, max_span=max_span, max_skip=max_skip)
              for x, c in zip(demos, candidates)]
    if method == "bp-ar-hmm":
        from .bp_ar_hmm import BPARHMM

        bp = BPARHMM(n_sweeps=100 if sweeps is None else int(sweeps), n_basis=n_basis or 15, seed=seed,
                     translation_invariant=translation_invariant, velocity=bool(translation_invariant),
                     ar_order=2 if translation_invariant else 1)
        return bp.fit(demos), graphs
    kw = {}
    if svi_steps is not None:
        kw["svi_steps"] = svi_steps
    if n_basis is not None:
        kw["n_basis"] = n_basis
    if temperature is not None:
        kw["temperature"] = temperature
    algo = ProbS(method, translation_invariant=translation_invariant, max_iter=max_iter, seed=seed, init=init, **kw)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return algo.fit(demos, graphs), graphs


def segmentation_figures(result, task) -> dict:
    """Headline figures of a segmentation ``result`` of ``task`` (with ground truth): K,
    iterations, mean encoding bits and active transitions per demonstration, boundary F1 and ARI
    (:func:`pgm.metrics.ground_truth_scores`, rounded to 3 places) and Σ log p(τ | Θ) (1 place)."""
    from pgm.metrics import ground_truth_scores

    bits = result.encoding_bits()
    scores = ground_truth_scores(result, task)
    return {"n_primitives": result.n_primitives, "iterations": result.n_iter,
            "mean_encoding_bits": sum(bits) / len(bits),
            "active_transitions": sum(len(s) - 1 for s in result.segmentations) / len(bits),
            "boundary_f1": round(scores["boundary_f1"], 3), "ari": round(scores["ari"], 3),
            "log_likelihood": round(result.log_likelihood, 1)}


def segments_by_primitive(demos, result) -> dict:
    """The fitted segments grouped by primitive name: ``{name: [(T_s, D) tensors]}`` (each
    ``x[start:end]`` of a segmentation in ``result.segmentations``)."""
    out = {}
    for x, seg in zip(demos, result.segmentations):
        for s, e, k in seg:
            out.setdefault(result.library.name(k), []).append(x[s:e])
    return out


# ---------------------------------------------------------------------------------------------
# grammar induction
# ---------------------------------------------------------------------------------------------
def _prior(name: str, task):
    from pgm.models.grammar_prior import make_prior

    return make_prior(name, eta_rules=task.eta_rules, eta_productions=task.eta_productions,
                      eta_length=task.eta_length)


def induce(task, connectivity, *, prior: str = "grammar-poisson", steps: int | None = None,
           method: str = "mh", seed: int = 0, t0: float = 0.3, t_end: float = 0.02, beam_width: int = 3,
           weights=None, chains: int | None = None, occam_window: float = 1.0, init: str | None = None,
           time_limit: float | None = None):
    """Search grammar space for an induction task; returns ``(InductionResult, prior object)``.

    ``task`` provides ``sequences``, the prior's ``eta_rules``, ``eta_productions``,
    ``eta_length`` and the defaults ``steps``, ``weights``, ``chains`` and ``init``
    (e.g. :class:`pgm.sim.tasks.InductionTask`); ``connectivity`` restricts the operators.
    ``init``: ``"lgg"`` starts MH from the least-general grammar (GR 4.6, the thesis);
    ``"beam"`` first runs the beam-search baseline and starts MH from its grammar (one shared
    score cache; ``result.initial`` is then the beam's grammar).  The temperature decays
    geometrically from ``t0`` to ``t_end``.  ``occam_window`` (nats) selects the reported grammar
    (:func:`pgm.inference.induction.occam_select`; 0 = the MAP grammar).  ``method="beam"`` runs
    only the beam search (width ``beam_width``); ``method="search"`` runs the data-driven search
    (:class:`pgm.inference.search.DataDrivenSearch`: compound rewrites, then ``steps`` MH polish
    steps, default 60); ``method="mcts"`` runs Monte Carlo tree search
    (:class:`pgm.inference.mcts.MCTSearch`: ``steps`` tree iterations, default 30 unless
    ``time_limit`` seconds bound it alone)."""
    from .induction import BeamSearch, GrammarMH, geometric_schedule

    pri = _prior(prior, task)
    n = task.steps if steps is None else int(steps)
    if n < 0:
        raise ConfigError("--steps must be >= 0")
    init = task.init if init is None else init
    if init not in INDUCTION_INITS:
        raise ConfigError(f"unknown initial grammar {init!r} (choose from {', '.join(INDUCTION_INITS)})")
    if method == "mh":
        mh = GrammarMH(pri, steps=n, weights=weights or task.weights, connectivity=connectivity,
                       temperature=geometric_schedule(t0, t_end, max(n, 1)),
                       chains=task.chains if chains is None else chains, occam_window=occam_window)
        scorer = mh.scorer(task.sequences)
        start = None
        if init == "beam":
            start = BeamSearch(pri, width=beam_width, connectivity=connectivity).fit(
                task.sequences, scorer=scorer).grammar
        return mh.fit(task.sequences, init=start, seed=seed, scorer=scorer), pri
    if method == "beam":
        return BeamSearch(pri, width=beam_width, connectivity=connectivity).fit(task.sequences, seed=seed), pri
    if method == "search":
        from .search import DataDrivenSearch

        polish = 60 if steps is None else int(steps)
        return DataDrivenSearch(pri, width=beam_width, polish_steps=polish, connectivity=connectivity,
                                weights=weights or task.weights, occam_window=occam_window).fit(
            task.sequences, seed=seed), pri
    if method == "mcts":
        from .mcts import MCTSearch

        if steps is not None and int(steps) < 1:
            raise ConfigError("--steps (MCTS iterations) must be >= 1 with --method mcts")
        its = int(steps) if steps is not None else (None if time_limit is not None else 30)
        return MCTSearch(pri, iterations=its, time_limit=time_limit, connectivity=connectivity,
                         occam_window=occam_window).fit(task.sequences, seed=seed), pri
    raise ConfigError(f"unknown method {method!r} (choose from {', '.join(INDUCTION_METHODS)})")


def held_out_scores(grammar, sequences) -> dict:
    """How well ``grammar`` generalises to ``sequences`` left out of its corpus:
    ``held_out_log_likelihood`` Σ log P(s | G) (``None`` when some sequence has probability 0),
    ``held_out_log_probabilities`` per sequence (``None`` for probability 0, e.g. a sequence with
    a terminal the grammar does not know), ``held_out_n`` and ``held_out_produced`` (how many
    have a tree)."""
    from pgm.parse import log_probability

    seqs = [tuple(s) for s in sequences]
    known = [s for s in seqs if all(grammar.is_terminal(t) for t in s)]
    lp = dict(zip(known, log_probability(grammar, known).tolist())) if known else {}
    per = [lp.get(s, -math.inf) for s in seqs]
    finite = [v if math.isfinite(v) else None for v in per]
    return {"held_out_log_likelihood": math.fsum(per) if all(v is not None for v in finite) else None,
            "held_out_log_probabilities": finite, "held_out_n": len(seqs),
            "held_out_produced": sum(v is not None for v in finite)}


def posterior_traces(result, task) -> dict:
    """Log posteriors of a chain's accepted grammars under all four priors (with the task's η)
    and their log-likelihoods: ``{"step": [...], "log_likelihood": [...], prior name: [...]}``."""
    from pgm.models.grammar_prior import PRIOR_NAMES

    priors = {n: _prior(n, task) for n in PRIOR_NAMES}
    recs = [r for r in result.history if r.accepted and r.grammar is not None]
    out = {"step": [r.step for r in recs], "log_likelihood": [r.log_likelihood for r in recs]}
    for n, p in priors.items():
        out[n] = [r.log_likelihood + p.log_prob(r.grammar) for r in recs]
    return out


# ---------------------------------------------------------------------------------------------
# reinforcement learning
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def single_thread():
    """Run torch on one intra-op thread inside the block (the learners run many small tensor
    ops, where more threads only add synchronisation), restoring the count after it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def learner(method: str, settings, *, iterations: int, samples: int, trials: int, record_params: bool = False):
    """NPG (Rprop step sizes ``settings["npg"]``: ``rate_init``, ``rate_max`` and optionally
    ``min_prob``, ``max_kl``) or REINFORCE (``settings["reinforce"]["learning_rate"]``)."""
    from .npg import NPG, Reinforce, Rprop

    if method == "npg":
        npg = dict(settings["npg"])
        rprop = Rprop(rate_init=npg.pop("rate_init"), rate_max=npg.pop("rate_max"))
        return NPG(iterations=iterations, samples=samples, trials=trials, record_params=record_params,
                   rprop=rprop, **npg)
    if method == "reinforce":
        return Reinforce(iterations=iterations, samples=samples, trials=trials, record_params=record_params,
                         learning_rate=settings["reinforce"]["learning_rate"])
    raise ConfigError(f"unknown method {method!r} (choose npg or reinforce)")


def learn(task, *, iterations=None, samples=None, trials=None, method="npg", seed=0) -> tuple[dict, dict]:
    """Learn a reward task's production probabilities; returns ``(result, extras)``.

    ``task`` provides ``name``, ``stages`` (model tasks: one, or a curriculum run by
    :func:`pgm.inference.npg.curriculum`) and ``settings`` (``iterations``, ``samples``,
    ``trials`` defaults, the learners' settings of :func:`learner`, ``record_params``), e.g.
    :class:`pgm.sim.tasks.RLTask`.  ``result`` (JSON-able) holds the settings, the history and
    the learned policy evaluated against the task's exact reference: a^n b^n the optimum of the
    exact expected reward; tic-tac-toe expectimax against the same opponent and the policy's exact
    expected return; cleaning the minimum number of steps of every legal board (bipartite
    matching on the collision map).  ``extras`` holds what the a^n b^n figure needs beyond it."""
    st = task.settings
    iterations = st["iterations"] if iterations is None else iterations
    samples = st["samples"] if samples is None else samples
    trials = st["trials"] if trials is None else trials
    for name, v in (("iterations", iterations), ("samples", samples), ("trials", trials)):
        if v < 1:
            raise ConfigError(f"--{name} must be positive, got {v}")
    head = {"task": task.name, "method": method, "iterations": iterations, "samples": samples,
            "trials": trials, "seed": seed}
    report = _REPORTS.get(type(task.stages[0]).__name__)
    if report is None:
        raise ConfigError(f"no evaluation for tasks of type {type(task.stages[0]).__name__}")
    m = learner(method, st, iterations=iterations, samples=samples, trials=trials,
                record_params=bool(st.get("record_params", False)))
    with single_thread():
        if len(task.stages) == 1:
            results = [m.fit(task.stages[0], seed=seed)]
        else:
            from .npg import curriculum

            results = curriculum(m, list(task.stages), seed=seed)
        return report(head, task.stages, results)


def _best_trial(history, key="return", last=10):
    """Index of the trial with the best mean training return over the last iterations."""
    rows = history[key][-last:]
    K = len(rows[0])
    means = [sum(r[k] for r in rows) / len(rows) for k in range(K)]
    return max(range(K), key=lambda k: means[k])


def _report_anbn(head, stages, results):
    from pgm.models.anbn import expected_c, expected_length, expected_reward, optimum

    task, res = stages[0], results[0]
    d = task.desired_length
    g = task.grammar
    mean = res.probs.mean(0)
    opt = optimum(d)
    hist = {k: v for k, v in res.history.items() if k != "params"}
    out = dict(head, desired_length=d, history=hist,
               parameters=[[p.lhs, " ".join(p.rhs), float(mean[i])] for i, p in enumerate(g.productions)],
               learned={"expected_reward": expected_reward(mean, d), "expected_length": expected_length(mean),
                        "expected_c": expected_c(mean),
                        "expected_reward_per_trial": [expected_reward(p, d) for p in res.probs]},
               reference={"probs": dict(zip(["a A b", "c A b", "a A c", "a b"], opt.probs)),
                          "expected_reward": opt.expected_reward, "expected_length": opt.expected_length})
    return out, {"params": torch.tensor(res.history["params"]), "grammar": g}


def _report_tictactoe(head, stages, results):
    from pgm.models.tictactoe import evaluate_policy, expectimax, reachable_states

    task, res = stages[0], results[0]
    evals = []
    for p in res.probs:
        e = evaluate_policy(task.policy_fn(p))
        evals.append({"expected_return": e.expected_return, "win": e.win, "draw": e.draw, "loss": e.loss})
    k = _best_trial(res.history)
    fn = task.policy_fn(res.probs[k])
    policy = {b: [float(x) for x in fn(b)] for b in reachable_states(fn)}
    ex = expectimax()
    out = dict(head, history=res.history, selected_trial=k, policy=policy,
               evaluation=dict(evals[k], expectimax=ex.expected_return,
                               expectimax_outcome={"win": ex.win, "draw": ex.draw, "loss": ex.loss}),
               evaluations=evals)
    return out, {}


def _report_cleaning(head, stages, results):
    from pgm.models.cleaning import check_plan, greedy_plans, legal_boards, min_steps

    cmap = stages[-1].collision_map
    probs = results[-1].probs
    k = 0 if probs.shape[0] == 1 else _best_trial(results[-1].history)
    plans = []
    n_free = n_min = raw_free = raw_min = 0
    mm = getattr(stages[-1], "max_markers", 9)  # a sub-grammar's policy plans the boards it covers
    boards = [b for b in legal_boards() if 9 - b.count(".") <= mm]
    raw_plans, safe_plans = greedy_plans(probs[k], boards, max_markers=mm), greedy_plans(probs[k], boards, cmap, mm)
    for b, raw_plan, steps in zip(boards, raw_plans, safe_plans):
        ms = min_steps(b, cmap)
        raw_steps, raw_coll = check_plan(b, raw_plan, cmap)
        raw_free += raw_coll == 0
        raw_min += raw_coll == 0 and raw_steps == ms
        ns, nc = check_plan(b, steps, cmap)
        n_free += nc == 0
        n_min += nc == 0 and ns == ms
        plans.append({"board": b, "steps": [list(s) for s in steps], "min_steps": ms, "collisions": nc})
    history = {"stages": [{"markers": t.markers, **s.history} for t, s in zip(stages, results)]}
    out = dict(head, history=history, selected_trial=k, collision_map=cmap.tolist(), plans=plans,
               evaluation={"boards": len(plans), "collision_free": n_free, "minimum_steps": n_min,
                           "fraction_minimum": n_min / len(plans),
                           "unmasked": {"collision_free": raw_free, "minimum_steps": raw_min}})
    return out, {}


# the evaluation against the exact reference, by the type of the task's model
_REPORTS = {"AnbnTask": _report_anbn, "TicTacToeTask": _report_tictactoe, "CleaningTask": _report_cleaning}


# ---------------------------------------------------------------------------------------------
# grammars: sampling and re-estimation
# ---------------------------------------------------------------------------------------------
def reestimate(grammar, sequences, *, max_iterations: int = 100, tol: float = 1e-9, pseudocount: float = 0.0,
               show_progress: bool = True):
    """Re-estimate ``grammar``'s production probabilities from ``sequences`` by inside-outside
    (:class:`pgm.inference.InsideOutside`).  Every sequence must use the grammar's terminals
    (:class:`pgm.errors.UnknownTerminalError` otherwise) and be producible
    (:class:`pgm.errors.InfeasibleError` naming one that is not)."""
    from pgm.errors import InfeasibleError
    from pgm.parse import compile_forests

    from .inside_outside import InsideOutside

    if max_iterations < 0:
        raise ConfigError(f"--iterations must be >= 0, got {max_iterations}")
    for s in sequences:
        grammar.check_sentence(s)
    res = InsideOutside(max_iterations=max_iterations, tol=tol, pseudocount=pseudocount,
                        show_progress=show_progress).fit(grammar, sequences)
    if not math.isfinite(res.log_likelihood):
        corpus = compile_forests(grammar, sequences)
        bad = [" ".join(s) for s, ok in zip(corpus.sentences, corpus.parsable) if not ok]
        if bad:
            raise InfeasibleError(f"the grammar cannot produce {len(bad)} sequence(s), e.g. {bad[0]!r}")
        raise InfeasibleError("the sequences have probability zero under the grammar")
    return res


def prior_score(grammar, log_likelihood: float, prior: str, *, eta_rules: float = 5.0,
                eta_productions: float = 2.0, eta_length: float = 3.0) -> dict:
    """``{"prior", "log_prior", "log_likelihood", "log_posterior"}`` of a grammar (with its
    estimated parameters and corpus log-likelihood) under the induction prior named ``prior``
    (:func:`pgm.models.grammar_prior.make_prior`): the score grammar induction maximises."""
    from pgm.models.grammar_prior import make_prior

    for name, v in (("eta-rules", eta_rules), ("eta-productions", eta_productions), ("eta-length", eta_length)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name} must be positive, got {v!r}")
    lp = float(make_prior(prior, eta_rules=eta_rules, eta_productions=eta_productions,
                          eta_length=eta_length).log_prob(grammar))
    ll = float(log_likelihood)
    return {"prior": prior, "log_prior": lp, "log_likelihood": ll, "log_posterior": lp + ll}


def recover_probabilities(truth, n: int, *, generator: torch.Generator, rng, max_iterations: int = 300,
                          max_length: int = 40):
    """Draw ``n`` sentences from ``truth`` (sentences longer than ``max_length`` are dropped),
    then re-estimate its probabilities by inside-outside from a random start (probabilities
    0.2 + U(0, 1) from ``rng``, a :class:`random.Random`, normalised; the truth is never used by
    the fit).  Returns ``(result, sentences, max |p_fit − p_true|, log-likelihood under the truth)``."""
    from pgm.compiled import sample
    from pgm.parse import log_probability

    from .inside_outside import InsideOutside

    batch = sample(truth, n, generator=generator, max_length=max_length, on_limit="truncate")
    sents = [batch.sentence(i) for i in range(n) if not bool(batch.truncated[i])]
    start = truth.with_probs([0.2 + rng.random() for _ in truth.productions], normalize=True)
    res = InsideOutside(max_iterations=max_iterations, tol=1e-10).fit(start, sents)
    err = max(abs(a.prob - b.prob) for a, b in zip(res.grammar.productions, truth.productions))
    return res, sents, err, float(log_probability(truth, sents).sum())


def sample_trees(grammar, n: int, seed: int, method: str = "compiled", max_depth=None, max_length=None) -> list[dict]:
    """``n`` samples from ``grammar`` as ``{"sentence", "tree", "log_probability"}`` dicts.

    ``method="compiled"``: the vectorised sampler :func:`pgm.compiled.sample` with a generator
    seeded by ``seed``; ``"pyro"``: one trace of :func:`pgm.models.grammar_program` per tree (the
    global torch generator is seeded with ``seed`` inside and restored after)."""
    from pgm.compiled import DEFAULT_MAX_DEPTH, DEFAULT_MAX_LENGTH, sample

    max_depth = DEFAULT_MAX_DEPTH if max_depth is None else max_depth
    max_length = DEFAULT_MAX_LENGTH if max_length is None else max_length
    if method == "compiled":
        batch = sample(grammar, n, generator=torch.Generator().manual_seed(seed),
                       max_depth=max_depth, max_length=max_length)
        sentences = batch.sentences_as_tuples()
        logp = batch.log_prob.tolist()
        return [{"sentence": list(sentences[i]), "tree": str(batch.tree(i)), "log_probability": logp[i]}
                for i in range(n)]
    if method != "pyro":
        raise ConfigError(f"unknown sampling method {method!r} (choose compiled or pyro)")
    from pyro import poutine

    from pgm.models.program import grammar_program
    from pgm.progress import progress

    program = grammar_program(grammar, max_depth=max_depth, max_length=max_length)
    out = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for _ in progress(range(n), total=n, desc="sampling"):
            trace = poutine.trace(program).get_trace()
            tree = trace.nodes["_RETURN"]["value"]
            out.append({"sentence": list(tree.leaves()), "tree": str(tree),
                        "log_probability": float(trace.log_prob_sum())})
    return out
