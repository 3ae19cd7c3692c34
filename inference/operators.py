"""Operators over grammar space and their proposal programs (thesis §4.5.2–4.5.3).

The four operators — merge, split, chunk, insert — act on the rule set of a
:class:`pgm.grammar.Grammar` and return a new grammar; the input is never changed.  Their
domains Ω_op (what each operator may act on) follow §4.5.2 and THESIS-NOTES:

* the start symbol is never merged, split or inserted;
* ``chunk`` takes any distinct contiguous subsequence of length ≥ 2 of any production and
  replaces every (non-overlapping, left-to-right) occurrence by a new nonterminal;
* ``insert`` takes nonterminals other than START with exactly one production and replaces every
  occurrence by that production;
* ``split`` takes nonterminals with ≥ 2 productions occurring ≥ 2 times across all productions;
* ``merge`` takes unordered pairs of nonterminals other than START that are *compatible* under
  the primitives' connectivity (first/last sets, §4.5.2).  After a merge, identical productions
  of one nonterminal become one and their probabilities add.

Three restrictions keep the space finite and parseable, each applied symmetrically to an
operator and its inverse so that the chain stays reversible: chunk does not take the whole
right-hand side of a nonterminal that has only one production (that would only add a unit
production ``B -> N``), and insert correspondingly does not take a nonterminal that is the sole
production of another; merge does not take pairs whose union would derive itself through unit
productions only (a unit cycle, infinitely many parse trees); insert does not take a
nonterminal whose production contains itself.

Compatibility.  The thesis compares unions of Con← over first(A) (and Con→ over last(A)).
pgm compares *intersections*: with I←(A) = ∩_{θ ∈ first(A)} Con←(θ) and I→(A) = ∩_{θ ∈ last(A)}
Con→(θ), A and B are compatible iff I←(A) = I←(B) and I→(A) = I→(B).  Every primitive that may
precede A in a connected grammar lies in I←(A), so equal intersections guarantee that the merged
nonterminal can start (and end) with any primitive of either part wherever either part was used
— the merge provably keeps the grammar connected, which equal unions do not (a test shows it).

Proposal programs (DESIGN.md "Inference is swappable").  :func:`proposal_program` returns a
Pyro callable whose sample sites are the operator (``"op"``, eq. 4.11) and that operator's random
choices; it returns a :class:`Move`.  The log-probability of its trace is q(G', op | G):
1/|Ω_merge| (4.13), 1/|Ω_chunk| (4.14), 1/|Ω_insert| (4.15), and for split
1/|Ω_split| · 2 / ((2^|R_A| - 2)(2^N_A - 2)) (4.12) — the program keeps the first production of A
in the first part, which removes the two-fold redundancy of the thesis' count exactly.
:func:`reverse_log_prob` scores the way back by conditioning the inverse operator's program on G'.
"""

from __future__ import annotations

import collections
import functools
import itertools
import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from torch.distributions import constraints

from pgm.connectivity import UNRESTRICTED, Connectivity
from pgm.errors import ConfigError
from pgm.grammar import Grammar, Production, _production, canonical_form, structure_token  # noqa: F401 (canonical_form re-exported)

OPERATORS = ("merge", "split", "chunk", "insert")
INVERSE = {"merge": "split", "split": "merge", "chunk": "insert", "insert": "chunk"}
Rhs = tuple[str, ...]


# ---------------------------------------------------------------------------------------------
# Connectivity of grammars (Connectivity itself lives in pgm.connectivity)
# ---------------------------------------------------------------------------------------------


def first_last_sets(grammar: Grammar) -> tuple[dict[str, frozenset], dict[str, frozenset]]:
    """first(A) and last(A): the terminals that can begin / end a sentence derived from A.

    The least fixed point of first(A) = ∪ over A's productions of first(rhs[0]) (first(t) = {t}
    for a terminal), and the same for last with rhs[-1]: each left side's distinct head (tail)
    symbols are collected once, then a work list propagates sets along the head (tail) edges
    only where one grew (:func:`symbol_sets`; a test compares it with the plain fixed point over
    all productions).  A grammar the incremental scorer has fitted carries the sets its
    relevance update solved with the same functions (``_symbol_sets``,
    :class:`inference.incremental._Relevance`); they are read from there."""
    rules = grammar.rules
    sets = grammar.__dict__.get("_symbol_sets")
    if sets is None:
        sets = symbol_sets(grammar)
    return {a: sets[a][0] for a in rules}, {a: sets[a][1] for a in rules}


def symbol_sets(grammar: Grammar) -> dict[str, tuple[frozenset, frozenset]]:
    """``{nonterminal: (first, last)}``: the terminals that can begin / end a sentence derived
    from it (least fixed point over the productions)."""
    sets: dict[str, tuple[frozenset, frozenset]] = {}
    _sets_over(grammar.nonterminal_index, grammar.rules, sets)
    return sets


def _sets_over(up, rules, sets) -> None:
    """First / last sets of the nonterminals in ``up`` (those of the others fixed in ``sets``),
    written into ``sets``: all of a grammar's nonterminals for :func:`symbol_sets`, those above
    a changed left side for the kept sets of :class:`inference.incremental._Relevance`."""
    first = {a: set() for a in up}
    last = {a: set() for a in up}
    up_first: dict = {a: set() for a in up}    # b -> {a : a -> b ...}
    up_last: dict = {a: set() for a in up}
    for a in up:
        fa, la = first[a], last[a]
        for p in rules[a]:
            x, y = p.rhs[0], p.rhs[-1]
            if x in up:
                up_first[x].add(a)
            elif x in sets:
                fa |= sets[x][0]
            else:
                fa.add(x)
            if y in up:
                up_last[y].add(a)
            elif y in sets:
                la |= sets[y][1]
            else:
                la.add(y)
    for table, upt in ((first, up_first), (last, up_last)):
        _close_upwards(table, upt, up)
    for a in up:
        sets[a] = (frozenset(first[a]), frozenset(last[a]))


def _close_upwards(table: dict, up: dict, symbols) -> None:
    """The least fixed point in place: each set of ``table`` takes in the sets of the symbols
    ``b`` it sits above (``a in up[b]``), starting from the non-empty sets of ``symbols``."""
    todo = [a for a in symbols if table[a]]
    while todo:
        b = todo.pop()
        tb = table[b]
        for a in up[b]:
            ta = table[a]
            if not tb <= ta:
                ta |= tb
                todo.append(a)


def is_connected(grammar: Grammar, connectivity: Connectivity) -> bool:
    """True iff every sentence of ``grammar`` joins only connectible primitives.

    For every production and every pair of adjacent symbols X Y, each terminal in last(X) must
    be connectible to each terminal in first(Y) (exact for grammars without useless symbols).
    """
    if connectivity.successors is None:
        return True
    first, last = first_last_sets(grammar)
    for p in grammar.productions:
        for x, y in zip(p.rhs, p.rhs[1:]):
            lx = last.get(x, {x})
            fy = first.get(y, {y})
            if not all(connectivity.connectible(a, b) for a in lx for b in fy):
                return False
    return True


# ---------------------------------------------------------------------------------------------
# Rule-set helpers
# ---------------------------------------------------------------------------------------------
def _rules(grammar: Grammar) -> dict[str, list[tuple[Rhs, float]]]:
    return {a: [(p.rhs, p.prob) for p in grammar.rules[a]] for a in grammar.nonterminals}


