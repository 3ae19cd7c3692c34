"""An incremental induction scorer: per-sequence parse forests kept across proposals.

A Metropolis-Hastings move changes a few productions of a grammar, yet
:class:`inference.induction.GrammarScorer` parses every distinct sequence again for every new
structure.  :class:`IncrementalScorer` keeps, for each distinct sequence ``s``, the packed forest
of ``s`` under a small *restricted* grammar ``R_s`` (the productions that can take part in a
parse tree of ``s``), and re-parses only the sequences whose restricted grammar may have grown.

Soundness (why the kept forests are exact).  Call a production ``A -> X1 .. Xk`` *relevant* to
``s`` under grammar ``G`` when, with first / last / alphabet sets of ``G`` (the terminals that can
begin / end / occur in a yield of a symbol; a terminal's sets are itself):

* every ``Xi``'s alphabet meets the terminals of ``s``, and
* for every adjacent pair ``Xi Xi+1`` some bigram ``u v`` of ``s`` has ``u`` in last(Xi) and
  ``v`` in first(Xi+1).

A tree of ``s`` that uses the production splits a substring of ``s`` into non-empty yields of
``X1 .. Xk`` (there are no ε-productions), so both conditions are necessary: a production not
relevant to ``s`` is in no tree of ``s``, and the trees of ``s`` under ``G`` are those under its
relevant productions.  The forest of ``s`` parsed under ``R_s`` (all of its relevant productions
when it was parsed) stays exact for a later grammar ``G'`` as long as every production of ``G'``
relevant to ``s`` is in ``R_s``: its trees under ``G'`` are then the kept trees whose productions
all survive in ``G'`` (edges of removed productions are dropped).  Between the grammar the store
last served (the *base*) and ``G'``, a production's verdict can only change if it is new or one
of its right-hand side nonterminals changed its first, last or alphabet set (a merge that gives
``N`` new alternatives changes ``N``'s sets, and an unchanged ``S -> a N d`` may now parse
sequences it could not parse before).  So only those productions are tested, and a sequence is
re-parsed exactly when one of them is relevant to it.  Sets of sequences are Python integers
used as bit sets (one bit per distinct sequence), so a test is a few big-integer ``&`` / ``|``.
The sets and masks themselves are kept from grammar to grammar (:class:`_Relevance`: only the
nonterminals above a changed left-hand side are solved again).

A sequence is parsed under its restricted grammar without a chart when that grammar has one
production per nonterminal (it derives one sentence: :meth:`IncrementalScorer._single_forest`)
or when an exhaustive top-down search within a budget finds at most one tree
(:meth:`IncrementalScorer._search_forest`); otherwise by the Earley chart, whose memory is
estimated first for long sequences (:class:`pgm.errors.BudgetError` over the budget).

The parameters are then fitted by inside-outside over all distinct sequences at once, weighted
by their counts: a forest with a single tree contributes a fixed vector of production counts;
the ambiguous forests are compiled into one :class:`pgm.semiring.Hypergraph` whose LOG pass and
outside pass are the E-step (:func:`inference.inside_outside.em`, the loop
:class:`~inference.inside_outside.InsideOutside` runs).  The log likelihood equals the full
re-parse's up to floating-point summation order (tests: every step of MH chains).
"""

from __future__ import annotations

import math
from collections import Counter, _count_elements
from typing import Sequence

import numpy as np
import torch

from pgm.grammar import Grammar, Production, structure_token
from pgm.semiring import NEG_INF, Hypergraph

from .induction import GrammarScorer
from .operators import _replace_seq, _sets_over, _write_out, symbol_sets

__all__ = ["IncrementalScorer", "symbol_sets", "relevant_masks"]


class _CorpusBits:
    """The distinct sequences as bit sets: which sequences contain a terminal, a bigram."""

    def __init__(self, sequences: Sequence[tuple[str, ...]]):
        self.term: dict[str, int] = {}
        self.bigram: dict[tuple[str, str], int] = {}
        self.succ: dict[str, set] = {}
        for i, s in enumerate(sequences):
            bit = 1 << i
            for t in set(s):
                self.term[t] = self.term.get(t, 0) | bit
            for u, v in set(zip(s, s[1:])):
                self.bigram[(u, v)] = self.bigram.get((u, v), 0) | bit
                self.succ.setdefault(u, set()).add(v)
        self._junction: dict[tuple[frozenset, frozenset], int] = {}

    def junction_mask(self, last: frozenset, first: frozenset) -> int:
        key = (last, first)
        m = self._junction.get(key)
        if m is None:
            m = 0
            bg = self.bigram
            for u in last:
                for v in self.succ.get(u, ()):
                    if v in first:
                        m |= bg[(u, v)]
            self._junction[key] = m
        return m


def _static_part(key, rhs, sets, bits: _CorpusBits, static: dict) -> tuple[int, tuple[str, ...]]:
    """``(mask, nonterminals)`` of one production: the sequences that hold each of its terminals
    and each junction between neighbouring symbols, and the nonterminals whose viable sets the
    fixed point still intersects; cached in ``static`` (by the production and, where it has
    nonterminals, the first/last sets of its distinct symbols, on which the junctions depend:
    ``static[key]`` holds the distinct symbols and a table by their sets)."""
    entry = static.get(key)
    if entry is None:
        entry = static[key] = (tuple(dict.fromkeys(rhs)), {})
    syms, table = entry
    sig = None if sets.keys().isdisjoint(syms) else tuple([sets.get(x) for x in syms])
    hit = table.get(sig)
    if hit is None:
        term = bits.term
        m = -1
        dyn = []
        for k, x in enumerate(rhs):
            if x in sets:
                dyn.append(x)
            else:
                m &= term.get(x, 0)
            if k + 1 < len(rhs):
                y = rhs[k + 1]
                last = sets[x][1] if x in sets else frozenset((x,))
                first = sets[y][0] if y in sets else frozenset((y,))
                m &= bits.junction_mask(last, first)
        hit = table[sig] = (m, tuple(dyn))
    return hit


