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

import math
from typing import Sequence

import numpy as np

from .tree import Tree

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
        self.nonterminals = cg.grammar.nonterminals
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


# ----------------------------------------------------------------------------------------------
# Batched Viterbi: the best trees of many short sentences straight from a max-plus chart
# ----------------------------------------------------------------------------------------------
#: longest sentence the max-plus chart takes (longer ones go through Earley forests)
VITERBI_MAX_LEN = 40
#: most floats (chart and largest per-span gather, all sentences of one batch) built at once
VITERBI_MAX_CELLS = 4_000_000
#: sentences are charted in plain Python (:func:`viterbi_sparse`) unless over half the
#: multi-word cells of this many rows are filled (then in NumPy batches, :func:`viterbi_batch`:
#: cheaper for dense charts); both give the same trees
VITERBI_SPARSE_CHECK = 8
#: :func:`viterbi_sparse` shares the cells of equal substrings up to this length (longer ones
#: rarely recur outside a shared suffix, and the lookup costs about as much as the cell)
VITERBI_MEMO_LEN = 10
#: ... and only in sentences longer than this: a shorter sentence's few cells rarely recur
#: outside its shared suffix rows and cost about what their lookups cost (the 5-word
#: tic-tac-toe turns chart faster without the lookups)
VITERBI_MEMO_MIN = 6
#: the fixed cost of one span length (about ten NumPy calls) in gathered floats, for grouping
#: sentences of different lengths into padded batches (:func:`viterbi_groups`)
VITERBI_STEP_FLOATS = 4000


