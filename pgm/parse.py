"""Earley parsing into a packed forest, and the semiring passes over it.

Grammars may be in any form: long right-hand sides, terminals mixed with nonterminals, unit
productions and cycles of unit productions (ε-productions are rejected by
:class:`~pgm.grammar.Grammar`).  :func:`earley` recognises a sentence with Earley's algorithm
and packs every parse into a :class:`Forest` whose size is polynomial in the sentence length even
when the number of trees is exponential: a node is a nonterminal over a span ``(A, i, j)`` or a
partly matched production, and each way of building it is one binary edge.  Passes over the
forest (compiled once by :class:`pgm.semiring.Hypergraph`) give

* the sentence probability (eq. 4.5 for one demonstration, summed over all its parse trees),
* the Viterbi tree, the k best trees in order, a tree sampled from the posterior given the
  sentence,
* outside values and expected production counts (the E-step of inside-outside),
* the exact number of trees (a Python int; ``math.inf`` when unit cycles allow infinitely many).

:func:`log_probability` scores many sentences at once (each distinct sentence parsed once) and
:func:`prefix_log_probability` answers "can this sequence still be completed, and how likely":
the total probability of all sentences that start with the prefix.

Example::

    >>> from pgm import Grammar
    >>> from pgm.parse import earley
    >>> g = Grammar.from_text("S -> S S [0.4] | a [0.6]")
    >>> f = earley(g, "a a a".split())
    >>> f.n_trees()
    2
"""

from __future__ import annotations

import functools
import gc
import math
import weakref
from typing import Iterable, Sequence

import numpy as np
import torch

from .errors import ConfigError, DataError, GrammarError, InfeasibleError
from .grammar import Grammar
from .semiring import LOG, NEG_INF, Hypergraph, _tarjan
from .tree import Tree
from . import cky as _cky
from .cky import Binarized, batch_forests, bucket_of

__all__ = ["earley", "Forest", "log_probability", "prefix_log_probability", "compile_forests", "viterbi_corpus",
           "parse_corpus"]


# ----------------------------------------------------------------------------------------------
# Grammar compilation (cached per Grammar object)
# ----------------------------------------------------------------------------------------------
class _Compiled:
    """Integer-coded view of a grammar for the parser.

    Nonterminals are ``0..V-1`` (``grammar.nonterminals`` order), terminals ``V + t``.  Only
    productions with positive probability take part unless ``keep_zero``.
    """

    def __init__(self, grammar: Grammar, keep_zero: bool):
        self.grammar = grammar
        nt = grammar.nonterminal_index
        V = len(grammar.nonterminals)
        self.V = V
        self.start = nt[grammar.start]
        code = {a: i for a, i in nt.items()}
        code.update({t: V + i for t, i in grammar.terminal_index.items()})
        self.code_of = {t: V + i for t, i in grammar.terminal_index.items()}
        self.rhs = [tuple(code[s] for s in p.rhs) for p in grammar.productions]
        self.lhs = [nt[p.lhs] for p in grammar.productions]
        probs = np.array([p.prob for p in grammar.productions], dtype=np.float64)
        with np.errstate(divide="ignore"):
            self.log_probs = np.log(probs)
        self.log_probs_list = self.log_probs.tolist()
        active = [i for i, p in enumerate(probs) if keep_zero or p > 0.0]
        self.by_lhs: list[list[int]] = [[] for _ in range(V)]
        for i in active:
            self.by_lhs[self.lhs[i]].append(i)
        # Left corners and FIRST sets: ``first[A]`` holds the terminals that can begin a string
        # derived from A (there are no ε-productions, so a string begins with a terminal of a
        # left corner chain).  Prediction at position j only adds what can begin with word j:
        # an item whose first symbol cannot would never advance (issue 15: a start symbol with
        # 1,000 alternatives predicted all of them at every position).
        left = [set() for _ in range(V)]
        parents = [set() for _ in range(V)]
        first: list[set] = [set() for _ in range(V)]
        for i in active:
            x = self.rhs[i][0]
            if x < V:
                left[self.lhs[i]].add(x)
                parents[x].add(self.lhs[i])
            else:
                first[self.lhs[i]].add(x)
        todo = [a for a in range(V) if first[a]]
        while todo:  # propagate FIRST up the left-corner edges to the fixed point
            b = todo.pop()
            for a in parents[b]:
                if not first[b] <= first[a]:
                    first[a] |= first[b]
                    todo.append(a)
        self.left = [tuple(x) for x in left]
        self.first = [frozenset(x) for x in first]
        self._closure: dict[tuple[int, int], tuple[int, ...]] = {}
        # Each nonterminal's productions by their first symbol: ``t_first[A][t]`` those starting
        # with terminal t (scanned at once), ``nt_first[A][t]`` those starting with a
        # nonterminal that can begin with t.
        self.nt_first: list[dict[int, tuple[int, ...]]] = []
        self.t_first: list[dict[int, tuple[int, ...]]] = []
        for a in range(V):
            tf: dict[int, list[int]] = {}
            nf: dict[int, list[int]] = {}
            for p in self.by_lhs[a]:
                x = self.rhs[p][0]
                if x >= V:
                    tf.setdefault(x, []).append(p)
                else:
                    for t in first[x]:
                        nf.setdefault(t, []).append(p)
            self.t_first.append({t: tuple(ps) for t, ps in tf.items()})
            self.nt_first.append({t: tuple(ps) for t, ps in nf.items()})
        self.n_prods = len(grammar.productions)
        self._log_z = None
        # Unit productions A -> B: a rank with B before A, unless they form a cycle.
        unit = [set() for _ in range(V)]
        for i in active:
            r = self.rhs[i]
            if len(r) == 1 and r[0] < V:
                unit[self.lhs[i]].add(r[0])
        rank = [-1] * V
        state = [0] * V  # 0 new, 1 on stack, 2 done
        counter = 0
        self.unit_cycles = False
        for a0 in range(V):
            if state[a0]:
                continue
            stack = [(a0, iter(unit[a0]))]
            state[a0] = 1
            while stack:
                a, it = stack[-1]
                nxt = next(it, None)
                if nxt is None:
                    stack.pop()
                    state[a] = 2
                    rank[a] = counter
                    counter += 1
                elif state[nxt] == 1:
                    self.unit_cycles = True
                elif state[nxt] == 0:
                    state[nxt] = 1
                    stack.append((nxt, iter(unit[nxt])))
        self.unit_rank = rank

    def closure(self, a: int, tok: int) -> tuple[int, ...]:
        """The nonterminals predicted from ``a`` before word ``tok``: ``a``'s left-corner
        closure restricted to those that can begin with ``tok`` (cached; a nonterminal that
        cannot begin with ``tok`` has no left corner that can, so the search stops there)."""
        key = (a, tok)
        out = self._closure.get(key)
        if out is None:
            first, left = self.first, self.left
            seen = {a} if tok in first[a] else set()
            todo = list(seen)
            while todo:
                b = todo.pop()
                for c in left[b]:
                    if c not in seen and tok in first[c]:
                        seen.add(c)
                        todo.append(c)
            out = self._closure[key] = tuple(seen)
        return out

    def codes(self, sentence: Sequence[str]) -> list[int]:
        sentence = self.grammar.check_sentence(sentence)
        ti = self.grammar.terminal_index
        return [self.V + ti[s] for s in sentence]

    def log_partition(self) -> np.ndarray:
        """(V,) log Z_A: the probability that A derives a finite string (1 for tight grammars)."""
        if self._log_z is None:
            with np.errstate(divide="ignore"):
                self._log_z = np.log(np.maximum(_partition(self), 0.0)) if self.V else np.zeros(0)
        return self._log_z