def _build(rules: Mapping[str, Sequence[tuple[Rhs, float]]], start: str) -> tuple[Grammar, bool]:
    """A grammar from ``rules`` (identical productions of one left side merged, probabilities
    added, each left side renormalised).  Returns ``(grammar, deduplicated)``."""
    groups: dict[str, list[Production]] = {}
    dedup = False
    for lhs, alts in rules.items():
        acc: dict[Rhs, float] = {}
        for rhs, p in alts:
            if rhs in acc:
                dedup = True
                acc[rhs] += p
            else:
                acc[rhs] = p
        total = math.fsum(acc.values())
        # the productions are the parent's (checked) with distinct right sides per left side:
        # the constructor's checks are skipped, its normalisation is kept (Grammar._from_groups)
        if acc:
            groups[lhs] = [_production(lhs, rhs if type(rhs) is tuple else tuple(rhs),
                                       float(p / total) if total > 0 else 1.0 / len(acc)) for rhs, p in acc.items()]
    return Grammar._from_groups(groups, start), dedup


def occurrences(grammar: Grammar, symbol: str) -> list[tuple[int, int]]:
    """Every ``(production index, position)`` where ``symbol`` occurs on a right-hand side."""
    return [(i, j) for i, p in enumerate(grammar.productions) for j, s in enumerate(p.rhs) if s == symbol]


def fresh_name(grammar: Grammar, taken: Sequence[str] = (), prefix: str = "N") -> str:
    """The first ``N1``, ``N2``, … that is neither a symbol of ``grammar`` nor in ``taken``."""
    used = set(grammar.nonterminals) | set(grammar.terminals) | set(taken)
    k = 1
    while f"{prefix}{k}" in used:
        k += 1
    return f"{prefix}{k}"


def _replace_seq(rhs: Rhs, seq: Rhs, name: str) -> Rhs:
    if seq[0] not in rhs:        # most right-hand sides of a large grammar: nothing to replace
        return rhs if type(rhs) is tuple else tuple(rhs)
    out: list[str] = []
    i, n = 0, len(seq)
    while i < len(rhs):
        if rhs[i:i + n] == seq:
            out.append(name)
            i += n
        else:
            out.append(rhs[i])
            i += 1
    return tuple(out)


def _unit_graph(grammar: Grammar) -> dict[str, set[str]]:
    g = {a: set() for a in grammar.nonterminals}
    for p in grammar.productions:
        if len(p.rhs) == 1 and p.rhs[0] in g:
            g[p.lhs].add(p.rhs[0])
    return g


def _unit_closure(graph: dict[str, set[str]], a: str) -> set[str]:
    """Nonterminals reachable from ``a`` through unit productions (``a`` included)."""
    stack, seen = [a], {a}
    while stack:
        for y in graph.get(stack.pop(), ()):
            if y not in seen:
                seen.add(y)
                stack.append(y)
    return seen


_CON_TABLES: dict = {}
"""(id(connectivity), terminal set) -> (connectivity, terminal set, Con← table, Con→ table): the
grammars of one chain share their terminals, so the tables are built once (bounded)."""


def _con_tables(connectivity: Connectivity, universe, memo: bool = False) -> tuple:
    """The terminal set and Con←(t), Con→(t) within it for each terminal ``t`` of ``universe``
    (and with ``memo=True`` a dict for the intersections of these over sets of terminals, shared
    by the grammars with this connectivity and terminal set)."""
    full = frozenset(universe)
    hit = _CON_TABLES.get((id(connectivity), full))
    if hit is None or hit[0] is not connectivity:
        if len(_CON_TABLES) > 64:
            _CON_TABLES.clear()
        hit = _CON_TABLES[(id(connectivity), full)] = (
            connectivity, full, {t: connectivity.con_prev(t, full) for t in full},
            {t: connectivity.con_next(t, full) for t in full}, {})
    return (full, hit[2], hit[3], hit[4]) if memo else (full, hit[2], hit[3])


def _compat_signatures(grammar: Grammar, nts, connectivity: Connectivity) -> dict:
    """(I←(first A), I→(last A)) per nonterminal: equal signatures = compatible (module doc)."""
    first, last = first_last_sets(grammar)
    full, prev, nxt, memo = _con_tables(connectivity, grammar.terminals, memo=True)

    def inter(terms, table, side):
        key = (side, terms)
        out = memo.get(key)
        if out is None:
            out = full
            for t in terms:
                out = out & table[t]
            if len(memo) >= 4096:
                memo.clear()
            memo[key] = out
        return out

    return {a: (inter(first[a], prev, 0), inter(last[a], nxt, 1)) for a in nts}


def _unit_reaches(graph: dict[str, set[str]], a: str, b: str) -> bool:
    stack, seen = [a], {a}
    while stack:
        x = stack.pop()
        if x == b:
            return True
        for y in graph.get(x, ()):
            if y not in seen:
                seen.add(y)
                stack.append(y)
    return False


# ---------------------------------------------------------------------------------------------
# Domains
# ---------------------------------------------------------------------------------------------
class Domains:
    """Ω_op for one grammar (ordered, so that an index names an element): ``merge``, ``split``,
    ``chunk``, ``insert``.

    ``chunk`` may be given as a function that makes it, with ``chunk_any`` (whether it has an
    element): it is then made on first use.  An MH step asks every proposed grammar which
    operators apply (:meth:`nonempty`), but needs its Ω_chunk itself only when chunk is drawn
    from it or an insert is undone at it, and enumerating the spans of long right-hand sides is
    most of the domains' cost."""

    __slots__ = ("merge", "split", "insert", "_chunk", "_chunk_fn", "_chunk_any")

    def __init__(self, merge, split, chunk, insert, *, chunk_any: bool | None = None):
        self.merge, self.split, self.insert = merge, split, insert
        if callable(chunk):
            if chunk_any is None:
                raise ConfigError("a chunk domain given as a function needs chunk_any")
            self._chunk, self._chunk_fn, self._chunk_any = None, chunk, bool(chunk_any)
        else:
            self._chunk, self._chunk_fn, self._chunk_any = chunk, None, len(chunk) > 0

    @property
    def chunk(self):
        if self._chunk_fn is not None:
            self._chunk, self._chunk_fn = self._chunk_fn(), None
        return self._chunk

    def size(self, op: str) -> int:
        return len(getattr(self, op))

    def nonempty(self, op: str) -> bool:
        """``size(op) > 0``, without making a deferred Ω_chunk."""
        return self._chunk_any if op == "chunk" else len(getattr(self, op)) > 0

    def _fields(self):
        return self.merge, self.split, self.chunk, self.insert

    def __eq__(self, other):
        return isinstance(other, Domains) and self._fields() == other._fields()

    def __hash__(self):
        return hash(self._fields())

    def __repr__(self) -> str:
        return "Domains(merge={!r}, split={!r}, chunk={!r}, insert={!r})".format(*self._fields())


ENUMERATED_SPANS = 20_000
"""Above this many chunkable spans (Σ over productions of ~|r|²/2) Ω_chunk is not enumerated:
the chunk program draws a span uniformly instead (:class:`SampledChunks`)."""


