"""One dynamic-programming core: semirings and a pass over a hypergraph in topological order.

Both of pgm's exact-inference structures are hypergraphs:

* a packed parse forest (:mod:`pgm.parse`): a node is a nonterminal over a span or a partly
  matched production, an edge ``head <- (c1, c2)`` one way of building it, weighted by the
  log-probability of its production (if any);
* a segment graph (:class:`pgm.segments.SegmentGraph`): a node is a boundary, segment ``s_ij``
  a unary edge ``j <- i`` weighted by ``log f(s_ij)`` (see :meth:`Hypergraph.from_segment_graph`).

Node ``0`` is the unit node ``ONE`` (its value is the semiring's one); a missing child, a
terminal child and boundary 0 all point at it.  A *semiring* says how to combine values:
``times`` along an edge (the weight and the children's values), ``plus`` over a node's edges.

========================  =====================================  ===========================
semiring                  plus / times                           gives
========================  =====================================  ===========================
:data:`LOG`               logsumexp / +  (log space)             log Z, inside; the gradient
                                                                 of log Z is the marginals
:data:`MAX`               max / + , with argmax back-pointers    Viterbi score and derivation
:data:`COUNT`             + / ×                                  number of derivations
:class:`KBest`            top-k merge / +                        the k best derivations
:data:`SAMPLE`            log forward, then top-down draws       exact posterior samples
========================  =====================================  ===========================

:meth:`Hypergraph.forward` is the one pass: nodes are grouped into *levels* (a node's level is
one more than the largest level of its children) and each level is a few vectorised torch
operations (gather the children, ``times``, ``plus`` per head), so the pass is differentiable:
``torch.autograd.grad(log_z, w)`` gives each edge's posterior marginal and, summed per
production, the expected counts (the E-step of inside-outside is the gradient of log Z).
Without autograd the same interface runs a no-grad fast path (NumPy level passes, and a scalar
topological pass for forests small enough that per-call overhead dominates); the outside pass
(:meth:`Hypergraph.outside`) is the hand-written reverse of the LOG pass for that path.

Unit-production cycles (``A -> B``, ``B -> A``) make a forest cyclic.  They are handled
exactly: each strongly connected component is solved as a small linear system in probability
space (scaled by its largest entry), ``x = b + M x``, i.e. ``x = (I - M)^{-1} b`` for inside and
``y = (I - M^T)^{-1} e`` for outside (differentiable through ``torch.linalg.solve``); MAX runs
Bellman-Ford there (a cycle has weight < 0), COUNT gives infinity.  A cycle of probability one
has no finite solution and is reported as a :class:`~pgm.errors.GrammarError`.

All values are float64 natural logarithms (COUNT: counts).
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import numpy as np
import torch

from .errors import ConfigError, GrammarError, InfeasibleError

NEG_INF = -math.inf
DTYPE = torch.float64

__all__ = ["Semiring", "LogSemiring", "MaxSemiring", "CountingSemiring", "KBest", "Sampling",
           "LOG", "MAX", "COUNT", "SAMPLE", "Hypergraph", "NEG_INF"]


# ----------------------------------------------------------------------------------------------
# Semirings
# ----------------------------------------------------------------------------------------------
class Semiring:
    """A commutative semiring on torch tensors: ``zero``, ``one``, ``times``, ``plus`` per head.

    ``plus(values, group, n)`` reduces ``values`` into ``n`` slots by ``group`` (the edges of a
    level grouped by their head); ``cycle`` closes a strongly connected component of unit edges.
    """

    name = "semiring"
    zero = 0.0
    one = 1.0

    def times(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def plus(self, values: torch.Tensor, group: torch.Tensor, n: int) -> torch.Tensor:
        raise NotImplementedError

    def plus_all(self, values: torch.Tensor) -> torch.Tensor:
        """``plus`` over all of ``values`` (a level with one head)."""
        return self.plus(values, torch.zeros(values.shape[0], dtype=torch.long), 1)[0]

    def cycle(self, b: torch.Tensor, hl, cl, w: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{self.name} semiring>"


class LogSemiring(Semiring):
    """Sum-product in log space: ``plus = logsumexp``, ``times = +``, zero ``-inf``, one ``0``."""

    name = "log"
    zero = NEG_INF
    one = 0.0

    def times(self, a, b):
        return a + b

    def plus(self, values, group, n):
        m = torch.full((n,), NEG_INF, dtype=values.dtype).scatter_reduce(
            0, group, values.detach(), "amax", include_self=True)
        safe = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
        s = torch.zeros(n, dtype=values.dtype).index_add(0, group, torch.exp(values - safe[group]))
        pos = s > 0
        return torch.where(pos, torch.log(torch.where(pos, s, torch.ones_like(s))) + safe,
                           torch.full_like(s, NEG_INF))

    def plus_all(self, values):
        m = values.detach().max()
        if not m > NEG_INF:
            return m
        return torch.log(torch.exp(values - m).sum()) + m

    def cycle(self, b, hl, cl, w):
        k = b.shape[0]
        M = torch.zeros(k, k, dtype=w.dtype).index_put((hl, cl), torch.exp(w), accumulate=True)
        top = b.detach().max()
        if not math.isfinite(float(top)):
            return torch.full((k,), NEG_INF, dtype=w.dtype)
        try:
            x = torch.linalg.solve(torch.eye(k, dtype=w.dtype) - M, torch.exp(b - top))
        except RuntimeError:
            raise GrammarError(_CYCLE_ONE) from None
        xd = x.detach()
        if not bool(torch.isfinite(xd).all()) or bool((xd < -1e-12 * xd.abs().max()).any()):
            raise GrammarError(_CYCLE_ONE)
        pos = xd > 0
        return torch.where(pos, torch.log(torch.where(pos, x, torch.ones_like(x))) + top,
                           torch.full_like(x, NEG_INF))


class MaxSemiring(Semiring):
    """Max-plus (Viterbi): ``plus = max`` with argmax back-pointers, ``times = +``.

    :meth:`Hypergraph.forward` returns the best score of every node and the edge attaining it
    (the first one on ties; ``-1`` for none); the gradient of a best score is the indicator of
    the edges of the best derivation (it does not flow through unit cycles)."""

    name = "max"
    zero = NEG_INF
    one = 0.0

    def times(self, a, b):
        return a + b

    def plus(self, values, group, n):
        return torch.full((n,), NEG_INF, dtype=values.dtype).scatter_reduce(
            0, group, values, "amax", include_self=True)

    def plus_all(self, values):
        return values.max()


class CountingSemiring(Semiring):
    """The number of derivations: ``plus = +``, ``times = ×`` (float64 in the torch pass, exact
    Python integers in :meth:`Hypergraph.n_derivations`); a cycle gives infinity."""

    name = "counting"
    zero = 0.0
    one = 1.0

    def times(self, a, b):
        return a * b

    def plus(self, values, group, n):
        return torch.zeros(n, dtype=values.dtype).index_add(0, group, values)

    def plus_all(self, values):
        return values.sum()

    def cycle(self, b, hl, cl, w):
        return torch.where(b > 0, torch.full_like(b, math.inf), b)


class KBest(Semiring):
    """The ``k`` best derivations (max-plus over lists of the top-``k`` scores).

    :meth:`Hypergraph.kbest` enumerates them best-first: a search over partial derivations
    (expanding the leftmost open node) whose heuristic, the MAX value of the open nodes, is
    exact, so derivations come out in order of score (ties in an unspecified order); works with
    unit cycles too.  Each derivation is its edges in pre-order (first child first)."""

    name = "k-best"
    zero = NEG_INF
    one = 0.0

    def __init__(self, k: int):
        if int(k) < 0:
            raise ConfigError(f"k must be >= 0, got {k}")
        self.k = int(k)

    def __repr__(self) -> str:
        return f"<k-best semiring, k={self.k}>"


class Sampling(Semiring):
    """Exact posterior samples: the LOG forward pass, then top-down draws (each node picks an
    incoming edge with probability ``w_e · inside(children) / inside(node)``) from a
    ``torch.Generator`` (:meth:`Hypergraph.sample`, :meth:`Hypergraph.chooser`)."""

    name = "sampling"
    zero = NEG_INF
    one = 0.0


LOG = LogSemiring()
MAX = MaxSemiring()
COUNT = CountingSemiring()
SAMPLE = Sampling()

_CYCLE_ONE = ("a cycle of unit productions has probability one; "
              "the grammar never finishes a derivation through it")


# ----------------------------------------------------------------------------------------------
# The hypergraph
# ----------------------------------------------------------------------------------------------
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
    unary: bool           # no edge of the level has a second child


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
    """A hypergraph compiled for semiring passes (one forest, a corpus of forests, or a
    segment graph).

    Parameters
    ----------
    n_nodes:
        Number of nodes including the unit node 0.
    head, c1, c2:
        (E,) int arrays or lists; children ``<= 0`` mean "none" (or a terminal): the unit node.
    prod:
        (E,) int array, the parameter index weighting each edge (``-1`` for none); only
        :meth:`edge_weights` uses it.  ``None``: edge ``e`` has parameter ``e``.
    roots:
        (R,) node ids, one per compiled structure (their values are the log Z's).
    forest_of_node:
        (n_nodes,) which root each node belongs to (``-1`` for node 0).
    acyclic:
        The caller guarantees there is no cycle: levels then come from a vectorised
        longest-path relaxation (or from ``level``) instead of Tarjan's components.
    level:
        Optional (n_nodes,) node levels given by the caller (acyclic graphs only).
    components:
        Optional ``(comps, cyclic)`` topological order for the scalar pass (lists of nodes,
        children first, with a flag per component telling whether it is a cycle), or
        ``(order, None)`` for an acyclic graph: the nodes (without 0) children first.
    incoming:
        Optional list, for each node, of the edges whose head it is (for the scalar pass).
    pad:
        Optional bound on ``-min(child)`` (negative child references, e.g. terminal positions).
    scalar:
        Use the scalar topological pass (Python floats) for the no-grad LOG/MAX/COUNT passes:
        cheapest for small single forests, where the fixed cost of the vectorised passes
        dominates.

    Every method takes and returns edges in the input order.
    """

    # Lazily built state (class defaults, so that a tiny forest's constructor stays cheap).
    _compiled = False
    _last_w = None  # (weights, compiled-order weights) of the last conversion
    _owner = _prod_sel = None
    _torch_plan = None
    _scalar_plan = None

    def __init__(self, n_nodes, head, c1, c2, prod=None, roots=(), forest_of_node=None, *,
                 acyclic: bool = False, level=None, components=None, incoming=None, pad=None, scalar: bool = False):
        self.n_nodes = n_nodes
        self._head_in = head
        self._c1_in = c1
        self._c2_in = c2
        self._prod_in = prod
        self.n_edges = len(head)
        self._roots = roots
        self._forest_of_node = forest_of_node
        self.acyclic = acyclic
        self._level_in = level
        self._components = components
        self._incoming = incoming
        self._pad = pad
        self.scalar = scalar

    @property
    def roots(self) -> np.ndarray:
        """(R,) the root nodes, one per compiled structure."""
        r = self._roots
        if not isinstance(r, np.ndarray):
            r = self._roots = np.asarray(r, dtype=np.int64)
        return r

    @property
    def forest_of_node(self) -> np.ndarray:
        """(n_nodes,) the root each node belongs to."""
        f = self._forest_of_node
        if not isinstance(f, np.ndarray):
            f = self._forest_of_node = (np.zeros(self.n_nodes, dtype=np.int64) if f is None
                                        else np.asarray(f, dtype=np.int64))
        return f

    # -- constructors --------------------------------------------------------------------------
    @classmethod
    def from_segment_graph(cls, graph) -> "Hypergraph":
        """The hypergraph of a :class:`pgm.segments.SegmentGraph`: node ``j`` is boundary ``j``
        (boundary 0 is the unit node), segment ``s`` the unary edge ``end_boundary[s] <-
        start_boundary[s]`` with parameter ``s`` (weight ``log f(s)``); the root is the last
        boundary and the level of boundary ``j`` is ``j``.  Kept on the graph (immutable)."""
        hit = graph._cache.get("hypergraph")
        if hit is not None:
            return hit
        M = graph.n_boundaries - 1
        head = graph.end_boundary.numpy().astype(np.int64)
        c1 = graph.start_boundary.numpy().astype(np.int64)
        hg = cls(M + 1, head, c1, np.zeros_like(c1), None, [M], None, acyclic=True,
                 level=np.arange(M + 1, dtype=np.int64))
        graph._cache["hypergraph"] = hg
        return hg

    # -- compilation (lazy) --------------------------------------------------------------------
    def _compile(self) -> None:
        """Sort the edges into levels (the vectorised passes' plan); done once, on first use."""
        if self._compiled:
            return
        head = np.asarray(self._head_in, dtype=np.int64)
        c1 = np.maximum(np.asarray(self._c1_in, dtype=np.int64), 0)
        c2 = np.maximum(np.asarray(self._c2_in, dtype=np.int64), 0)
        prod = (np.arange(head.shape[0], dtype=np.int64) if self._prod_in is None
                else np.asarray(self._prod_in, dtype=np.int64))
        cyclic: list[list[int]] = []
        if self._level_in is not None:
            level = np.asarray(self._level_in, dtype=np.int64)
            comp_of = np.arange(self.n_nodes)
        elif self.acyclic:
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
            internal = (comp_of[head] == comp_of[c1]) & (c1 > 0) | (comp_of[head] == comp_of[c2]) & (c2 > 0)
        ext = np.flatnonzero(~internal)
        order = ext[np.lexsort((head[ext], level[head[ext]]))]
        int_edges = np.flatnonzero(internal)
        # Re-index: external edges first (sorted), then internal ones.
        perm = np.concatenate([order, int_edges])
        self.permutation = perm  # compiled edge e is input edge permutation[e]
        self._identity = bool(np.array_equal(perm, np.arange(perm.shape[0])))
        self.head, self.c1, self.c2, self.prod = head[perm], c1[perm], c2[perm], prod[perm]
        self._prod_input = prod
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
                                 sstarts.shape[0] == sb - sa, tuple(scc_by_level.get(lv, ())), lv - 1,
                                 not bool(self.c2[a:b].any())))
        self.levels = tuple(levels)
        by_level: dict[int, set] = {}
        for r, lv in zip(self.roots.tolist(), level[self.roots].tolist()):
            by_level.setdefault(lv, set()).add(r)
        empty = np.zeros(0, dtype=np.int64)
        self._roots_by_level = [np.array(sorted(by_level[lv]), dtype=np.int64) if lv in by_level else empty
                                for lv in range(1, max_level + 1)]
        self._compiled = True

    def _to_compiled(self, w):
        """Input-order edge weights -> compiled order (the last conversion is remembered: the
        passes of one E-step share their weights)."""
        if self._identity:
            return w
        last = self._last_w
        if last is None or last[0] is not w:  # one tuple: threads sharing the forest never mix pairs
            last = self._last_w = (w, w[self.permutation])
        return last[1]

    def _to_input(self, v, fill):
        """Compiled-order per-edge values -> input order."""
        if self._identity:
            return v
        out = np.empty_like(v) if isinstance(v, np.ndarray) else torch.empty_like(v)
        out[self.permutation] = v
        return out

    # -- weights -------------------------------------------------------------------------------
    def edge_weights(self, log_probs):
        """(E,) log weight of every edge (input order) from (P,) log parameters: a NumPy array
        gives a NumPy array, a torch tensor a torch tensor (differentiable)."""
        prod = self._prod_input_array()
        if isinstance(log_probs, torch.Tensor):
            lp = torch.cat([log_probs.to(DTYPE).reshape(-1), torch.zeros(1, dtype=DTYPE)])
            return lp[torch.from_numpy(prod)]
        lp = np.append(np.asarray(log_probs, dtype=np.float64), 0.0)
        return lp[prod]  # prod == -1 picks the appended 0.0

    def _prod_input_array(self) -> np.ndarray:
        p = getattr(self, "_prod_cache", None)
        if p is None:
            p = (np.arange(self.n_edges, dtype=np.int64) if self._prod_in is None
                 else np.asarray(self._prod_in, dtype=np.int64))
            self._prod_cache = p
        return p

    # -- the pass ------------------------------------------------------------------------------
    def forward(self, semiring: Semiring, w):
        """One pass in topological order: the value of every node under ``semiring``.

        ``w`` is the (E,) edge weights (input order).  A torch tensor that requires grad runs
        the differentiable torch pass; otherwise the no-grad fast path runs (same values).
        Returns a (n_nodes,) float64 tensor; for :data:`MAX` a pair ``(best, arg)`` with the
        best edge of each node (input order, ``-1`` for none).  The node values of
        :data:`SAMPLE` are those of :data:`LOG`."""
        if isinstance(semiring, Sampling):
            semiring = LOG
        if isinstance(semiring, KBest):
            semiring = MAX
        grad = isinstance(w, torch.Tensor) and w.requires_grad and torch.is_grad_enabled()
        if semiring is COUNT or isinstance(semiring, CountingSemiring):
            # one per edge of positive weight (derivations of probability zero do not count)
            w = torch.as_tensor(w, dtype=DTYPE).detach()
            return self._torch_pass(semiring, (w > NEG_INF).to(DTYPE))
        if grad or not isinstance(semiring, (LogSemiring, MaxSemiring)):
            return self._torch_pass(semiring, torch.as_tensor(w, dtype=DTYPE))
        wn = w.detach().numpy() if isinstance(w, torch.Tensor) else np.asarray(w, dtype=np.float64)
        if isinstance(semiring, MaxSemiring):
            best, arg = self.viterbi(wn)
            return torch.as_tensor(np.asarray(best)), torch.as_tensor(np.asarray(arg, dtype=np.int64))
        return torch.as_tensor(np.asarray(self.inside(wn)))

    def log_z(self, w):
        """(R,) log Z of every root (LOG semiring), differentiable in ``w``."""
        return self.forward(LOG, w)[torch.from_numpy(self.roots)]

    def _plan_torch(self):
        """Per level: the edge slice, the children (a slice when contiguous, else an index; None
        for an absent second child), the heads (an int for a level with one head), the edges'
        head group, and the cyclic components."""
        if self._torch_plan is None:
            self._compile()
            plan = []
            for L in self.levels:
                a, b = L.edges.start, L.edges.stop
                nh = int(L.heads.shape[0])
                grp = (torch.from_numpy(np.repeat(np.arange(nh), np.diff(np.append(L.starts, b - a))))
                       if b > a and nh > 1 and not L.single else None)
                sccs = tuple((torch.from_numpy(m), torch.from_numpy(hl), torch.from_numpy(cl), torch.from_numpy(es))
                             for m, hl, cl, es in L.sccs)
                c1 = _slice_or_index(self.c1[a:b])
                c2 = None if L.unary else _slice_or_index(self.c2[a:b])
                heads = int(L.heads[0]) if nh == 1 else _slice_or_index(L.heads)
                plan.append((L.edges, c1, c2, heads, grp, nh, L.single, sccs))
            self._torch_plan = plan
        return self._torch_plan

    def _torch_pass(self, sem: Semiring, w: torch.Tensor):
        plan = self._plan_torch()
        wc = w if self._identity else w[torch.from_numpy(self.permutation)]
        x = torch.full((self.n_nodes,), sem.zero, dtype=DTYPE)
        x[0] = sem.one
        is_max = isinstance(sem, MaxSemiring)
        if is_max:
            arg = torch.full((self.n_nodes,), -1, dtype=torch.long)
        for edges, c1, c2, heads, grp, nh, single, sccs in plan:
            if nh:
                vals = x[c1] if c2 is None else sem.times(x[c1], x[c2])
                vals = sem.times(wc[edges], vals)
                if single:
                    new = vals
                elif nh == 1:
                    new = sem.plus_all(vals)
                else:
                    new = sem.plus(vals, grp, nh)
                x[heads] = new  # in place: autograd records it (the reads above saved nothing of x)
                if is_max:
                    _record_argmax(arg, vals.detach(), new.detach(), edges, heads, grp, nh, single)
            for members, hl, cl, es in sccs:
                if is_max:  # Bellman-Ford on detached values (no gradient through cycles)
                    xs, bp = _bellman_ford(x.detach().numpy()[members.numpy()], arg.numpy()[members.numpy()],
                                           hl.numpy(), cl.numpy(), wc.detach().numpy()[es.numpy()], es.numpy())
                    x[members] = torch.from_numpy(xs)
                    arg[members] = torch.from_numpy(bp)
                else:
                    x[members] = sem.cycle(x[members], hl, cl, wc[es])
        if is_max:
            if not self._identity:
                perm = torch.from_numpy(self.permutation)
                arg = torch.where(arg >= 0, perm[arg.clamp(min=0)], arg)
            return x, arg
        return x

    # -- no-grad fast path: NumPy level passes -----------------------------------------------
    def inside(self, w: np.ndarray) -> np.ndarray:
        """(n_nodes,) log inside values, no-grad fast path (NumPy in, NumPy out — a list from
        the scalar pass; ``w`` in input order).  Same values as ``forward(LOG, w)``."""
        if self.scalar:  # a list
            return self.scalar_pass(LOG, w if isinstance(w, list) else np.asarray(w).tolist())[0]
        self._compile()
        w = self._to_compiled(np.asarray(w, dtype=np.float64))
        ins = np.full(self.n_nodes, NEG_INF)
        ins[0] = 0.0
        c1, c2 = self.c1, self.c2
        for L in self.levels:
            nh = L.heads.shape[0]
            if nh:
                e = L.edges
                sc = w[e] + ins[c1[e]] if L.unary else w[e] + ins[c1[e]] + ins[c2[e]]
                if L.single:
                    ins[L.heads] = sc
                elif nh == 1:  # one head (a segment graph's boundary): a plain logsumexp
                    m = sc.max()
                    ins[L.heads] = m + math.log(np.exp(sc - m).sum()) if m > NEG_INF else NEG_INF
                else:
                    ins[L.heads] = _segment_logsumexp(sc, L.starts)
            for members, hl, cl, es in L.sccs:
                ins[members] = _solve_log(ins[members], hl, cl, w[es], transpose=False)
        return ins

    def outside(self, w: np.ndarray, ins: np.ndarray) -> np.ndarray:
        """(n_nodes,) log outside values (each root's outside is log 1): the reverse of the LOG
        pass, for the no-grad path (with autograd, the gradient of log Z gives the same)."""
        self._compile()
        w = self._to_compiled(np.asarray(w, dtype=np.float64))
        out = np.full(self.n_nodes, NEG_INF)
        for L in reversed(self.levels):
            ns = L.slot_nodes.shape[0]
            if ns:
                s = L.slots
                ed = self.slot_edge[s]
                sc = out[self.head[ed]] + w[ed] + ins[self.slot_other[s]]
                if L.slot_single:
                    out[L.slot_nodes] = sc
                elif ns == 1:
                    m = sc.max()
                    out[L.slot_nodes] = m + math.log(np.exp(sc - m).sum()) if m > NEG_INF else NEG_INF
                else:
                    out[L.slot_nodes] = _segment_logsumexp(sc, L.slot_starts)
            r = self._roots_by_level[L.index]
            if r.shape[0]:
                out[r] = np.logaddexp(out[r], 0.0)
            for members, hl, cl, es in L.sccs:
                out[members] = _solve_log(out[members], hl, cl, w[es], transpose=True)
        return out

    def edge_log_marginals(self, w: np.ndarray, ins: np.ndarray, out: np.ndarray) -> np.ndarray:
        """(E,) log of outside(head) · weight · inside(children), un-normalised (input order)."""
        return self._to_input(self._edge_log_marginals(w, ins, out), NEG_INF)

    def _edge_log_marginals(self, w, ins, out) -> np.ndarray:
        """:meth:`edge_log_marginals` in compiled edge order."""
        self._compile()
        wc = self._to_compiled(np.asarray(w, dtype=np.float64))
        with np.errstate(invalid="ignore"):
            m = out[self.head] + wc + ins[self.c1] + ins[self.c2]
        return np.where(np.isnan(m), NEG_INF, m)

    def marginals(self, w, *, return_log_z: bool = False):
        """(E,) posterior probability of every edge (input order) given its root: the gradient
        of ``Σ_r log Z_r`` with respect to ``w`` (autograd when ``w`` requires grad — the result
        is then differentiable too —, else the outside pass).  Zero for edges of roots with
        ``log Z = -inf``.  ``return_log_z``: also return the (R,) log Z of the roots."""
        if isinstance(w, torch.Tensor) and w.requires_grad and torch.is_grad_enabled():
            lz = self.log_z(w)
            finite = torch.where(torch.isfinite(lz), lz, torch.zeros_like(lz))
            (g,) = torch.autograd.grad(finite.sum(), w, create_graph=True)
            return (g, lz) if return_log_z else g
        wn = w.detach().numpy() if isinstance(w, torch.Tensor) else np.asarray(w, dtype=np.float64)
        ins = self._inside_vec(wn)
        out = self.outside(wn, ins)
        g = torch.as_tensor(self._to_input(self._posterior(wn, ins, out), 0.0))
        return (g, torch.as_tensor(np.asarray(ins)[self.roots])) if return_log_z else g

    def _inside_vec(self, w):
        scalar, self.scalar = self.scalar, False
        try:
            return self.inside(w)
        finally:
            self.scalar = scalar

    def _posterior(self, w, ins, out, forest_weights=None) -> np.ndarray:
        """(E,) edge posteriors given their roots, compiled edge order."""
        log_z = ins[self.roots]
        m = self._edge_log_marginals(w, ins, out)
        owner = self._owner
        if owner is None:
            owner = self._owner = self.forest_of_node[self.head]
        fz = log_z[owner]
        with np.errstate(invalid="ignore"):
            post = np.exp(m - fz)
        post = np.where(np.isfinite(fz), post, 0.0)
        if forest_weights is not None:
            post = post * np.asarray(forest_weights, dtype=np.float64)[owner]
        return post

    def _head_input(self) -> np.ndarray:
        h = getattr(self, "_head_cache", None)
        if h is None:
            h = self._head_cache = np.asarray(self._head_in, dtype=np.int64)
        return h

    def expected_counts(self, w, ins, out, n_prods: int, forest_weights=None) -> np.ndarray:
        """(P,) expected parameter counts (edge marginals summed per ``prod``), summed over the
        roots weighted by ``forest_weights`` (no-grad path; the gradient of log Z otherwise)."""
        post = self._posterior(w, ins, out, forest_weights)
        if self._prod_sel is None:
            sel = self.prod >= 0
            self._prod_sel = (None if sel.all() else sel, self.prod[sel])
        sel, used = self._prod_sel
        return np.bincount(used, weights=post if sel is None else post[sel], minlength=n_prods)

    def viterbi(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """No-grad MAX pass: ((n_nodes,) best log score, (n_nodes,) best edge (input order),
        ``-1`` for none); NumPy arrays (lists from the scalar pass)."""
        if self.scalar:  # lists
            return self.scalar_pass(MAX, w if isinstance(w, list) else np.asarray(w).tolist())
        self._compile()
        w = self._to_compiled(np.asarray(w, dtype=np.float64))
        best = np.full(self.n_nodes, NEG_INF)
        best[0] = 0.0
        arg = np.full(self.n_nodes, -1, dtype=np.int64)
        for L in self.levels:
            if L.heads.shape[0]:
                e = L.edges
                sc = w[e] + best[self.c1[e]] if L.unary else w[e] + best[self.c1[e]] + best[self.c2[e]]
                if L.single:
                    best[L.heads] = sc
                    arg[L.heads] = np.arange(e.start, e.stop)
                elif L.heads.shape[0] == 1:
                    k = int(sc.argmax())
                    best[L.heads] = sc[k]
                    arg[L.heads] = e.start + k if sc[k] > NEG_INF else -1
                else:
                    idx = np.arange(e.start, e.stop)
                    m = np.maximum.reduceat(sc, L.starts)
                    counts = np.diff(np.append(L.starts, sc.shape[0]))
                    hit = sc == np.repeat(m, counts)
                    first = np.minimum.reduceat(np.where(hit, idx, np.iinfo(np.int64).max), L.starts)
                    best[L.heads] = m
                    arg[L.heads] = np.where(np.isfinite(m), first, -1)
            for members, hl, cl, es in L.sccs:
                best[members], arg[members] = _bellman_ford(best[members], arg[members], hl, cl, w[es], es)
        if not self._identity:
            arg = np.where(arg >= 0, self.permutation[np.maximum(arg, 0)], -1)
        return best, arg

    # -- no-grad fast path: the scalar topological pass ----------------------------------------
    def _plan_scalar(self):
        if self._scalar_plan is None:
            c1 = _int_list(self._c1_in)
            c2 = _int_list(self._c2_in)
            inc = self._incoming
            if inc is None or self._components is None:
                head = _int_list(self._head_in)
            if inc is None:
                inc = [[] for _ in range(self.n_nodes)]
                for e, h in enumerate(head):
                    inc[h].append(e)
            if self._components is not None:
                comps, cyc = self._components
                if cyc is None:  # acyclic: a flat order
                    cyc = None
            else:
                kids: list[list[int]] = [[] for _ in range(self.n_nodes)]
                for h, a, b in zip(head, c1, c2):
                    if a > 0:
                        kids[h].append(a)
                    if b > 0:
                        kids[h].append(b)
                comps = [c for c in _tarjan(self.n_nodes, kids) if c != [0]]
                cyc = [len(c) > 1 or c[0] in kids[c[0]] for c in comps]
                if not any(cyc):
                    comps, cyc = [c[0] for c in comps], None
            # A negative child reference -k reads the k-th last entry of a node-value list: the
            # scalar passes append ``pad`` unit values so that it means the unit node.
            pad = self._pad if self._pad is not None else -min(min(c1) if c1 else 0, min(c2) if c2 else 0, 0)
            self._scalar_plan = (inc, c1, c2, comps, cyc, pad)
        return self._scalar_plan

    def incoming(self) -> list[list[int]]:
        """For each node, the indices of the edges (input order) whose head it is."""
        return self._plan_scalar()[0]

    @property
    def cyclic(self) -> bool:
        """Whether some component is a cycle (of unit edges)."""
        if self.acyclic:
            return False
        cyc = self._plan_scalar()[4]
        return cyc is not None and any(cyc)

    def scalar_pass(self, semiring: Semiring, w: list) -> tuple[list, list]:
        """The no-grad pass as a scalar loop over the nodes in topological order (Python floats;
        :data:`COUNT` in exact Python integers).  ``w``: (E,) list of edge weights (input
        order; ignored by COUNT).  Returns ``(values, arg)`` (``arg`` only for MAX)."""
        inc, c1, c2, comps, cyc, pad = self._scalar_plan or self._plan_scalar()
        n = self.n_nodes
        arg = [-1] * n
        if cyc is None:
            return self._scalar_acyclic(semiring, w, inc, c1, c2, comps, pad, arg)
        if semiring is COUNT:
            x = [0] * n + [1] * pad
            x[0] = 1
            for comp, cy in zip(comps, cyc):
                if cy:
                    for v in comp:
                        x[v] = math.inf
                    continue
                v = comp[0]
                x[v] = sum(x[c1[e]] * x[c2[e]] for e in inc[v])
            return (x[:n] if pad else x), arg
        x = [NEG_INF] * n + [0.0] * pad
        x[0] = 0.0
        if isinstance(semiring, MaxSemiring):
            for comp, cy in zip(comps, cyc):
                for v in comp:
                    for e in inc[v]:
                        s = w[e] + x[c1[e]] + x[c2[e]]
                        if s > x[v]:
                            x[v], arg[v] = s, e
                if cy:  # Bellman-Ford: going round a unit cycle never helps (weight < 0)
                    for _ in range(len(comp)):
                        changed = False
                        for v in comp:
                            for e in inc[v]:
                                s = w[e] + x[c1[e]] + x[c2[e]]
                                if s > x[v]:
                                    x[v], arg[v], changed = s, e, True
                        if not changed:
                            break
            return (x[:n] if pad else x), arg
        exp, log = math.exp, math.log
        for comp, cy in zip(comps, cyc):
            if not cy:
                v = comp[0]
                es = inc[v]
                if not es:
                    continue
                if len(es) == 1:
                    e = es[0]
                    x[v] = w[e] + x[c1[e]] + x[c2[e]]
                    continue
                vals = [w[e] + x[c1[e]] + x[c2[e]] for e in es]
                m = max(vals)
                x[v] = m + log(sum(exp(t - m) for t in vals)) if m > NEG_INF else NEG_INF
                continue
            members = sorted(comp)
            local = {v: k for k, v in enumerate(members)}
            b = np.full(len(members), NEG_INF)
            hl, cl, wi = [], [], []
            for v in members:
                for e in inc[v]:
                    a, c = c1[e], c2[e]
                    inner = a if a in local else (c if c in local else None)
                    if inner is not None:
                        hl.append(local[v])
                        cl.append(local[inner])
                        wi.append(w[e])
                    else:
                        b[local[v]] = np.logaddexp(b[local[v]], w[e] + x[a] + x[c])
            sol = _solve_log(b, np.array(hl, dtype=np.int64), np.array(cl, dtype=np.int64), np.array(wi),
                             transpose=False)
            for v, val in zip(members, sol.tolist()):
                x[v] = val
        return (x[:n] if pad else x), arg

    def _scalar_acyclic(self, semiring, w, inc, c1, c2, order, pad, arg):
        """:meth:`scalar_pass` over a flat topological order (no cycles)."""
        n = self.n_nodes
        if semiring is COUNT:
            x = [0] * n + [1] * pad
            x[0] = 1
            for v in order:
                x[v] = sum(x[c1[e]] * x[c2[e]] for e in inc[v])
            return (x[:n] if pad else x), arg
        x = [NEG_INF] * n + [0.0] * pad
        x[0] = 0.0
        if isinstance(semiring, MaxSemiring):
            for v in order:
                for e in inc[v]:
                    t = w[e] + x[c1[e]] + x[c2[e]]
                    if t > x[v]:
                        x[v] = t
                        arg[v] = e
            return (x[:n] if pad else x), arg
        exp, log = math.exp, math.log
        for v in order:
            es = inc[v]
            if len(es) == 1:
                e = es[0]
                x[v] = w[e] + x[c1[e]] + x[c2[e]]
            elif es:
                vals = [w[e] + x[c1[e]] + x[c2[e]] for e in es]
                m = max(vals)
                x[v] = m + log(sum(exp(t - m) for t in vals)) if m > NEG_INF else NEG_INF
        return (x[:n] if pad else x), arg

    def n_derivations(self, root: int) -> int | float:
        """Exact number of derivations of ``root`` (COUNT semiring in Python integers;
        ``math.inf`` when a cycle lets it have infinitely many)."""
        if not self.acyclic and self.cyclic:
            return math.inf
        return self.scalar_pass(COUNT, [])[0][root]

    # -- k-best --------------------------------------------------------------------------------
    def kbest(self, w, k: int | KBest, root: int, best=None) -> list[tuple[list[int], float]]:
        """The ``k`` best derivations of ``root`` as ``(edges in pre-order, score)``, best
        first (see :class:`KBest`).  ``best``: the MAX values of the nodes, if known."""
        k = k.k if isinstance(k, KBest) else KBest(k).k
        if k <= 0:
            return []
        w = w.detach().tolist() if isinstance(w, torch.Tensor) else list(np.asarray(w, dtype=np.float64).tolist())
        if best is None:
            best = self.scalar_pass(MAX, w)[0]
        if not math.isfinite(best[root]):
            return []
        inc, c1, c2, _, _, pad = self._plan_scalar()
        best = list(best) + [0.0] * pad
        tie = itertools.count()
        # Entry: (-f, tiebreak, g, open stack (tuple, top last), choices (linked list)).
        heap = [(-best[root], next(tie), 0.0, (root,), None)]
        out: list[tuple[list[int], float]] = []
        while heap and len(out) < k:
            negf, _, g, stack, choices = heapq.heappop(heap)
            if not stack:
                seq = []
                while choices is not None:
                    seq.append(choices[0])
                    choices = choices[1]
                seq.reverse()
                out.append((seq, float(g)))
                continue
            v = stack[-1]
            rest = stack[:-1]
            h_rest = -negf - g - best[v]
            for e in inc[v]:
                a, b = c1[e], c2[e]
                g2 = g + w[e]
                f2 = g2 + h_rest + best[a] + best[b]
                if f2 > NEG_INF:
                    new = rest + tuple(x for x in (b, a) if x > 0)
                    heapq.heappush(heap, (-f2, next(tie), g2, new, (e, choices)))
        return out

    # -- sampling ------------------------------------------------------------------------------
    def _choice_logits(self, w: np.ndarray, ins: np.ndarray) -> np.ndarray:
        """(E,) log p(edge | its head) in the posterior (input order)."""
        head = self._head_input()
        c1 = np.maximum(np.asarray(self._c1_in, dtype=np.int64), 0)
        c2 = np.maximum(np.asarray(self._c2_in, dtype=np.int64), 0)
        with np.errstate(invalid="ignore"):
            lg = w + ins[c1] + ins[c2] - ins[head]
        return np.where(np.isnan(lg), NEG_INF, lg)

    def sample(self, w, n: int, generator: torch.Generator | None = None, root: int | None = None) -> torch.Tensor:
        """``n`` exact posterior derivations of ``root`` (acyclic graphs), drawn top-down level
        by level, all samples at once: the LOG forward pass, then each used node picks an
        incoming edge with probability ``w_e · inside(children) / inside(node)`` by inverse CDF
        from ``generator``.

        Returns an ``(n, n_nodes)`` long tensor: the edge (input order) chosen at each node
        used by the sample, ``-1`` at unused nodes."""
        if self.cyclic:
            raise ConfigError("Hypergraph.sample needs an acyclic hypergraph (use chooser() for cycles)")
        root = int(self.roots[0]) if root is None else int(root)
        wn = w.detach().numpy() if isinstance(w, torch.Tensor) else np.asarray(w, dtype=np.float64)
        ins = self._inside_vec(wn)
        if not math.isfinite(ins[root]):
            raise InfeasibleError("the hypergraph's root has no derivation of positive weight")
        self._compile()
        plan = self._sample_plan(wn, ins)
        choice = torch.full((n, self.n_nodes), -1, dtype=torch.long)
        used = torch.zeros(n, self.n_nodes, dtype=torch.bool)
        used[:, root] = True
        c1 = torch.from_numpy(self.c1)
        c2 = torch.from_numpy(self.c2)
        perm = None if self._identity else torch.from_numpy(self.permutation)
        for heads, cum, start, lo, hi, unary in reversed(plan):
            if isinstance(heads, int):  # one head: its samples draw among its edges
                rows = torch.nonzero(used[:, heads]).squeeze(1)
                if not rows.numel():
                    continue
                u = torch.rand(rows.shape[0], dtype=DTYPE, generator=generator)
                e = (torch.searchsorted(cum, u, right=True) + start).clamp_(max=hi - 1)
                v = heads
            else:
                rows, cols = torch.nonzero(used[:, heads], as_tuple=True)
                if not rows.numel():
                    continue
                u = torch.rand(rows.shape[0], dtype=DTYPE, generator=generator)
                # inverse CDF inside each head's run of the level's cumulative probabilities
                pos = torch.searchsorted(cum, u + cols.to(DTYPE), right=True) + start
                e = torch.minimum(torch.maximum(pos, lo[cols]), hi[cols] - 1)
                v = heads[cols]
            choice[rows, v] = e if perm is None else perm[e]
            used[rows, c1[e]] = True
            if not unary:
                used[rows, c2[e]] = True
        return choice

    def _sample_plan(self, wn, ins):
        """Per level (top-down use): heads, the cumulative conditional edge probabilities with
        head ``r`` of the level offset by ``r`` (so one searchsorted serves the level), and each
        head's edge range (compiled order)."""
        lg = self._to_compiled(self._choice_logits(wn, ins))
        plan = []
        for L in self.levels:
            a, b = L.edges.start, L.edges.stop
            if b == a:
                continue
            n_h = L.heads.shape[0]
            counts = np.diff(np.append(L.starts, b - a))
            grp = np.repeat(np.arange(n_h), counts)
            p = np.exp(lg[a:b])
            tot = np.add.reduceat(p, L.starts)
            cum = np.cumsum(p) - np.repeat(np.cumsum(tot) - tot, counts)
            cum = cum / np.repeat(np.where(tot > 0, tot, 1.0), counts) + grp
            if n_h == 1:
                plan.append((int(L.heads[0]), torch.from_numpy(cum), a, None, b, L.unary))
            else:
                lo = torch.from_numpy(a + L.starts)
                hi = torch.from_numpy(a + L.starts + counts)
                plan.append((torch.from_numpy(L.heads), torch.from_numpy(cum), a, lo, hi, L.unary))
        return plan

    def chooser(self, w, generator: torch.Generator | None = None, ins=None):
        """A function ``node -> edge`` (input order) drawing a fresh posterior choice at every
        call (one visit of a node in a derivation): top-down sampling for any hypergraph, unit
        cycles included.  Uniforms come from ``generator`` in chunks."""
        wl = w.detach().tolist() if isinstance(w, torch.Tensor) else list(np.asarray(w, dtype=np.float64).tolist())
        if ins is None:
            ins = self.scalar_pass(LOG, wl)[0] if self.scalar else self._inside_vec(np.asarray(wl)).tolist()
        elif not isinstance(ins, list):
            ins = np.asarray(ins).tolist()
        inc, c1, c2, _, _, pad = self._plan_scalar()
        ins = ins + [0.0] * pad
        table: dict[int, tuple] = {}
        buf: list[float] = []
        exp = math.exp

        def uniform():
            if not buf:
                buf.extend(reversed(torch.rand(4096, generator=generator, dtype=DTYPE).tolist()))
            return buf.pop()

        def choose(v):
            t = table.get(v)
            if t is None:
                es = inc[v]
                cum = np.cumsum([exp(wl[e] + ins[c1[e]] + ins[c2[e]] - ins[v]) for e in es])
                t = table[v] = (es, cum / cum[-1])
            es, cum = t
            if len(es) == 1:
                return es[0]
            return es[min(int(np.searchsorted(cum, uniform(), side="right")), len(es) - 1)]

        return choose


def _int_list(a) -> list:
    return a if isinstance(a, list) else np.asarray(a, dtype=np.int64).tolist()


def _slice_or_index(idx: np.ndarray):
    """A slice when ``idx`` is a contiguous increasing run (a view, no gather), else a tensor."""
    n = idx.shape[0]
    if n and int(idx[-1]) - int(idx[0]) == n - 1 and (n == 1 or bool(np.all(np.diff(idx) == 1))):
        return slice(int(idx[0]), int(idx[0]) + n)
    return torch.from_numpy(idx)


def _record_argmax(arg, vals, new, edges, heads, grp, nh, single):
    """Back-pointers of a MAX level: the first edge attaining each head's maximum."""
    idx = torch.arange(edges.start, edges.stop)
    if single:
        a = idx
    elif nh == 1:
        a = idx[torch.argmax(vals)].reshape(())
    else:
        hit = vals == new[grp]
        big = torch.iinfo(torch.long).max
        a = torch.full((nh,), big, dtype=torch.long).scatter_reduce(
            0, grp, torch.where(hit, idx, torch.full_like(idx, big)), "amin", include_self=True)
    arg[heads] = torch.where(torch.isfinite(new), a, torch.full_like(a, -1))


def _bellman_ford(x, bp, hl, cl, we, es):
    """Max-plus closure of a cyclic component (a cycle never helps: its weight is < 0)."""
    x = np.array(x, dtype=np.float64)
    bp = np.array(bp, dtype=np.int64)
    for _ in range(len(x)):
        changed = False
        for h, c, wt, e in zip(hl.tolist(), cl.tolist(), np.asarray(we).tolist(), es.tolist()):
            cand = wt + x[c]
            if cand > x[h]:
                x[h], bp[h], changed = cand, e, True
        if not changed:
            break
    return x, bp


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
        raise GrammarError(_CYCLE_ONE) from None
    if not np.all(np.isfinite(x)) or np.any(x < -1e-12 * np.max(np.abs(x))):
        raise GrammarError(_CYCLE_ONE)
    with np.errstate(divide="ignore"):
        return np.log(np.maximum(x, 0.0)) + top


def _run_starts(keys: np.ndarray) -> np.ndarray:
    """Start offsets of the runs of equal values in a grouped (sorted) key array."""
    if keys.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1]).astype(np.int64)