_CACHE: dict[tuple[int, bool], _Compiled] = {}


def _without_gc(fn):
    """Run ``fn`` with the cyclic garbage collector paused (restored afterwards).

    Chart and forest construction allocate millions of small tuples and lists and no reference
    cycles; left on, the collector rescans them again and again (its generation thresholds
    count allocations), which doubles the time of a long sentence's chart."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not gc.isenabled():
            return fn(*args, **kwargs)
        gc.disable()
        try:
            return fn(*args, **kwargs)
        finally:
            gc.enable()

    return wrapper


def _binarized(cg: _Compiled) -> Binarized:
    """The binarised form of a compiled grammar for the batched charts (cached on it)."""
    bz = getattr(cg, "_bin", None)
    if bz is None:
        bz = cg._bin = Binarized(cg)
    return bz


def _compiled(grammar: Grammar, keep_zero: bool = False) -> _Compiled:
    key = (id(grammar), keep_zero)
    c = _CACHE.get(key)
    if c is None or c.grammar is not grammar:
        c = _Compiled(grammar, keep_zero)
        _CACHE[key] = c
        weakref.finalize(grammar, _CACHE.pop, key, None)
    return c


def _spectral_radius(M) -> float:
    """Largest |eigenvalue| of a nonnegative square matrix (dense or scipy sparse), exactly,
    block by block.

    The matrix is block triangular in its strongly connected components, so its spectrum is the
    union of the diagonal blocks' spectra: a component of one node without a self-loop adds 0,
    and only the (usually small) cyclic components need a dense eigen-solve.  A 10,000-rule unit
    chain thus costs one graph pass instead of a 10,000 x 10,000 dense eigenproblem."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    M = csr_matrix(M)
    M.eliminate_zeros()
    n_comp, labels = connected_components(M, directed=True, connection="strong")
    rho = 0.0
    sizes = np.bincount(labels, minlength=n_comp)
    for c in np.flatnonzero(sizes > 1):
        idx = np.flatnonzero(labels == c)
        block = M[idx][:, idx].toarray()
        rho = max(rho, float(np.max(np.abs(np.linalg.eigvals(block)))))
    single = np.flatnonzero(sizes[labels] == 1)
    if len(single):
        rho = max(rho, float(np.max(np.abs(M.diagonal()[single]))))
    return rho


def _solve_left_corner(n: int, rows: list, cols: list, vals: list, rhs: np.ndarray) -> np.ndarray:
    """Solve (I - L) x = rhs for the left-corner matrix L given as triplets: dense when small,
    a sparse LU otherwise (a long unit or left-corner chain predicts thousands of nonterminals
    at one position, and a dense matrix would be quadratic in memory and cubic in time).
    Without left corners x = rhs; a single nonterminal is one division."""
    if not rows:
        return np.array(rhs, dtype=np.float64)
    if n == 1:
        one = 1.0 - math.fsum(vals)
        if not one > 0.0:
            raise GrammarError("left recursion with probability one: prefix probabilities are undefined")
        return np.asarray(rhs, dtype=np.float64) / one
    if n <= 256:
        L = np.zeros((n, n))
        np.add.at(L, (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)), vals)
        try:
            x = np.linalg.solve(np.eye(n) - L, rhs)
        except np.linalg.LinAlgError:
            x = None
    else:
        from scipy.sparse import coo_matrix, identity
        from scipy.sparse.linalg import splu
        A = (identity(n, format="csc") - coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsc()).tocsc()
        try:
            x = splu(A).solve(rhs)
        except RuntimeError:  # exactly singular
            x = None
    if x is None or not np.all(np.isfinite(x)):
        raise GrammarError("left recursion with probability one: prefix probabilities are undefined")
    return x


def _partition(cg: _Compiled) -> np.ndarray:
    """Termination probabilities: the least fixed point of Z_A = Σ_p P(p) Π_{B in rhs} Z_B.

    A proper grammar (each left side's probabilities sum to one) whose expected-children matrix
    has spectral radius ρ < 1 is consistent, Z = 1 (Booth & Thompson 1973).  Otherwise Z comes
    from Newton's method started at 0 (monotone; Etessami & Yannakakis 2009); in the critical
    case ρ = 1, where Newton converges only linearly, values within 1e-6 of 1 are the fixed
    point 1 (degenerate cycles such as ``A -> a A [1]`` stay at their exact value 0).
    """
    V = cg.V
    P = np.exp(cg.log_probs)
    from scipy.sparse import coo_matrix

    rows, cols, vals = [], [], []
    for p in range(cg.n_prods):
        for s in cg.rhs[p]:
            if s < V:
                rows.append(cg.lhs[p])
                cols.append(s)
                vals.append(P[p])
    J1 = coo_matrix((vals, (rows, cols)), shape=(V, V)).tocsr()  # duplicates summed
    rho = _spectral_radius(J1) if V else 0.0
    if rho < 1.0 - 1e-12:
        return np.ones(V)

    def F(z):
        out = np.zeros(V)
        for p in range(cg.n_prods):
            t = P[p]
            for s in cg.rhs[p]:
                if s < V:
                    t *= z[s]
            out[cg.lhs[p]] += t
        return out

    def J(z):
        out = np.zeros((V, V))
        for p in range(cg.n_prods):
            r = [s for s in cg.rhs[p] if s < V]
            for k, s in enumerate(r):
                t = P[p]
                for m, u in enumerate(r):
                    if m != k:
                        t *= z[u]
                out[cg.lhs[p], s] += t
        return out

    z = np.zeros(V)
    for _ in range(200):
        step, *_ = np.linalg.lstsq(np.eye(V) - J(z), F(z) - z, rcond=None)
        z_new = np.clip(z + step, 0.0, 1.0)
        if np.max(np.abs(z_new - z)) < 1e-15:
            z = z_new
            break
        z = z_new
    if rho <= 1.0 + 1e-9:
        z = np.where(z > 1.0 - 1e-6, 1.0, z)
    return z