class SampledChunks:
    """Ω_chunk of a grammar with long right-hand sides, never enumerated (memory O(|G|)).

    Enumerating every distinct subsequence of a production of n symbols stores O(n³) symbols
    (400 symbols: 0.7 GB).  Instead the chunk program draws one *span* uniformly among all
    chunkable spans (i, j) of all productions (j − i ≥ 2; not the whole right-hand side of a rule
    set with one production) and chunks the subsequence it covers; the probability of chunking a
    sequence is the fraction of spans that cover it, q = #spans(seq) / #spans.  This proposal
    depends only on the current grammar, so MH stays valid (the reverse move is scored the same
    way at G').  Used by :func:`domains` when the number of spans exceeds ``ENUMERATED_SPANS``;
    small grammars keep the thesis' uniform choice over distinct subsequences (eq. 4.14).
    """

    def __init__(self, grammar: Grammar):
        self.grammar = grammar
        rows, counts = [], []
        for a in grammar.nonterminals:
            single = len(grammar.rules[a]) == 1
            for p in grammar.rules[a]:
                n = len(p.rhs)
                c = n * (n - 1) // 2 - (1 if single and n >= 2 else 0)
                if c > 0:
                    rows.append((p.rhs, single))
                    counts.append(c)
        self.rows, self.counts = rows, counts
        self.total = sum(counts)

    def __len__(self) -> int:
        return self.total

    def span(self, k: int) -> Rhs:
        """The subsequence of the k-th span (spans ordered by production, start, then end)."""
        for (r, single), c in zip(self.rows, self.counts):
            if k < c:
                n = len(r)
                for i in range(n - 1):
                    m = n - i - 1 - (1 if single and i == 0 else 0)
                    if k < m:
                        return r[i:i + 2 + k]
                    k -= m
            k -= c
        raise IndexError("span index out of range")

    def n_spans(self, seq: Rhs) -> int:
        """How many chunkable spans cover exactly ``seq``."""
        seq, m, out = tuple(seq), len(seq), 0
        if m < 2:
            return 0
        for r, single in self.rows:
            for i in range(len(r) - m + 1):
                if r[i:i + m] == seq and not (single and m == len(r)):
                    out += 1
        return out

    def __contains__(self, seq) -> bool:
        return self.n_spans(seq) > 0

    def __iter__(self):
        """Distinct subsequences of 2 to 8 symbols (a bounded sample of Ω_chunk, for the beam)."""
        seen: dict[Rhs, None] = {}
        for r, single in self.rows:
            for m in range(2, min(len(r), 8) + 1):
                for i in range(len(r) - m + 1):
                    if not (single and m == len(r)):
                        seen.setdefault(r[i:i + m], None)
        return iter(seen)


class SpanChoice(dist.TorchDistribution):
    """The chunk site over a :class:`SampledChunks` domain: the value is a span index; its
    log-probability is that of the *sequence* the span covers (all its spans together)."""

    arg_constraints = {}
    support = constraints.nonnegative_integer
    has_enumerate_support = False

    def __init__(self, chunks: SampledChunks, validate_args=None):
        self.chunks = chunks
        super().__init__(torch.Size(), torch.Size(), validate_args=False)

    def sample(self, sample_shape=torch.Size()):
        return torch.randint(self.chunks.total, tuple(sample_shape))

    def log_prob(self, value):
        k = int(value)
        if not 0 <= k < self.chunks.total:
            return torch.tensor(-math.inf, dtype=torch.float64)
        n = self.chunks.n_spans(self.chunks.span(k))
        return torch.tensor(math.log(n / self.chunks.total), dtype=torch.float64)

    def index(self, seq: Rhs) -> int | None:
        """A span index covering ``seq`` (``None`` if none does)."""
        seq, m, offset = tuple(seq), len(seq), 0
        for (r, single), c in zip(self.chunks.rows, self.chunks.counts):
            n = len(r)
            for i in range(n - m + 1):
                if r[i:i + m] == seq and not (single and m == n):
                    before = sum(n - x - 1 for x in range(i)) - (1 if single and i > 0 else 0)
                    return offset + before + (m - 2)
            offset += c
        return None


ENUMERATED_PAIRS = 20_000
"""Above this many candidate pairs (Σ over compatibility groups of n(n-1)/2) Ω_merge is not
enumerated: :class:`MergePairs` indexes the same ordered pairs arithmetically."""


class MergePairs:
    """Ω_merge without its list: the pairs ``(a, b)`` of one compatibility group, ``a`` before
    ``b``, less the unit-closure exclusions, in the order of the enumerated tuple (by the position
    of ``a``, then of ``b``, among the nonterminals).  ``len``, indexing, ``in``, ``index`` and
    iteration as for that tuple; memory O(nonterminals + exclusions) instead of O(n²) (a
    least-general grammar of 1,000 sequences has 499,500 pairs)."""

    def __init__(self, nts, groups, closure):
        import bisect

        self._bisect = bisect.bisect_right
        order = {a: i for i, a in enumerate(nts)}
        self._group, self._pos, self._skip = {}, {}, {}
        for g in groups:
            g = sorted(g, key=order.__getitem__)
            for k, a in enumerate(g):
                self._group[a], self._pos[a] = g, k
        if closure is not None:
            for a in nts:
                for b in closure[a]:
                    if b != a and b in self._group and self._group[b] is self._group[a]:
                        x, y = (a, b) if order[a] < order[b] else (b, a)
                        self._skip.setdefault(x, set()).add(self._pos[y])
        self._skip = {a: sorted(s) for a, s in self._skip.items()}
        self._nts = list(nts)
        self._rank = order
        cum, total = [], 0
        for a in self._nts:
            g = self._group.get(a)
            n = 0 if g is None else len(g) - self._pos[a] - 1 - len(self._skip.get(a, ()))
            total += n
            cum.append(total)
        self._cum, self.total = cum, total

    def __len__(self) -> int:
        return self.total

    def __getitem__(self, i: int) -> tuple[str, str]:
        i = int(i)
        if i < 0:
            i += self.total
        if not 0 <= i < self.total:
            raise IndexError("merge pair index out of range")
        r = self._bisect(self._cum, i)
        a = self._nts[r]
        k = i - (self._cum[r - 1] if r else 0)
        pos = self._pos[a] + 1 + k
        for s in self._skip.get(a, ()):   # sorted excluded positions: step over those at or before
            if s <= pos:
                pos += 1
        return a, self._group[a][pos]

    def __contains__(self, pair) -> bool:
        a, b = pair
        g = self._group.get(a)
        return (g is not None and self._group.get(b) is g and self._pos[a] < self._pos[b]
                and self._pos[b] not in self._skip.get(a, ()))

    def index(self, pair) -> int:
        if pair not in self:
            raise ValueError(f"{pair!r} is not a merge candidate")
        a, b = pair
        r = self._rank[a]
        before = self._cum[r - 1] if r else 0
        skipped = sum(1 for s in self._skip.get(a, ()) if s < self._pos[b])
        return before + self._pos[b] - self._pos[a] - 1 - skipped

    def __iter__(self):
        for a in self._nts:
            g = self._group.get(a)
            if g is None:
                continue
            skip = set(self._skip.get(a, ()))
            for k in range(self._pos[a] + 1, len(g)):
                if k not in skip:
                    yield a, g[k]


def compatible(grammar: Grammar, a: str, b: str, connectivity: Connectivity) -> bool:
    """Whether ``a`` and ``b`` may be merged without breaking connectivity (intersection form, see module doc)."""
    if connectivity.successors is None:
        return True
    sig = _compat_signatures(grammar, (a, b), connectivity)
    return sig[a] == sig[b]


_SPANS: dict = {}
"""(rhs, sole production) -> its chunkable spans (shared by the grammars of a chain, whose
moves leave most right-hand sides as they are; bounded by the symbols it holds,
:data:`SPAN_CACHE_SYMBOLS`)."""
SPAN_CACHE_SYMBOLS = 2_000_000
_span_symbols = [0]


