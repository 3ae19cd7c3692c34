"""A data-driven search for the maximum-a-posteriori grammar (issue 15).

The thesis' chain (:class:`pgm.inference.induction.GrammarMH`) proposes one of four small
operators uniformly at random; structures such as recursion need a run of moves that each lower
the posterior before the last one raises it, and a cooling chain rarely crosses such a valley.
:class:`DataDrivenSearch` is an optimiser, not a sampler: a beam search whose neighbours are
*compound* rewrites read off the grammar's own productions, each of which the four operators
could reach in several moves:

* ``chunk`` — a sequence of ≥ 2 symbols occurring at least twice becomes a nonterminal;
* ``merge`` — two nonterminals become one (the operator of §4.5.2);
* ``abstract`` — productions of one rule set that differ in one position only become one
  production over a new (or an existing, equal) nonterminal deriving the differing symbols
  (independent choices → factorised nonterminals);
* ``generalise`` — a symbol ``s`` in one production is replaced by a nonterminal with a
  production ``B -> s`` (the step from what was seen to what the factors allow);
* ``prefix`` / ``suffix`` — productions of one rule set sharing a first (last) symbol become
  ``A -> x F`` with ``F`` deriving the rests (optional elements);
* ``repeat`` — maximal runs of a symbol ``X`` become ``R`` with ``R -> X R | X`` (repeated
  blocks → recursion);
* ``insert`` — a nonterminal with one production is replaced by its body (one, or all of them).

Every candidate is scored like the chain's proposals (inside-outside parameters, the prior, one
shared cache, unused productions pruned), the ``width`` best distinct grammars form the next
beam, and the search stops after ``patience`` rounds without a better grammar or when the
evaluation budget is spent.  Then a short :class:`GrammarMH` chain from the best grammar polishes
it with the thesis' operators (``polish_steps``, seeded).  The plain thesis chain remains
``method="mh"``.
"""

from __future__ import annotations

import math
from typing import Iterator

import torch

from pgm.connectivity import UNRESTRICTED, Connectivity
from pgm.errors import ConfigError
from pgm.grammar import Grammar, canonical_form, least_general_grammar
from pgm.history import History, Record
from pgm.progress import progress

from .induction import GrammarMH, GrammarScorer, InductionResult, Score, _prepare, occam_select, step_record
from .naming import readable_names
from .operators import _build, _replace_seq, domains, fresh_name, insert, is_connected, merge

Rhs = tuple[str, ...]


def _rules(g: Grammar) -> dict[str, list[Rhs]]:
    return {a: [p.rhs for p in g.rules[a]] for a in g.nonterminals}


def _make(rules: dict[str, list[Rhs]], start: str) -> Grammar:
    return _build({a: [(r, 1.0) for r in alts] for a, alts in rules.items()}, start)[0]


def _existing(rules: dict[str, list[Rhs]], alts: list[Rhs], start: str) -> str | None:
    """A nonterminal (not the start) whose rule set is exactly ``alts``, if there is one."""
    want = set(alts)
    for a, r in rules.items():
        if a != start and set(r) == want:
            return a
    return None


def _with_new(g: Grammar, rules: dict[str, list[Rhs]], alts: list[Rhs]) -> tuple[dict, str]:
    name = _existing(rules, alts, g.start)
    if name is None:
        name = fresh_name(g, tuple(rules))
        rules[name] = list(dict.fromkeys(alts))
    return rules, name


def chunk_candidates(g: Grammar, limit: int = 40) -> list[Rhs]:
    """Sequences of ≥ 2 symbols occurring at least twice in the right-hand sides, the ``limit``
    with the largest saving (occurrences − 1) · (length − 1); at most 8 symbols long, so the
    enumeration is linear in the grammar's size."""
    counts: dict[Rhs, int] = {}
    for p in g.productions:
        r = p.rhs
        for n in range(2, min(len(r), 8) + 1):
            for i in range(len(r) - n + 1):
                counts[r[i:i + n]] = counts.get(r[i:i + n], 0) + 1
    rep = [(s, c) for s, c in counts.items() if c >= 2]
    rep.sort(key=lambda sc: (-(sc[1] - 1) * (len(sc[0]) - 1), sc[0]))
    return [s for s, _ in rep[:limit]]


def _chunk(g: Grammar, seq: Rhs) -> Grammar:
    rules = _rules(g)
    name = fresh_name(g)
    new = {a: [_replace_seq(r, seq, name) for r in alts] for a, alts in rules.items()}
    new[name] = [seq]
    return _make(new, g.start)