# ----------------------------------------------------------------------------------------------
# Earley recognition
# ----------------------------------------------------------------------------------------------
class _Chart:
    """Earley sets with back-pointers.

    ``items[j][(p, d, i)]`` lists the split points ``k`` of item ``p`` with ``d`` symbols matched
    over ``[i, j)``: the first ``d-1`` symbols over ``[i, k)`` and symbol ``d`` over ``[k, j)``.
    ``done[j][(A, i)]`` lists the productions of ``A`` complete over ``[i, j)``;
    ``predicted[j]`` is the set of nonterminals predicted at ``j`` that can begin with word ``j``
    (empty at the end: nothing predicted there can match).

    Right recursion stays linear (Leo 1991): when the only item of set ``i`` waiting for ``X``
    is ``A -> α . X`` (its last symbol), completing ``X`` over ``[i, j)`` jumps straight to the
    topmost item of that deterministic chain instead of completing every item on the way
    (``S -> a S`` would otherwise complete ``S`` over every span: n^2/2 items).  The skipped
    spans are recorded once per set (``leo_hits``) and rebuilt on demand by :meth:`leo_edges`
    when the forest needs them.  Off for grammars with unit cycles.
    """

    __slots__ = ("cg", "tokens", "items", "done", "predicted", "waiting", "leo_memo", "leo_hits", "_leo_edges")

    @_without_gc
    def __init__(self, cg: _Compiled, tokens: list[int]):
        self.cg = cg
        self.tokens = tokens
        n = len(tokens)
        V = cg.V
        rhs, lhs = cg.rhs, cg.lhs
        items: list[dict] = [dict() for _ in range(n + 1)]
        done: list[dict] = [dict() for _ in range(n + 1)]
        waiting: list[dict] = [dict() for _ in range(n + 1)]
        predicted: list[set] = [set() for _ in range(n + 1)]
        nt_first, t_first, closure = cg.nt_first, cg.t_first, cg.closure
        memo: dict = {}
        use_leo = not cg.unit_cycles
        leo_hits: list[list] = [[] for _ in range(n + 1)]

        def leo(x, i):
            """(topmost item, its split) of the deterministic chain above ``x`` completed from
            ``i``, or None (iterative, memoised; sets before the current one are final)."""
            cur = (x, i)
            path = []
            while True:
                if cur in memo:
                    res = memo[cur]
                    break
                wl = waiting[cur[1]].get(cur[0])
                if wl is None or len(wl) != 1 or wl[0][1] + 1 != len(rhs[wl[0][0]]):
                    res = memo[cur] = None
                    break
                path.append((cur, wl[0]))
                cur = (lhs[wl[0][0]], wl[0][2])
            for el, (q, e, h) in reversed(path):
                if res is None:
                    res = ((q, e + 1, h), el[1])
                memo[el] = res
            return res

        for j in range(n + 1):
            fired: set = set()
            hits_j = leo_hits[j]
            S = items[j]
            agenda: list = list(S.keys())
            tok = tokens[j] if j < n else -1
            nxt = items[j + 1] if j < n else None
            wait_j = waiting[j]
            pred_j = predicted[j]

            def predict(new):
                # (r, 0, j) for the productions starting with a nonterminal that can begin
                # with the next word; those starting with the next word itself go straight to
                # set j + 1 as (r, 1, j); no other production can match there.
                for b in new:
                    for r2 in nt_first[b].get(tok, ()):
                        k2 = (r2, 0, j)
                        if k2 not in S:
                            S[k2] = []
                            agenda.append(k2)
                    for r2 in t_first[b].get(tok, ()):
                        nxt.setdefault((r2, 1, j), []).append(j)

            asked: set = set()  # nonterminals whose prediction at j was done

            def ask(x):
                asked.add(x)
                if nxt is None:  # nothing can begin at the end of the sentence
                    return
                new = [b for b in closure(x, tok) if b not in pred_j]
                pred_j.update(new)
                predict(new)

            if j == 0:
                ask(cg.start)
            while agenda:
                key = agenda.pop()
                p, d, i = key
                r = rhs[p]
                if d == len(r):
                    a = lhs[p]
                    comp = done[j]
                    lst = comp.get((a, i))
                    if lst is not None:
                        lst.append(p)
                        continue
                    comp[(a, i)] = [p]
                    if use_leo:
                        top = leo(a, i)
                        if top is not None:
                            hits_j.append((a, i))
                            if top not in fired:  # one chain, one split of its top item
                                fired.add(top)
                                k2, split = top
                                bp = S.get(k2)
                                if bp is None:
                                    S[k2] = [split]
                                    agenda.append(k2)
                                else:
                                    bp.append(split)
                            continue
                    for (q, e, h) in waiting[i].get(a, ()):
                        k2 = (q, e + 1, h)
                        bp = S.get(k2)
                        if bp is None:
                            S[k2] = [i]
                            agenda.append(k2)
                        else:
                            bp.append(i)
                    continue
                x = r[d]
                if x < V:
                    wl = wait_j.get(x)
                    if wl is None:
                        wait_j[x] = [key]
                    else:
                        wl.append(key)
                    if x not in asked and x not in pred_j:
                        ask(x)
                elif x == tok:
                    k2 = (p, d + 1, i)
                    bp = nxt.get(k2)
                    if bp is None:
                        nxt[k2] = [j]
                    else:
                        bp.append(j)
        self.items = items
        self.done = done
        self.predicted = predicted
        self.waiting = waiting
        self.leo_memo = memo
        self.leo_hits = leo_hits
        self._leo_edges: dict = {}

    def leo_edges(self, j: int) -> dict:
        """``{(A, i): [(p, k), ...]}``: the spans ``A`` over ``[i, j)`` completed inside Leo
        chains at set ``j`` (not in ``done[j]``), each with its production ``p`` and the split
        ``k`` of its last child (built on first use)."""
        E = self._leo_edges.get(j)
        if E is None:
            E = self._leo_edges[j] = {}
            waiting, memo, lhs = self.waiting, self.leo_memo, self.cg.lhs
            for cur in self.leo_hits[j]:
                while True:
                    q, _, h = waiting[cur[1]][cur[0]][0]
                    parent = (lhs[q], h)
                    if memo.get(parent) is None:  # the chain's top: a real item of set j
                        break
                    lst = E.setdefault(parent, [])
                    if (q, cur[1]) in lst:  # the rest of the chain is recorded already
                        break
                    lst.append((q, cur[1]))
                    cur = parent
        return E