class ViterbiTables:
    """Max-plus tables of one binarised grammar under its own probabilities (built once per
    :class:`Binarized`: the grammar is immutable, just as NLTK's parser is built once).

    Unit productions are folded into the other steps: the best chain of unit productions from
    each nonterminal ``A`` down to each nonterminal ``B`` below it (every log-weight is
    ``<= 0``, so a shortest-path search on ``-log p`` finds it, cycles included) is composed
    with ``B``'s binary and lexical steps, so a head's candidates over a span are its own binary
    steps and those of every nonterminal it reaches by unit chains.  ``classes``: the heads
    (one class, or the one-candidate heads such as partial productions apart when that saves
    padding), each as ``(heads, left children, right children, log-weights)`` arrays of shape
    ``(heads, candidates)`` padded with weight ``-inf``; ``R[s]``, ``ent_pair[s]``,
    ``ent_left[s]``, ``ent_right[s]``: head ``s``'s class width and, per candidate, its unit
    chain (``1 +`` chain, ``0`` for none) and children.  ``lex_w[t, A]``, ``lex_pair[t, A]``:
    the best log-weight and unit chain of ``A`` over one word ``t`` (row ``T``: padding).
    ``usable`` is False when a unit production has probability above one (then there is no
    best chain)."""

    def __init__(self, bz: Binarized, log_probs: np.ndarray):
        import heapq
        V, T = bz.V, bz.T
        lp = np.asarray(log_probs, dtype=np.float64)
        self.usable = bz.usable
        out: dict[int, list] = {}
        for a, b, p in zip(bz.unit_a.tolist(), bz.unit_b.tolist(), bz.unit_p.tolist()):
            if lp[p] > 0.0:
                self.usable = False
            out.setdefault(a, []).append((-float(lp[p]), b))
        self.unit_paths: list[tuple[int, ...]] = []  # chain -> (A, X1, .., Xm) above its bottom
        self.unit_bottom: list[int] = []
        below: dict[int, list] = {}  # A -> [(chain, B, log-weight)]
        for a in sorted(out):
            dist, prev, heap, settled = {a: 0.0}, {}, [(0.0, a)], set()
            while heap:
                d, x = heapq.heappop(heap)
                if x in settled:
                    continue
                settled.add(x)
                for c, y in sorted(out.get(x, ())):
                    if y not in dist or d + c < dist[y]:
                        dist[y], prev[y] = d + c, x
                        heapq.heappush(heap, (d + c, y))
            for b in sorted(dist):
                if b != a:
                    chain = [prev[b]]
                    while chain[-1] != a:
                        chain.append(prev[chain[-1]])
                    below.setdefault(a, []).append((len(self.unit_paths), b, -dist[b]))
                    self.unit_paths.append(tuple(reversed(chain)))
                    self.unit_bottom.append(b)
        # binary candidates per head: its own steps, then those below its unit chains
        rules_of: dict[int, list[int]] = {}
        for r, h in enumerate(bz.par.tolist()):
            rules_of.setdefault(h, []).append(r)
        wr = np.where(bz.prod >= 0, lp[np.maximum(bz.prod, 0)], 0.0) if bz.par.shape[0] else np.zeros(0)
        ents = {}
        for h in sorted(set(rules_of) | set(below)):
            e = [(0, r, 0.0) for r in rules_of.get(h, ())]
            for c, b, uw in below.get(h, ()):
                e += [(c + 1, r, uw) for r in rules_of.get(b, ())]
            if e:
                ents[h] = e
        # Heads padded to the longest candidate list; heads of one candidate (the partial
        # productions) in a class of their own when that saves over a quarter of the padding.
        single = [h for h in sorted(ents) if len(ents[h]) == 1]
        multi = [h for h in sorted(ents) if len(ents[h]) > 1]
        R = max((len(e) for e in ents.values()), default=1)
        if single and multi and len(single) * (R - 1) * 4 > len(ents) * R:
            groups = [single, multi]
        else:
            groups = [sorted(ents)] if ents else []
        self.classes = []
        self.R = {}  # symbol -> candidates of its class (back-pointer stride)
        self.ent_pair, self.ent_left, self.ent_right = {}, {}, {}  # symbol -> lists per candidate
        for heads in groups:
            Rc = max(len(ents[h]) for h in heads)
            pair = np.zeros((len(heads), Rc), dtype=np.int64)
            rule = np.zeros((len(heads), Rc), dtype=np.int64)
            w = np.full((len(heads), Rc), -np.inf)
            for row, h in enumerate(heads):
                for k, (c, r, uw) in enumerate(ents[h]):
                    pair[row, k], rule[row, k], w[row, k] = c, r, uw + wr[r]
                self.R[h] = Rc
                self.ent_pair[h] = pair[row].tolist()
                self.ent_left[h] = bz.left[rule[row]].tolist()
                self.ent_right[h] = bz.right[rule[row]].tolist()
            self.classes.append((np.asarray(heads, dtype=np.int64), bz.left[rule], bz.right[rule], w))
        self.H = sum(c[0].shape[0] * c[3].shape[1] for c in self.classes)  # padded candidates
        # one word: the best lexical step of each nonterminal, directly or below a unit chain
        direct = np.full((T + 1, V), -np.inf)
        for a, t, p in zip(bz.lex_a.tolist(), bz.lex_t.tolist(), bz.lex_p.tolist()):
            direct[t - V, a] = max(direct[t - V, a], lp[p])
        self.lex_w = direct.copy()
        self.lex_pair = np.zeros((T + 1, V), dtype=np.int64)
        for a, lst in below.items():
            for c, b, uw in lst:
                cand = direct[:, b] + uw
                better = cand > self.lex_w[:, a]
                self.lex_w[better, a] = cand[better]
                self.lex_pair[better, a] = c + 1
        self._plans: dict[int, list] = {}
        self.S, self.V, self.T = bz.S, V, T
        self.nonterminals = bz.nonterminals
        self.longest_chain = max((len(p) for p in self.unit_paths), default=0)

    def sparse(self):
        """(``words``, ``binl``) for :func:`viterbi_sparse` (built on first use, from the
        grammar alone): ``words[t]`` the chart cell of word ``t``, ``{t: (0, 0, 0)}`` and
        ``{A: (log-weight, 0, 1 + chain or 0)}`` for the nonterminals over it;
        ``binl[X][Y]`` the ``(head, log-weight, candidate)`` of the binary candidates with
        children ``X Y``."""
        hit = self.__dict__.get("_sparse")
        if hit is None:
            lex1: dict = {}
            for t in range(self.T):
                cell = lex1[self.V + t] = {self.V + t: (0.0, 0, 0)}
                for a in np.flatnonzero(np.isfinite(self.lex_w[t])).tolist():
                    cell[a] = (float(self.lex_w[t, a]), 0, int(self.lex_pair[t, a]))
            binl: dict = {}
            for heads, ls, rs, w in self.classes:
                for row, h in enumerate(heads.tolist()):
                    for e, (x, y, we) in enumerate(zip(ls[row].tolist(), rs[row].tolist(), w[row].tolist())):
                        if we > -math.inf:
                            binl.setdefault(x, {}).setdefault(y, []).append((h, we, e))
            hit = self._sparse = (lex1, binl)
        return hit

    def sparse_roles(self):
        """(``lefts``, ``rights``, ``word_lefts``, ``word_rights``): the symbols that are the
        left / right child of some binary candidate, and the words whose cell holds one (sets;
        built on first use).  :func:`viterbi_sparse` pairs a cell with the cells after it only
        when it holds a left child and they hold a right child."""
        hit = self.__dict__.get("_sparse_roles")
        if hit is None:
            words, binl = self.sparse()
            lefts, rights = frozenset(binl), frozenset(y for d in binl.values() for y in d)
            hit = self._sparse_roles = (lefts, rights,
                                        frozenset(t for t, c in words.items() if not lefts.isdisjoint(c)),
                                        frozenset(t for t, c in words.items() if not rights.isdisjoint(c)))
        return hit

    def tree_info(self):
        """(``info``, ``chains``) for :func:`viterbi_tree` (built on first use): ``info[s][e]``
        of head ``s`` and candidate ``e`` the labels of its unit chain above the node, the
        node's label, its two children; ``chains[c]`` the chain's labels above its bottom and
        the bottom's label."""
        hit = self.__dict__.get("_tree_info")
        if hit is None:
            nts = self.nonterminals
            chains = [(tuple(nts[x] for x in p), nts[b]) for p, b in zip(self.unit_paths, self.unit_bottom)]
            info = {}
            for s, pairs in self.ent_pair.items():
                lab = nts[s] if s < self.V else None
                info[s] = [(chains[c - 1][0] if c else (), chains[c - 1][1] if c else lab, x, y)
                           for c, x, y in zip(pairs, self.ent_left[s], self.ent_right[s])]
            hit = self._tree_info = (info, chains)
        return hit

    def tree_plans(self):
        """(``plans``, ``words``) for :func:`sparse_tree` (built on first use):
        ``plans[s][e]`` of head ``s`` and candidate ``e`` is ``(ups, label, kind of the left
        child, left child, kind of the right child, right child)`` with ``ups`` the labels of
        its unit chain from the node up (innermost first) and a kind ``0`` for a terminal,
        ``1`` for a nonterminal, ``2`` for a partial production (only ever a left child);
        ``words[c]`` the same ``(ups, label)`` for the unit chain ``c >= 1`` above a
        nonterminal over one word."""
        hit = self.__dict__.get("_tree_plans")
        if hit is None:
            info, chains = self.tree_info()
            V, VT = self.V, self.V + self.T

            def kind(x):
                return 1 if x < V else 0 if x < VT else 2

            plans = {s: [(tuple(reversed(ups)), lab, kind(x), x, kind(y), y) for ups, lab, x, y in lst]
                     for s, lst in info.items()}
            words = [None] + [(tuple(reversed(u)), lab) for u, lab in chains]
            hit = self._tree_plans = (plans, words)
        return hit

    @property
    def max_len(self) -> int:
        """The longest sentence the charts take: at most :data:`VITERBI_MAX_LEN` words and
        :data:`VITERBI_MAX_CELLS` floats for one sentence's dense chart."""
        n = VITERBI_MAX_LEN
        while n > 0 and self.floats(n) > VITERBI_MAX_CELLS:
            n -= 1
        return n

    def floats(self, L: int) -> int:
        """Floats held per sentence of a batch padded to ``L`` words (chart and largest gather)."""
        return (L + 1) ** 2 * self.S + (L * L // 4 + 1) * self.H

    def work(self, L: int) -> int:
        """Floats written per sentence of a batch padded to ``L`` words (chart and gathers)."""
        return (L + 1) ** 2 * self.S + (L ** 3 - L) // 6 * self.H

    def plan(self, L: int) -> list:
        """Row indices of the ``((L+1)^2 * S, B)`` chart for each span length (cached per padded
        length): row ``(i * (L+1) + j) * S + s`` is symbol ``s`` over ``[i, j)``."""
        hit = self._plans.get(L)
        if hit is not None:
            return hit
        S, W, V = self.S, L + 1, self.V
        i0 = np.arange(L)
        plan = [(i0 * W + i0 + 1) * S]  # l = 1: the cells (i, i + 1)
        for l in range(2, L + 1):
            i0 = np.arange(L - l + 1)
            K = np.arange(1, l)
            lc = (i0 * W + i0)[:, None] + K
            rc = (i0[:, None] + K) * W + i0[:, None] + l
            steps = []
            for heads, ls, rs, w in self.classes:
                left = lc[:, None, :, None] * S + ls[None, :, None, :]
                right = rc[:, None, :, None] * S + rs[None, :, None, :]
                steps.append((left, right, ((i0 * W + i0 + l)[:, None] * S + heads).ravel(), w[:, None, :]))
            plan.append(steps)
        self._plans[L] = plan
        return plan


def viterbi_tables(bz: Binarized, log_probs: np.ndarray) -> ViterbiTables:
    """The :class:`ViterbiTables` of ``bz`` under ``log_probs`` (cached on ``bz``)."""
    vt = bz.__dict__.get("_viterbi")
    if vt is None:
        vt = bz._viterbi = ViterbiTables(bz, log_probs)
    return vt


def viterbi_groups(vt: ViterbiTables, lengths: Sequence[int]) -> list[list[int]]:
    """Batches of sentence indices (by ``lengths``) that :func:`viterbi_batch` pads to their
    longest member: contiguous runs of the sorted lengths chosen by dynamic programming to
    minimise ``span lengths x VITERBI_STEP_FLOATS + sentences x floats per sentence`` (few
    batches for few sentences, tighter padding for many), each under ``VITERBI_MAX_CELLS``."""
    order = sorted(range(len(lengths)), key=lengths.__getitem__)
    distinct = sorted(set(lengths))
    count = [0] * len(distinct)
    pos = {n: k for k, n in enumerate(distinct)}
    for n in lengths:
        count[pos[n]] += 1
    k = len(distinct)
    best, cut = [0.0] + [math.inf] * k, [0] * (k + 1)
    for j in range(1, k + 1):
        L = distinct[j - 1]
        per, step = vt.work(L), L * VITERBI_STEP_FLOATS * max(1, len(vt.classes))
        chunk = max(1, VITERBI_MAX_CELLS // per)
        size = 0
        for i in range(j, 0, -1):
            size += count[i - 1]
            c = best[i - 1] + -(-size // chunk) * step + size * per
            if c < best[j]:
                best[j], cut[j] = c, i - 1
    bounds, j = [], k
    while j > 0:
        bounds.append((cut[j], j))
        j = cut[j]
    out, start = [], 0
    for a, b in reversed(bounds):
        size = sum(count[a:b])
        idx = order[start:start + size]
        start += size
        chunk = max(1, VITERBI_MAX_CELLS // vt.floats(distinct[b - 1]))
        out.extend(idx[c:c + chunk] for c in range(0, len(idx), chunk))
    return out


def viterbi_batch(vt: ViterbiTables, start: int, tokens: Sequence[Sequence[int]]):
    """Best-tree log-probabilities and back-pointers of the sentences ``tokens`` (terminal
    codes, each non-empty) in one max-plus CKY pass over all of them, padded to the longest
    (a padded position holds no word).  Per span length and head class: two gathers of the
    children's values over every split, head and sentence, one ``argmax``, one gather.

    Returns ``(score, bp, L)``: ``score[b]`` the best tree's log-probability (``-inf``: no
    tree), ``bp`` the ``(B, (L+1)^2 * S)`` back-pointers (read by :func:`viterbi_tree`)."""
    V, T, S = vt.V, vt.T, vt.S
    B = len(tokens)
    n = np.array([len(t) for t in tokens], dtype=np.int64)
    L = int(n.max())
    W = L + 1
    plan = vt.plan(L)
    tok = np.full((B, L), V + T, dtype=np.int64)  # padding: the extra terminal row
    for b, t in enumerate(tokens):
        tok[b, :len(t)] = t
    C = np.full((B, W * W * S), -np.inf)
    BP = np.zeros(C.shape, dtype=np.int64)
    cell1 = plan[0]
    real = tok < V + T
    C[np.nonzero(real)[0], (cell1 + tok)[real]] = 0.0  # the words themselves
    if V:
        rows = (cell1[:, None] + np.arange(V)).ravel()
        C[:, rows] = vt.lex_w[tok - V].reshape(B, L * V)
        BP[:, rows] = vt.lex_pair[tok - V].reshape(B, L * V)
    for steps in plan[1:]:
        for left, right, heads, w in steps:
            sc = C.take(left, axis=1)
            sc += C.take(right, axis=1)
            sc += w
            sc = sc.reshape(-1, w.shape[-1] * left.shape[2])
            arg = sc.argmax(axis=1)
            BP[:, heads] = arg.reshape(B, -1)
            C[:, heads] = sc[np.arange(sc.shape[0]), arg].reshape(B, -1)
    score = C[np.arange(B), n * S + start]
    return score, BP, L


def viterbi_sparse(vt: ViterbiTables, tokens: Sequence[Sequence[int]]) -> list:
    """The max-plus charts of short sentences in plain Python, holding only the symbols that
    cover each span.  Built row by row from the last word back: the row of start ``i``
    (cells ``[i, i + L)`` by length ``L``) depends only on the suffix ``toks[i:]``, so sentences
    sharing a suffix share its rows (the rows form a trie of the reversed sentences: each row
    maps a word to the row of that word followed by its suffix, so a lookup costs the same at
    any length), and a cell depends only on its substring, so equal substrings share one cell
    (within one call; substrings of up to :data:`VITERBI_MEMO_LEN` words in sentences of more
    than :data:`VITERBI_MEMO_MIN`).

    Inside a row, a cell is a candidate only when some split has both parts non-empty: each new
    cell ``[i, i + L)`` queues ``L + L2`` for every non-empty ``[i + L, i + L + L2)``, and the
    candidates are taken shortest first, so an unambiguous grammar costs about its non-empty
    cells.  Returns per sentence its rows, ``rows[i][L]`` = ``{symbol: (log-weight, k, e)}``
    (split ``i + k`` and candidate ``e`` of the head; over one word ``k = 0`` and the unit chain
    ``e = 1 + c``), or ``None`` for a sentence whose chart turned out dense (over half of at
    least :data:`VITERBI_SPARSE_CHECK` rows' multi-word cells filled): the NumPy batch is
    cheaper there.  Candidates are tried in the order of :func:`viterbi_batch`'s ``argmax``
    (split, then candidate) and a later one wins only when strictly better, with the same
    float additions: both give the same scores and the same trees."""
    memo: dict = {}  # short substring -> cell
    words, binl = vt.sparse()
    lefts_of, rights_of, word_lefts, word_rights = vt.sparse_roles()
    binl_get = binl.get
    end = ({}, (), {})  # the empty row after the last word
    memo_len, check_len = VITERBI_MEMO_LEN, VITERBI_SPARSE_CHECK
    out = []
    for toks in tokens:
        toks = tuple(toks)
        n = len(toks)
        short = memo_len if n > VITERBI_MEMO_MIN else 0  # short sentences: suffix rows only
        rows: list = [None] * n + [end[0]]
        rls: list = [None] * n + [()]  # per row: lengths of its cells that can be a right child
        filled = seen = 0
        check = n >= check_len
        _, nrl, before = end
        for i in range(n - 1, -1, -1):
            t = toks[i]
            hit = before.get(t)
            if hit is None:
                row = {1: words[t]}
                rl = [1] if t in word_rights else []
                m = n - i if nrl and t in word_lefts else 1  # else no longer cell starts here
                if m > 1:
                    pend: list = [None] * (m + 1)  # total length -> left lengths (ascending)
                    for l2 in nrl:
                        pend[1 + l2] = [1]
                for L in range(2, m + 1):
                    lefts = pend[L]
                    if lefts is None:
                        continue
                    if L <= short:  # short substrings recur in other suffixes
                        sub = toks[i:i + L]
                        cell = memo.get(sub)
                        if cell is None:
                            cell = memo[sub] = {}
                        else:
                            lefts = ()
                    else:
                        cell = {}
                    for k in lefts:
                        right = rows[i + k][L - k]
                        for x, vx in row[k].items():
                            d = binl_get(x)
                            if d is None:
                                continue
                            sx = vx[0]
                            for y, vy in right.items():
                                lst = d.get(y)
                                if lst is None:
                                    continue
                                sxy = sx + vy[0]
                                for h, w, e in lst:
                                    v = sxy + w
                                    old = cell.get(h)
                                    if old is None or v > old[0] or (v == old[0] and k == old[1] and e < old[2]):
                                        cell[h] = (v, k, e)
                    if cell:
                        row[L] = cell
                        if not rights_of.isdisjoint(cell):
                            rl.append(L)
                        if not lefts_of.isdisjoint(cell):
                            for l2 in rls[i + L]:  # [i, i + L) + [i + L, i + L + l2)
                                q = pend[L + l2]
                                if q is None:
                                    pend[L + l2] = [L]
                                else:
                                    q.append(L)
                hit = before[t] = (row, rl, {})
            row, rl, before = hit
            rows[i] = row
            rls[i] = nrl = rl
            if check:
                filled += len(row) - 1
                seen += n - i - 1
                if n - i >= check_len and 2 * filled > seen:
                    rows = None
                    break
        out.append(rows)
    return out


def dense_codes(vt: ViterbiTables, bp: np.ndarray, b: int, L: int):
    """``get(i, j, s) -> (_, k, e)`` for sentence ``b`` of a :func:`viterbi_batch`, in the
    form of :func:`viterbi_sparse`'s cells (for :func:`viterbi_tree`)."""
    item, W, S, Rs = bp[b].item, L + 1, vt.S, vt.R

    def get(i, j, s):
        c = item((i * W + j) * S + s)
        if j == i + 1:
            return 0, 0, c
        k, e = divmod(c, Rs[s])
        return 0, k + 1, e

    return get


def viterbi_tree(vt: ViterbiTables, nts, sent, get, start: int, shared: dict | None = None) -> Tree:
    """The best tree of ``sent`` from its back-pointers ``get(i, j, s) -> (_, k, e)``
    (:func:`viterbi_sparse`'s cells, or :func:`dense_codes`).  Recursive for short sentences
    and short unit chains, else iterative (any depth).  ``shared``: a dictionary kept over the
    sentences of one :func:`viterbi_sparse` call, so that a substring's subtree is built once
    and shared by every tree that holds it (trees are immutable; keyed by the identity of its
    cell entry, which lives as long as the cells)."""
    V, VT = vt.V, vt.V + vt.T
    info, chains = vt.tree_info()
    if len(sent) * (2 + vt.longest_chain) > 400:
        return _tree_iterative(vt, nts, sent, get, start)
    memo = shared if shared is not None else {}

    def node(i, j, s):
        ent = get(i, j, s)
        t = memo.get(id(ent)) if shared is not None else None
        if t is not None:
            return t
        _, k, e = ent
        if j == i + 1:
            if not e:
                t = memo[id(ent)] = Tree(nts[s], (sent[i],))
                return t
            ups, lab = chains[e - 1]
            t = Tree(lab, (sent[i],))
        else:
            ups, lab, ls, rs = info[s][e]
            kids: list = []
            m = i + k
            if V <= ls < VT:
                kids.append(sent[i])
            else:
                part(i, m, ls, kids)
            if V <= rs < VT:
                kids.append(sent[m])
            else:
                part(m, j, rs, kids)
            t = Tree(lab, tuple(kids))
        for x in reversed(ups):
            t = Tree(x, (t,))
        memo[id(ent)] = t
        return t

    def part(i, j, s, kids):
        if s < V:
            kids.append(node(i, j, s))
        elif s < VT:
            kids.append(sent[i])
        else:  # a partial production: its two parts join the same node's children
            _, k, e = get(i, j, s)
            _, _, ls, rs = info[s][e]
            part(i, i + k, ls, kids)
            part(i + k, j, rs, kids)

    tree = node(0, len(sent), start)
    node = part = None  # the closures refer to each other: break the cycle
    return tree


def sparse_trees(vt: ViterbiTables, sents, charts, start: int) -> list:
    """The best tree and its log-probability of each sentence of ``sents`` from its
    :func:`viterbi_sparse` rows ``charts`` (``None`` where it has no tree or its chart went to
    the dense batch); the same trees as :func:`viterbi_tree`.  A substring's subtree is built
    once and shared by every tree of the batch that holds it (trees are immutable; keyed by the
    identity of its cell entry, which lives as long as the rows).  Recursive over the
    nonterminal levels (a production's partial steps are walked by a loop) for short sentences
    and unit chains, else :func:`viterbi_tree`'s explicit stack."""
    plans, words = vt.tree_plans()
    nts = vt.nonterminals
    deep = 400 // (2 + vt.longest_chain)
    shared: dict = {}
    memo_get = shared.get
    new = object.__new__
    rows: list = []

    def node(i, L, s):
        ent = rows[i][L][s]
        key = id(ent)
        t = memo_get(key)
        if t is not None:
            return t
        t = new(Tree)
        d = t.__dict__
        if L == 1:
            c = ent[2]
            if not c:
                d["label"], d["children"] = nts[s], (sent[i],)
                shared[key] = t
                return t
            ups, d["label"] = words[c]
            d["children"] = (sent[i],)
        else:
            k = ent[1]
            ups, d["label"], lk, ls, rk, rs = plans[s][ent[2]]
            m = i + k
            right = node(m, L - k, rs) if rk else sent[m]
            if lk == 2:  # a partial production: walk its steps leftwards, children last first
                kids = [right]
                L0 = k
                while lk == 2:
                    e0 = rows[i][L0][ls]
                    k0 = e0[1]
                    _, _, lk, ls, rk, rs = plans[ls][e0[2]]
                    m = i + k0
                    kids.append(node(m, L0 - k0, rs) if rk else sent[m])
                    L0 = k0
                kids.append(node(i, L0, ls) if lk else sent[i])
                kids.reverse()
                d["children"] = tuple(kids)
            else:
                d["children"] = ((node(i, k, ls) if lk else sent[i]), right)
        for x in ups:
            u = new(Tree)
            d = u.__dict__
            d["label"], d["children"] = x, (t,)
            t = u
        shared[key] = t
        return t

    out = []
    for sent, rows in zip(sents, charts):
        n = len(sent)
        top = rows[0].get(n) if rows is not None else None
        ent = top.get(start) if top is not None else None
        if ent is None:
            out.append(None)
        elif n > deep:
            out.append((_tree_iterative(vt, nts, sent, lambda i, j, s, r=rows: r[i][j - i][s], start), ent[0]))
        else:
            out.append((node(0, n, start), ent[0]))
    node = None  # the closure refers to itself: break the cycle, so the rows go now, not at a GC pass
    return out


def _tree_iterative(vt: ViterbiTables, nts, sent, get, start: int) -> Tree:
    """:func:`viterbi_tree` with an explicit stack (no recursion limit)."""
    V, VT = vt.V, vt.V + vt.T
    info, chains = vt.tree_info()
    root: list = []
    stack: list = [(None, root, [(0, len(sent), start)])]
    while stack:
        label, kids, todo = stack[-1]
        if not todo:
            stack.pop()
            if label is not None:
                stack[-1][1].append(Tree(label, tuple(kids)))
            continue
        i, j, s = todo.pop()
        if s >= VT:  # a partial production: its two parts join the same node's children
            _, k, e = get(i, j, s)
            _, _, ls, rs = info[s][e]
            todo.append((i + k, j, rs))
            todo.append((i, i + k, ls))
        elif s >= V:
            kids.append(sent[i])
        elif j == i + 1:
            _, _, c = get(i, j, s)
            if c:
                ups, lab = chains[c - 1]
                stack.extend([(x, [], ()) for x in ups])
                stack.append((lab, [sent[i]], ()))
            else:
                kids.append(Tree(nts[s], (sent[i],)))
        else:
            _, k, e = get(i, j, s)
            ups, lab, ls, rs = info[s][e]
            if ups:
                stack.extend([(x, [], ()) for x in ups])
            stack.append((lab, [], [(i + k, j, rs), (i, i + k, ls)]))
    return root[0]