def _abstract(g: Grammar) -> Iterator[tuple[str, Grammar]]:
    """Per rule set A, production length n and position i: every group of A's productions that
    are equal except at i becomes one production over a nonterminal deriving the differing
    symbols (groups with the same symbols share it; an existing equal rule set is reused)."""
    rules = _rules(g)
    for a, alts in rules.items():
        for n in sorted({len(r) for r in alts}):
            same = [r for r in alts if len(r) == n]
            if len(same) < 2:
                continue
            for i in range(n):
                groups: dict[tuple, list[Rhs]] = {}
                for r in same:
                    groups.setdefault(r[:i] + ("\0",) + r[i + 1:], []).append(r)
                new = {b: list(x) for b, x in rules.items()}
                changed = False
                for key, grp in groups.items():
                    syms = list(dict.fromkeys(r[i] for r in grp))
                    if len(syms) < 2 or a in syms:
                        continue
                    new, name = _with_new(g, new, [(s,) for s in syms])
                    if name == a:          # the group is A's whole rule set: A -> A would remain
                        continue
                    new[a] = [r for r in new[a] if r not in grp] + [key[:i] + (name,) + key[i + 1:]]
                    changed = True
                if changed:
                    yield f"abstract {a}[{i}]", _make(new, g.start)


def _generalise(g: Grammar, limit: int = 60) -> Iterator[tuple[str, Grammar]]:
    """A symbol s on a right-hand side replaced by a nonterminal B (not the start, not the rule's
    own left side) with a production B -> s: the rule set then derives everything B does there."""
    rules = _rules(g)
    derives: dict[str, list[str]] = {}
    for b, alts in rules.items():
        if b != g.start and len(alts) >= 2:
            for r in alts:
                if len(r) == 1:
                    derives.setdefault(r[0], []).append(b)
    count = 0
    for a, alts in rules.items():
        for k, r in enumerate(alts):
            for i, s in enumerate(r):
                for b in derives.get(s, ()):
                    if b == a:
                        continue
                    new = {c: list(x) for c, x in rules.items()}
                    r2 = r[:i] + (b,) + r[i + 1:]
                    new[a][k] = r2
                    yield f"generalise {a}[{k}][{i}]->{b}", _make(new, g.start)
                    # and at once abstract a group that the generalised production now joins
                    # (a generalisation alone usually lowers the likelihood; the pair pays off)
                    for j in range(len(r2)):
                        grp = [x for x in new[a] if len(x) == len(r2) and x[:j] == r2[:j] and x[j + 1:] == r2[j + 1:]]
                        syms = list(dict.fromkeys(x[j] for x in grp))
                        if j == i or len(syms) < 2 or a in syms:
                            continue
                        both = {c: list(x) for c, x in new.items()}
                        both, name = _with_new(g, both, [(t,) for t in syms])
                        if name == a:
                            continue
                        both[a] = [x for x in both[a] if x not in grp] + [r2[:j] + (name,) + r2[j + 1:]]
                        yield f"generalise+abstract {a}[{k}][{i}]->{b} [{j}]", _make(both, g.start)
                    count += 1
                    if count >= limit:
                        return


def _factor(g: Grammar, side: str) -> Iterator[tuple[str, Grammar]]:
    rules = _rules(g)
    for a, alts in rules.items():
        groups: dict[str, list[Rhs]] = {}
        for r in alts:
            if len(r) >= 2:
                groups.setdefault(r[0] if side == "prefix" else r[-1], []).append(r)
        for x, grp in groups.items():
            if len(grp) < 2:
                continue
            rests = [r[1:] if side == "prefix" else r[:-1] for r in grp]
            new = {b: list(y) for b, y in rules.items()}
            new, name = _with_new(g, new, rests)
            if name == a:
                continue
            body = (x, name) if side == "prefix" else (name, x)
            new[a] = [r for r in new[a] if r not in grp] + [body]
            yield f"{side} {a}:{x}", _make(new, g.start)


def _runs(rhs: Rhs, x: str, name: str) -> Rhs:
    out: list[str] = []
    for s in rhs:
        if s == x:
            if not out or out[-1] != name:
                out.append(name)
        else:
            out.append(s)
    return tuple(out)