def _rhs_spans(r: Rhs, single: bool) -> list[Rhs]:
    """The subsequences r[i:j], j - i >= 2, by start then end; not the whole of ``r`` when it is
    its left side's only production."""
    hit = _SPANS.get((r, single))
    if hit is None:
        n = len(r)
        hit = [r[i:j] for i in range(n - 1) for j in range(i + 2, n + 1) if not (single and i == 0 and j == n)]
        size = n * (n + 1) * (n + 2) // 6 - n     # symbols in all spans of length >= 2
        if _span_symbols[0] + size > SPAN_CACHE_SYMBOLS:
            _SPANS.clear()
            _span_symbols[0] = 0
        _SPANS[(r, single)] = hit
        _span_symbols[0] += size
    return hit


def _chunk_spans(grammar: Grammar) -> tuple[Rhs, ...]:
    """Ω_chunk enumerated: the distinct spans in order of first appearance (left side,
    production, start, end)."""
    return tuple(dict.fromkeys(itertools.chain.from_iterable(
        _rhs_spans(p.rhs, len(prods) == 1) for prods in grammar.rules.values() for p in prods)))


def domains(grammar: Grammar, connectivity: Connectivity = UNRESTRICTED) -> Domains:
    """Ω_merge, Ω_split, Ω_chunk and Ω_insert of ``grammar`` (module doc for the exact rules)."""
    start = grammar.start
    rules = grammar.rules
    nts = [a for a in grammar.nonterminals if a != start]
    # one pass over the rule sets: occurrences of each symbol, the unit graph, the bodies of
    # sole unit productions, the number of chunkable spans
    counts = collections.Counter(itertools.chain.from_iterable(p.rhs for p in grammar.productions))
    sole = set()
    units: dict[str, set[str]] = {}
    total = 0
    for a, prods in rules.items():
        single = len(prods) == 1
        for p in prods:
            n = len(p.rhs)
            if n == 1:
                if single:
                    sole.add(p.rhs[0])
                if p.rhs[0] in rules:
                    units.setdefault(a, set()).add(p.rhs[0])
            else:
                total += n * (n - 1) // 2 - (1 if single else 0)
    split = tuple(a for a in nts if len(rules[a]) >= 2 and counts[a] >= 2)
    insert = tuple(a for a in nts if len(rules[a]) == 1 and a not in rules[a][0].rhs and a not in sole)
    # the distinct spans are listed on first use (Domains); a sampled domain is made now
    chunk = functools.partial(_chunk_spans, grammar) if total <= ENUMERATED_SPANS else SampledChunks(grammar)
    closure = {a: _unit_closure(units, a) for a in nts} if units else None
    if connectivity.successors is None:
        groups = [nts]
    else:
        sig = _compat_signatures(grammar, nts, connectivity)
        by_sig: dict = {}
        for a in nts:
            by_sig.setdefault(sig[a], []).append(a)
        groups = list(by_sig.values())
    order = {a: i for i, a in enumerate(nts)}
    if sum(len(g) * (len(g) - 1) // 2 for g in groups) > ENUMERATED_PAIRS:
        return Domains(MergePairs(nts, groups, closure), split, chunk, insert, chunk_any=total > 0)
    merge = []
    for group in groups:
        for i, a in enumerate(group):
            for b in group[i + 1:]:
                if closure is not None and (b in closure[a] or a in closure[b]):
                    continue
                merge.append((a, b))
    merge.sort(key=lambda pr: (order[pr[0]], order[pr[1]]))
    return Domains(tuple(merge), split, chunk, insert, chunk_any=total > 0)


# ---------------------------------------------------------------------------------------------
# The operators (deterministic given their choices)
# ---------------------------------------------------------------------------------------------
def merge(grammar: Grammar, a: str, b: str, name: str | None = None) -> tuple[Grammar, bool]:
    """Merge nonterminals ``a`` and ``b`` into ``name`` (R = R_a ∪ R_b, every occurrence renamed).

    Returns ``(grammar, deduplicated)``; ``deduplicated`` tells whether identical productions were
    joined (then no split can give the input back exactly).  The merged rule's parameters are
    the average of the two parts' (they are re-estimated by the search anyway).
    """
    if a == b or grammar.start in (a, b):
        raise ConfigError(f"cannot merge {a!r} and {b!r}")
    name = name or fresh_name(grammar)
    ren = {a: name, b: name}
    rules: dict[str, list[tuple[Rhs, float]]] = {}
    for lhs, alts in _rules(grammar).items():
        new_lhs = ren.get(lhs, lhs)
        bucket = rules.setdefault(new_lhs, [])
        bucket.extend((rhs if a not in rhs and b not in rhs else tuple(ren.get(s, s) for s in rhs), p)
                      for rhs, p in alts)
    return _build(rules, grammar.start)


def split(grammar: Grammar, a: str, production_mask: Sequence[bool], occurrence_mask: Sequence[bool],
          names: tuple[str, str] | None = None) -> Grammar:
    """Split ``a`` into two nonterminals.

    ``production_mask[i]`` (one per production of ``a``) sends production i to the second part;
    ``occurrence_mask[k]`` (one per entry of :func:`occurrences`) replaces occurrence k by the
    second part.  Both parts must receive at least one production and one occurrence.
    """
    prods = grammar.rules[a]
    occ = occurrences(grammar, a)
    pm, om = [bool(x) for x in production_mask], [bool(x) for x in occurrence_mask]
    if len(pm) != len(prods) or len(om) != len(occ):
        raise ConfigError("split masks do not match the productions/occurrences of " + repr(a))
    if all(pm) or not any(pm) or all(om) or not any(om):
        raise ConfigError("a split must give both parts a production and an occurrence")
    if names is None:
        n1 = fresh_name(grammar)
        names = (n1, fresh_name(grammar, (n1,)))
    occ_set = {pos: second for pos, second in zip(occ, om)}
    place = {q.rhs: k for k, q in enumerate(prods)}      # right sides are distinct within a rule
    rules: dict[str, list[tuple[Rhs, float]]] = {}
    for i, p in enumerate(grammar.productions):
        rhs = p.rhs if a not in p.rhs else tuple(
            (names[1] if occ_set[(i, j)] else names[0]) if s == a else s for j, s in enumerate(p.rhs))
        if p.lhs == a:
            k = place[p.rhs]
            lhs = names[1] if pm[k] else names[0]
        else:
            lhs = p.lhs
        rules.setdefault(lhs, []).append((rhs, p.prob))
    return _build(rules, grammar.start)[0]


def chunk(grammar: Grammar, seq: Sequence[str], name: str | None = None) -> Grammar:
    """Create ``name -> seq`` and replace every occurrence of ``seq`` (left to right, non-overlapping)."""
    seq = tuple(seq)
    if len(seq) < 2:
        raise ConfigError("chunk needs a subsequence of length >= 2")
    name = name or fresh_name(grammar)
    rules = {lhs: [(_replace_seq(rhs, seq, name), p) for rhs, p in alts] for lhs, alts in _rules(grammar).items()}
    rules[name] = [(seq, 1.0)]
    return _build(rules, grammar.start)[0]


def _write_out(rhs: Rhs, a: str, body: Rhs) -> Rhs:
    """``rhs`` with every occurrence of ``a`` replaced by ``body`` (what insert does to a
    right-hand side)."""
    return tuple([x for s in rhs for x in (body if s == a else (s,))])


def insert(grammar: Grammar, a: str) -> tuple[Grammar, bool]:
    """Replace every occurrence of ``a`` (which has one production) by its right-hand side; drop ``a``.

    Returns ``(grammar, deduplicated)``.
    """
    if a == grammar.start or len(grammar.rules[a]) != 1:
        raise ConfigError(f"cannot insert {a!r}")
    body = grammar.rules[a][0].rhs
    rules: dict[str, list[tuple[Rhs, float]]] = {}
    for lhs, alts in _rules(grammar).items():
        if lhs == a:
            continue
        rules[lhs] = [(rhs if a not in rhs else _write_out(rhs, a, body), p) for rhs, p in alts]
    return _build(rules, grammar.start)


# ---------------------------------------------------------------------------------------------
# Grammars up to renaming of nonterminals: the canonical form lives in pgm.grammar
# ---------------------------------------------------------------------------------------------
def isomorphic_structure(g1: Grammar, g2: Grammar) -> bool:
    """Same rule structure up to renaming nonterminals (parameters ignored)."""
    return canonical_form(g1)[0] == canonical_form(g2)[0]


# ---------------------------------------------------------------------------------------------
# A uniform distribution over subsets, for the split program's choices
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=4096)
def _subset_log_count(n: int, min_size: int, max_size: int) -> float:
    """log of the number of subsets of ``n`` items with ``min_size`` to ``max_size`` members."""
    if not 0 <= min_size <= max_size <= n:
        raise ConfigError(f"empty subset range [{min_size}, {max_size}] of {n}")
    return math.log(sum(math.comb(n, k) for k in range(min_size, max_size + 1)))