class _Builder:
    """Turn chart items into hypergraph nodes and edges (node 0 is the unit node)."""

    def __init__(self, chart: _Chart):
        self.chart = chart
        self.ids: dict[tuple, int] = {}
        self.keys: list[tuple | None] = [None]
        self.head: list[int] = []
        self.c1: list[int] = []
        self.c2: list[int] = []
        self.prod: list[int] = []
        self.todo: list[tuple] = []
        self.ranges: dict[int, tuple[int, int]] = {}  # node -> its edges head[a:b]

    def node(self, key: tuple) -> int:
        v = self.ids.get(key)
        if v is None:
            v = len(self.keys)
            self.ids[key] = v
            self.keys.append(key)
            self.todo.append(key)
        return v

    @_without_gc
    def run(self) -> None:
        """Expand every pending node into its edges.

        A child reference is ``0`` (nothing: the empty start of a production), ``-(1 + k)`` (the
        terminal at position ``k``), or a node id: ``("N", X, k, j)`` for nonterminal ``X`` over
        ``[k, j)``, ``("I", p, d, i, k)`` for the first ``d >= 2`` symbols of production ``p``.
        The first symbol alone is never a node (it is the symbol's own reference)."""
        cg = self.chart.cg
        V, rhs = cg.V, cg.rhs
        items, done = self.chart.items, self.chart.done
        ids, keys, todo, ranges = self.ids, self.keys, self.todo, self.ranges
        head, c1, c2, prod = self.head, self.c1, self.c2, self.prod

        def node(key):
            v = ids.get(key)
            if v is None:
                v = len(keys)
                ids[key] = v
                keys.append(key)
                todo.append(key)
            return v

        while todo:
            key = todo.pop()
            v = ids[key]
            if key[0] == "N":
                _, a, i, j = key
                jobs = [(p, len(rhs[p]), p, items[j][(p, len(rhs[p]), i)]) for p in done[j].get((a, i), ())]
                if self.chart.leo_hits[j]:
                    jobs += [(p, len(rhs[p]), p, (k,)) for p, k in self.chart.leo_edges(j).get((a, i), ())]
            else:
                _, p0, d0, i, j = key
                jobs = [(p0, d0, -1, items[j][(p0, d0, i)])]
            first = len(head)
            for p, d, weight, splits in jobs:
                r = rhs[p]
                x = r[d - 1]
                for k in splits:
                    # left part: the first d-1 symbols over [i, k)
                    if d == 1:
                        left = 0
                    elif d == 2:
                        y = r[0]
                        left = -(1 + i) if y >= V else node(("N", y, i, k))
                    else:
                        left = node(("I", p, d - 1, i, k))
                    right = -(1 + k) if x >= V else node(("N", x, k, j))
                    head.append(v)
                    c1.append(left)
                    c2.append(right)
                    prod.append(weight)
            ranges[v] = (first, len(head))