def _repeat(g: Grammar) -> Iterator[tuple[str, Grammar]]:
    rules = _rules(g)
    symbols = {r[i] for alts in rules.values() for r in alts for i in range(len(r) - 1) if r[i] == r[i + 1]}
    for x in sorted(symbols):
        if x == g.start:
            continue
        name = fresh_name(g)
        new = {a: [_runs(r, x, name) for r in alts] for a, alts in rules.items()}
        new[name] = [(x, name), (x,)]
        yield f"repeat {x}", _make(new, g.start)


def neighbours(g: Grammar, connectivity: Connectivity = UNRESTRICTED, chunk_limit: int = 40
               ) -> Iterator[tuple[str, Grammar]]:
    """The compound rewrites of ``g`` (module doc), as ``(label, grammar)``; under a restricted
    ``connectivity`` only grammars that stay connected."""
    def gen():
        for seq in chunk_candidates(g, chunk_limit):
            yield "chunk " + " ".join(seq), _chunk(g, seq)
        d = domains(g, connectivity)
        for a, b in d.merge:
            yield f"merge {a} {b}", merge(g, a, b)[0]
        for a in d.insert:
            yield f"insert {a}", insert(g, a)[0]
        if len(d.insert) > 1:
            h = g
            for a in d.insert:
                if a in h.nonterminal_index and a in domains(h, connectivity).insert:
                    h = insert(h, a)[0]
            yield "insert all", h
        yield from _abstract(g)
        yield from _generalise(g)
        yield from _factor(g, "prefix")
        yield from _factor(g, "suffix")
        yield from _repeat(g)

    restricted = connectivity.successors is not None
    for label, h in gen():
        if not restricted or is_connected(h, connectivity):
            yield label, h


def beam_rounds(scorer: GrammarScorer, first: Score, expand, *, width: int, patience: int, max_rounds: int,
                max_evaluations: int, label: str, desc: str, prune: bool = True, progress_bar: bool = True):
    """The beam loop shared by :class:`DataDrivenSearch` and
    :class:`pgm.inference.induction.BeamSearch`: from ``first``, every beam grammar's neighbours
    (``expand(grammar)`` yields grammars) not seen before are scored (unused productions pruned
    when ``prune``), the ``width`` best with a positive likelihood form the next beam; stops after
    ``patience`` rounds without a better (pruned) grammar, ``max_rounds`` rounds, no new
    candidate, or ``max_evaluations`` score evaluations made by the loop.  Returns ``(best,
    best_round, history, visited)``: the best pruned grammar, the round that found it, one record
    per round (``label`` as its operator; ``desc`` names the progress bar) and every scored
    grammar by canonical key with the round that first scored it."""
    best, best_round = GrammarMH._pruned(scorer, first), 0
    visited = {canonical_form(first.grammar)[0]: (first, 0)}
    visited.setdefault(canonical_form(best.grammar)[0], (best, 0))
    beam, history, stale, spent = [first], [], 0, 0
    rounds = range(1, max_rounds + 1)
    for it in progress(rounds, total=max_rounds, desc=desc) if progress_bar else rounds:
        cands: list[Score] = []
        for sc in beam:
            for g in expand(sc.grammar):
                key = canonical_form(g)[0]
                if key in visited:
                    continue
                before = scorer.evaluations
                new = scorer.score(g)
                new = GrammarMH._pruned(scorer, new) if prune else new
                spent += scorer.evaluations - before
                visited[key] = (new, it)
                visited.setdefault(canonical_form(new.grammar)[0], (new, it))
                if new.log_posterior > -math.inf:
                    cands.append(new)
                if spent >= max_evaluations:
                    break
            if spent >= max_evaluations:
                break
        if not cands:
            break
        cands.sort(key=lambda s: -s.log_posterior)
        beam = cands[:width]
        history.append(step_record(it, label, True, beam[0].log_posterior, beam[0].log_likelihood,
                                   beam[0].log_prior, 0.0, 0.0, 1.0, beam[0].grammar, beam[0].log_posterior))
        top = beam[0] if prune else GrammarMH._pruned(scorer, beam[0])
        if top.log_posterior > best.log_posterior + 1e-9:
            best, best_round, stale = top, it, 0
        else:
            stale += 1
            if stale >= patience:
                break
        if spent >= max_evaluations:
            break
    return best, best_round, history, visited