class UniformSubset(dist.TorchDistribution):
    """Uniform over bool vectors of length ``n`` with between ``min_size`` and ``max_size`` True entries."""

    arg_constraints = {}
    support = constraints.boolean
    has_enumerate_support = False

    def __init__(self, n: int, min_size: int, max_size: int, validate_args=None):
        self.n, self.min_size, self.max_size = int(n), int(min_size), int(max_size)
        if not 0 <= self.min_size <= self.max_size <= self.n:
            raise ConfigError(f"empty subset range [{min_size}, {max_size}] of {n}")
        self._log_count = _subset_log_count(self.n, self.min_size, self.max_size)
        super().__init__(torch.Size(), torch.Size([self.n]), validate_args=validate_args)

    def sample(self, sample_shape=torch.Size()):
        if sample_shape != torch.Size():
            raise NotImplementedError("UniformSubset draws one subset at a time")
        while True:
            x = torch.rand(self.n) < 0.5
            k = int(x.sum())
            if self.min_size <= k <= self.max_size:
                return x

    def log_prob(self, value):
        k = int(torch.as_tensor(value).sum())
        ok = value.shape[-1] == self.n and self.min_size <= k <= self.max_size
        return torch.tensor(-self._log_count if ok else -math.inf, dtype=torch.float64)


# ---------------------------------------------------------------------------------------------
# Proposal programs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Move:
    """One proposal: the operator, its choice, the new grammar and what the reverse needs."""

    op: str
    choice: object
    grammar: Grammar
    created: tuple[str, ...] = ()   # new nonterminal names in ``grammar``
    removed: tuple[str, ...] = ()   # nonterminals of the old grammar that are gone
    exact_inverse: bool = True      # False when the inverse operator cannot give the input back
                                    # (identical productions were joined; an insert whose body
                                    # occurs elsewhere too)
    raw: dict = field(default_factory=dict, compare=False)


@dataclass
class ProposalSpace:
    """Operator weights η_op, connectivity and a domain cache shared by the programs."""

    weights: Mapping[str, float] = field(default_factory=lambda: {op: 1.0 for op in OPERATORS})
    connectivity: Connectivity = UNRESTRICTED
    _cache: dict = field(default_factory=dict, repr=False)
    _op_tables: dict = field(default_factory=dict, repr=False)
    _moves: dict = field(default_factory=dict, repr=False)
    _reverse: dict = field(default_factory=dict, repr=False)    # mh_step's reverse log q per move
    _own: dict = field(default_factory=dict, repr=False)        # structure token -> its domains

    def __post_init__(self):
        unknown = set(self.weights) - set(OPERATORS)
        if unknown:
            raise ConfigError(f"unknown operator(s) {sorted(unknown)}; operators are {', '.join(OPERATORS)}")
        self.weights = {op: float(self.weights.get(op, 0.0)) for op in OPERATORS}
        if any(w < 0 or not math.isfinite(w) for w in self.weights.values()):
            raise ConfigError("operator weights must be finite and non-negative")

    def domains(self, grammar: Grammar) -> Domains:
        # the same grammar object is asked for several times per step (proposal, op
        # probabilities, reverse move): an identity check first; then a cache keyed by the
        # grammar's value (equal grammars share their domains, in the order of the first one
        # stored; the grammar memoises its hash)
        last = self._cache.get("last")
        if last is not None and last[0] is grammar:
            return last[1]
        d = self._cache.get(grammar)
        if d is None:
            if len(self._cache) > 256:
                self._cache.clear()
            d = self._cache[grammar] = self._own_domains(grammar)
        self._cache["last"] = (grammar, d)
        return d

    def _own_domains(self, grammar: Grammar) -> Domains:
        """``domains(grammar, connectivity)``, computed once per structure token
        (:func:`pgm.grammar.structure_token`): the domains are a function of the start symbol and
        the productions in their order alone, and the fitted copy that becomes the chain's
        state after an accept shares the token of the proposal whose domains the reverse move
        computed (its probabilities differ, so the value cache above does not find it)."""
        token = structure_token(grammar)
        own = self._own
        d = own.get(token)
        if d is None:
            if len(own) > 256:
                own.clear()
            d = own[token] = domains(grammar, self.connectivity)
        return d

    def op_probs(self, grammar: Grammar) -> torch.Tensor:
        """p(op | G, η) (eq. 4.11): η_op (1 - δ_|Ω_op|) normalised; all zero if no operator applies."""
        d = self.domains(grammar)
        w = torch.tensor([self.weights[op] * d.nonempty(op) for op in OPERATORS], dtype=torch.float64)
        return w

    def op_table(self, grammar: Grammar) -> "OpTable | None":
        """The ``op`` site of ``grammar``'s program, computed once per set of applicable
        operators (``None`` if none applies); see :class:`OpTable`."""
        d = self.domains(grammar)
        key = tuple(d.nonempty(op) for op in OPERATORS)
        tables = self._op_tables
        if key not in tables:
            w = torch.tensor([self.weights[op] * on for op, on in zip(OPERATORS, key)], dtype=torch.float64)
            tables[key] = OpTable(w) if float(w.sum()) > 0 else None
        return tables[key]


