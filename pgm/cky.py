"""Batched chart construction: the packed forests of many short sentences in one vectorised pass.

Earley's algorithm (:mod:`pgm.parse`) builds one chart per sentence with a few dictionary
operations per item; for a corpus of short sentences that per-sentence Python work dominates
everything else.  This module builds the *same* forests for a whole batch of sentences at once
with NumPy boolean tensors over the grammar's binarised form:

* every production ``A -> X1 .. Xm`` (m >= 2) becomes the chain of binary steps
  ``[p,2] -> X1 X2``, ``[p,3] -> [p,2] X3``, ..., ``A -> [p,m-1] Xm``, where ``[p,d]`` (the first
  ``d`` symbols of production ``p``) is exactly the Earley forest's ``("I", p, d, i, j)`` node;
  ``A -> t`` is a lexical step and ``A -> B`` a unit step;
* a bottom-up pass over span lengths marks which symbol can cover which span of which sentence
  (a tensor ``(sentences, start, end, symbol)``; each span length is a handful of gathers,
  an ``any`` over split points and a ``logical_or.reduceat`` over the rules of each parent;
  unit steps are closed through their transitive closure);
* a top-down pass from each sentence's root keeps the spans that take part in a tree and lists
  the forest's edges (head, children, production) as arrays.

The result has the node keys and child references of :class:`pgm.parse._Builder`, so
:class:`pgm.parse.CompiledCorpus` compiles it into one :class:`pgm.semiring.Hypergraph` with the
Earley forests of the sentences that are too long for a dense chart; the semiring passes
(inside, outside, Viterbi, ...) then run over all forests at once.  Sentences are padded to the
longest one of their length bucket; a padded position matches no terminal.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: a length bucket uses the batched chart when it holds at least this many sentences per word
#: of its padded length: each span length costs a fixed ~25 NumPy calls whatever the batch size,
#: while an Earley chart costs a few dictionary operations per item and sentence, so batching
#: pays once a bucket holds a few sentences per span length (measured crossover: 2-4 per word
#: for GR 5.1; ``benchmarks/viterbi.py`` reports both sides)
MIN_BATCH_PER_WORD = 4
#: most boolean operations per sentence (``Binarized.work``) for a dense chart
MAX_WORK = 4_000_000
#: largest chart tensor (sentences x (L+1)^2 x symbols booleans) built at once
MAX_CELLS = 8_000_000
#: most (ancestor, descendant) pairs of the unit-production closure before giving up on it
MAX_UNIT_PAIRS = 50_000
#: length buckets: sentences are padded to the bucket's upper bound
BUCKETS = (3, 6, 10, 16, 24)


class Binarized:
    """The binarised grammar of one compiled grammar (see the module docstring).

    Symbols: nonterminals ``0..V-1``, terminals ``V..V+T-1`` (the parser's codes), then one
    symbol per partial production ``[p, d]``.  ``usable`` is False when the unit closure is too
    large for the dense passes (then every sentence goes through Earley)."""

    def __init__(self, cg):
        V = cg.V
        T = len(cg.grammar.terminals)
        self.V, self.T = V, T
        partial: list[tuple[int, int]] = []
        par, left, right, prod = [], [], [], []
        lex_a, lex_t, lex_p = [], [], []
        unit_a, unit_b, unit_p = [], [], []
        for a in range(V):
            for p in cg.by_lhs[a]:
                r = cg.rhs[p]
                m = len(r)
                if m == 1:
                    if r[0] >= V:
                        lex_a.append(a), lex_t.append(r[0]), lex_p.append(p)
                    else:
                        unit_a.append(a), unit_b.append(r[0]), unit_p.append(p)
                    continue
                prev = r[0]
                for d in range(2, m + 1):
                    if d == m:
                        head, weight = a, p
                    else:
                        head, weight = V + T + len(partial), -1
                        partial.append((p, d))
                    par.append(head), left.append(prev), right.append(r[d - 1]), prod.append(weight)
                    prev = head
        self.S = V + T + len(partial)
        self.partial = partial
        order = np.argsort(np.asarray(par, dtype=np.int64), kind="stable")
        self.par = np.asarray(par, dtype=np.int64)[order]
        self.left = np.asarray(left, dtype=np.int64)[order]
        self.right = np.asarray(right, dtype=np.int64)[order]
        self.prod = np.asarray(prod, dtype=np.int64)[order]
        self.par_starts, self.par_heads = _groups(self.par)
        self.lex_a = np.asarray(lex_a, dtype=np.int64)
        self.lex_t = np.asarray(lex_t, dtype=np.int64)
        self.lex_p = np.asarray(lex_p, dtype=np.int64)
        o = np.argsort(self.lex_a, kind="stable")
        self.lex_starts, self.lex_heads = _groups(self.lex_a[o])
        self.lex_t_sorted = self.lex_t[o]
        self.unit_a = np.asarray(unit_a, dtype=np.int64)
        self.unit_b = np.asarray(unit_b, dtype=np.int64)
        self.unit_p = np.asarray(unit_p, dtype=np.int64)
        # Transitive closure of the unit steps: (ancestor A, descendant B) with A ->+ B, A != B.
        kids: dict[int, set] = {}
        for a, b in zip(unit_a, unit_b):
            kids.setdefault(a, set()).add(b)
        anc, desc = [], []
        self.usable = True
        for a in kids:
            seen, todo = set(), [a]
            while todo:
                x = todo.pop()
                for y in kids.get(x, ()):
                    if y not in seen:
                        seen.add(y)
                        todo.append(y)
            seen.discard(a)
            anc.extend([a] * len(seen))
            desc.extend(seen)
            if len(anc) > MAX_UNIT_PAIRS:
                self.usable = False
                break
        anc_a, desc_a = np.asarray(anc, dtype=np.int64), np.asarray(desc, dtype=np.int64)
        o = np.lexsort((anc_a, desc_a))  # grouped by the descendant (top-down propagation)
        self.down_src, (self.down_starts, self.down_heads) = anc_a[o], _groups(desc_a[o])
        o = np.lexsort((desc_a, anc_a))  # grouped by the ancestor (bottom-up closure)
        self.up_src, (self.up_starts, self.up_heads) = desc_a[o], _groups(anc_a[o])
        # Levels for the hypergraph (acyclic unit steps): a node over a span of length l sits
        # above every shorter span; inside a span, A above B when A ->+ B.
        self.acyclic = not cg.unit_cycles
        depth = np.zeros(self.S, dtype=np.int64)
        if self.acyclic and len(unit_a):
            order_nt = sorted(range(V), key=cg.unit_rank.__getitem__)  # children before parents
            dl = [0] * V
            for a in order_nt:
                for b in kids.get(a, ()):
                    dl[a] = max(dl[a], dl[b] + 1)
            depth[:V] = dl
        self.depth = depth
        self.stride = int(depth.max()) + 1 if self.S else 1
        self.is_node = np.ones(self.S, dtype=bool)
        self.is_node[V:V + T] = False

    def work(self, length: int) -> float:
        """A bound on the boolean operations of one sentence's chart of ``length`` words."""
        L = length
        return (L + 1) ** 2 * self.S + L ** 3 / 6.0 * max(len(self.par), 1)


def _groups(sorted_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start offsets, key) of the runs of a sorted key array."""
    if sorted_keys.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), sorted_keys
    starts = np.concatenate([[0], np.flatnonzero(np.diff(sorted_keys)) + 1]).astype(np.int64)
    return starts, sorted_keys[starts]


def bucket_of(length: int) -> int:
    """The padded length of a sentence of ``length`` words (``0``: too long for a dense chart)."""
    for b in BUCKETS:
        if length <= b:
            return b
    return 0


def _plan(bz: Binarized, L: int) -> list:
    """Row indices of the chart for each span length (cached per padded length).

    The chart is a ``((L+1)^2 * S, B)`` boolean matrix: row ``(i * (L+1) + j) * S + s`` says
    whether symbol ``s`` covers ``[i, j)`` in each sentence, so every step below is a row
    gather (``take``) of whole batch columns."""
    cache = bz.__dict__.setdefault("_plans", {})
    hit = cache.get(L)
    if hit is not None:
        return hit
    S, W = bz.S, L + 1
    plan = []
    for l in range(1, L + 1):
        nc = L - l + 1
        i0 = np.arange(nc)
        cell = ((i0 * W + i0 + l) * S)[:, None]
        step = {"l": l, "unit_up": (cell + bz.up_src, cell + bz.up_heads),
                "unit_down": (cell + bz.down_src, cell + bz.down_heads),
                "unit_edges": (cell + bz.unit_a, cell + bz.unit_b)}
        if l == 1:
            step["lex"] = (cell + bz.lex_t_sorted, cell + bz.lex_heads, cell + bz.lex_a, cell + bz.lex_t)
        else:
            I = i0[:, None, None]
            K = np.arange(1, l)[None, :, None]
            step["bin"] = ((I * W + I + K) * S + bz.left, ((I + K) * W + I + l) * S + bz.right,
                           cell + bz.par_heads, cell + bz.par)
        plan.append(step)
    cache[L] = plan
    return plan


def batch_forests(bz: Binarized, start: int, tokens: Sequence[Sequence[int]], L: int) -> dict:
    """The packed forests of ``tokens`` (sentences of at most ``L`` terminal codes) in one pass.

    Returns arrays over the batch: ``keys`` (node keys, Earley form, node ``k`` of the batch is
    local id ``k + 1``), ``sentence`` (the sentence of each node), ``level`` (hypergraph level of
    each node), ``head``, ``c1``, ``c2`` (child references: a local id, ``0`` for none,
    ``-(1 + k)`` for the terminal at position ``k``), ``prod`` (production or ``-1``) per edge,
    and ``root`` (local id of each sentence's root, ``0`` where the sentence has no tree)."""
    B = len(tokens)
    V, S, W = bz.V, bz.S, L + 1
    plan = _plan(bz, L)
    lens = np.array([len(t) for t in tokens], dtype=np.int64)
    C = np.zeros((W * W * S, B), dtype=bool)
    for b, t in enumerate(tokens):
        k = np.arange(len(t))
        C[(k * W + k + 1) * S + np.asarray(t, dtype=np.int64), b] = True
    has_bin, has_lex, has_unit, has_units = len(bz.par) > 0, len(bz.lex_a) > 0, len(bz.up_src) > 0, len(bz.unit_a) > 0
    por = np.logical_or.reduceat
    # ---- bottom-up: which symbol covers which span
    for st in plan:
        if st["l"] == 1:
            if has_lex:
                src, dst = st["lex"][:2]
                C[dst] |= por(C[src], bz.lex_starts, axis=1)
        elif has_bin:
            lr, rr, hr, _ = st["bin"]
            g = C[lr]
            g &= C[rr]
            C[hr] |= por(g.any(axis=1), bz.par_starts, axis=1)
        if has_unit:
            src, dst = st["unit_up"]
            C[dst] |= por(C[src], bz.up_starts, axis=1)
    # ---- top-down: the spans used by some tree of the sentence, and the edges
    R = np.zeros_like(C)
    bi = np.arange(B)
    root_rows = (lens * S + start)  # span [0, n): row (0 * W + n) * S + start
    R[root_rows, bi] = C[root_rows, bi]
    E_head, E_c1, E_c2, E_prod = [], [], [], []
    for st in reversed(plan):
        l = st["l"]
        if has_unit:
            src, dst = st["unit_down"]
            R[dst] |= por(R[src], bz.down_starts, axis=1) & C[dst]
        if has_units:
            ha, hb = st["unit_edges"]
            c, u, b = np.nonzero(R[ha] & C[hb])
            E_head.append(ha[c, u] * B + b)
            E_c1.append(np.full(b.shape[0], -1, dtype=np.int64))  # none
            E_c2.append(hb[c, u] * B + b)
            E_prod.append(bz.unit_p[u])
        if l == 1:
            if has_lex:
                _, _, ha, ht = st["lex"]
                c, u, b = np.nonzero(R[ha] & C[ht])
                E_head.append(ha[c, u] * B + b)
                E_c1.append(np.full(b.shape[0], -1, dtype=np.int64))
                E_c2.append(-2 - c)  # the terminal at position c (shifted by one below)
                E_prod.append(bz.lex_p[u])
            continue
        if not has_bin:
            continue
        lr, rr, _, pr = st["bin"]
        g = C[lr]
        g &= C[rr]
        g &= R[pr][:, None]
        c, k, r, b = np.nonzero(g)
        lrow, rrow = lr[c, k, r], rr[c, k, r]
        R[lrow, b] = True
        R[rrow, b] = True
        E_head.append(pr[c, r] * B + b)
        lt, rt = bz.left[r], bz.right[r]
        k = k + 1
        E_c1.append(np.where((lt >= V) & (lt < V + bz.T), -2 - c, lrow * B + b))
        E_c2.append(np.where((rt >= V) & (rt < V + bz.T), -2 - (c + k), rrow * B + b))
        E_prod.append(bz.prod[r])
    R &= bz.is_node[np.arange(W * W * S) % S][:, None]
    nodes = np.flatnonzero(R)  # sorted flat indices row * B + b

    def cat(xs):
        return np.concatenate(xs) if xs else np.zeros(0, dtype=np.int64)

    def ref(x):  # flat index -> local id; -1 -> 0 (none); -2 - k -> -(1 + k) (terminal k)
        return np.where(x >= 0, 1 + np.searchsorted(nodes, np.maximum(x, 0)), np.where(x == -1, 0, x + 1))

    head, c1, c2, prod = cat(E_head), cat(E_c1), cat(E_c2), cat(E_prod)
    row, b_of = np.divmod(nodes, B)
    span, sym = np.divmod(row, S)
    i, j = np.divmod(span, W)
    level = 1 + (j - i - 1) * bz.stride + bz.depth[sym]
    partial, VT = bz.partial, V + bz.T
    keys = [("N", s, a, e) if s < V else ("I",) + partial[s - VT] + (a, e)
            for s, a, e in zip(sym.tolist(), i.tolist(), j.tolist())]
    root = np.where(R[root_rows, bi], 1 + np.searchsorted(nodes, root_rows * B + bi), 0)
    return {"keys": keys, "sentence": b_of, "level": level, "head": ref(head), "c1": ref(c1),
            "c2": ref(c2), "prod": prod, "root": root}