def search_result(visited: dict, initial: Score, method: str, accepted: int, history: list,
                  occam_window: float, steps: int | None = None) -> InductionResult:
    """The :class:`InductionResult` of a search that scored the grammars in ``visited``
    (canonical key -> ``(Score, step first scored)``): the grammar :func:`occam_select` picks
    from them (``occam_window`` nats), the best one as ``map``, readable names on both."""
    scores = [sc for sc, _ in visited.values() if sc.log_posterior > -math.inf] or [initial]
    top = max(scores, key=lambda s: s.log_posterior)
    chosen = occam_select(scores, occam_window)
    step_of = visited.get(canonical_form(chosen.grammar)[0], (chosen, 0))[1]
    top_step = visited.get(canonical_form(top.grammar)[0], (top, 0))[1]
    return InductionResult(readable_names(chosen.grammar), chosen.log_posterior, chosen.log_likelihood,
                           chosen.log_prior, step_of, accepted, len(history) if steps is None else steps,
                           History(history), initial, method,
                           Score(readable_names(top.grammar), top.log_likelihood, top.log_prior), top_step,
                           occam_window)


class DataDrivenSearch:
    """Beam search over data-driven compound rewrites, then a short MH polish (module doc).

    ``width``: beam width; ``patience``: rounds without improvement before stopping (3: on the
    ``optional`` family of :mod:`pgm.corpora` under the MDL priors the first rewrite after the flat
    grammar lowers the posterior twice before the factored grammar raises it; with 2 the search
    stopped 14 nats below it);
    ``max_evaluations``: most new score evaluations of the beam phase; ``polish_steps``: steps of
    the closing :class:`GrammarMH` chain (temperature ``polish_temperature``, constant);
    ``occam_window``: as in :class:`GrammarMH`.
    """

    def __init__(self, prior, *, width: int = 3, patience: int = 3, max_evaluations: int = 600,
                 polish_steps: int = 60, polish_temperature: float = 0.05, connectivity: Connectivity = UNRESTRICTED,
                 weights=None, occam_window: float = 1.0, progress_bar: bool = True, max_rounds: int = 60):
        if width < 1 or patience < 1 or max_evaluations < 1 or polish_steps < 0 or max_rounds < 1:
            raise ConfigError("width, patience, max_evaluations and max_rounds must be >= 1, polish_steps >= 0")
        self.prior = prior
        self.width, self.patience, self.max_evaluations = int(width), int(patience), int(max_evaluations)
        self.polish_steps, self.polish_temperature = int(polish_steps), float(polish_temperature)
        self.connectivity = connectivity
        self.weights = weights
        self.occam_window = float(occam_window)
        self.progress_bar = progress_bar
        self.max_rounds = int(max_rounds)

    def fit(self, sequences, init: Grammar | None = None, *, seed: int | None = None,
            generator: torch.Generator | None = None, scorer: GrammarScorer | None = None) -> InductionResult:
        seqs = _prepare(sequences)
        scorer = scorer or GrammarMH(self.prior).scorer(seqs)   # the chain's default: the incremental scorer
        start = init if init is not None else least_general_grammar(seqs)
        s0 = scorer.score(start)
        best, _, history, visited = beam_rounds(
            scorer, GrammarMH._pruned(scorer, s0), lambda g: (h for _, h in neighbours(g, self.connectivity)),
            width=self.width, patience=self.patience, max_rounds=self.max_rounds,
            max_evaluations=self.max_evaluations, label="search", desc="data-driven search",
            progress_bar=self.progress_bar)
        n_rounds = len(history)
        accepted = 0
        if self.polish_steps:
            mh = GrammarMH(self.prior, steps=self.polish_steps, temperature=self.polish_temperature,
                           connectivity=self.connectivity, weights=self.weights, occam_window=0.0,
                           progress_bar=False)
            res = mh.fit(seqs, init=best.grammar, seed=seed, generator=generator, scorer=scorer)
            accepted = res.accepted
            for r in res.history:
                history.append(Record(r, step=n_rounds + r.step))
            for rec in res.history:
                if rec.grammar is not None and rec.log_posterior > -math.inf:
                    sc = Score(rec.grammar, rec.log_likelihood, rec.log_prior)
                    visited.setdefault(canonical_form(sc.grammar)[0], (sc, n_rounds + rec.step))
            m = res.map
            visited.setdefault(canonical_form(m.grammar)[0], (m, n_rounds + res.map_step))
        return search_result(visited, s0, "search", accepted, history, self.occam_window)