class OpTable:
    """The operator site of a proposal program for one weight vector ``w`` (eq. 4.11): the
    program's ``Categorical(probs=w / w.sum())``, its 2-D probabilities (what its ``sample`` hands
    to ``torch.multinomial``) and its log-probability of each operator as a float (what its
    ``log_prob`` returns).  Built by that distribution itself, so a compiled draw and a compiled
    log q are the traced program's to the last bit."""

    def __init__(self, w: torch.Tensor):
        self.w = w
        self.site = dist.Categorical(probs=w / w.sum(), validate_args=False)
        self.probs_2d = self.site.probs.reshape(-1, len(OPERATORS))
        self.log_probs = tuple(float(self.site.log_prob(torch.tensor(k))) for k in range(len(OPERATORS)))
        self._probs = self.probs_2d[0].tolist()
        self.weights = tuple(w.tolist())                # float(w[k]) without indexing a tensor
        self._q = torch.empty_like(self.probs_2d)      # the exponential draws land here
        self._q_row = self._q[0]

    def draw(self, generator: torch.Generator | None) -> torch.Tensor:
        """The site's ``sample()``: ``torch.multinomial(probs_2d, 1, True)``, whose one-sample
        path is argmax(p / q) with q ~ Exp(1) drawn by ``exponential_`` into a tensor like
        ``probs_2d`` (Gumbel-max); the same exponential draw is made here and the argmax taken
        over floats (the same IEEE quotients; a NaN counts as the maximum, as in
        ``torch.argmax``), without multinomial's argument checks, which cost most of its time.
        The compiled-path test pins this to ``torch.multinomial`` draw for draw."""
        self._q.exponential_(1, generator=generator)      # the values multinomial would draw
        q = self._q_row.tolist()
        ratios = [p / x if x != 0.0 else (math.inf if p > 0 else math.nan) for p, x in zip(self._probs, q)]
        best = 0
        for k, r in enumerate(ratios):
            if r != r:
                best = k
                break
            if r > ratios[best]:
                best = k
        return torch.scalar_tensor(best, dtype=torch.long)     # what torch.tensor(best) makes, sooner


def _program_body(grammar: Grammar, space: ProposalSpace, sample, memo: dict | None = None):
    """The proposal program with its sample statements abstracted: ``sample(name, kind, arg)``
    returns the site's value, with ``kind`` one of ``"op"`` (``arg``: the :class:`OpTable`),
    ``"uniform"`` (``arg``: the domain size), ``"subset"`` (``arg``: ``(n, min, max)``) or
    ``"span"`` (``arg``: a :class:`SampledChunks`).  :func:`proposal_program` runs it with
    ``pyro.sample``; :func:`propose_compiled` with direct draws from a generator.

    ``memo``: moves already made from this grammar object, keyed by what the choices select
    (the pair, the nonterminal and masks, the sequence) — a move is a function of the grammar
    and of those alone, so a repeated choice returns the same :class:`Move` (and its grammar
    object) instead of building it again; the draws are made all the same."""
    d = space.domains(grammar)
    table = space.op_table(grammar)
    if table is None:
        return None
    op = OPERATORS[int(sample("op", "op", table))]
    if op == "merge":
        a, b = d.merge[int(sample("merge.pair", "uniform", d.size("merge")))]
        key = ("merge", a, b)
    elif op == "split":
        a = d.split[int(sample("split.nonterminal", "uniform", d.size("split")))]
        n_prod = len(grammar.rules[a])
        n_occ = len(occurrences(grammar, a))
        rest = sample("split.productions", "subset", (n_prod - 1, 1, n_prod - 1))
        occ = sample("split.occurrences", "subset", (n_occ, 1, n_occ - 1))
        pm = (False,) + tuple(bool(x) for x in rest.tolist())
        om = tuple(bool(x) for x in occ.tolist())
        key = ("split", a, pm, om)
    elif op == "chunk":
        if isinstance(d.chunk, SampledChunks):
            seq = d.chunk.span(int(sample("chunk.sequence", "span", d.chunk)))
        else:
            seq = d.chunk[int(sample("chunk.sequence", "uniform", d.size("chunk")))]
        key = ("chunk", seq)
    else:
        a = d.insert[int(sample("insert.nonterminal", "uniform", d.size("insert")))]
        key = ("insert", a)
    if memo is not None:
        move = memo.get(key)
        if move is None:
            move = memo[key] = _make_move(grammar, key)
        return move
    return _make_move(grammar, key)


def _make_move(grammar: Grammar, key: tuple) -> Move:
    """The move selected by ``key`` (see :func:`_program_body`)."""
    op = key[0]
    if op == "merge":
        _, a, b = key
        name = fresh_name(grammar)
        g2, dedup = merge(grammar, a, b, name)
        raw = {"n_productions": len(grammar.rules[a]) + len(grammar.rules[b]),
               "n_occurrences": len(occurrences(grammar, a)) + len(occurrences(grammar, b))}
        return Move("merge", (a, b), g2, (name,), (a, b), not dedup, raw)
    if op == "split":
        _, a, pm, om = key
        n1 = fresh_name(grammar)
        names = (n1, fresh_name(grammar, (n1,)))
        g2 = split(grammar, a, list(pm), list(om), names)
        return Move("split", (a, pm, om), g2, names, (a,))
    if op == "chunk":
        seq = key[1]
        name = fresh_name(grammar)
        g2 = chunk(grammar, seq, name)
        g2.__dict__["_move_origin"] = (grammar.productions, structure_token(grammar), "chunk", seq, name)
        sets = grammar.__dict__.get("_symbol_sets")
        if sets is not None:
            # chunk keeps every nonterminal's language: the parent's first / last sets, and
            # those of seq's ends for the new one (first_last_sets reads them)
            sets = dict(sets)
            x, y = seq[0], seq[-1]
            sets[name] = (sets[x][0] if x in sets else frozenset((x,)), sets[y][1] if y in sets else frozenset((y,)))
            g2.__dict__["_symbol_sets"] = sets
        return Move("chunk", seq, g2, (name,))
    a = key[1]
    g2, dedup = insert(grammar, a)
    body = grammar.rules[a][0].rhs
    # where the move's grammar comes from: the incremental scorer maps the parent's parse counts
    # through a chunk or insert instead of parsing (IncrementalScorer._derived_counts)
    g2.__dict__["_move_origin"] = (grammar.productions, structure_token(grammar), "insert", body, a)
    sets = grammar.__dict__.get("_symbol_sets")
    if sets is not None:           # insert keeps the other nonterminals' languages too
        g2.__dict__["_symbol_sets"] = {x: v for x, v in sets.items() if x != a}
    return Move("insert", a, g2, (), (a,), not dedup and _chunk_restores(g2, body, a, grammar), {"body": body})


def _pyro_site(name: str, kind: str, arg):
    """A sample statement of the traced program (the site distributions of the module doc)."""
    if kind == "op":
        fn = dist.Categorical(probs=arg.w / arg.w.sum(), validate_args=False)
    elif kind == "uniform":
        fn = _uniform(arg)
    elif kind == "subset":
        fn = UniformSubset(*arg)
    else:
        fn = SpanChoice(arg)
    return pyro.sample(name, fn)


def proposal_program(grammar: Grammar, space: ProposalSpace):
    """The Pyro program of q(G', op | G); returns a :class:`Move` (or ``None`` if no operator applies).

    Sites: ``op`` (eq. 4.11) and then ``merge.pair`` | ``split.nonterminal``,
    ``split.productions``, ``split.occurrences`` | ``chunk.sequence`` | ``insert.nonterminal``.
    :func:`propose_compiled` runs the same program without Pyro.
    """

    def program():
        return _program_body(grammar, space, _pyro_site)

    return program


def _chunk_restores(new: Grammar, body: Rhs, name: str, old: Grammar) -> bool:
    """Whether chunking ``body`` back into ``name`` turns ``new`` into ``old`` exactly: an insert
    has no exact inverse when its body also occurs elsewhere in ``new`` (chunk replaces every
    occurrence) or is a single symbol (chunk needs two)."""
    if len(body) < 2:
        return False
    back = [(p.lhs, _replace_seq(p.rhs, body, name)) for p in new.productions] + [(name, body)]
    return len(back) == len(old.productions) and set(back) == {p.key for p in old.productions}