class Forest:
    """All parse trees of one sentence under one grammar, packed (see the module docstring).

    Build with :func:`earley`.  Attributes: ``grammar``, ``sentence`` (tuple of terminals),
    ``n_nodes`` and ``n_edges`` (the forest's size), ``recognized`` (the sentence has a tree).
    Every pass runs in the semiring core (:class:`pgm.semiring.Hypergraph`): its scalar no-grad
    pass for small forests, its vectorised passes for large ones and for outside / expected
    counts, its differentiable torch pass when :meth:`log_inside` gets production
    log-probabilities that require grad.  Results for the grammar's own probabilities are cached.
    """

    #: forests with more edges than this use the vectorised no-grad passes for inside and Viterbi
    VECTORISE_ABOVE = 100_000

    def __init__(self, grammar: Grammar, sentence: tuple[str, ...], cg: _Compiled, chart: _Chart):
        self.grammar = grammar
        self.sentence = sentence
        self._cg = cg
        n = len(sentence)
        self.recognized = n > 0 and (cg.start, 0) in chart.done[n]
        b = _Builder(chart)
        if self.recognized:
            b.node(("N", cg.start, 0, n))
            b.run()
        self._keys = b.keys
        # Child references keep the terminal positions -(1 + k) for building trees; the
        # hypergraph sees every terminal (and a missing child) as the unit node.
        self._raw1, self._raw2, self._prod = b.c1, b.c2, b.prod
        self._head = b.head
        lp = cg.log_probs_list
        self._w = [lp[p] if p >= 0 else 0.0 for p in b.prod]
        # A topological order, children first, as a list of components.
        c1, c2 = b.c1, b.c2  # a terminal -(1 + k) is the unit node for the hypergraph
        if cg.unit_cycles:
            kids: list[list[int]] = [[] for _ in self._keys]
            for h, a, c in zip(b.head, c1, c2):
                if a > 0:
                    kids[h].append(a)
                if c > 0:
                    kids[h].append(c)
            comps = [c for c in _tarjan(len(self._keys), kids) if c != [0]]
            cyclic = [len(c) > 1 or c[0] in kids[c[0]] for c in comps]
        else:
            # Children cover shorter spans, except unit edges (ordered by the unit rank) and
            # the first two symbols of a long production (an item follows its nonterminals).
            rank = cg.unit_rank
            ks = [(k[3] - k[2], 1, rank[k[1]]) if k[0] == "N" else (k[4] - k[3], 2, 0)
                  for k in self._keys[1:]]
            comps = [v + 1 for v in sorted(range(len(ks)), key=ks.__getitem__)]
            cyclic = None  # a flat order
        inc: list = [()] * len(self._keys)
        for v, (lo, hi) in b.ranges.items():
            inc[v] = range(lo, hi)
        self._hg = Hypergraph(len(self._keys), b.head, c1, c2, b.prod, [1] if self.recognized else [], None,
                              acyclic=not cg.unit_cycles, components=(comps, cyclic), incoming=inc, pad=n + 1,
                              scalar=len(b.head) <= self.VECTORISE_ABOVE)
        self._cache: dict = {}

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Number of forest nodes (excluding the unit node)."""
        return len(self._keys) - 1

    @property
    def n_edges(self) -> int:
        """Number of packed edges (ways of building a node from its children)."""
        return len(self._head)

    def __repr__(self) -> str:
        return f"Forest({len(self.sentence)} terminals, {self.n_nodes} nodes, {self.n_edges} edges)"

    @property
    def hypergraph(self) -> Hypergraph:
        """The forest as a :class:`~pgm.semiring.Hypergraph` (edge ``e`` weighted by production
        ``hypergraph.edge_weights(log_probs)[e]``; the root is node 1)."""
        self._hg.scalar = self.n_edges <= self.VECTORISE_ABOVE
        return self._hg

    def _weights(self, log_probs):
        """Edge weights for ``log_probs`` (None: the grammar's own, as a list for the scalar
        pass), checking the shape."""
        if log_probs is None:
            return self._w
        return _edge_weights(self.hypergraph, log_probs, self._cg.n_prods)

    # -- inside / outside ----------------------------------------------------------------------
    def _inside(self) -> list:
        if "inside" not in self._cache:
            ins = self._hg.inside(self._w)
            self._cache["inside"] = ins if isinstance(ins, list) else ins.tolist()
        return self._cache["inside"]

    def _outside(self) -> np.ndarray:
        if "outside" not in self._cache:
            hg = self.hypergraph
            self._cache["outside"] = hg.outside(np.asarray(self._w), np.asarray(self._inside()))
        return self._cache["outside"]

    def log_inside(self, log_probs=None):
        """log P(sentence | grammar): the sum over all parse trees (eq. 4.5); ``-inf`` if none.

        ``log_probs``: optional (P,) production log-probabilities in ``grammar.productions``
        order (default: the grammar's own; then a float is returned).  A torch tensor gives a
        0-d float64 tensor, differentiable when ``log_probs`` requires grad (its gradient is the
        expected production counts); a NumPy array gives a float.  The forest holds the
        productions of positive probability in the grammar (all of them with
        ``earley(..., keep_zero=True)``): others get no gradient.
        """
        if log_probs is None:
            return float(self._inside()[1]) if self.recognized else NEG_INF
        w = self._weights(log_probs)
        if isinstance(log_probs, torch.Tensor):
            if not self.recognized:
                return log_probs.sum() * 0.0 + NEG_INF
            return self.hypergraph.forward(LOG, w)[1]
        return float(self.hypergraph.inside(w)[1]) if self.recognized else NEG_INF

    def inside(self) -> dict[tuple[str, int, int], float]:
        """Log inside value of every nonterminal span ``(A, i, j)`` in the forest."""
        ins = self._inside()
        nts = self.grammar.nonterminals
        return {(nts[k[1]], k[2], k[3]): float(ins[v]) for v, k in enumerate(self._keys) if k and k[0] == "N"}

    def outside(self) -> dict[tuple[str, int, int], float]:
        """Log outside value of every nonterminal span ``(A, i, j)``: log of the total probability
        of derivations of the sentence with ``A`` over ``[i, j)`` cut out (the root has log 1).
        ``inside + outside - log_inside()`` is the log posterior that the span is used."""
        if not self.recognized:
            return {}
        out = self._outside().tolist()
        nts = self.grammar.nonterminals
        return {(nts[k[1]], k[2], k[3]): float(out[v]) for v, k in enumerate(self._keys) if k and k[0] == "N"}

    def expected_counts(self) -> torch.Tensor:
        """(P,) float64 expected number of uses of each production (``grammar.productions``
        order) in a tree drawn from the posterior given the sentence; zeros if unparsable.
        Equal to the gradient of ``log_inside(log_probs)`` at the grammar's log-probabilities."""
        P = self._cg.n_prods
        if not self.recognized or not math.isfinite(self.log_inside()):
            return torch.zeros(P, dtype=torch.float64)
        hg = self.hypergraph
        c = hg.expected_counts(np.asarray(self._w), np.asarray(self._inside()), self._outside(), P)
        return torch.as_tensor(c, dtype=torch.float64)

    # -- trees ---------------------------------------------------------------------------------
    def _tree(self, choose) -> Tree:
        """Build a tree top-down, ``choose(node) -> edge`` picking each node occurrence's edge.

        Nodes are chosen in pre-order, left child first (the order of the core's k-best
        derivations); iterative, so deep trees do not hit Python's recursion limit."""
        return _build_tree(self.grammar.nonterminals, self.sentence, self._keys, self._raw1, self._raw2, 1, choose)

    def _viterbi(self):
        hit = self._cache.get("viterbi")
        if hit is None:
            best, arg = self._hg.viterbi(self._w)
            hit = self._cache["viterbi"] = (best, arg) if isinstance(best, list) else (best.tolist(), arg.tolist())
        return hit

    def viterbi(self) -> tuple[Tree, float] | None:
        """The most probable parse tree and its log-probability, or ``None`` if there is none
        (the MAX semiring with back-pointers)."""
        if not self.recognized:
            return None
        best, arg = self._viterbi()
        if not math.isfinite(best[1]):
            return None
        return self._tree(arg.__getitem__), float(best[1])

    def kbest(self, k: int) -> list[tuple[Tree, float]]:
        """The ``k`` most probable trees (fewer if the forest has fewer), most probable first
        (ties in an unspecified order); works with unit cycles too.  The core's k-best
        derivations (:meth:`pgm.semiring.Hypergraph.kbest`)."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ConfigError(f"kbest needs an integer k >= 0, got {k!r}")  # kbest(-1) returned []
        if k == 0 or not self.recognized:
            return []
        best, _ = self._viterbi()
        out = []
        for edges, score in self.hypergraph.kbest(self._w, k, 1, best=best):
            it = iter(edges)
            out.append((self._tree(lambda v: next(it)), score))
        return out

    def n_trees(self) -> int | float:
        """Exact number of parse trees (a Python int, possibly huge); ``math.inf`` when a cycle
        of unit productions lets the forest produce infinitely many; 0 if unparsable (the
        COUNT semiring)."""
        if not self.recognized:
            return 0
        if "n_trees" not in self._cache:
            self._cache["n_trees"] = self.hypergraph.n_derivations(1)
        return self._cache["n_trees"]

    def sample(self, generator: torch.Generator | None = None) -> Tree:
        """One tree drawn from the posterior p(T | sentence) ∝ p(T) (top-down, by inside values).

        ``generator`` is a ``torch.Generator`` (the global RNG when ``None``)."""
        return self.samples(1, generator=generator)[0]

    def samples(self, n: int, generator: torch.Generator | None = None) -> list[Tree]:
        """``n`` independent posterior samples (see :meth:`sample`; the core's SAMPLE semiring,
        a fresh draw at every node visit, so unit cycles are sampled exactly too)."""
        if not self.recognized or not math.isfinite(self.log_inside()):
            raise InfeasibleError(f"the sentence {' '.join(self.sentence)!r} has no parse tree")
        choose = self.hypergraph.chooser(self._w, generator, ins=self._inside())
        return [self._tree(choose) for _ in range(n)]


def _build_tree(nts, sent, keys, raw1, raw2, root: int, choose) -> Tree:
    """Build the tree below forest node ``root`` top-down, ``choose(node) -> edge`` picking each
    node occurrence's edge; ``raw1/raw2`` are the edges' child references (a node id, ``0`` for
    none, ``-(1 + k)`` for the terminal at position ``k``).  Nodes are chosen in pre-order, left
    child first (the order of the core's k-best derivations); iterative (any depth)."""
    e = choose(root)
    stack = [(nts[keys[root][1]], [], [raw2[e], raw1[e]])]
    while True:
        label, kids, todo = stack[-1]
        if not todo:
            stack.pop()
            t = Tree(label, tuple(kids))
            if not stack:
                return t
            stack[-1][1].append(t)
            continue
        c = todo.pop()
        if c < 0:
            kids.append(sent[-c - 1])
        elif c > 0:
            e = choose(c)
            if keys[c][0] == "I":
                todo.append(raw2[e])
                todo.append(raw1[e])
            else:
                stack.append((nts[keys[c][1]], [], [raw2[e], raw1[e]]))


def viterbi_corpus(grammar: Grammar, sentences: Iterable[Sequence[str]], *,
                   batch_min: float | None = None, dense: bool = True) -> list[tuple[Tree, float] | None]:
    """The Viterbi tree and its log-probability of every sentence (``None`` where it has no
    tree), in input order; the same scores as ``earley(grammar, s).viterbi()`` one sentence at
    a time, and the same tree for the same sentence whatever else is in the batch.

    Each distinct sentence is parsed once.  Sentences of up to
    :data:`pgm.cky.VITERBI_MAX_LEN` words get no forest: a max-plus chart keeps the best entry
    per span and symbol (:func:`pgm.cky.viterbi_sparse`, plain Python over the non-empty cells,
    rows and cells shared by sentences with equal suffixes and substrings; charts that fill up
    go to padded NumPy batches, :func:`pgm.cky.viterbi_batch`, with the same answers), and each
    tree is read off the back-pointers.  The rest (or all with ``dense=False``) are packed into
    a :class:`CompiledCorpus` and maximised in one pass over all forests (``batch_min`` as
    there).  The grammar's compiled tables are built once per :class:`~pgm.grammar.Grammar`
    object and reused (it is immutable); nothing else is kept between calls."""
    sentences = [tuple(s) for s in sentences]
    if not sentences:
        return []
    cg = _compiled(grammar)
    index: dict[tuple, int] = {}
    inverse = [index.setdefault(s, len(index)) for s in sentences]
    distinct = list(index)
    code = cg.code_of
    try:
        toks = [tuple(map(code.__getitem__, s)) for s in distinct]
    except (KeyError, TypeError):  # name the symbol (UnknownTerminalError)
        toks = [cg.codes(s) for s in distinct]
    per: list = [None] * len(distinct)
    rest = list(range(len(distinct)))
    bz = _binarized(cg)
    if dense and bz.usable:
        vt = _cky.viterbi_tables(bz, cg.log_probs)
        if vt.usable:
            top = vt.__dict__.get("_max_len")
            if top is None:
                top = vt._max_len = vt.max_len
            short = [i for i, t in enumerate(toks) if 0 < len(t) <= top]
            rest = [i for i, t in enumerate(toks) if not 0 < len(t) <= top] if len(short) < len(toks) else []
            _viterbi_charts(cg, vt, distinct, toks, short, per)
    if rest:
        corpus = CompiledCorpus(grammar, [distinct[i] for i in rest], batch_min=batch_min)
        for i, v in zip(rest, corpus.viterbi()):
            per[i] = v
    return [per[i] for i in inverse]


@_without_gc
def _viterbi_charts(cg, vt, distinct, toks, short, per) -> None:
    """Fill ``per[i]`` for the sentences ``short``: sparse charts in plain Python
    (:func:`pgm.cky.viterbi_sparse`), dense ones in padded NumPy batches
    (:func:`pgm.cky.viterbi_groups`, :func:`pgm.cky.viterbi_batch`)."""
    nts, start = cg.grammar.nonterminals, cg.start
    every = len(short) == len(toks)  # the usual case: no list of the short ones to build
    charts = _cky.viterbi_sparse(vt, toks if every else [toks[i] for i in short])
    many = [i for i, cells in zip(short, charts) if cells is None]
    found = _cky.sparse_trees(vt, distinct if every else [distinct[i] for i in short], charts, start)
    if every:
        per[:] = found
    else:
        for i, res in zip(short, found):
            per[i] = res
    for group in _cky.viterbi_groups(vt, [len(toks[i]) for i in many]) if many else ():
        idx = [many[g] for g in group]
        score, bp, L = _cky.viterbi_batch(vt, start, [toks[i] for i in idx])
        for b, (i, sc) in enumerate(zip(idx, score.tolist())):
            if sc > NEG_INF:
                per[i] = (_cky.viterbi_tree(vt, nts, distinct[i], _cky.dense_codes(vt, bp, b, L), start), sc)


def parse_corpus(grammar: Grammar, sentences: Iterable[Sequence[str]], *,
                 batch_min: float | None = None) -> list[dict]:
    """Score and Viterbi-parse many sentences in one go (what ``pgm parse --sentences`` prints).

    One :class:`CompiledCorpus` (distinct sentences parsed once, short ones in batched charts),
    one inside pass and one MAX pass over all forests.  Returns, in input order, one dict per
    sentence: ``sentence`` (list), ``probability``, ``log_probability`` (``None`` when 0) and
    ``viterbi`` (``{"tree": str, "probability": p}`` or ``None``)."""
    sentences = [tuple(s) for s in sentences]
    if not sentences:
        return []
    corpus = CompiledCorpus(grammar, sentences, batch_min=batch_min)
    ll = corpus.log_likelihoods(corpus._log_probs).tolist()
    vit = corpus.viterbi()
    per = []
    for s, lp, v in zip(corpus.sentences, ll, vit):
        fin = math.isfinite(lp)
        per.append({"sentence": list(s), "probability": math.exp(lp) if fin else 0.0,
                    "log_probability": lp if fin else None,
                    "viterbi": None if v is None else {"tree": str(v[0]), "probability": math.exp(v[1])}})
    return [dict(per[i], sentence=list(per[i]["sentence"])) for i in corpus.inverse]


#: bytes per Earley chart entry (a dict slot, its key tuple and a split in its list), measured
CHART_ENTRY_BYTES = 200


def chart_bytes_estimate(grammar: Grammar, sentence: Sequence[str], probe: int = 64) -> float:
    """Roughly how many bytes parsing ``sentence`` needs, from the chart of its first words.

    Earley charts are built left to right, so the chart of a prefix is the start of the
    sentence's chart.  Up to ``probe`` words the chart is simply built and counted; beyond, the
    entries (items and their split points) of the first ``probe / 2`` and ``probe`` words give
    the growth exponent (1 for left and, with Leo's chains, right recursion; 2 or 3 for
    ambiguous grammars such as ``S -> S S``), clipped to [1, 3], and the count is extrapolated."""
    cg = _compiled(grammar)
    toks = cg.codes(sentence)

    def entries(t):
        chart = _Chart(cg, t)
        return 1 + sum(len(bp) for S in chart.items for bp in S.values()) + sum(len(d) for d in chart.done)

    n = len(toks)
    if n <= probe:
        return float(entries(toks) * CHART_ENTRY_BYTES)
    e1, e2 = entries(toks[:probe // 2]), entries(toks[:probe])
    power = min(3.0, max(1.0, math.log2(e2 / e1)))
    return e2 * (n / probe) ** power * CHART_ENTRY_BYTES


def _edge_weights(hg: Hypergraph, log_probs, n_prods: int):
    """(E,) edge weights from (P,) production log-probabilities (torch or NumPy), shape checked."""
    shape = tuple(log_probs.shape) if hasattr(log_probs, "shape") else (len(log_probs),)
    if shape != (n_prods,):
        raise DataError(f"log_probs must have shape ({n_prods},) (one per production, in "
                        f"grammar.productions order), got {shape}")
    if isinstance(log_probs, torch.Tensor):
        if log_probs.dtype != torch.float64:
            log_probs = log_probs.to(torch.float64)
        return hg.edge_weights(log_probs)
    return hg.edge_weights(np.asarray(log_probs, dtype=np.float64))


def earley(grammar: Grammar, sentence: Sequence[str], *, keep_zero: bool = False) -> Forest:
    """Parse ``sentence`` (a sequence of terminals) with Earley's algorithm into a :class:`Forest`.

    Raises :class:`~pgm.errors.UnknownTerminalError` naming a symbol that is not a terminal of
    the grammar.  An unparsable sentence gives a forest with ``recognized == False``
    (``log_inside() == -inf``, ``n_trees() == 0``).  ``keep_zero`` keeps zero-probability
    productions in the forest (for scoring other probabilities with ``log_inside(log_probs)``).
    """
    cg = _compiled(grammar, keep_zero)
    tokens = cg.codes(sentence)
    return Forest(grammar, tuple(sentence), cg, _Chart(cg, tokens))


# ----------------------------------------------------------------------------------------------
# Many sentences at once
# ----------------------------------------------------------------------------------------------
class CompiledCorpus:
    """The forests of a corpus' distinct sentences compiled into one :class:`Hypergraph`.

    ``counts[s]`` is how often distinct sentence ``s`` occurs; ``parsable[s]`` whether it has a
    tree.  :meth:`log_likelihoods` and :meth:`expected_counts` are single vectorised passes for
    any production probabilities (the structure does not depend on them), which is what makes
    each inside-outside iteration cheap.
    """

    #: a length bucket is charted in one batch when it holds at least this many sentences per
    #: word of its padded length (``pgm.cky.MIN_BATCH_PER_WORD``; 0 batches every bucket)
    batch_min = _cky.MIN_BATCH_PER_WORD

    def __init__(self, grammar: Grammar, sentences: Iterable[Sequence[str]], *, keep_zero: bool = False,
                 batch_min: float | None = None):
        cg = _compiled(grammar, keep_zero)
        if batch_min is not None:
            self.batch_min = batch_min
        self.grammar = grammar
        self.n_prods = cg.n_prods
        index: dict[tuple, int] = {}
        self.inverse: list[int] = []
        for s in sentences:
            s = tuple(s)
            if s not in index:
                index[s] = len(index)
            self.inverse.append(index[s])
        self.sentences = list(index)
        self.counts = np.bincount(np.asarray(self.inverse, dtype=np.int64), minlength=len(index)).astype(np.float64)
        toks = [cg.codes(s) for s in self.sentences]  # checks every symbol first
        bz = _binarized(cg)
        groups: dict[int, list[int]] = {}
        long: list[int] = []
        for si, t in enumerate(toks):
            L = bucket_of(len(t)) if (bz.usable and t) else 0
            if L and (L + 1) ** 2 * bz.S <= _cky.MAX_CELLS and bz.work(L) <= _cky.MAX_WORK:
                groups.setdefault(L, []).append(si)
            else:
                long.append(si)
        for L in list(groups):  # a bucket of few sentences: Earley is cheaper
            if len(groups[L]) < self.batch_min * L:
                long.extend(groups.pop(L))
        long.sort()
        heads, r1, r2, prods, levels, sent_of = [], [], [], [], [], []
        keys: list = [None]
        root_of = np.zeros(len(toks), dtype=np.int64)
        n_nodes = 1
        for L, idx in sorted(groups.items()):  # many short sentences: one batched chart each
            chunk = max(1, _cky.MAX_CELLS // ((L + 1) ** 2 * bz.S))
            for a in range(0, len(idx), chunk):
                sub = np.asarray(idx[a:a + chunk], dtype=np.int64)
                out = batch_forests(bz, cg.start, [toks[i] for i in sub.tolist()], L)
                off = n_nodes - 1
                heads.append(out["head"] + off)
                r1.append(np.where(out["c1"] > 0, out["c1"] + off, out["c1"]))
                r2.append(np.where(out["c2"] > 0, out["c2"] + off, out["c2"]))
                prods.append(out["prod"])
                levels.append(out["level"])
                sent_of.append(sub[out["sentence"]])
                keys.extend(out["keys"])
                root_of[sub] = np.where(out["root"] > 0, out["root"] + off, 0)
                n_nodes += len(out["keys"])
        e_head, e_r1, e_r2, e_prod, e_keys, e_sent = [], [], [], [], [], []
        for si in long:  # long (or unusual) sentences: one Earley chart each
            s = self.sentences[si]
            chart = _Chart(cg, toks[si])
            if not (len(s) > 0 and (cg.start, 0) in chart.done[len(s)]):
                continue
            b = _Builder(chart)
            b.node(("N", cg.start, 0, len(s)))
            b.run()
            off = n_nodes - 1
            e_head.extend(h + off for h in b.head)
            e_r1.extend(x + off if x > 0 else x for x in b.c1)
            e_r2.extend(x + off if x > 0 else x for x in b.c2)
            e_prod.extend(b.prod)
            k = b.keys[1:]
            e_keys.extend(k)
            e_sent.extend([si] * len(k))
            root_of[si] = 1 + off
            n_nodes += len(k)
        if e_head:
            heads.append(np.asarray(e_head, dtype=np.int64))
            r1.append(np.asarray(e_r1, dtype=np.int64))
            r2.append(np.asarray(e_r2, dtype=np.int64))
            prods.append(np.asarray(e_prod, dtype=np.int64))
            depth, stride = bz.depth, bz.stride
            levels.append(np.array([1 + (x[-1] - x[-2] - 1) * stride + (int(depth[x[1]]) if x[0] == "N" else 0)
                                    for x in e_keys], dtype=np.int64))
            sent_of.append(np.asarray(e_sent, dtype=np.int64))
            keys.extend(e_keys)

        def cat(xs):
            return np.concatenate(xs) if xs else np.zeros(0, dtype=np.int64)

        raw1, raw2 = cat(r1), cat(r2)
        self.parsable = root_of > 0
        self._rows = np.flatnonzero(self.parsable)
        roots = root_of[self.parsable]
        rank = np.cumsum(self.parsable) - 1
        owner = np.concatenate([[-1], rank[cat(sent_of)]]).astype(np.int64)
        self._raw1, self._raw2, self._keys, self._log_probs = raw1.tolist(), raw2.tolist(), keys, cg.log_probs
        extra = {}
        if bz.acyclic:
            level = np.concatenate([[0], cat(levels)]).astype(np.int64)
            extra = {"level": level, "components": ((np.argsort(level[1:], kind="stable") + 1).tolist(), None)}
        self.hypergraph = Hypergraph(n_nodes, cat(heads), np.maximum(raw1, 0), np.maximum(raw2, 0), cat(prods),
                                     roots, owner, acyclic=bz.acyclic, **extra)

    def log_likelihoods(self, log_probs):
        """(S,) log P(s) of each distinct sentence (``-inf`` where unparsable).

        ``log_probs``: (P,) production log-probabilities in ``grammar.productions`` order.  A
        NumPy array gives a NumPy array (the no-grad fast path); a torch tensor gives a float64
        tensor, differentiable when ``log_probs`` requires grad (the gradient of
        ``Σ_s c_s log P(s)`` is the expected production counts)."""
        hg = self.hypergraph
        w = _edge_weights(hg, log_probs, self.n_prods)
        if isinstance(log_probs, torch.Tensor):
            out = torch.full((len(self.sentences),), NEG_INF, dtype=torch.float64)
            if self._rows.shape[0]:
                out = out.index_put((torch.from_numpy(self._rows),), hg.log_z(w))
            return out
        out = np.full(len(self.sentences), NEG_INF)
        out[self._rows] = hg.inside(w)[hg.roots]
        return out

    def viterbi(self) -> list[tuple[Tree, float] | None]:
        """The most probable tree of each distinct sentence and its log-probability (``None``
        where there is none), under the grammar's own probabilities: one MAX pass over all the
        corpus' forests at once (vectorised), then the trees from its back-pointers."""
        hg = self.hypergraph
        scalar = hg.scalar
        hg.scalar = len(self._raw1) <= Forest.VECTORISE_ABOVE  # small corpora: the scalar pass
        try:
            best, arg = hg.viterbi(hg.edge_weights(self._log_probs))
        finally:
            hg.scalar = scalar
        arg = arg if isinstance(arg, list) else arg.tolist()
        nts = self.grammar.nonterminals
        out: list = [None] * len(self.sentences)
        for s, root in zip(self._rows.tolist(), hg.roots.tolist() if hasattr(hg.roots, "tolist") else hg.roots):
            if math.isfinite(best[root]):
                tree = _build_tree(nts, self.sentences[s], self._keys, self._raw1, self._raw2, root,
                                   arg.__getitem__)
                out[s] = (tree, float(best[root]))
        return out

    def e_step(self, log_probs: np.ndarray) -> tuple[float, np.ndarray]:
        """(corpus log-likelihood Σ_s count_s log P(s), (P,) expected production counts)."""
        hg = self.hypergraph
        w = hg.edge_weights(log_probs)
        ins = hg.inside(w)
        if not self.parsable.all():
            return NEG_INF, np.zeros(self.n_prods)
        ll_s = ins[hg.roots]
        if not np.all(np.isfinite(ll_s)):
            return NEG_INF, np.zeros(self.n_prods)
        ll = float(np.dot(self.counts, ll_s))
        out = hg.outside(w, ins)
        return ll, hg.expected_counts(w, ins, out, self.n_prods, self.counts)


def compile_forests(grammar: Grammar, sentences: Iterable[Sequence[str]], *, keep_zero: bool = False,
                    batch_min: float | None = None) -> CompiledCorpus:
    """Parse every distinct sentence once and compile the forests together (see
    :class:`CompiledCorpus`).  ``keep_zero`` keeps zero-probability productions in the forests
    (needed when their probabilities may later become positive, e.g. with a pseudocount).
    ``batch_min``: sentences per word a length bucket needs to be charted in one batch
    (default :data:`pgm.cky.MIN_BATCH_PER_WORD`; ``0`` batches all short sentences,
    ``math.inf`` none)."""
    return CompiledCorpus(grammar, sentences, keep_zero=keep_zero, batch_min=batch_min)


def log_probability(grammar: Grammar, sentences: Iterable[Sequence[str]]) -> torch.Tensor:
    """(N,) float64 log P(sentence | grammar) of each sentence (``-inf`` if it has no tree).

    Each distinct sentence is parsed once; all forests are scored in one vectorised pass.
    Raises :class:`~pgm.errors.UnknownTerminalError` for a symbol that is not a terminal.
    """
    sentences = [tuple(s) for s in sentences]
    if not sentences:
        return torch.zeros(0, dtype=torch.float64)
    corpus = CompiledCorpus(grammar, sentences)
    ll = corpus.log_likelihoods(_compiled(grammar).log_probs)
    return torch.as_tensor(ll[np.asarray(corpus.inverse)], dtype=torch.float64)


# ----------------------------------------------------------------------------------------------
# Prefix probabilities
# ----------------------------------------------------------------------------------------------
def prefix_log_probability(grammar: Grammar, prefix: Sequence[str]) -> float:
    """log Σ_{w : prefix ⊑ w} P(w): the probability that a sentence starts with ``prefix``.

    ``-inf`` means the sequence cannot be completed to a sentence of the grammar.  Exact: over
    the Earley chart of the prefix, with ``pre(A, i)`` the probability that ``A`` derives
    ``prefix[i:]`` followed by anything,

        pre(A, i) = Σ_{A → X_1..X_m} P · Σ_k inside(X_1..X_{k-1} over [i, j)) · pre(X_k, j) · Π_{l>k} Z(X_l),

    where ``k`` is the child holding the prefix's last symbol and ``Z(X)`` is the probability
    that ``X`` derives a finite string (1 for tight grammars).  The ``k = 1`` terms couple the
    nonterminals predicted at the same position (left recursion); they are solved exactly as a
    linear system with the left-corner matrix, as in Stolcke (1995).  The empty prefix has
    probability Z(start) (1 for tight grammars).
    """
    cg = _compiled(grammar)
    tokens = cg.codes(prefix)
    log_z = cg.log_partition()
    n = len(tokens)
    if n == 0:
        return float(log_z[cg.start])
    V = cg.V
    chart = _Chart(cg, tokens)
    # Inside values of the left parts of the incomplete items (p, d >= 1, i) in sets j < n (the
    # only inside values the recursion below reads), and of what they are built from.  Complete
    # items are not enumerated: a right-recursive grammar has O(n^2) of them, but only those
    # below an incomplete item's left part matter.
    b = _Builder(chart)
    by_origin: list[list[tuple[int, int, int]]] = [[] for _ in range(n)]
    for j in range(1, n):
        for (p, d, i) in chart.items[j]:
            r = cg.rhs[p]
            if 1 <= d < len(r):
                by_origin[i].append((p, d, j))
                if d >= 2:
                    b.node(("I", p, d, i, j))
                elif r[0] < V:
                    b.node(("N", r[0], i, j))
    b.run()
    hg = Hypergraph(len(b.keys), b.head, np.maximum(b.c1, 0), np.maximum(b.c2, 0), b.prod, [],
                    np.zeros(len(b.keys), dtype=np.int64), acyclic=not cg.unit_cycles)
    ins = hg.inside(hg.edge_weights(cg.log_probs))
    lp = cg.log_probs

    # log Π_{l > k} Z(X_l) for each production and position k (0-based: symbols after index k).
    def tail(p, k):
        return sum(float(log_z[s]) for s in cg.rhs[p][k + 1:] if s < V)

    last = tokens[-1]
    pre = [dict() for _ in range(n + 1)]  # pre[i][A] = log value
    for i in range(n - 1, -1, -1):
        nts = sorted(chart.predicted[i])
        loc = {a: k for k, a in enumerate(nts)}
        bvec = np.full(len(nts), NEG_INF)
        rows, cols, vals = [], [], []
        for a in nts:
            for p in cg.by_lhs[a]:
                x = cg.rhs[p][0]
                if x < V:
                    if x in loc:  # a left corner that cannot begin with word i adds nothing
                        rows.append(loc[a])
                        cols.append(loc[x])
                        vals.append(math.exp(lp[p] + tail(p, 0)))
                elif i == n - 1 and x == last:
                    bvec[loc[a]] = np.logaddexp(bvec[loc[a]], lp[p] + tail(p, 0))
        for (p, d, j) in by_origin[i]:
            a = cg.lhs[p]
            if a not in loc:
                continue
            ref = b.ids.get(("I", p, d, i, j)) if d >= 2 else (
                b.ids.get(("N", cg.rhs[p][0], i, j)) if cg.rhs[p][0] < V else 0)
            if ref is None:
                continue
            x = cg.rhs[p][d]
            if x < V:
                tail_pre = pre[j].get(x, NEG_INF)
            else:
                tail_pre = 0.0 if (j == n - 1 and x == last) else NEG_INF
            val = lp[p] + ins[ref] + tail_pre + tail(p, d)
            if math.isfinite(val):
                bvec[loc[a]] = np.logaddexp(bvec[loc[a]], val)
        top = np.max(bvec) if len(nts) else NEG_INF
        if not math.isfinite(top):
            pre[i] = {a: NEG_INF for a in nts}
            continue
        x = _solve_left_corner(len(nts), rows, cols, vals, np.exp(bvec - top))
        with np.errstate(divide="ignore"):
            vals = np.log(np.maximum(x, 0.0)) + top
        pre[i] = {a: float(vals[loc[a]]) for a in nts}
    return pre[0].get(cg.start, NEG_INF)