def relevant_masks(grammar: Grammar, bits: _CorpusBits, sets=None,
                   static: dict | None = None) -> tuple[list[int], dict[str, int]]:
    """``(masks, viable)``: for each production of ``grammar`` the bit set of the distinct
    sequences it is relevant to, and for each nonterminal the sequences with a substring it may
    derive (see the module docstring; the least fixed point of ``viable(A) = ∪ relevant(A -> β)``,
    ``relevant(A -> X1..Xk) = ∩ viable(Xi) ∩ junctions``, a terminal's viable set being the
    sequences that contain it).  ``static``: a cache of each production's terminal-only part."""
    sets = symbol_sets(grammar) if sets is None else sets
    static = {} if static is None else static
    prods = grammar.productions
    viable = dict.fromkeys(sets, 0)
    plans = []
    for p in prods:
        rhs = p.rhs
        plans.append(_static_part(p.key, rhs, sets, bits, static))
    masks = [0] * len(prods)
    lhs = [p.lhs for p in prods]
    # a production without nonterminals has its static mask: set once; the fixed point iterates
    # over the others (a monotone iteration: the same least fixed point in any order)
    dynamic = []
    for i, (m, dyn) in enumerate(plans):
        if dyn:
            dynamic.append((i, m, dyn))
        elif m:
            masks[i] = m
            viable[lhs[i]] |= m
    changed = True
    while changed:
        changed = False
        for i, m, dyn in dynamic:
            for x in dyn:
                if not m:
                    break
                m &= viable[x]
            if m != masks[i]:
                masks[i] = m
                a = lhs[i]
                viable[a] |= m
                changed = True
    return masks, viable


class _Relevance:
    """:func:`relevant_masks` and :func:`symbol_sets` kept across grammars.

    Between the grammar it last served (the base) and a new one, only the nonterminals above a
    changed left-hand side can change their first / last / viable sets: call ``C`` the left
    sides of the added and removed productions (and the nonterminals that appear or disappear),
    ``U`` its upward closure (the left sides of productions whose right-hand side holds a member).
    A nonterminal outside ``U`` derives through the same productions as before, so its sets are
    the base's; a production whose right-hand side has no member of ``U`` and which the base had
    keeps its mask.  The least fixed points are solved again over ``U`` alone, the rest held at
    the base's values (the same least fixed point: tests compare every step with the full one)."""

    def __init__(self, bits: _CorpusBits, static: dict):
        self.bits, self.static = bits, static
        self.sets: dict | None = None

    def update(self, grammar: Grammar):
        """``(masks, sets, viable, changed, added)``: ``masks`` in ``grammar.productions`` order,
        ``changed`` the nonterminals whose sets differ from the base's (``None`` the first
        time), ``added`` the production keys the base lacked."""
        keys = grammar.production_index
        prods = grammar.productions
        if self.sets is None:
            sets = symbol_sets(grammar)
            masks, viable = relevant_masks(grammar, self.bits, sets, self.static)
            self.sets, self.viable = sets, viable
            grammar.__dict__["_symbol_sets"] = sets
            self.mask = dict(zip(keys, masks))
            uses: dict = {}
            for k in keys:
                for x in set(k[1]):
                    uses.setdefault(x, set()).add(k)
            self.uses = uses
            return masks, sets, viable, None, set(keys)
        old_mask, uses = self.mask, self.uses
        added = keys.keys() - old_mask.keys()
        removed = old_mask.keys() - keys.keys()
        nts = grammar.nonterminal_index
        c = {k[0] for k in added} | {k[0] for k in removed}
        c.update(nts.keys() ^ self.sets.keys())
        for k in removed:
            for x in set(k[1]):
                uses[x].discard(k)
        for k in added:
            for x in set(k[1]):
                uses.setdefault(x, set()).add(k)
        up = set()
        todo = [a for a in c if a in nts]
        up.update(todo)
        while todo:
            for k in uses.get(todo.pop(), ()):
                a = k[0]
                if a not in up:
                    up.add(a)
                    todo.append(a)
        sets = {a: v for a, v in self.sets.items() if a in nts}
        viable = {a: v for a, v in self.viable.items() if a in nts}
        rules = grammar.rules
        _sets_over(up, rules, sets)
        mask = dict(old_mask)
        for k in removed:
            del mask[k]
        redo = set(added)
        for x in up:
            redo.update(uses.get(x, ()))
        self._masks_over(up, rules, sets, viable, mask, redo)
        changed = {a for a in up if self.sets.get(a) != sets[a] or self.viable.get(a) != viable[a]}
        self.sets, self.viable, self.mask = sets, viable, mask
        # the grammar's first / last sets, for its operator domains (operators.first_last_sets);
        # ``sets`` is not changed after this (the next update builds a new dict)
        grammar.__dict__["_symbol_sets"] = sets
        return [mask[k] for k in keys], sets, viable, changed, added

    def _masks_over(self, up, rules, sets, viable, mask, redo) -> None:
        """Masks of the productions in ``redo`` and viable sets of ``up`` (the rest fixed)."""
        bits, static = self.bits, self.static
        dynamic = []
        for a in up:
            viable[a] = 0
        for k in redo:
            lhs, rhs = k
            m, dyn = _static_part(k, rhs, sets, bits, static)
            if dyn:
                mask[k] = 0
                dynamic.append((k, lhs, m, dyn))
            else:
                mask[k] = m
        for a in up:
            v = 0
            for p in rules[a]:
                v |= mask[p.key]
            viable[a] = v
        changed = True
        while changed:
            changed = False
            for k, a, m, dyn in dynamic:
                for x in dyn:
                    if not m:
                        break
                    m &= viable[x]
                if m != mask[k]:
                    mask[k] = m
                    viable[a] |= m
                    changed = True


def _bits(m: int):
    while m:
        low = m & -m
        yield low.bit_length() - 1
        m ^= low


COUNT_MEMO = 256
"""How many grammars' production counts :class:`IncrementalScorer` keeps for the chunk and insert
moves made from them (:meth:`IncrementalScorer._derived_counts`)."""
MEMO_EDGES = 2_000_000
"""The memo of rejected moves' forests drops its older half when its ambiguous forests hold
more edges (four int64 arrays each: about 64 MB) or it holds ``memo_size`` forests."""
PROBE_WORDS = 64
"""Sequences longer than this get a memory estimate before their chart is built."""
FOREST_ENTRY_BYTES = 500
"""Bytes per chart entry (an item's split point) from the chart to the E-step: the chart's
lists, the forest's edges, their hypergraph and its passes (measured on ``S -> S S | a | b``:
about 300 at 200 words, where the E-step's hypergraph is the peak)."""