class UniformChoice(dist.TorchDistribution):
    """Uniform over the indices 0..n-1 (a light Categorical with equal probabilities)."""

    arg_constraints = {}
    has_enumerate_support = False

    def __init__(self, n: int, validate_args=None):
        self.n = int(n)
        self._lp = -math.log(self.n)
        super().__init__(torch.Size(), torch.Size(), validate_args=False)

    @property
    def support(self):
        return constraints.integer_interval(0, self.n - 1)

    def sample(self, sample_shape=torch.Size()):
        return torch.randint(self.n, tuple(sample_shape))

    def log_prob(self, value):
        v = int(value)
        return torch.tensor(self._lp if 0 <= v < self.n else -math.inf, dtype=torch.float64)


def _uniform(n: int) -> UniformChoice:
    return UniformChoice(n)


def propose(grammar: Grammar, space: ProposalSpace) -> tuple[Move | None, float]:
    """Run the proposal program once: ``(move, log q(G', op | G))`` from its trace."""
    move, lq, _ = propose_traced(grammar, space)
    return move, lq


def propose_traced(grammar: Grammar, space: ProposalSpace) -> tuple[Move | None, float, dict]:
    """:func:`propose` plus the trace's choices ``{site: value}`` (which, passed to
    :func:`log_prob_of_choice`, replay the same move).

    Pyro's sample statements draw from torch's global random state; callers that own a
    ``torch.Generator`` run this under :func:`generator_as_global_rng`."""
    tr = poutine.trace(proposal_program(grammar, space)).get_trace()
    move = tr.nodes["_RETURN"]["value"]
    if move is None:
        return None, -math.inf, {}
    choices = {name: site["value"] for name, site in tr.nodes.items() if site["type"] == "sample"}
    return move, _log_prob_sum(tr), choices


MOVE_MEMO_GRAMMARS = 64
""":func:`propose_compiled` remembers the moves made from this many grammar objects (an MH chain
proposes again and again from its current grammar while it rejects)."""


def propose_compiled(grammar: Grammar, space: ProposalSpace,
                     generator: torch.Generator | None = None) -> tuple[Move | None, float, dict]:
    """:func:`propose_traced` without Pyro: the program of :func:`proposal_program` run with
    each sample statement replaced by the draw its distribution's ``sample`` makes, taken from
    ``generator`` (``None``: torch's global stream) — ``torch.multinomial`` for the operator,
    ``torch.randint`` for a uniform index or span, ``torch.rand(n) < 0.5`` until the size fits
    for a subset — and its log-probability as a float.  Under ``generator_as_global_rng(g)`` the
    traced program draws the same numbers from the same stream, so both return the same move,
    the same choices and the same log q to the last bit (a test checks this over many seeds
    and grammars); this one skips the trace, the distribution objects and the swap of torch's
    global state."""
    if generator is not None and generator.device.type != "cpu":
        raise ConfigError("the proposal programs need a CPU torch.Generator")
    choices: dict = {}
    log_q = [0.0]

    def sample(name, kind, arg):
        if kind == "op":
            value = arg.draw(generator)
            lp = arg.log_probs[int(value)]
        elif kind == "uniform":
            value = torch.randint(arg, (), generator=generator)
            lp = -math.log(arg)
        elif kind == "subset":
            n, lo, hi = arg
            lp = -_subset_log_count(n, lo, hi)
            while True:
                value = torch.rand(n, generator=generator) < 0.5
                if lo <= int(value.sum()) <= hi:
                    break
        else:
            value = torch.randint(arg.total, (), generator=generator)
            lp = math.log(arg.n_spans(arg.span(int(value))) / arg.total)
        choices[name] = value
        log_q[0] = log_q[0] + lp
        return value

    moves = space._moves
    entry = moves.get(id(grammar))
    if entry is None or entry[0] is not grammar:
        if len(moves) >= MOVE_MEMO_GRAMMARS:
            moves.clear()
        entry = moves[id(grammar)] = (grammar, {})
    move = _program_body(grammar, space, sample, entry[1])
    if move is None:
        return None, -math.inf, {}
    return move, log_q[0], choices


def _log_prob_sum(trace) -> float:
    """``trace.log_prob_sum()`` for the proposal programs' traces: the same site log-probabilities
    added in the same order (the programs use no scale, mask or plate, so Pyro's scale-and-mask
    step is the identity), without Pyro's per-site bookkeeping and validation calls, which cost
    as much as the rest of an MH step on small grammars."""
    total = 0.0
    for site in trace.nodes.values():
        if site["type"] == "sample":
            total = total + site["fn"].log_prob(site["value"])
    return float(total)


@contextmanager
def generator_as_global_rng(generator: torch.Generator | None):
    """Run a block that samples through Pyro with ``generator``'s random stream.

    ``pyro.sample`` calls ``distribution.sample()`` without a generator argument, so the draws of
    a traced program come from torch's global random state.  Inside this block the global state
    is ``generator``'s; on leaving, the generator takes the advanced state (so the next block
    continues its stream) and the global state is restored to what it was — nothing outside sees
    or disturbs the block's randomness.  ``None`` (or torch's default generator) runs the block
    on the global state unchanged."""
    if generator is None or generator is torch.default_generator:
        yield
        return
    if generator.device.type != "cpu":
        raise ConfigError("the proposal programs need a CPU torch.Generator")
    saved = torch.get_rng_state()
    torch.set_rng_state(generator.get_state())
    try:
        yield
    finally:
        generator.set_state(torch.get_rng_state())
        torch.set_rng_state(saved)


def log_prob_of_choice(grammar: Grammar, space: ProposalSpace, data: Mapping[str, torch.Tensor]) -> tuple[float, Move | None]:
    """Condition the proposal program of ``grammar`` on ``data`` (site values) and return the
    trace's log-probability and the move it makes."""
    w = space.op_probs(grammar)
    if float(w.sum()) <= 0:
        return -math.inf, None
    k = OPERATORS.index(_op_of(data))
    if float(w[k]) <= 0:
        return -math.inf, None
    tr = poutine.trace(poutine.condition(proposal_program(grammar, space), data=dict(data))).get_trace()
    return _log_prob_sum(tr), tr.nodes["_RETURN"]["value"]


def _op_of(data):
    return OPERATORS[int(data["op"])]


def conditioned_log_prob(grammar: Grammar, space: ProposalSpace, data: Mapping[str, torch.Tensor]) -> float:
    """``log_prob_of_choice(grammar, space, data)[0]`` without running the program: the site
    log-probabilities of the program's distributions (the operator's from its :class:`OpTable`,
    the uniform and subset sites' closed forms, which are what those distributions return),
    added as floats in the program's site order, so the result is the same float; no grammar and
    no distribution object is built (the move itself is not needed to score a reverse move
    without ``exact``).  ``data`` must lie in the domains at ``grammar``, as
    :func:`inverse_choice` makes it."""
    return _sites_log_prob(grammar, space, {k: _plain(v) for k, v in data.items()})


def _plain(value):
    """A site value as the plain Python value :func:`_sites_log_prob` reads: an int for an index,
    a tuple of bools for a subset."""
    if torch.is_tensor(value):
        return int(value) if value.dim() == 0 else tuple(bool(x) for x in value.tolist())
    return value


