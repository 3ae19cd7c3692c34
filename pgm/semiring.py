"""Semiring passes over packed parse forests, compiled to flat arrays.

A packed forest is a hypergraph: *nodes* (a nonterminal over a span, or a partly matched
production) and *edges* ``head <- (c1, c2)`` with at most two child nodes and an optional
production whose log-probability weights the edge.  Node ``0`` is the unit node ``ONE`` (inside
value log 1); a missing child or a terminal child points at it.

:class:`Hypergraph` sorts the edges once into *levels* (a node's level is one more than the
largest level of its children), so that every pass is a short loop over levels of vectorised
numpy work — gather, add, segment-logsumexp — instead of Python recursion over nodes.  Several
forests can be compiled into one hypergraph (one pass then scores a whole corpus).

Unit-production cycles (``A -> B``, ``B -> A``) make the forest cyclic.  They are handled
exactly: each strongly connected component is solved as a small linear system in probability
space (scaled by its largest entry), ``x = b + M x``, i.e. ``x = (I - M)^{-1} b`` for inside and
``y = (I - M^T)^{-1} e`` for outside.  A cycle of probability one has no finite solution and is
reported as a :class:`~pgm.errors.GrammarError`.

All values are float64 natural logarithms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import GrammarError

NEG_INF = -math.inf


@dataclass(frozen=True)
class _Level:
    edges: slice          # external edges whose head is on this level (sorted by head)
    heads: np.ndarray     # unique heads of those edges
    starts: np.ndarray    # start offsets of each head's run inside the slice
    single: bool          # every head has exactly one edge
    slots: slice          # outside slots whose child is on this level (sorted by child)
    slot_nodes: np.ndarray
    slot_starts: np.ndarray
    slot_single: bool
    sccs: tuple           # cyclic components on this level: (members, heads_local, child_local, edges)
    index: int            # position in Hypergraph.levels


def _segment_logsumexp(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    m = np.maximum.reduceat(values, starts)
    safe = np.where(np.isfinite(m), m, 0.0)
    counts = np.diff(np.append(starts, values.shape[0]))
    with np.errstate(divide="ignore"):
        return np.log(np.add.reduceat(np.exp(values - np.repeat(safe, counts)), starts)) + safe


def _tarjan(n_nodes: int, children: list[list[int]]) -> list[list[int]]:
    """Strongly connected components, children before parents (iterative Tarjan)."""
    index = [-1] * n_nodes
    low = [0] * n_nodes
    on_stack = [False] * n_nodes
    stack: list[int] = []
    out: list[list[int]] = []
    counter = 0
    for root in range(n_nodes):
        if index[root] >= 0:
            continue
        work = [(root, 0)]
        while work:
            v, pos = work.pop()
            if pos == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on_stack[v] = True
            kids = children[v]
            recursed = False
            while pos < len(kids):
                w = kids[pos]
                pos += 1
                if index[w] < 0:
                    work.append((v, pos))
                    work.append((w, 0))
                    recursed = True
                    break
                if on_stack[w]:
                    low[v] = min(low[v], index[w])
            if recursed:
                continue
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack[w] = False
                    comp.append(w)
                    if w == v:
                        break
                out.append(comp)
            if work:
                u = work[-1][0]
                low[u] = min(low[u], low[v])
    return out


class Hypergraph:
    """A compiled packed forest (or several): flat edge arrays grouped by level.

    Parameters
    ----------
    n_nodes:
        Number of nodes including the unit node 0.
    head, c1, c2:
        (E,) int arrays; children ``0`` mean "none" (or a terminal).
    prod:
        (E,) int array, the production index weighting each edge, ``-1`` for none.
    roots:
        (R,) node ids, one per compiled forest.
    forest_of_node:
        (n_nodes,) which forest each node belongs to (``-1`` for node 0).
    acyclic:
        The caller guarantees there is no cycle (no unit-production cycle in the grammar):
        levels then come from a vectorised longest-path relaxation instead of Tarjan's
        strongly connected components.
    """

    def __init__(self, n_nodes, head, c1, c2, prod, roots, forest_of_node, *, acyclic: bool = False):
        head = np.asarray(head, dtype=np.int64)
        c1 = np.asarray(c1, dtype=np.int64)
        c2 = np.asarray(c2, dtype=np.int64)
        prod = np.asarray(prod, dtype=np.int64)
        self.n_nodes = int(n_nodes)
        self.roots = np.asarray(roots, dtype=np.int64)
        self.forest_of_node = np.asarray(forest_of_node, dtype=np.int64)
        cyclic: list[list[int]] = []
        if acyclic:
            # Longest-path levels by relaxation: one vectorised sweep per level of depth.
            level = np.zeros(self.n_nodes, dtype=np.int64)
            if head.shape[0]:
                for _ in range(self.n_nodes + 1):
                    new = np.zeros(self.n_nodes, dtype=np.int64)
                    np.maximum.at(new, head, 1 + np.maximum(level[c1], level[c2]))
                    if np.array_equal(new, level):
                        break
                    level = new
                else:
                    raise GrammarError("internal error: the forest is cyclic")  # pragma: no cover
            comp_of = np.arange(self.n_nodes)
        else:
            children: list[list[int]] = [[] for _ in range(self.n_nodes)]
            for h, a, b in zip(head.tolist(), c1.tolist(), c2.tolist()):
                if a:
                    children[h].append(a)
                if b:
                    children[h].append(b)
            comps = _tarjan(self.n_nodes, children)
            comp_of = np.empty(self.n_nodes, dtype=np.int64)
            level = np.zeros(self.n_nodes, dtype=np.int64)
            for ci, comp in enumerate(comps):
                members = set(comp)
                for v in comp:
                    comp_of[v] = ci
                lv = 0
                for v in comp:
                    for w in children[v]:
                        if w not in members:
                            lv = max(lv, int(level[w]))
                lv = 0 if comp == [0] else lv + 1
                for v in comp:
                    level[v] = lv
                if len(comp) > 1 or comp[0] in children[comp[0]]:
                    cyclic.append(comp)
        self.level = level
        self.has_cycles = bool(cyclic)
        internal = np.zeros(head.shape[0], dtype=bool)
        if cyclic:
            same = (comp_of[head] == comp_of[c1]) & (c1 > 0) | (comp_of[head] == comp_of[c2]) & (c2 > 0)
            internal = same
        ext = np.flatnonzero(~internal)
        order = ext[np.lexsort((head[ext], level[head[ext]]))]
        int_edges = np.flatnonzero(internal)
        # Re-index: external edges first (sorted), then internal ones.
        perm = np.concatenate([order, int_edges])
        self.permutation = perm  # hypergraph edge e is input edge permutation[e]
        self.head, self.c1, self.c2, self.prod = head[perm], c1[perm], c2[perm], prod[perm]
        self.n_edges = int(perm.shape[0])
        n_ext = order.shape[0]
        ext_levels = level[self.head[:n_ext]]
        # Outside slots: (child, edge, other child) for external edges.
        e_idx = np.arange(n_ext)
        sl_child = np.concatenate([self.c1[:n_ext], self.c2[:n_ext]])
        sl_edge = np.concatenate([e_idx, e_idx])
        sl_other = np.concatenate([self.c2[:n_ext], self.c1[:n_ext]])
        keep = sl_child > 0
        sl_child, sl_edge, sl_other = sl_child[keep], sl_edge[keep], sl_other[keep]
        so = np.lexsort((sl_child, level[sl_child]))
        self.slot_child, self.slot_edge, self.slot_other = sl_child[so], sl_edge[so], sl_other[so]
        slot_levels = level[self.slot_child]
        max_level = int(level.max()) if self.n_nodes else 0
        # Cyclic components grouped by level.
        scc_by_level: dict[int, list] = {}
        if cyclic:
            int_range = np.arange(n_ext, self.n_edges)
            for comp in cyclic:
                members = np.array(sorted(comp), dtype=np.int64)
                local = {v: k for k, v in enumerate(members.tolist())}
                mask = np.isin(self.head[int_range], members)
                es = int_range[mask]
                hl = np.array([local[v] for v in self.head[es].tolist()], dtype=np.int64)
                kid = np.where(self.c1[es] > 0, self.c1[es], self.c2[es])
                cl = np.array([local[v] for v in kid.tolist()], dtype=np.int64)
                scc_by_level.setdefault(int(level[members[0]]), []).append((members, hl, cl, es))
        levels = []
        e_bounds = np.searchsorted(ext_levels, np.arange(max_level + 2))
        s_bounds = np.searchsorted(slot_levels, np.arange(max_level + 2))
        for lv in range(1, max_level + 1):
            a, b = int(e_bounds[lv]), int(e_bounds[lv + 1])
            hs = self.head[a:b]
            starts = _run_starts(hs)
            sa, sb = int(s_bounds[lv]), int(s_bounds[lv + 1])
            cs = self.slot_child[sa:sb]
            sstarts = _run_starts(cs)
            levels.append(_Level(slice(a, b), hs[starts] if b > a else hs, starts, starts.shape[0] == b - a,
                                 slice(sa, sb), cs[sstarts] if sb > sa else cs, sstarts,
                                 sstarts.shape[0] == sb - sa, tuple(scc_by_level.get(lv, ())), lv - 1))
        self.levels = tuple(levels)
        by_level: dict[int, set] = {}
        for r, lv in zip(self.roots.tolist(), level[self.roots].tolist()):
            by_level.setdefault(lv, set()).add(r)
        empty = np.zeros(0, dtype=np.int64)
        self._roots_by_level = [np.array(sorted(by_level[lv]), dtype=np.int64) if lv in by_level else empty
                                for lv in range(1, max_level + 1)]

    # -- weights -------------------------------------------------------------------------------
    def edge_weights(self, log_probs: np.ndarray) -> np.ndarray:
        """(E,) log weight of every edge from (P,) log production probabilities."""
        lp = np.append(np.asarray(log_probs, dtype=np.float64), 0.0)
        return lp[self.prod]  # prod == -1 picks the appended 0.0

    # -- passes --------------------------------------------------------------------------------
    def inside(self, w: np.ndarray) -> np.ndarray:
        """(n_nodes,) log inside values (sum over all sub-derivations of each node)."""
        ins = np.full(self.n_nodes, NEG_INF)
        ins[0] = 0.0
        for L in self.levels:
            if L.heads.shape[0]:
                e = L.edges
                sc = w[e] + ins[self.c1[e]] + ins[self.c2[e]]
                ins[L.heads] = sc if L.single else _segment_logsumexp(sc, L.starts)
            for members, hl, cl, es in L.sccs:
                ins[members] = _solve_log(ins[members], hl, cl, w[es], transpose=False)
        return ins

    def outside(self, w: np.ndarray, ins: np.ndarray) -> np.ndarray:
        """(n_nodes,) log outside values; each root's outside is log 1."""
        out = np.full(self.n_nodes, NEG_INF)
        for L in reversed(self.levels):
            if L.slot_nodes.shape[0]:
                s = L.slots
                ed = self.slot_edge[s]
                sc = out[self.head[ed]] + w[ed] + ins[self.slot_other[s]]
                out[L.slot_nodes] = sc if L.slot_single else _segment_logsumexp(sc, L.slot_starts)
            r = self._roots_by_level[L.index]
            if r.shape[0]:
                out[r] = np.logaddexp(out[r], 0.0)
            for members, hl, cl, es in L.sccs:
                out[members] = _solve_log(out[members], hl, cl, w[es], transpose=True)
        return out

    def edge_log_marginals(self, w: np.ndarray, ins: np.ndarray, out: np.ndarray) -> np.ndarray:
        """(E,) log of outside(head) · weight · inside(children), un-normalised."""
        with np.errstate(invalid="ignore"):
            m = out[self.head] + w + ins[self.c1] + ins[self.c2]
        return np.where(np.isnan(m), NEG_INF, m)

    def expected_counts(self, w, ins, out, n_prods: int, forest_weights=None) -> np.ndarray:
        """(P,) expected production counts, summed over forests weighted by ``forest_weights``."""
        log_z = ins[self.roots]
        m = self.edge_log_marginals(w, ins, out)
        fz = log_z[self.forest_of_node[self.head]]
        with np.errstate(invalid="ignore"):
            post = np.exp(m - fz)
        post = np.where(np.isfinite(fz), post, 0.0)
        if forest_weights is not None:
            post = post * np.asarray(forest_weights, dtype=np.float64)[self.forest_of_node[self.head]]
        sel = self.prod >= 0
        return np.bincount(self.prod[sel], weights=post[sel], minlength=n_prods)

    def viterbi(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Max-product pass: ((n_nodes,) best log score, (n_nodes,) best edge index, -1 for none)."""
        best = np.full(self.n_nodes, NEG_INF)
        best[0] = 0.0
        arg = np.full(self.n_nodes, -1, dtype=np.int64)
        for L in self.levels:
            if L.heads.shape[0]:
                e = L.edges
                sc = w[e] + best[self.c1[e]] + best[self.c2[e]]
                idx = np.arange(e.start, e.stop)
                if L.single:
                    best[L.heads] = sc
                    arg[L.heads] = idx
                else:
                    m = np.maximum.reduceat(sc, L.starts)
                    counts = np.diff(np.append(L.starts, sc.shape[0]))
                    hit = sc == np.repeat(m, counts)
                    first = np.minimum.reduceat(np.where(hit, idx, np.iinfo(np.int64).max), L.starts)
                    best[L.heads] = m
                    arg[L.heads] = np.where(np.isfinite(m), first, -1)
            for members, hl, cl, es in L.sccs:
                # Bellman-Ford in the max-plus semiring: a cycle never helps (its weight is < 0).
                x = best[members].copy()
                bp = arg[members].copy()
                we = w[es]
                for _ in range(len(members)):
                    changed = False
                    for h, c, wt, e in zip(hl.tolist(), cl.tolist(), we.tolist(), es.tolist()):
                        cand = wt + x[c]
                        if cand > x[h]:
                            x[h], bp[h], changed = cand, e, True
                    if not changed:
                        break
                best[members] = x
                arg[members] = bp
        return best, arg

    def incoming(self) -> list[list[int]]:
        """For each node, the indices of the edges whose head it is."""
        inc: list[list[int]] = [[] for _ in range(self.n_nodes)]
        for e, h in enumerate(self.head.tolist()):
            inc[h].append(e)
        return inc


def _solve_log(b_log: np.ndarray, hl, cl, w_log, *, transpose: bool) -> np.ndarray:
    """Solve ``x = b + M x`` (or with M transposed) in scaled probability space, returning log x."""
    k = b_log.shape[0]
    M = np.zeros((k, k))
    np.add.at(M, (hl, cl), np.exp(w_log))
    if transpose:
        M = M.T
    top = np.max(b_log)
    if not np.isfinite(top):
        return np.full(k, NEG_INF)
    b = np.exp(b_log - top)
    A = np.eye(k) - M
    try:
        x = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        raise GrammarError("a cycle of unit productions has probability one; "
                           "the grammar never finishes a derivation through it") from None
    if not np.all(np.isfinite(x)) or np.any(x < -1e-12 * np.max(np.abs(x))):
        raise GrammarError("a cycle of unit productions has probability one; "
                           "the grammar never finishes a derivation through it")
    with np.errstate(divide="ignore"):
        return np.log(np.maximum(x, 0.0)) + top


def _run_starts(keys: np.ndarray) -> np.ndarray:
    """Start offsets of the runs of equal values in a grouped (sorted) key array."""
    if keys.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1]).astype(np.int64)