def _check_forest_memory(cg, toks, n_prods: int) -> None:
    """Raise :class:`pgm.errors.BudgetError` before parsing ``toks`` when its forest would not
    fit the memory budget (:mod:`pgm.budget`): the charts of the first ``PROBE_WORDS / 2`` and
    ``PROBE_WORDS`` words give the growth exponent of the entry count (1 for linear and, with Leo's
    chains, right-recursive grammars; up to 3 for ``S -> S S``), extrapolated to the whole
    sequence (as :func:`pgm.parse.chart_bytes_estimate`)."""
    from pgm.budget import check
    from pgm.parse import _Chart

    def entries(t):
        chart = _Chart(cg, t)
        return 1 + sum(len(bp) for S in chart.items for bp in S.values()) + sum(len(d) for d in chart.done)

    n = len(toks)
    e1, e2 = entries(toks[:PROBE_WORDS // 2]), entries(toks[:PROBE_WORDS])
    power = min(3.0, max(1.0, math.log2(e2 / e1)))
    check(e2 * (n / PROBE_WORDS) ** power * FOREST_ENTRY_BYTES,
          f"the parse forest of a {n}-symbol sequence under a proposed grammar ({n_prods} productions)",
          "split long sequences")


def _compile_search(by_lhs: dict, kid=None) -> tuple[dict, dict]:
    """The productions of ``by_lhs`` (each nonterminal's; a symbol without any counts as a
    terminal) as the top-down search reads them: ``(fixed, rules)``; ``kid`` (a function of a
    production key) writes each key as its id instead.  ``fixed[A] = (sentence,
    keys)`` for each nonterminal that derives exactly one sentence (one production, over
    terminals and such nonterminals: no cycle), ``keys`` the productions of that derivation with
    repeats.  ``rules[A]``, for the others: per production ``(items, keys, least)``, its
    right-hand side with each run of terminals and fixed nonterminals as one tuple of words,
    the production's key and those of the fixed derivations it holds, and the fewest words it
    derives (a nonterminal derives at least one)."""
    fixed: dict = {}
    state: dict = {}                  # 1: on the depth-first stack, 2: done
    for root in by_lhs:
        if root in state:
            continue
        state[root] = 1
        stack = [root]
        while stack:
            a = stack[-1]
            rules = by_lhs[a]
            if len(rules) == 1:
                rhs = rules[0].rhs
                nxt = next((x for x in rhs if x in by_lhs and x not in state), None)
                if nxt is not None:
                    state[nxt] = 1
                    stack.append(nxt)
                    continue
                words: list = []
                keys = [rules[0].key if kid is None else kid(rules[0].key)]
                for x in rhs:
                    if x not in by_lhs:
                        words.append(x)
                        continue
                    fx = fixed.get(x)
                    if fx is None:        # several sentences, or on the stack (a cycle)
                        break
                    words.extend(fx[0])
                    keys.extend(fx[1])
                else:
                    fixed[a] = (tuple(words), tuple(keys))
            state[a] = 2
            stack.pop()
    compiled: dict = {}
    for a, rules in by_lhs.items():
        if a in fixed:
            continue
        out = []
        for p in rules:
            items: list = []
            keys = [p.key if kid is None else kid(p.key)]
            run: list = []
            least = 0
            for x in p.rhs:
                if x not in by_lhs:
                    run.append(x)
                elif x in fixed:
                    w, k = fixed[x]
                    run.extend(w)
                    keys.extend(k)
                else:
                    if run:
                        items.append(tuple(run))
                        least += len(run)
                        run = []
                    items.append(x)
                    least += 1
            if run:
                items.append(tuple(run))
                least += len(run)
            out.append((items, tuple(keys), least))
        compiled[a] = out
    return fixed, compiled


class _KeptForest:
    """One sequence's forest under its restricted grammar: production keys as global ids.

    ``tree``: the forest holds one tree (every node has one edge); then only ``uses`` is needed,
    the tree's ``(production id, times used)`` pairs (``prods`` lists the ids of its edges, each
    as often as it is used; partial-item edges left out)."""

    __slots__ = ("n_nodes", "head", "c1", "c2", "_prods", "uses", "tree", "cyclic", "dead")

    def __init__(self, n_nodes, head, c1, c2, prods, tree, cyclic, dead=False):
        self.n_nodes, self.head, self.c1, self.c2 = n_nodes, head, c1, c2
        self.tree, self.cyclic, self.dead = tree, cyclic, dead
        self._prods = prods
        self.uses = tuple(Counter(prods.tolist()).items()) if tree and not dead else ()

    @classmethod
    def one_tree(cls, ids: list) -> "_KeptForest":
        """The forest of one tree that uses the production ids ``ids`` (with repeats)."""
        f = cls.__new__(cls)
        f.n_nodes, f.head, f.c1, f.c2, f._prods = 0, None, None, None, None
        f.tree, f.cyclic, f.dead = True, False, False
        uses: dict = {}
        _count_elements(uses, ids)      # what Counter(ids) counts with, in the same order
        f.uses = tuple(uses.items())
        return f

    @property
    def prods(self):
        if self._prods is None and not self.dead:
            self._prods = np.asarray([k for k, m in self.uses for _ in range(m)], dtype=np.int64)
        return self._prods


_DEAD = _KeptForest(0, None, None, None, None, True, False, True)


class _Restricted:
    """The few productions of one sequence's restricted grammar, as the parser's compiler reads a
    grammar (a :class:`pgm.grammar.Grammar` would validate and index them first: most of the cost
    of a small parse).  Probabilities play no part in the forest's structure (all are 1)."""

    def __init__(self, prods, start, nonterminals):
        nts = list(dict.fromkeys([start] + [p.lhs for p in prods]))
        self.nonterminals = nts
        self.nonterminal_index = {a: i for i, a in enumerate(nts)}
        terms = dict.fromkeys(x for p in prods for x in p.rhs if x not in nonterminals)
        self.terminal_index = {t: i for i, t in enumerate(terms)}
        self.productions = prods
        self.start = start


class _Parameters:
    """Production probabilities over a grammar's productions, as :func:`inside_outside.em` and
    :meth:`GrammarScorer.fitted` read a grammar (``productions``, ``nonterminals``,
    ``lhs_tensor``, ``prob_tensor``, ``prob_list``, ``with_probs``) without building a
    :class:`~pgm.grammar.Grammar` of a thousand productions twice per fit.  ``theta`` and
    ``lhs``: arrays or lists."""

    def __init__(self, grammar: Grammar, theta, lhs):
        self.productions, self.nonterminals = grammar.productions, grammar.nonterminals
        self._grammar, self._theta, self._lhs = grammar, theta, lhs

    @classmethod
    def uniform(cls, grammar: Grammar) -> "_Parameters":
        nti = grammar.nonterminal_index
        lhs = np.array([nti[p.lhs] for p in grammar.productions], dtype=np.int64)
        n = np.bincount(lhs, minlength=len(grammar.nonterminals)).astype(np.float64)
        return cls(grammar, 1.0 / n[lhs], lhs)

    def lhs_tensor(self):
        return torch.as_tensor(np.asarray(self._lhs, dtype=np.int64))

    def prob_tensor(self):
        return torch.as_tensor(np.asarray(self._theta, dtype=np.float64))

    def prob_list(self) -> list[float]:
        """The probabilities in ``productions`` order, as floats."""
        return self._theta.tolist() if isinstance(self._theta, np.ndarray) else list(self._theta)

    def with_probs(self, probs, normalize: bool = True) -> "_Parameters":
        theta = np.asarray(probs, dtype=np.float64)
        lhs = np.asarray(self._lhs, dtype=np.int64)
        if normalize:
            tot = np.bincount(lhs, weights=theta, minlength=len(self.nonterminals))
            theta = theta / tot[lhs]
        return _Parameters(self._grammar, theta, lhs)


SMALL_PASS_EDGES = 256
"""The E-step of ambiguous forests with at most this many edges in all runs
:class:`_SmallPasses` (Python floats, a few NumPy calls per level) instead of the vectorised
passes of :class:`pgm.semiring.Hypergraph`, whose fixed cost per level and call dominates on
the small forests of an induction chain (the same floats either way)."""


def _segment_sums(values: list, groups: list, n_groups: int, starts) -> list:
    """``_segment_logsumexp`` of :mod:`pgm.semiring` over Python floats: per run of ``values``
    (``groups``: each value's run, ``starts``: the runs' start offsets as an array) the maximum
    ``m`` (0 where it is -inf), then NumPy's exp of ``value - m``, its ``add.reduceat`` and log
    (the same array operations on the same floats), plus ``m``."""
    m = [NEG_INF] * n_groups
    for v, g in zip(values, groups):
        if v > m[g]:
            m[g] = v
    safe = [x if x > NEG_INF else 0.0 for x in m]      # no +inf or NaN among the values
    sums = np.add.reduceat(np.exp(np.array([v - safe[g] for v, g in zip(values, groups)])), starts)
    if all(x > NEG_INF for x in m):            # every sum is at least 1
        logs = np.log(sums).tolist()
    else:
        with np.errstate(divide="ignore"):
            logs = np.log(sums).tolist()
    return [lg + sf for lg, sf in zip(logs, safe)]


def _one_sum(values: list) -> float:
    """The one-head case of the Hypergraph passes: ``m + math.log(np.exp(sc - m).sum())``."""
    m = max(values)
    if not m > NEG_INF:
        return NEG_INF
    return m + math.log(np.exp(np.array([v - m for v in values])).sum())


def _put_sums(values: list, sc: list, kind: int, nodes: list, starts, groups) -> None:
    """Write one level's log sums into ``values``: ``sc`` holds the level's terms in plan
    order; kind 0 (one term per node) writes them as they are, kind 1 (one node) their sum,
    kind 2 the sums of each node's run of terms (``groups``, ``starts``)."""
    if kind == 0:
        for v, h in zip(sc, nodes):
            values[h] = v
    elif kind == 1:
        values[nodes[0]] = _one_sum(sc)
    else:
        for v, h in zip(_segment_sums(sc, groups, len(nodes), starts), nodes):
            values[h] = v


class _SmallPasses:
    """The inside pass, outside pass and expected counts of an acyclic
    :class:`pgm.semiring.Hypergraph` (LOG semiring, no-grad path) over Python floats, with its
    compiled plan (levels, edge order, outside slots) and the same floating-point operations
    in the same order: sums of a head's (or a slot node's) terms by the same NumPy calls as the
    hypergraph's (``exp``, ``add.reduceat`` or ``sum``, ``log``), the additions and
    multiplications in Python (IEEE, as NumPy's), the edge posteriors' ``exp`` by one NumPy call
    over all edges and the per-production sums in edge order (as ``np.bincount``).  A test
    compares every value with the hypergraph's bit for bit."""

    def __init__(self, hg: Hypergraph):
        hg._compile()
        head, c1, c2, prod = hg.head.tolist(), hg.c1.tolist(), hg.c2.tolist(), hg.prod.tolist()
        self.n_nodes = hg.n_nodes
        self.roots = hg.roots.tolist()
        slot_edge, slot_other = hg.slot_edge.tolist(), hg.slot_other.tolist()

        def plan(single, nodes, starts, n_terms):
            n = len(nodes)
            if single:
                return 0, nodes, None, None
            if n == 1:
                return 1, nodes, None, None
            bounds = starts.tolist() + [n_terms]
            groups = [g for g in range(n) for _ in range(bounds[g], bounds[g + 1])]
            return 2, nodes, starts, groups

        self.inside_plan = []
        for L in hg.levels:
            if L.sccs:
                raise ValueError("_SmallPasses needs an acyclic hypergraph")
            nodes = L.heads.tolist()
            if not nodes:
                continue
            a, b = L.edges.start, L.edges.stop
            terms = [(prod[e], c1[e], c2[e]) for e in range(a, b)]
            self.inside_plan.append((L.unary, terms) + plan(L.single, nodes, L.starts, b - a))
        self.outside_plan = []
        for L in reversed(hg.levels):
            nodes = L.slot_nodes.tolist()
            roots = hg._roots_by_level[L.index].tolist()
            s = L.slots
            terms = [(head[e], prod[e], o) for e, o in zip(slot_edge[s], slot_other[s])]
            self.outside_plan.append((roots, terms) + plan(L.slot_single, nodes, L.slot_starts, len(terms)))
        fon = hg.forest_of_node.tolist()
        self.edges = [(h, p, x, y, fon[h]) for h, p, x, y in zip(head, prod, c1, c2)]

    def inside(self, lp: list) -> list:
        """Log inside values of every node; ``lp``: log θ per production id, then 0.0 (the
        weight of an edge without a production, ``prod == -1``)."""
        ins = [NEG_INF] * self.n_nodes
        ins[0] = 0.0
        for unary, terms, kind, nodes, starts, groups in self.inside_plan:
            if unary:
                sc = [lp[p] + ins[x] for p, x, _ in terms]
            else:
                sc = [lp[p] + ins[x] + ins[y] for p, x, y in terms]
            _put_sums(ins, sc, kind, nodes, starts, groups)
        return ins

    def outside(self, lp: list, ins: list) -> list:
        """Log outside values (each root's outside is log 1)."""
        out = [NEG_INF] * self.n_nodes
        for roots, terms, kind, nodes, starts, groups in self.outside_plan:
            if terms:
                sc = [out[h] + lp[p] + ins[o] for h, p, o in terms]
                _put_sums(out, sc, kind, nodes, starts, groups)
            for r in roots:
                out[r] = 0.0 if out[r] == NEG_INF else float(np.logaddexp(out[r], 0.0))
        return out

    def expected_counts(self, lp: list, ins: list, out: list, n_prods: int, forest_weights: list) -> list:
        """Per production the edge posteriors summed over the forests, each forest's weighted by
        ``forest_weights`` (in edge order, from 0.0, as ``np.bincount``)."""
        log_z = [ins[r] for r in self.roots]
        diffs = []
        for h, p, x, y, f in self.edges:
            m = out[h] + lp[p] + ins[x] + ins[y]
            if m != m:
                m = NEG_INF
            diffs.append(m - log_z[f])
        post = np.exp(np.array(diffs)).tolist()
        counts = [0.0] * n_prods
        for (h, p, x, y, f), q in zip(self.edges, post):
            if p >= 0:
                fz = log_z[f]
                counts[p] += (q if -math.inf < fz < math.inf else 0.0) * forest_weights[f]
        return counts


class IncrementalScorer(GrammarScorer):
    """:class:`inference.induction.GrammarScorer` that re-parses only the sequences a move can
    affect (see the module docstring); same scores (up to summation order), same cache.

    ``stats`` counts ``fits``, ``reparsed`` (sequences whose forest was rebuilt; ``memo`` of them
    found under the same restricted grammar earlier, ``no_chart`` found without a chart, ``charts``
    parsed by the chart) and ``kept`` (forests reused) over the scorer's life.  Falls back to the full scorer for ``parameters="uniform"``
    and ``likelihood=False`` (nothing is parsed there, or once)."""

    def __init__(self, corpus, prior, **kwargs):
        super().__init__(corpus, prior, **kwargs)
        index: dict[tuple, int] = {}
        inverse = []
        for s in self.corpus:
            inverse.append(index.setdefault(s, len(index)))
        self.distinct = list(index)
        self.counts = np.bincount(np.asarray(inverse, dtype=np.int64), minlength=len(index)).astype(np.float64)
        self._bits = _CorpusBits(self.distinct)
        self._all = (1 << len(self.distinct)) - 1
        self._forests: list[_KeptForest | None] = [None] * len(self.distinct)
        self._key_id: dict[tuple, int] = {}
        self._static: dict = {}
        self._relevance = _Relevance(self._bits, self._static)
        self.stats = {"fits": 0, "reparsed": 0, "kept": 0, "memo": 0, "charts": 0, "no_chart": 0, "derived": 0}
        self._tree_counts: dict = {}     # structure token -> counts of a one-tree-forests grammar
        self._memo: dict = {}
        self._memo_edges = 0        # the ambiguous memo forests' edges (bounded by MEMO_EDGES)
        self._users: dict[int, int] = {}    # production id -> uses in one-tree forests (none: absent)
        self._uses: dict[int, float] = {}     # production id -> count-weighted uses in them
        self._count_of = self.counts.tolist()
        self._n_dead = 0
        self._ambiguous: set = set()
        self.memo_size = max(4096, 8 * len(self.distinct))
        self._second_tree = False     # whether the last search stopped at a second tree
        self._compiled: dict | None = None   # during an update: compiled rules per production list

    # -- forests ---------------------------------------------------------------------------
    def _kid(self, key) -> int:
        k = self._key_id.get(key)
        if k is None:
            k = self._key_id[key] = len(self._key_id)
        return k

    def _parse(self, si: int, prods: list[Production], start: str, nonterminals) -> _KeptForest:
        """The forest of distinct sequence ``si`` under ``prods`` (its relevant productions of a
        grammar with ``nonterminals``), after dropping the unproductive and unreachable ones;
        remembered per restricted grammar (a rejected move's sequences come back to the forests
        they had)."""
        s = self.distinct[si]
        by_lhs: dict[str, list] = {}
        for p in prods:
            by_lhs.setdefault(p.lhs, []).append(p)
        if start not in by_lhs:         # no start production is relevant: no tree
            return _DEAD
        # first the top-down search over the relevant productions as they are: it finds the one
        # tree (or none) of most sequences, whatever the unproductive or unreachable ones
        self._second_tree = False
        forest = self._search_forest(s, by_lhs, start)
        if forest is not None:
            self.stats["no_chart"] += 1
            return forest
        ambiguous = self._second_tree     # (pruning below keeps every tree: no need to search again)
        alive: set = set()
        changed = True
        while changed:      # productive within the restricted set
            changed = False
            for p in prods:
                if p.lhs not in alive and all(x in alive or x not in nonterminals for x in p.rhs):
                    alive.add(p.lhs)
                    changed = True
        keep = [p for p in prods if all(x in alive or x not in nonterminals for x in p.rhs)]
        if start not in alive:
            return _DEAD
        by_lhs = {}
        for p in keep:
            by_lhs.setdefault(p.lhs, []).append(p)
        reach, todo = {start}, [start]
        while todo:
            for p in by_lhs.get(todo.pop(), ()):
                for x in p.rhs:
                    if x in by_lhs and x not in reach:
                        reach.add(x)
                        todo.append(x)
        keep = [p for p in keep if p.lhs in reach]
        if not set(s) <= {x for p in keep for x in p.rhs if x not in nonterminals}:
            return _DEAD
        if len(keep) == len(reach):     # one production per nonterminal: at most one tree
            self.stats["no_chart"] += 1
            return self._single_forest(s, keep, start)
        memo_key = (si, frozenset(p.key for p in keep))
        hit = self._memo.pop(memo_key, None)
        if hit is not None:        # parsed under the same restricted grammar before (a move undone)
            self.stats["memo"] += 1
            self._memo[memo_key] = hit          # now the most recent
            return hit
        if len(self._memo) >= self.memo_size or self._memo_edges > MEMO_EDGES:
            self._evict()
        forest = None if ambiguous else self._search_forest(s, by_lhs, start)
        if forest is not None:
            self.stats["no_chart"] += 1
        else:
            self.stats["charts"] += 1
            forest = self._chart_forest(s, keep, start, nonterminals)
        self._memo[memo_key] = forest
        if not forest.tree:
            self._memo_edges += forest.head.shape[0]
        return forest

    def _set_forest(self, si: int, forest: _KeptForest) -> None:
        """Replace sequence ``si``'s forest, keeping the sums the E-step reads: per production id
        the count-weighted uses in one-tree forests (integers: exact in any order, so equal to
        a sum over all forests) and how many such forests use it, the dead forests, the ambiguous
        ones."""
        old = self._forests[si]
        if old is not None:
            self._account(si, old, -1)
        self._forests[si] = forest
        self._account(si, forest, 1)

    def _account(self, si: int, f: _KeptForest, sign: int) -> None:
        if f.dead:
            self._n_dead += sign
        elif not f.tree:
            (self._ambiguous.add if sign > 0 else self._ambiguous.discard)(si)
        else:
            users, uses = self._users, self._uses
            w = sign * self._count_of[si]
            for k, m in f.uses:
                u = users.get(k, 0) + sign * m
                if u:
                    users[k] = u
                    uses[k] = uses.get(k, 0.0) + m * w
                else:               # no one-tree forest uses it now: its weighted sum is 0 too
                    del users[k], uses[k]

    def _grow(self) -> None:
        """(Kept for callers of the array view: the sums are dictionaries now.)"""

    @property
    def _tree_users(self) -> np.ndarray:
        """The per-production-id uses in one-tree forests as an array (one entry per id given out)."""
        out = np.zeros(len(self._key_id), dtype=np.int64)
        out[list(self._users)] = list(self._users.values())
        return out

    @property
    def _tree_count(self) -> np.ndarray:
        out = np.zeros(len(self._key_id))
        out[list(self._uses)] = list(self._uses.values())
        return out

    def _evict(self) -> None:
        """Drop the older half of the memo (insertion order: the moves of longest ago)."""
        memo = self._memo
        for k in list(memo)[: len(memo) // 2 + 1]:
            f = memo.pop(k)
            if not f.tree:
                self._memo_edges -= f.head.shape[0]

    def _search_forest(self, s, by_lhs, start, budget: int | None = None) -> _KeptForest | None:
        """The forest of ``s`` when it has at most one tree, found by an exhaustive top-down
        search (expand the leftmost pending symbol in every way, drop a branch at the first
        terminal that differs from ``s`` or when its pending symbols outnumber the words left);
        ``None`` when the search finds a second tree or takes more than ``budget`` expansions
        (default ``32 * len(s)``: left recursion and unit cycles end there), and the caller
        builds the chart.  ``by_lhs``: each nonterminal's productions (unproductive ones and
        unreachable left sides may be among them; they find nothing)."""
        forest, self._second_tree = self._search(s, by_lhs, start, budget)
        return forest

    def _search(self, s, by_lhs, start, budget: int | None = None) -> tuple[_KeptForest | None, bool]:
        """:meth:`_search_forest` and whether a ``None`` means a second tree (else the budget).
        The search runs over :func:`_compile_search`'s rules: a nonterminal that derives one
        sentence and a run of words are compared with the sequence as one slice, and only the
        other nonterminals branch (and spend the budget); a branch is not made when its first
        words differ from the sequence's or it needs more words than are left.  Pending items
        and used keys are linked lists of pairs ``(head, rest)``: a step shares the rest of its
        branch instead of copying it.  The same trees as the plain expansion: each branch is one
        choice of production per branching nonterminal, the fixed ones have no choice."""
        s = tuple(s)
        n = len(s)
        budget = 32 * n if budget is None else budget
        if start not in by_lhs:
            return _DEAD, False
        cache = self._compiled
        if cache is None:
            fixed, compiled = _compile_search(by_lhs, self._kid)
        else:       # within one update: sequences with the same relevant productions share it
            key = tuple([id(p) for rules in by_lhs.values() for p in rules])
            hit = cache.get(key)
            if hit is None:
                hit = cache[key] = _compile_search(by_lhs, self._kid)
            fixed, compiled = hit
        # (the compiled rules hold production ids: a tree's ids are its rules' ids)
        if start in fixed:                # one sentence: compare it
            words, ids = fixed[start]
            return (_KeptForest.one_tree(ids) if words == s else _DEAD), False
        found = None
        todo = [((start, None), 1, 0, None)]  # pending items, the fewest words they need, position, keys used
        while todo:
            pending, need, pos, used = todo.pop()
            while pending is not None:
                x, rest = pending
                if x.__class__ is tuple:      # words
                    end = pos + len(x)
                    if s[pos:end] != x:
                        break
                    pos = end
                    need -= len(x)
                    pending = rest
                    continue
                rules = compiled[x]
                budget -= len(rules)
                if budget < 0:
                    return None, False
                need -= 1
                room = n - pos - need
                first = None
                for items, keys, least in rules:
                    if least > room:
                        continue
                    h = items[0]
                    if h.__class__ is tuple and s[pos:pos + len(h)] != h:
                        continue
                    node = rest
                    for y in reversed(items):
                        node = (y, node)
                    branch = (node, need + least, pos, (keys, used))
                    if first is None:
                        first = branch
                    else:
                        todo.append(branch)
                if first is None:
                    break
                pending, need, pos, used = first
            else:
                if pos == n:
                    if found is not None:
                        return None, True     # a second tree: the caller packs the forest
                    found = used
        if found is None:
            return _DEAD, False
        ids = []
        while found is not None:
            keys, found = found
            ids.extend(keys)
        return _KeptForest.one_tree(ids), False

    def _single_forest(self, s, keep, start) -> _KeptForest:
        """The forest of ``s`` under ``keep``, productive productions reachable from ``start``
        with one production per left side: the grammar derives one sentence (no recursion, as
        every symbol is productive), so the forest is its one tree if that sentence is ``s``,
        else empty.  The tree is found by expanding from ``start`` left to right, stopping at the
        first terminal that differs from ``s`` or when the pending symbols outnumber the words
        left (every symbol yields at least one)."""
        rule = {p.lhs: p for p in keep}
        n = len(s)
        used = []
        stack = [start]
        pos = 0
        while stack:
            x = stack.pop()
            p = rule.get(x)
            if p is None:
                if pos >= n or s[pos] != x:
                    return _DEAD
                pos += 1
                continue
            used.append(p.key)
            if len(stack) + len(p.rhs) > n - pos:
                return _DEAD
            stack.extend(reversed(p.rhs))
        if pos != n:
            return _DEAD
        kid = self._kid
        return _KeptForest.one_tree([kid(k) for k in used])

    def _chart_forest(self, s, keep, start, nonterminals) -> _KeptForest:
        from pgm.parse import _Builder, _Chart, _Compiled

        g = _Restricted(keep, start, nonterminals)
        cg = _Compiled(g, True)
        toks = [cg.V + g.terminal_index[x] for x in s]
        n = len(s)
        if n > PROBE_WORDS:
            _check_forest_memory(cg, toks, len(keep))
        chart = _Chart(cg, toks)
        if (cg.start, 0) not in chart.done[n]:
            return _DEAD
        b = _Builder(chart)
        b.node(("N", cg.start, 0, n))
        b.run()
        kid = [self._kid(p.key) for p in keep]
        prods_e = np.asarray([kid[p] if p >= 0 else -1 for p in b.prod], dtype=np.int64)
        n_nodes = len(b.keys)
        if len(b.head) == n_nodes - 1:    # every node (but the unit node) has one edge: one tree
            return _KeptForest(n_nodes, None, None, None, prods_e[prods_e >= 0], True, False)
        return _KeptForest(n_nodes, np.asarray(b.head, dtype=np.int64),
                           np.maximum(np.asarray(b.c1, dtype=np.int64), 0),
                           np.maximum(np.asarray(b.c2, dtype=np.int64), 0), prods_e, False, cg.unit_cycles)

    def _update(self, grammar: Grammar) -> None:
        """Bring every kept forest up to ``grammar``: re-parse the sequences some new production,
        or some production over a nonterminal whose first, last or viable set changed, is
        relevant to (all of them the first time)."""
        masks, sets, viable, changed, added = self._relevance.update(grammar)
        if len(self._static) > 200_000:
            self._static.clear()
        prods = grammar.productions
        if changed is None:
            affected = self._all
        else:
            mask, uses = self._relevance.mask, self._relevance.uses
            affected = 0
            for k in added:
                affected |= mask[k]
            for a in changed:
                for k in uses.get(a, ()):
                    affected |= mask[k]
            for si, f in enumerate(self._forests):
                if f is None:
                    affected |= 1 << si
        n_affected = bin(affected).count("1")
        if affected:
            per_seq: dict[int, list] = {}
            for i, m in enumerate(masks):
                m &= affected
                if m:
                    p = prods[i]
                    for si in _bits(m):
                        per_seq.setdefault(si, []).append(p)
            nts = grammar.nonterminal_index
            self._compiled = {}           # keyed by production ids: only while ``grammar`` holds them
            try:
                for si in _bits(affected):
                    self._set_forest(si, self._parse(si, per_seq.get(si, []), grammar.start, nts))
            finally:
                self._compiled = None
        self.stats["reparsed"] += n_affected
        self.stats["kept"] += len(self._forests) - n_affected

    # -- the fit ----------------------------------------------------------------------------
    def _fit(self, grammar: Grammar) -> tuple[Grammar, float]:
        if not (self.likelihood and self.parameters == "inside-outside") or \
                not self._terminals <= grammar.terminal_index.keys():
            return super()._fit(grammar)
        from pgm.inference.inside_outside import em

        self.stats["fits"] += 1
        if self.io_iterations > 0:
            fixed = self._derived_counts(grammar)
            if fixed is not None:         # a chunk or insert of a grammar fitted in closed form
                self.stats["derived"] += 1
                self._remember_counts(grammar, fixed)
                return self._tree_fit(grammar, fixed)
        self._update(grammar)
        if not self._ambiguous and not self._n_dead and self.io_iterations > 0:
            fixed = self._fixed_counts(grammar)
            if fixed is not None:
                self._remember_counts(grammar, fixed)
                return self._tree_fit(grammar, fixed)
        e_step = self._e_step(grammar)
        uniform = _Parameters.uniform(grammar)
        if e_step is None:
            return uniform, -math.inf
        res = em(uniform, e_step, max_iterations=self.io_iterations, tol=self.io_tol)
        return res.grammar, float(res.log_likelihood)

    def _remember_counts(self, grammar: Grammar, fixed: list) -> None:
        """Keep the count-weighted production uses of a grammar all of whose forests are one
        tree (in ``productions`` order), under its structure token (its fitted copies share it:
        the chain proposes from the fitted copy), for :meth:`_derived_counts`; the most recent
        :data:`COUNT_MEMO` grammars."""
        memo = self._tree_counts
        token = structure_token(grammar)
        memo.pop(token, None)
        if len(memo) >= COUNT_MEMO:
            del memo[next(iter(memo))]
        memo[token] = fixed

    def _derived_counts(self, grammar: Grammar) -> list | None:
        """The count-weighted production uses of a chunk or insert move's grammar, from those
        of the grammar it was made from (:meth:`_remember_counts`), without a parse; ``None``
        for any other grammar.

        Both moves keep every nonterminal's language and map parse trees one to one: chunk
        ``N -> seq`` turns each tree's use of a production ``p`` into a use of ``p`` with its
        occurrences of ``seq`` replaced and that many uses of ``N -> seq``; insert of ``A ->
        body`` turns a use of ``p`` and of ``A``'s production under it into a use of ``p`` with
        ``A`` written out (two productions that become one add up: both unused, or the parent
        had two trees).  So when every forest of the parent is one tree, so is every forest of
        the move's grammar, and its counts are the parent's mapped through the move: sums and
        products of integers, the same floats as the running sums of the re-parsed forests
        (:meth:`_fixed_counts`; a test compares both on every such fit of many chains)."""
        origin = grammar.__dict__.get("_move_origin")
        if origin is None:
            return None
        parent_prods, token, op, arg, name = origin
        memo = self._tree_counts
        counts = memo.get(token)
        if counts is None or len(counts) != len(parent_prods):
            return None
        memo[token] = memo.pop(token)            # the chain's state: kept as the most recent
        new: dict = {}
        if op == "chunk":
            seq, first, total = arg, arg[0], 0.0
            for p, c in zip(parent_prods, counts):
                rhs = p.rhs
                if first in rhs:
                    rhs = _replace_seq(rhs, seq, name)
                    k = rhs.count(name)
                    if k:
                        total += k * c
                new[(p.lhs, rhs)] = c
            new[(name, seq)] = total
        elif op == "insert":
            body = arg
            for p, c in zip(parent_prods, counts):
                if p.lhs == name:
                    continue
                rhs = p.rhs
                if name in rhs:
                    rhs = _write_out(rhs, name, body)
                key = (p.lhs, rhs)
                new[key] = new.get(key, 0.0) + c
        else:
            return None
        if len(new) != len(grammar.productions):
            return None
        get = new.get
        fixed = [get(p.key) for p in grammar.productions]
        return None if None in fixed else fixed

    def _fixed_counts(self, grammar: Grammar) -> list | None:
        """The count-weighted uses of ``grammar``'s productions in the one-tree forests (in
        ``productions`` order), or ``None`` when such a forest uses a production ``grammar``
        lacks (it has no tree under ``grammar`` then)."""
        key_id, uses = self._key_id, self._uses
        ids = [key_id.get(p.key, -1) for p in grammar.productions]
        if len(self._users) > len(ids) or not set(ids).issuperset(self._users):
            return None
        return [uses.get(k, 0.0) for k in ids]

    def _tree_fit(self, grammar: Grammar, fixed: list) -> tuple["_Parameters", float]:
        """Inside-outside's answer when every forest is one tree, in closed form: the expected
        counts are then ``fixed`` whatever the parameters, so EM's first M-step is its fixed
        point (the next update leaves θ unchanged and :func:`inference.inside_outside.em` stops).
        The same floats as ``em``: per-left-side totals summed in production order (as
        ``np.bincount``), correctly rounded divisions, the logarithm and the sum of the log
        likelihood's terms by NumPy over the same (P,) arrays; θ renormalised as ``em``'s
        returned parameters are, the log likelihood at the θ before that."""
        nti = grammar.nonterminal_index
        lhs = [nti[p.lhs] for p in grammar.productions]
        n = [0] * len(nti)
        tot = [0.0] * len(nti)
        for a, c in zip(lhs, fixed):
            n[a] += 1
            tot[a] += c
        theta = [c / tot[a] if tot[a] > 0.0 else 1.0 / n[a] for a, c in zip(lhs, fixed)]
        # θ = 0 only where the count is 0, whose term is 0: log 1 there instead of log 0
        logs = np.log([t if t > 0.0 else 1.0 for t in theta]).tolist()
        ll = float(np.array([c * lg if c > 0.0 else 0.0 for c, lg in zip(fixed, logs)]).sum())
        tot = [0.0] * len(nti)
        for a, t in zip(lhs, theta):
            tot[a] += t
        return _Parameters(grammar, [t / tot[a] for a, t in zip(lhs, theta)], lhs), ll

    def _e_step(self, grammar: Grammar):
        """The E-step over all kept forests under ``grammar`` (a function ``log θ -> (LL,
        expected counts)``), or ``None`` when some sequence has no tree."""
        P = len(grammar.productions)
        key_id = self._key_id
        if self._n_dead:
            return None
        fixed = self._fixed_counts(grammar)
        if fixed is None:                # a one-tree forest uses a production not in the grammar
            return None
        fixed = np.array(fixed)
        prod_kid = np.fromiter((key_id.get(p.key, -1) for p in grammar.productions), dtype=np.int64, count=P)
        known = prod_kid >= 0
        forests = self._forests
        to_index = np.full(len(key_id) + 1, -1, dtype=np.int64)
        to_index[prod_kid[known]] = np.flatnonzero(known)
        heads, c1s, c2s, pr, roots, owners, weights = [], [], [], [], [], [], []
        off = 1            # node 0 is the shared unit node
        cyclic = False
        for si in sorted(self._ambiguous):
            f = forests[si]
            mapped = np.where(f.prods >= 0, to_index[f.prods], -1)
            live = (f.prods < 0) | (mapped >= 0)
            h = f.head[live]
            heads.append(h + (off - 1))
            c1 = f.c1[live]
            c2 = f.c2[live]
            c1s.append(np.where(c1 > 0, c1 + (off - 1), 0))
            c2s.append(np.where(c2 > 0, c2 + (off - 1), 0))
            pr.append(mapped[live])
            roots.append(off)                        # local node 1 is the root
            owners.append(np.full(f.n_nodes - 1, len(roots) - 1, dtype=np.int64))
            weights.append(self.counts[si])
            off += f.n_nodes - 1
            cyclic |= f.cyclic
        if not heads:
            def e_step(log_theta):
                with np.errstate(invalid="ignore"):
                    terms = np.where(fixed > 0, fixed * log_theta, 0.0)
                return float(terms.sum()), fixed
            return e_step
        hg = Hypergraph(off, np.concatenate(heads), np.concatenate(c1s), np.concatenate(c2s), np.concatenate(pr),
                        np.asarray(roots, dtype=np.int64), np.concatenate([[-1]] + owners), acyclic=not cyclic)
        forest_w = np.asarray(weights)
        if not cyclic and hg.n_edges <= SMALL_PASS_EDGES:
            return self._small_e_step(hg, fixed, forest_w, P)

        def e_step(log_theta):
            w = hg.edge_weights(log_theta)
            ins = hg.inside(w)
            ll_s = ins[hg.roots]
            if not np.all(np.isfinite(ll_s)):
                return NEG_INF, np.zeros(P)
            with np.errstate(invalid="ignore"):
                terms = np.where(fixed > 0, fixed * log_theta, 0.0)
            ll = float(np.dot(forest_w, ll_s)) + float(terms.sum())
            out = hg.outside(w, ins)
            return ll, hg.expected_counts(w, ins, out, P, forest_w) + fixed
        return e_step

    @staticmethod
    def _small_e_step(hg: Hypergraph, fixed: np.ndarray, forest_w: np.ndarray, P: int):
        """The E-step of :meth:`_e_step` through :class:`_SmallPasses`: the same floats (the log
        likelihood's terms summed by the same NumPy calls, over the same arrays)."""
        passes = _SmallPasses(hg)
        weights = forest_w.tolist()
        roots = passes.roots
        where = np.flatnonzero(fixed > 0)
        fixed_w = fixed[where]
        terms = np.zeros(P)

        def e_step(log_theta):
            lp = log_theta.tolist()
            lp.append(0.0)
            ins = passes.inside(lp)
            ll_s = [ins[r] for r in roots]
            if not all(-math.inf < v < math.inf for v in ll_s):
                return NEG_INF, np.zeros(P)
            # np.where(fixed > 0, fixed * log θ, 0.0): the products where fixed > 0, zeros elsewhere
            terms[where] = fixed_w * log_theta[where]
            ll = float(np.dot(forest_w, np.array(ll_s))) + float(terms.sum())
            out = passes.outside(lp, ins)
            return ll, np.array(passes.expected_counts(lp, ins, out, P, weights)) + fixed
        return e_step