def _sites_log_prob(grammar: Grammar, space: ProposalSpace, data: Mapping[str, object]) -> float:
    """:func:`conditioned_log_prob` of site values given as plain Python values (an int per
    index, a tuple of bools per subset), as :func:`_inverse_sites` makes them: the same floats
    added in the same order, without a tensor."""
    table = space.op_table(grammar)
    if table is None:
        return -math.inf
    k = int(data["op"])
    op = OPERATORS[k]
    if table.weights[k] <= 0:
        return -math.inf
    d = space.domains(grammar)
    total = 0.0 + table.log_probs[k]
    if op == "merge":
        return total + _uniform_log_prob(d.size("merge"), data["merge.pair"])
    if op == "split":
        i = data["split.nonterminal"]
        a = d.split[int(i)]
        n_prod, n_occ = len(grammar.rules[a]), _n_occurrences(grammar, a)
        total = total + _uniform_log_prob(d.size("split"), i)
        total = total + _plain_subset_log_prob(n_prod - 1, 1, n_prod - 1, data["split.productions"])
        return total + _plain_subset_log_prob(n_occ, 1, n_occ - 1, data["split.occurrences"])
    if op == "chunk":
        if isinstance(d.chunk, SampledChunks):
            return total + float(SpanChoice(d.chunk).log_prob(torch.tensor(int(data["chunk.sequence"]))))
        return total + _uniform_log_prob(d.size("chunk"), data["chunk.sequence"])
    return total + _uniform_log_prob(d.size("insert"), data["insert.nonterminal"])


def _n_occurrences(grammar: Grammar, symbol: str) -> int:
    """``len(occurrences(grammar, symbol))``."""
    return sum(p.rhs.count(symbol) for p in grammar.productions)


def _plain_subset_log_prob(n: int, min_size: int, max_size: int, value: Sequence[bool]) -> float:
    """:func:`_subset_log_prob` of a subset given as a sequence of bools."""
    count = _subset_log_count(n, min_size, max_size)
    k = sum(bool(x) for x in value)
    return -count if len(value) == n and min_size <= k <= max_size else -math.inf


def _uniform_log_prob(n: int, value) -> float:
    """``UniformChoice(n).log_prob(value)`` as a float."""
    return -math.log(n) if 0 <= int(value) < n else -math.inf


def _subset_log_prob(n: int, min_size: int, max_size: int, value) -> float:
    """``UniformSubset(n, min_size, max_size).log_prob(value)`` as a float."""
    count = _subset_log_count(n, min_size, max_size)
    k = int(torch.as_tensor(value).sum())
    return -count if value.shape[-1] == n and min_size <= k <= max_size else -math.inf


def inverse_choice(old: Grammar, move: Move, space: ProposalSpace) -> dict | None:
    """The site values under which the inverse operator's program, run on ``move.grammar``,
    undoes ``move`` — or ``None`` if the inverse operator's domain at G' does not contain it."""
    sites = _inverse_sites(old, move, space)
    if sites is None:
        return None
    return {k: (torch.tensor(v) if type(v) is int else torch.tensor(list(v), dtype=torch.bool))
            for k, v in sites.items()}


def _inverse_sites(old: Grammar, move: Move, space: ProposalSpace) -> dict | None:
    """:func:`inverse_choice` as plain values: an int per index site, a tuple of bools per
    subset site (no tensor is made; :func:`_sites_log_prob` scores them)."""
    new = move.grammar
    d = space.domains(new)
    op_site = OPERATORS.index(INVERSE[move.op])
    if move.op == "chunk":
        (name,) = move.created
        if name not in d.insert:
            return None
        return {"op": op_site, "insert.nonterminal": d.insert.index(name)}
    if move.op == "insert":
        body = move.raw["body"]
        if isinstance(d.chunk, SampledChunks):
            k = SpanChoice(d.chunk).index(body)
            return None if k is None else {"op": op_site, "chunk.sequence": int(k)}
        if body not in d.chunk:
            return None
        return {"op": op_site, "chunk.sequence": d.chunk.index(body)}
    if move.op == "split":
        pair = tuple(move.created)
        pair = pair if pair in d.merge else pair[::-1]
        if pair not in d.merge:
            return None
        return {"op": op_site, "merge.pair": d.merge.index(pair)}
    # merge -> split of the merged nonterminal, assigning productions/occurrences to the parts
    (name,) = move.created
    if not move.exact_inverse or name not in d.split:
        return None
    a, b = move.choice
    rhs_b = set()
    for p in old.rules[b]:
        rhs_b.add(tuple(name if s in (a, b) else s for s in p.rhs))
    prods = new.rules[name]
    pm = [p.rhs in rhs_b for p in prods]
    # occurrences of `name` in G', in order; recover which part each came from
    old_occ_b = _renamed_occurrence_labels(old, a, b, name)
    new_occ = occurrences(new, name)
    om = [old_occ_b[(new.productions[i].lhs, new.productions[i].rhs, j)] for i, j in new_occ]
    if pm[0]:
        pm = [not x for x in pm]
        om = [not x for x in om]
    return {"op": op_site,
            "split.nonterminal": d.split.index(name),
            "split.productions": tuple(pm[1:]),
            "split.occurrences": tuple(om)}


def _renamed_occurrence_labels(old: Grammar, a: str, b: str, name: str) -> dict:
    """For each occurrence of a or b in ``old``, keyed by its production *after* renaming
    (lhs', rhs', position), whether it was ``b``."""
    out = {}
    for p in old.productions:
        lhs = name if p.lhs in (a, b) else p.lhs
        rhs = tuple(name if s in (a, b) else s for s in p.rhs)
        for j, s in enumerate(p.rhs):
            if s in (a, b):
                out[(lhs, rhs, j)] = s == b
    return out


def reverse_log_prob(old: Grammar, move: Move, space: ProposalSpace, *, exact: bool = True,
                     inverse=None) -> float:
    """log q(G, op̄ | G'): the inverse operator's program on G' conditioned to undo ``move``.

    With ``exact=True`` a move that has no exact inverse (a merge or insert that joined identical
    productions, or whose inverse choice is not in the inverse domain at G') gets -inf, i.e. it is
    never accepted and the chain is exactly reversible.  With ``exact=False`` such moves are scored
    the way the thesis evaluates the reverse operator at G': a merge that joined productions is
    charged the closed form (4.12) with the counts of the un-joined union, and an insert whose
    production also occurs elsewhere is charged the chunk program's probability of that production.
    ``inverse`` replaces :func:`inverse_choice` (same signature).
    """
    if inverse is None and not exact:
        # a conditioned inverse counts whether or not it gives ``old`` back: score it without
        # building the grammar it makes, from plain site values (the same float as the traced
        # program; a test compares it with conditioned_log_prob of inverse_choice)
        sites = _inverse_sites(old, move, space)
        if sites is not None:
            return _sites_log_prob(move.grammar, space, sites)
        data = None
    else:
        data = (inverse or inverse_choice)(old, move, space)
    if data is not None:
        if not exact:
            return conditioned_log_prob(move.grammar, space, data)
        lp, back = log_prob_of_choice(move.grammar, space, data)
        if back is not None and canonical_form(back.grammar)[0] == canonical_form(old)[0]:
            return lp
        if exact:
            return -math.inf
        return lp
    if exact:
        return -math.inf
    if move.op == "merge":
        new = move.grammar
        d = space.domains(new)
        (name,) = move.created
        w = space.op_probs(new)
        k = OPERATORS.index("split")
        n_split = d.size("split") + (0 if name in d.split else 1)
        wk = space.weights["split"]
        total = float(w.sum()) + (wk if float(w[k]) == 0 else 0.0)
        if wk <= 0 or total <= 0:
            return -math.inf
        r, n = move.raw["n_productions"], move.raw["n_occurrences"]
        return (math.log(wk / total) - math.log(n_split) + math.log(2.0)
                - math.log(2.0 ** r - 2.0) - math.log(2.0 ** n - 2.0))
    return -math.inf
