"""The compiled path: many parse trees at once.

:func:`sample` draws ``n`` trees from a grammar *level by level*: every open nonterminal of
every tree at the current depth is expanded in one batched categorical draw, and the next
level's open nonterminals are laid out with index arithmetic (a repeat by the number of
nonterminals on each right-hand side) — about twenty NumPy array operations per level, none per
tree (:func:`_level_sample`; a NumPy call costs a fraction of a tensor operation's fixed cost,
and uint64 arithmetic wraps and shifts logically as the hash needs).  A draw is one lookup in a
guide table by the top bits of the node's hash (:func:`_guide`), with the exact integer
inverse-CDF comparisons only for the few nodes whose bucket holds a threshold.  It is the
vectorised twin of the Pyro program :func:`models.grammar_program` (which stays the
definition): the same distribution over trees (eq. 5.2), the same depth guard, the same
truncation rule.  :func:`log_prob_counts` scores trees from their production counts,
log π(T) = Σ_r c_r log p_r.

The production counts (one ``bincount`` over all nodes), lengths and log-probabilities are
computed while sampling.  The padded derivations and sentences are laid out on first access:
two passes over the levels turn the drawn productions into them — bottom-up, every node's
subtree size and yield length (sums over its children); top-down, its pre-order position and
the position of its first terminal in the sentence (the parent's plus the sizes of the earlier
siblings) — and then one scatter each.

**Randomness is keyed by the node, not by the order of work.**  Tree ``i``'s root has the key
``seed + i·γ`` (γ the splitmix64 increment, ``seed`` one 63-bit number drawn from the caller's
generator); a node's uniform comes from splitmix64 of its key and its ``r``-th nonterminal child
(left to right) has the key ``hash + (r + 1)·γ``.  So a tree depends only on ``seed`` and ``i``
(the first samples are the same whatever ``n``), and any sampler that follows these keys draws
the same tree.  The depth-first *stack machine* :func:`_stack_sample` (the previous sampler,
which expands each tree's leftmost open nonterminal per step) follows them too: the trees that
hit the depth or length guard — or grow past :data:`NODE_CAP` nodes (fewer in big batches), whose level frontier would
be large — are handed to it and redrawn identically, so the guard semantics (the prefix drawn in
leftmost order) are exactly those of the Pyro program.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import DataError, RecursionLimitError
from .grammar import Grammar, production_probs, tree_from_derivation

DEFAULT_MAX_DEPTH = 200
DEFAULT_MAX_LENGTH = 10_000
#: a tree with more nodes than this (drawn level by level) is finished by the stack machine,
#: whose memory is bounded by the tree's height rather than its width
NODE_CAP = 100_000
#: ... and so is a tree past ``NODE_BUDGET / n`` nodes (at least 500): the level sampler then
#: holds at most about this many nodes for the whole batch (e.g. supercritical grammars)
NODE_BUDGET = 4_000_000
_G = 0x9E3779B97F4A7C15 - (1 << 64)   # splitmix64's increment γ, as a signed 64-bit integer
_C1 = 0xBF58476D1CE4E5B9 - (1 << 64)
_C2 = 0x94D049BB133111EB - (1 << 64)
_M53 = (1 << 53) - 1
# The same constants for the level sampler's NumPy uint64 arrays.
_NG, _NC1, _NC2 = (np.uint64(c % (1 << 64)) for c in (_G, _C1, _C2))
_S11, _S27, _S30, _S31 = (np.uint64(s) for s in (11, 27, 30, 31))


def _tmix(x: torch.Tensor) -> torch.Tensor:
    """splitmix64 elementwise on int64 tensors (add γ, then the finaliser); the products wrap
    modulo 2**64 and the masks make the right shifts logical.  In place on one new tensor."""
    x = x + _G
    t = torch.empty_like(x)
    for shift, c in ((30, _C1), (27, _C2), (31, None)):
        torch.bitwise_right_shift(x, shift, out=t)
        t &= (1 << (64 - shift)) - 1
        x ^= t
        if c is not None:
            x *= c
    return x


def _node_draws(h: torch.Tensor) -> torch.Tensor:
    """A node's draw r in [0, 2**53): the top 53 bits of its hash.  The uniform is
    v = 1 - r / 2**53 in (0, 1], and cum < v exactly when r < 2**53 - floor(cum * 2**53), so
    the inverse CDF compares integers (:func:`_cum_columns`)."""
    r = h >> 11
    r &= _M53
    return r


__all__ = ["SampleBatch", "sample", "log_prob_counts", "DEFAULT_MAX_DEPTH", "DEFAULT_MAX_LENGTH"]


@dataclass(frozen=True)
class SampleBatch:
    """``n`` sampled parse trees (all tensors have first dimension ``n``).

    Fields: ``counts (n, P) long`` production counts; ``sentences (n, Lmax) long`` terminal
    indices into ``grammar.terminals``, padded with -1; ``lengths (n,) long``; ``log_prob (n,)
    float64`` = log π(T) under the sampling probabilities (eq. 5.2); ``derivations (n, Dmax)
    long`` production indices in pre-order (leftmost derivation), padded with -1; ``truncated
    (n,) bool`` samples stopped by the depth/length guard (their derivation is the prefix that
    was drawn, their sentence the terminals produced so far and their log_prob that of the
    prefix).

    ``counts``, ``lengths``, ``log_prob`` and ``truncated`` are computed while sampling; the
    padded matrices ``derivations`` and ``sentences`` are laid out from the drawn trees on first
    access (two passes over the tree levels and one scatter each) and then kept.
    """

    grammar: Grammar
    counts: torch.Tensor
    lengths: torch.Tensor
    log_prob: torch.Tensor
    truncated: torch.Tensor
    _layout: object = field(repr=False, compare=False)

    def _padded(self) -> tuple[torch.Tensor, torch.Tensor]:
        cached = self.__dict__.get("_padded_cache")
        if cached is None:
            cached = self._layout()
            self.__dict__["_padded_cache"] = cached
        return cached

    @property
    def derivations(self) -> torch.Tensor:
        return self._padded()[0]

    @property
    def sentences(self) -> torch.Tensor:
        return self._padded()[1]

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    def sentence(self, i: int) -> tuple[str, ...]:
        """Sample ``i``'s sentence as a tuple of terminal names."""
        terms = self.grammar.terminals
        return tuple(terms[j] for j in self.sentences[i, : int(self.lengths[i])].tolist())

    def tree(self, i: int):
        """Sample ``i`` as a :class:`~pgm.tree.Tree` (a truncated sample keeps its unexpanded
        nonterminals as leaves)."""
        return tree_from_derivation(self.grammar, self.derivations[i], partial=bool(self.truncated[i]))

    def sentences_as_tuples(self) -> list[tuple[str, ...]]:
        """All sentences as tuples of terminal names."""
        terms = self.grammar.terminals
        rows = self.sentences.tolist()
        return [tuple(terms[j] for j in row[:k]) for row, k in zip(rows, self.lengths.tolist())]


class _Tables:
    """The stack machine's tables of a grammar (built once per grammar, from ``grammar.index``).

    A production ``A -> t1 .. tj X ...`` is split into its *lead* (the terminals before the
    first nonterminal, emitted as soon as the production is drawn) and its *rest* (pushed on
    the stack in reverse, so its first symbol ends on top).  Symbol codes are those of
    :class:`~pgm.grammar.GrammarIndex` (terminals ``0..T-1``, nonterminal ``A`` as ``T + A``).
    """

    def __init__(self, grammar: Grammar):
        ix = grammar.index
        T, V, P = ix.n_terminals, ix.n_nonterminals, ix.n_productions
        leads, rests = [], []
        for codes, n in zip(ix.rhs.tolist(), ix.rhs_len.tolist()):
            codes = codes[:n]
            first_nt = next((j for j, c in enumerate(codes) if c >= T), len(codes))
            leads.append(codes[:first_nt])
            rests.append(codes[first_nt:][::-1])
        self.lead_max = max(1, max(len(x) for x in leads))
        self.rest_max = max(1, max(len(x) for x in rests))
        kmax_nt = max(1, max(sum(c >= T for c in x) for x in rests))
        rels = [[j for j, c in enumerate(rs) if c >= T] for rs in rests]

        def padded(rows, width):
            return torch.tensor([r + [0] * (width - len(r)) for r in rows], dtype=torch.long)

        lead = padded(leads, self.lead_max)
        rest = padded(rests, self.rest_max)
        nt_rel = padded(rels, kmax_nt)
        self.T, self.V, self.P = T, V, P
        self.kmax_nt = kmax_nt
        self.lead, self.rest, self.nt_rel = lead, rest, nt_rel
        self.lead_len = torch.tensor([len(x) for x in leads], dtype=torch.long)
        self.rest_len = torch.tensor([len(x) for x in rests], dtype=torch.long)
        self.nt_cnt = torch.tensor([sum(c >= T for c in x) for x in rests], dtype=torch.long)
        self.term_cnt = ix.n_rhs_terminals
        prod_of = ix.prods
        kmax = prod_of.shape[1]
        self.prod_of = prod_of
        self.lhs = ix.lhs
        # One row per production (plus a do-nothing row P for finished samples), so a step
        # needs a single lookup: [lead_len, rest_len, nt_cnt, term_cnt, lead..., rest..., nt_rel...].
        self.packed = torch.cat([
            torch.stack([self.lead_len, self.rest_len, self.nt_cnt, self.term_cnt], 1), lead, rest, nt_rel,
        ], 1)
        # Row P: the production "DEAD -> DEAD" of the sentinel nonterminal (code T + V) that sits
        # at the bottom of every stack; a finished sample keeps re-expanding it, changing nothing.
        dead = torch.zeros(1, self.packed.shape[1], dtype=torch.long)
        dead[0, 1] = 1  # rest_len
        dead[0, 2] = 1  # nt_cnt
        dead[0, 4 + self.lead_max] = T + V  # rest = (DEAD,), nt_rel = (0,)
        self.packed = torch.cat([self.packed, dead])
        # Split for the sampler: counts and nonterminal offsets (64-bit, they index) and the
        # symbols to write (32-bit, they are stored).
        sym_cols = slice(4, 4 + self.lead_max + self.rest_max)
        self.packed_idx = torch.cat([self.packed[:, :4], self.packed[:, sym_cols.stop:]], 1)
        self.packed_sym = self.packed[:, sym_cols].to(torch.int32)
        self.prod_of_ext = torch.cat([prod_of, torch.full((1, kmax), -1, dtype=torch.long)])
        self.prod_of_ext[V, 0] = P
        # Level-by-level tables: per production its nonterminals left to right (``nt_sym``, as
        # nonterminal indices), the number of terminals before each of them (``tb_nt``), its
        # terminals left to right (``term_code``) and the number of nonterminals before each.
        tmax_t = max(1, int(self.term_cnt.max()))
        nt_sym, tb_nt, term_code, nb_term = [], [], [], []
        for codes, n in zip(ix.rhs.tolist(), ix.rhs_len.tolist()):
            ns, tb, tc, nb = [], [], [], []
            for c in codes[:n]:
                if c >= T:
                    ns.append(c - T)
                    tb.append(len(tc))
                else:
                    tc.append(c)
                    nb.append(len(ns))
            nt_sym.append(ns)
            tb_nt.append(tb)
            term_code.append(tc)
            nb_term.append(nb)
        self.tmax = tmax_t
        self.nt_sym = padded(nt_sym, kmax_nt).reshape(-1)
        self.tb_nt = padded(tb_nt, kmax_nt).reshape(-1)
        self.term_code = padded(term_code, tmax_t)
        self.nb_term = padded(nb_term, tmax_t)
        # With at most one nonterminal per right-hand side: the terminals before it ("leading",
        # all of them when there is none) and after it ("trailing").
        self.chain_lead = torch.tensor([tb[0] if tb else len(tc) for tb, tc in zip(tb_nt, term_code)],
                                       dtype=torch.long)
        self.chain_trail = self.term_cnt - self.chain_lead


def _tables(grammar: Grammar) -> _Tables:
    cached = grammar.__dict__.get("_compiled_tables")
    if cached is None:
        cached = _Tables(grammar)
        grammar.__dict__["_compiled_tables"] = cached
    return cached


def _limit_error(what: str) -> RecursionLimitError:
    return RecursionLimitError(
        f"sampling exceeded {what} (the grammar may recurse forever or its trees are very large); "
        f"raise the limit or pass on_limit='truncate' to flag such samples instead")


def sample(grammar: Grammar, n: int, *, probs=None, generator: torch.Generator | None = None,
           max_depth: int = DEFAULT_MAX_DEPTH, max_length: int = DEFAULT_MAX_LENGTH,
           on_limit: str = "raise", num_threads: int | None = 1) -> SampleBatch:
    """Draw ``n`` parse trees from ``grammar`` at once (the vectorised twin of
    :func:`models.grammar_program`).

    Parameters
    ----------
    probs:
        Production probabilities in ``grammar.productions`` order instead of the grammar's own:
        shape ``(P,)`` for all samples, or ``(n, P)`` one row per sample (e.g. several policy
        parameter vectors in one batch).  Each left-hand side's entries are normalised to sum
        to one (as ``pyro.distributions.Categorical`` does; :func:`pgm.grammar.production_probs`
        checks them).  No gradient flows through sampling;
        use :func:`log_prob_counts` on ``counts`` for differentiable scores.
    generator:
        A ``torch.Generator`` for reproducible draws (default: torch's global generator, which
        ``pyro.set_rng_seed`` seeds).  Exactly one number is drawn from it; sample ``i`` depends
        only on that number and ``i`` (the first samples are the same whatever ``n``; see the
        module docstring for the keys).
    max_depth, max_length:
        The guard: a tree higher than ``max_depth`` nonterminal levels, or a sentence longer than
        ``max_length`` terminals, hits the limit.  The depth check happens before a node is
        expanded, the length check after the production that overflows was drawn.
    on_limit:
        ``"raise"`` (default) raises :class:`~pgm.errors.RecursionLimitError`; ``"truncate"``
        stops that sample and flags it in ``truncated``.
    num_threads:
        torch intra-op threads while sampling (restored afterwards).  The loop is many small,
        memory-bound tensor operations, for which handing work to other threads costs more
        than it gains — badly so when the cores are shared (e.g. ``pytest -n 2``); ``None``
        keeps torch's current setting.

    Returns a :class:`SampleBatch`.
    """
    if num_threads is None or num_threads == torch.get_num_threads():
        return _sample(grammar, n, probs, generator, max_depth, max_length, on_limit)
    previous = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        return _sample(grammar, n, probs, generator, max_depth, max_length, on_limit)
    finally:
        torch.set_num_threads(previous)


def _cum_columns(tab: _Tables, pr: torch.Tensor) -> tuple[list[torch.Tensor], int]:
    """Cumulative probabilities per nonterminal row, ``(V+1, K)`` or ``(n, V+1, K)`` flattened to
    rows, as the list of their first ``K - 1`` columns (a draw v in (0, 1] never exceeds the last,
    1.0): the draw is ``k = #{j : cum[j] < v}``, computed column by column — as integer
    thresholds ``2**53 - floor(cum[j] * 2**53)`` for the node's 53-bit draw (:func:`_node_draws`).  Padding repeats the
    row total; the extra row V (the stack machine's finished samples) always picks row P."""
    pad = tab.prod_of < 0
    cum = pr[..., tab.prod_of.clamp(min=0)].masked_fill(pad, 0.0).cumsum(-1)
    cum = cum / cum[..., -1:]  # the last entry (and the padding) is exactly 1.0
    cum = torch.cat([cum, torch.ones(cum.shape[:-2] + (1, cum.shape[-1]), dtype=torch.float64)], -2)
    K = cum.shape[-1]
    flat = cum.reshape(-1, K)
    scale = float(2 ** 53)
    return [(2 ** 53 - torch.floor(flat[:, j] * scale).to(torch.long)).contiguous() for j in range(K - 1)], K


def _sample(grammar, n, probs, generator, max_depth, max_length, on_limit) -> SampleBatch:
    if on_limit not in ("raise", "truncate"):
        raise DataError(f"on_limit must be 'raise' or 'truncate', not {on_limit!r}")
    n = int(n)
    if n < 0:
        raise DataError(f"n must be non-negative, got {n}")
    if max_depth < 1 or max_length < 1:
        raise DataError("max_depth and max_length must be at least 1")
    tab = _tables(grammar)
    V1, P = tab.V + 1, tab.P
    pr, grp = _distinct_probs(grammar, probs, n)
    per_sample = grp is not None
    # One seed from the caller's generator; tree i's root key is seed + i * γ (wrapping).
    seed = int(torch.randint(0, 2**63 - 1, (1,), generator=generator))
    keys = np.arange(n, dtype=np.uint64) * _NG + np.uint64(seed)
    start = grammar.nonterminal_index[grammar.start]
    draws = _own_draws(tab, pr) if probs is None else _draw_tables(tab, pr)
    cols, K = draws[0], draws[1]
    rows = grp.numpy() * V1 if per_sample else None
    tree, prod, levels, flagged = _level_sample(tab, n, start, keys, draws, rows, max_depth, max_length)
    code = tree * P
    code += prod
    counts = np.bincount(code, minlength=n * P).reshape(n, P)
    lengths = counts @ _level_tables(tab).term
    counts, lengths = torch.from_numpy(counts), torch.from_numpy(lengths)
    if per_sample:
        pr = pr.index_select(0, grp)  # one row per tree
    trunc = torch.zeros(n, dtype=torch.bool)
    fallback = None
    if flagged is not None:  # finished by the stack machine, with the same keys
        rows = torch.from_numpy(np.flatnonzero(flagged))
        sub_cols, _ = _cum_columns(tab, pr[rows]) if per_sample else (cols, K)
        fder, fsent, flen, ftr = _stack_sample(tab, rows.numel(), start, torch.from_numpy(keys.view(np.int64))[rows],
                                               sub_cols, K, per_sample, max_depth, max_length, on_limit)
        lengths[rows] = flen
        trunc[rows] = ftr
        fcounts = torch.zeros(rows.numel(), P + 1, dtype=torch.long)
        fcounts.scatter_add_(1, fder + 1, torch.ones((), dtype=torch.long).expand(fder.shape))
        counts[rows] = fcounts[:, 1:]
        fallback = (rows, fder, fsent)

    def layout():
        if tab.kmax_nt == 1:
            der, sent = _assemble_chain(tab, n, tree, prod, levels)
        else:
            tree_t, prod_t = torch.from_numpy(tree), torch.from_numpy(prod)
            tl = [(tree_t[o: o + m], prod_t[o: o + m], None if par is None else torch.from_numpy(par),
                   None if rank is None else torch.from_numpy(rank)) for o, m, par, rank in levels]
            der, sent = _assemble(tab, n, tl)
        if fallback is None:
            return der, sent
        rows, fder, fsent = fallback
        good = torch.ones(n, dtype=torch.bool)
        good[rows] = False
        dw = max(int((der[good] >= 0).sum(1).max()) if bool(good.any()) else 0, fder.shape[1], 1)
        lw = max(int(lengths[good].max()) if bool(good.any()) else 0, fsent.shape[1])
        der, sent = _fit(der, dw), _fit(sent, lw)
        der[rows] = _fit(fder, dw)
        sent[rows] = _fit(fsent, lw)
        return der, sent

    log_prob = log_prob_counts(pr, counts)
    return SampleBatch(grammar=grammar, counts=counts, lengths=lengths, log_prob=log_prob,
                       truncated=trunc, _layout=layout)


def _distinct_probs(grammar, probs, n):
    """The sampling probabilities: ``(pr, None)`` with ``pr (P,)`` for all trees, or ``(pr,
    grp)`` with one row of ``pr (U, P)`` per run of equal consecutive rows of ``probs (n, P)``
    and ``grp (n,)`` each tree's run (e.g. NPG's trials, each a block of trees).  The checks,
    the normalisation and the thresholds are row by row, so a run's row gives what each of its
    rows would."""
    raw = None if probs is None else torch.as_tensor(probs).detach()
    if raw is not None and raw.dim() == 2 and raw.is_floating_point() and n > 1 \
            and tuple(raw.shape) == (n, len(grammar.productions)):
        x = raw.to(torch.float64)
        new = torch.ones(n, dtype=torch.bool)
        new[1:] = (x[1:] != x[:-1]).any(1)
        if 2 * int(new.sum()) <= n:
            return production_probs(grammar, x[new], batch=True), new.cumsum(0) - 1
    pr = production_probs(grammar, raw, batch=n)
    return (pr, torch.arange(n)) if pr.dim() == 2 else (pr, None)


def _fit(t: torch.Tensor, width: int) -> torch.Tensor:
    """``t`` cut or padded with -1 to ``width`` columns."""
    if t.shape[1] >= width:
        return t[:, :width].contiguous()
    out = torch.full((t.shape[0], width), -1, dtype=t.dtype)
    out[:, : t.shape[1]] = t
    return out


class _LevelTables:
    """The level sampler's NumPy tables of a grammar: per production its number of nonterminals
    (``cnt``, ``has``), of terminals (``term``) and its nonterminals left to right (``nsym``,
    ``kmax`` per production); ``gam[r]`` = (r + 2)·γ, what a rank-r child adds to its parent's
    hash (its key's offset plus splitmix64's increment)."""

    def __init__(self, tab: _Tables):
        self.cnt = tab.nt_cnt.numpy()
        self.has = self.cnt > 0
        self.term = tab.term_cnt.numpy()
        self.nsym = tab.nt_sym.numpy()
        self.prod_flat = tab.prod_of_ext.reshape(-1).numpy()
        self.chain_lead, self.chain_trail = tab.chain_lead.numpy(), tab.chain_trail.numpy()
        self.term_code, self.tmax = tab.term_code.numpy(), tab.tmax
        self.gam = np.array([((r + 2) * _G) % (1 << 64) for r in range(tab.kmax_nt)], dtype=np.uint64)


def _level_tables(tab: _Tables) -> _LevelTables:
    cached = tab.__dict__.get("_level_np")
    if cached is None:
        cached = tab.__dict__["_level_np"] = _LevelTables(tab)
    return cached


def _nmix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser in place on a uint64 array ``x`` that already has γ added (the
    multiplications wrap modulo 2**64, the right shifts are logical); returns ``x``."""
    t = np.empty_like(x)
    np.right_shift(x, _S30, out=t)
    x ^= t
    x *= _NC1
    np.right_shift(x, _S27, out=t)
    x ^= t
    x *= _NC2
    np.right_shift(x, _S31, out=t)
    x ^= t
    return x


#: the guide table of the level sampler's draws has at most this many entries (rows x buckets)
GUIDE_ENTRIES = 1 << 15


def _guide(cols: list[np.ndarray], K: int, V1: int, prod_flat: np.ndarray) -> tuple[np.ndarray, int] | None:
    """A guide table for the inverse CDF: ``(guide, b)`` with ``guide[row << b | B]`` the
    production drawn (slot ``A*K + #{j : cols[j][row] > r}`` of ``prod_flat``, ``A = row % V1``)
    for every 53-bit draw ``r`` in bucket ``B = r >> (53 - b)`` — or -1 where a threshold lies
    inside the bucket, so that the count depends on the low bits (about K / 2**b of the draws;
    they take the column comparisons).  None when there are no thresholds (one production per
    nonterminal) or the table would have fewer than 2**6 buckets per row (very many rows, e.g.
    one row per tree): the draws then take the column comparisons."""
    R = cols[0].size if cols else 0
    b = 12
    while b > 6 and R << b > GUIDE_ENTRIES:
        b -= 1
    if R == 0 or R << b > GUIDE_ENTRIES:   # b == 6 and still too many entries
        return None
    sh = 53 - b
    W = (1 << b) + 1                       # a threshold's bucket is in [0, 2**b]
    thr = np.stack(cols, 1)                # (R, K-1), non-increasing along a row
    cell = (np.arange(R)[:, None] * W + (thr >> sh)).ravel()
    # #{j : thr_j > r} on bucket B counts the thresholds in the buckets above B
    below = np.cumsum(np.bincount(cell, minlength=R * W).reshape(R, W), 1)[:, :-1]
    guide = prod_flat.take((np.arange(R) % V1 * K)[:, None] + (K - 1) - below)
    inside = cell[(thr & ((1 << sh) - 1)).ravel() != 0]   # thresholds strictly inside their bucket
    guide.reshape(-1)[(inside // W) * (1 << b) + inside % W] = -1
    return guide.reshape(-1), b


def _draw_tables(tab: _Tables, pr: torch.Tensor) -> tuple:
    """``(cols, K, cols as NumPy arrays, guide)`` for probabilities ``pr``: the thresholds of
    :func:`_cum_columns` and the :func:`_guide` table over them."""
    cols, K = _cum_columns(tab, pr)
    cn = [c.numpy() for c in cols]
    return cols, K, cn, _guide(cn, K, tab.V + 1, _level_tables(tab).prod_flat)


def _own_draws(tab: _Tables, pr: torch.Tensor) -> tuple:
    """:func:`_draw_tables` of the grammar's own probabilities, built once per grammar (and
    table size)."""
    cached = tab.__dict__.get("_own_draws")
    if cached is None or cached[0] != GUIDE_ENTRIES:
        cached = tab.__dict__["_own_draws"] = (GUIDE_ENTRIES, _draw_tables(tab, pr))
    return cached[1]


def _level_sample(tab, n, start, keys, draws, rows, max_depth, max_length):
    """Draw all trees level by level, in NumPy (uint64 hashes; a level costs about twenty array
    operations, whose fixed cost is a fraction of a tensor operation's).  ``keys`` are the
    roots' keys (uint64), ``draws`` the thresholds and guide table of :func:`_draw_tables` and
    ``rows`` (per tree, or None) the first row of its tree's threshold table.  A node's
    production is one lookup in the :func:`_guide` table by the top bits of its hash (and the
    column comparisons for the few whose bucket holds a threshold).

    Returns ``(tree, prod, levels, flagged)``: every node's tree and production, level after
    level (one array each); per level ``(offset, size, parent, rank)`` (parent: index into the
    previous level's nodes; rank: among the parent's nonterminal children, None when no
    right-hand side has two); ``flagged`` (bool (n,), or None), the trees that hit a guard or
    grew past :data:`NODE_CAP` nodes — unfinished here and left to the stack machine."""
    lt = _level_tables(tab)
    kmax, tmax, V1 = tab.kmax_nt, tab.tmax, tab.V + 1
    _, K, cols, g = draws
    guide, b = g if g is not None else (None, 0)
    shift = np.uint64(64 - b)
    # at: each node's threshold row (its tree's first row plus its nonterminal), shifted by b
    at = np.full(n, start << b, dtype=np.int64)
    if rows is not None:
        rows = rows << b
        at += rows
    nsym_b = lt.nsym << b
    # kmax == 1: the child's row (shifted by b) per production, -1 where there is none
    nxt_b = np.where(lt.has, nsym_b, -1) if kmax == 1 else None
    x = keys + _NG
    # The nodes' trees and productions, level after level, in buffers that grow by doubling.
    size = max(8 * n, 64)
    tree_buf = np.empty(size, dtype=np.int64)
    prod_buf = np.empty(size, dtype=np.int64)
    tree_buf[:n] = np.arange(n)
    o, m = 0, n
    par = rank = None
    levels = []            # per level: (offset, size, parent index, rank among siblings)
    flagged = None
    counting = False       # per-tree terminal and node counts, once a guard could fire
    tcount = ncount = None
    bound_t = bound_n = 0  # upper bounds on any tree's terminals and nodes so far
    width = 1              # upper bound on any tree's number of nodes at this level
    cap = min(NODE_CAP, max(500, NODE_BUDGET // max(n, 1)))
    depth = 0
    while m:
        tree = tree_buf[o: o + m]
        depth += 1
        if depth > max_depth:  # these trees have a node below the depth limit
            flagged = _flag(flagged, n, tree)
            break
        h = _nmix(x)
        p = prod_buf[o: o + m]
        if guide is not None:
            at += (h >> shift).view(np.int64)
            np.take(guide, at, out=p, mode="clip")
            if p.min() < 0:   # the bucket holds a threshold: compare with the columns
                fix = np.flatnonzero(p < 0)
                row = at.take(fix) >> b
                r = (h.take(fix) >> _S11).view(np.int64)
                kf = row % V1 * K
                for col in cols:
                    kf += col.take(row) > r
                p[fix] = lt.prod_flat.take(kf)
        else:
            r = (h >> _S11).view(np.int64)
            row = at >> b
            kf = row % V1 * K
            for col in cols:
                kf += col.take(row) > r
            np.take(lt.prod_flat, kf, out=p, mode="clip")
        levels.append((o, m, par, rank))
        width = min(width, m)
        bound_t += tmax * width
        bound_n += width
        bad = None
        if counting or bound_t > max_length or bound_n > cap:
            if not counting:
                counting = True
                tcount = np.zeros(n, dtype=np.int64)
                ncount = np.zeros(n, dtype=np.int64)
                lo = 0
            else:
                lo = o
            lt_, lp = tree_buf[lo: o + m], prod_buf[lo: o + m]
            tcount += np.bincount(lt_, weights=lt.term.take(lp), minlength=n).astype(np.int64)
            ncount += np.bincount(lt_, minlength=n)
            bad = (tcount > max_length) | (ncount > cap)
            if flagged is not None:
                bad &= ~flagged
            if not bad.any():
                bad = None
        # The next level: the nonterminals of the drawn right-hand sides, in order.
        if kmax == 1:
            nb = nxt_b.take(p)
            par = np.flatnonzero(nb >= 0)
            at = nb.take(par)
            x = h.take(par)
            x += lt.gam[0]
        else:
            c = lt.cnt.take(p)
            par = np.repeat(np.arange(m), c)
            rank = np.arange(par.size) - (np.cumsum(c) - c).take(par)
            at = nsym_b.take(p.take(par) * kmax + rank)
            x = h.take(par)
            x += lt.gam.take(rank)
        if bad is not None:  # stop expanding those trees
            flagged = bad if flagged is None else flagged | bad
            keep = np.flatnonzero(~flagged.take(tree.take(par)))
            par, at, x = par.take(keep), at.take(keep), x.take(keep)
            if rank is not None:
                rank = rank.take(keep)
        o, m = o + m, par.size
        if o + m > tree_buf.size:
            grow = max(2 * tree_buf.size, o + m)
            tree_buf = np.concatenate([tree_buf[:o], np.empty(grow - o, dtype=np.int64)])
            prod_buf = np.concatenate([prod_buf[:o], np.empty(grow - o, dtype=np.int64)])
        nxt = tree_buf[o: o + m]
        np.take(tree, par, out=nxt, mode="clip")
        if rows is not None:
            at += rows.take(nxt)
        width *= kmax
    return tree_buf[:o], prod_buf[:o], levels, flagged


def _flag(flagged, n, tree):
    f = np.zeros(n, dtype=bool) if flagged is None else flagged.copy()
    f[tree] = True
    return f


def _assemble(tab, n, levels):
    """The padded derivations (pre-order) and sentences of the drawn levels."""
    P, kmax, tmax = tab.P, tab.kmax_nt, tab.tmax
    W = kmax + 1
    term_cnt = tab.term_cnt
    L = len(levels)
    tb_any = bool(tab.tb_nt.any())
    # Bottom-up: per node the running sums over its children (by rank) of [size, yield].
    Z = [None] * L
    below = None
    for l in range(L - 1, -1, -1):
        _, p, _, _ = levels[l]
        m = p.numel()
        z = torch.zeros(m * W, 2, dtype=torch.long)
        if below is not None and below.numel():
            _, _, cpar, crank = levels[l + 1]
            z.index_add_(0, cpar * W + crank + 1, below)
        z = z.view(m, W, 2)
        if W > 2:  # running sums over the ranks (with one nonterminal child, z[:, 1] is the sum)
            z = z.cumsum(1)
        Z[l] = z
        below = z[:, -1] + torch.stack([torch.ones_like(p), term_cnt.index_select(0, p)], 1)
    totals = below if L else torch.zeros(n, 2, dtype=torch.long)  # roots: [size, length] per tree
    # Top-down: pre-order index and first sentence position of every node.
    pos = [torch.zeros(n, 2, dtype=torch.long)] if L else []
    one_zero = torch.tensor([1, 0])
    for l in range(1, L):
        _, _, cpar, crank = levels[l]
        slot = cpar * W + crank
        local = Z[l - 1].view(-1, 2).index_select(0, slot)
        local += one_zero
        if tb_any:  # terminals before the child in its parent's right-hand side
            pp = levels[l - 1][1].index_select(0, cpar)
            local[:, 1] += tab.tb_nt.index_select(0, pp * kmax + crank)
        pos.append(pos[-1].index_select(0, cpar) + local)
    dw = max(int(totals[:, 0].max()) if n else 0, 1)
    lw = int(totals[:, 1].max()) if n else 0
    der = torch.empty(n * dw, dtype=torch.long).fill_(-1)
    sent = torch.empty(n * lw + 1, dtype=torch.long).fill_(-1)  # the last entry is a write-off slot
    if L:
        tree = torch.cat([lv[0] for lv in levels])
        p = torch.cat([lv[1] for lv in levels])
        ps = torch.cat(pos)
        der.scatter_(0, tree * dw + ps[:, 0], p)
        if lw:
            zy = torch.cat([z[:, :, 1] for z in Z])
            tp = (ps[:, 1] + tree * lw)[:, None] + torch.arange(tmax) + zy.gather(1, tab.nb_term.index_select(0, p))
            ok = torch.arange(tmax) < term_cnt.index_select(0, p)[:, None]
            tp = torch.where(ok, tp, n * lw)
            sent.scatter_(0, tp.view(-1), tab.term_code.index_select(0, p).view(-1))
    return der.view(n, dw), sent[:-1].view(n, lw)


def _assemble_chain(tab, n, tree, prod, levels):
    """The padded derivations and sentences for grammars whose right-hand sides hold at most one
    nonterminal, in NumPy: every tree is a chain, node ``d`` of it is its ``d``-th derivation
    entry, and its terminals are the leading ones of all levels, top-down, followed by the
    trailing ones, bottom-up.  So a terminal's position follows from the leading and trailing
    counts of the levels above it and the sentence length (one top-down pass)."""
    lt = _level_tables(tab)
    L, N = len(levels), tree.size
    dw = max(L, 1)
    der = np.full(n * dw, -1, dtype=np.int64)
    depth = np.repeat(np.arange(L), [m for _, m, _, _ in levels])
    der[tree * dw + depth] = prod
    lengths = np.bincount(tree, weights=lt.term.take(prod), minlength=n).astype(np.int64)
    lw = int(lengths.max()) if n else 0
    sent = np.full(n * lw + 1, -1, dtype=np.int64)  # the last entry is a write-off slot
    if L and lw:
        lead, trail = lt.chain_lead.take(prod), lt.chain_trail.take(prod)
        # Leading and trailing terminals of the strict ancestors, top-down.
        b_lead, b_trail = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=np.int64)
        for (o0, m0, _, _), (o, m, par, _) in zip(levels, levels[1:]):
            np.take(b_lead[o0: o0 + m0] + lead[o0: o0 + m0], par, out=b_lead[o: o + m])
            np.take(b_trail[o0: o0 + m0] + trail[o0: o0 + m0], par, out=b_trail[o: o + m])
        base = tree * lw
        tail = base + lengths.take(tree) - b_trail - trail - lead   # + q: the trailing q-th
        b_lead += base
        cnt = lt.term.take(prod)
        codes = lt.term_code.take(prod, axis=0)
        for q in range(lt.tmax):
            pos = np.where(q < lead, b_lead + q, tail + q)
            pos[q >= cnt] = n * lw
            sent[pos] = codes[:, q]
    return torch.from_numpy(der.reshape(n, dw)), torch.from_numpy(sent[:-1].reshape(n, lw))


def _stack_sample(tab, n, start, root_keys, cum_cols, K, per_sample, max_depth, max_length, on_limit):
    """The depth-first stack machine: per step every unfinished tree expands its leftmost open
    nonterminal (one draw per tree, keyed as in :func:`_level_sample`, so it draws the same
    trees).  It finishes the trees the level sampler hands over: its memory follows the trees'
    height, and it stops a tree exactly where the guard fires in leftmost order.

    How a step works (shapes for the ``m`` trees still running): ``sym (m, S)`` is the symbol
    stack (terminals ``0..T-1``, nonterminal ``A`` as ``T + A``), ``H (m,)`` its height; ``nts
    (m, S2)`` lists the stack positions (and depths) of the pending nonterminals and ``kst`` their
    keys, so the leftmost one is ``sym[nts[top2 - 1]]``.  The terminals above it are released to
    the sentence in one gather, then it is popped, its production drawn by inverse CDF, the
    production's leading terminals written to the sentence and the rest of its right-hand side
    pushed in reverse.  A sentinel nonterminal at the bottom of every stack, with the production
    ``DEAD -> DEAD``, keeps finished trees inert without masks.

    Returns ``(derivations, sentences, lengths, truncated)`` for the ``n`` trees."""
    T, V, P = tab.T, tab.V, tab.P
    V1 = V + 1
    prod_flat = tab.prod_of_ext.reshape(-1).to(torch.int32)
    kmax_nt, lead_max, rest_max = tab.kmax_nt, tab.lead_max, tab.rest_max
    packed, packed_sym = tab.packed_idx, tab.packed_sym
    c_rel = 4
    ar_lead = torch.arange(lead_max)
    ar_rest = torch.arange(rest_max)
    ar_k = torch.arange(kmax_nt)
    SHIFT = 32
    LOW = (1 << SHIFT) - 1
    I32 = torch.int32  # stored values (not indices) are kept in 32 bits: half the memory traffic

    # Working state of the rows still in the batch.  Position 0 of every symbol stack holds the
    # sentinel DEAD (code T + V), and the bottom entry of every nonterminal stack points at it:
    # a sample with no pending nonterminal "expands" DEAD -> DEAD and so stays as it is.
    ids = torch.arange(n)
    sym = torch.zeros(n, 8 + rest_max, dtype=I32)     # symbol stacks (top at H - 1)
    sym[:, 0] = T + V
    sym[:, 1] = T + start
    H = torch.full((n,), 2, dtype=torch.long)
    # Pending nonterminals, innermost last: stack position | depth << 32 (the root has depth 1).
    nts = torch.zeros(n, 8 + kmax_nt, dtype=torch.long)
    nts[:, 1] = 1 | (1 << SHIFT)
    kst = torch.zeros(n, 8 + kmax_nt, dtype=torch.long)  # keys of the pending nonterminals
    kst[:, 1] = root_keys
    top2 = torch.full((n,), 2, dtype=torch.long)
    emitted = torch.zeros(n, dtype=torch.long)
    n_terms = None  # tracked only once the length guard can fire
    tmax = int(tab.term_cnt.max())
    term_all = torch.cat([tab.term_cnt, torch.zeros(1, dtype=torch.long)])  # DEAD -> DEAD: none
    bound_terms = bound_h = bound_nt = 2  # upper bounds: terminals drawn, stack height, pending
    trunc = torch.zeros(n, dtype=torch.bool)
    sent = torch.full((n, 8), -1, dtype=I32)   # the last column is a write-off slot
    der = torch.full((n, 8), -1, dtype=I32)
    done_chunks: list[tuple] = []

    def grow(t: torch.Tensor, width: int, fill: int) -> torch.Tensor:
        new = torch.full((t.shape[0], width), fill, dtype=t.dtype)
        new[:, : t.shape[1]] = t
        return new

    def ensure_sent(width: int) -> None:
        nonlocal sent
        if width + 1 > sent.shape[1]:
            old = sent.shape[1]
            sent = grow(sent, max(width + 1, 2 * old), -1)
            sent[:, old - 1] = -1  # the old write-off slot becomes a real column

    def release(rows: torch.Tensor, count: torch.Tensor, skip_nonterminals: bool) -> None:
        """Move the top ``count`` stack entries of ``rows`` (long indices) to their sentences."""
        width = int(count.max())
        if width == 0:
            return
        j = torch.arange(width)
        h = H[rows]
        r2 = rows[:, None]
        vals = sym[r2, (h[:, None] - 1 - j).clamp(min=0)]
        keep = j < count[:, None]
        e = emitted[rows]
        if skip_nonterminals:
            keep &= vals < T
            add = keep.sum(1)
            pos = e[:, None] + keep.cumsum(1) - 1
        else:
            add = count
            pos = e[:, None] + j
        ensure_sent(int((e + add).max()))
        sent[r2, torch.where(keep, pos, sent.shape[1] - 1)] = vals
        emitted[rows] = e + add

    def truncate(over: torch.Tensor) -> None:
        """Flag ``over`` rows, write out their terminals and reduce their stacks to the sentinel."""
        nonlocal trunc, H, top2
        rows = over.nonzero().squeeze(1)
        release(rows, H[rows] - 1, True)
        trunc = trunc | over
        H = torch.where(over, 1, H)
        top2 = torch.where(over, 1, top2)

    step = 0
    while True:
        slot = top2 - 1
        info = nts.gather(1, slot[:, None]).squeeze(1)
        q = info & LOW             # stack position of the leftmost pending nonterminal (0: none)
        depth = info >> SHIFT
        # Release the terminals above it (all that are left if there is none).
        r = H - 1 - q
        if bool((r > 0).any()):
            rows = (r > 0).nonzero().squeeze(1)
            release(rows, r[rows], False)
            H = q + 1
        live = q > 0
        # A node at depth d needs d - 1 expansions above it: no check before step max_depth.
        over = live & (depth > max_depth) if step >= max_depth else None
        if over is not None and bool(over.any()):
            if on_limit == "raise":
                raise _limit_error(f"max_depth={max_depth}")
            truncate(over)
            q = torch.where(over, 0, q)
            slot = top2 - 1
            live = live & ~over
        # Compact: move finished rows out once they are half of the working set.
        n_live = int(live.sum())
        if n_live <= live.numel() // 2:
            fin = (~live).nonzero().squeeze(1)
            if fin.numel():
                fsent = sent[fin]
                fe = emitted[fin]
                # Lead writes may have left up to lead_max - 1 ... lead_max values past the end.
                fsent.scatter_(1, (fe[:, None] + ar_lead).clamp(max=fsent.shape[1] - 1), -1)
                fder = der[fin]
                fder.masked_fill_(fder == P, -1)  # the sentinel's DEAD -> DEAD steps
                done_chunks.append((ids[fin], fsent[:, :-1].long(), fder.long(), fe, trunc[fin]))
            if n_live == 0:
                break
            keep = live.nonzero().squeeze(1)
            ids, sym, H, nts, kst, top2, emitted, trunc, sent, der, slot, q, depth = (
                x.index_select(0, keep) for x in
                (ids, sym, H, nts, kst, top2, emitted, trunc, sent, der, slot, q, depth))
            if n_terms is not None:
                n_terms = n_terms.index_select(0, keep)
        # Pop the nonterminal and draw its production by inverse CDF.
        A = sym.gather(1, q[:, None]).squeeze(1).long() - T
        at = ids * V1 + A if per_sample else A
        h = _tmix(kst.gather(1, slot[:, None]).squeeze(1))
        r = _node_draws(h)
        k = A * K
        for col in cum_cols:
            k += col[at] > r
        p = prod_flat[k]
        if step + 1 > der.shape[1]:
            der = grow(der, 2 * der.shape[1], -1)
        der[:, step] = p
        step += 1
        row = packed[p]
        row_sym = packed_sym[p]
        # Emit the production's leading terminals at once.  All lead_max slots are written;
        # the ones past the lead are overwritten later or cleared at the end.
        ll = row[:, 0]
        if bound_terms + lead_max + 1 > sent.shape[1]:
            ensure_sent(int(emitted.max()) + lead_max)
        sent.scatter_(1, emitted[:, None] + ar_lead, row_sym[:, :lead_max])
        emitted = emitted + ll
        # Push the rest (reversed) where the nonterminal was.
        # Capacity: a step adds at most rest_max - 1 stack entries and kmax_nt - 1 pending
        # nonterminals, so the bounds below avoid a reduction per step.
        bound_h += rest_max - 1
        if bound_h + 1 > sym.shape[1] and int(q.max()) + rest_max + 1 > sym.shape[1]:
            sym = grow(sym, 2 * sym.shape[1] + rest_max, 0)
        sym.scatter_(1, q[:, None] + ar_rest, row_sym[:, lead_max:])
        H = q + row[:, 1]
        bound_nt += kmax_nt - 1
        if bound_nt + 1 > nts.shape[1] and int(slot.max()) + kmax_nt + 1 > nts.shape[1]:
            nts = grow(nts, 2 * nts.shape[1] + kmax_nt, 0)
            kst = grow(kst, nts.shape[1], 0)
        nts.scatter_(1, slot[:, None] + ar_k, (q + ((depth + 1) << SHIFT))[:, None] + row[:, c_rel:])
        # Entry i of the pushed nonterminals is the (nt_cnt - 1 - i)-th from the left.
        kst.scatter_(1, slot[:, None] + ar_k, h[:, None] + (row[:, 2:3] - ar_k) * _G)
        top2 = slot + row[:, 2]
        # Length guard (after the production that overflows), once it can fire.
        bound_terms += tmax
        if bound_terms > max_length:
            if n_terms is None:  # terminals drawn so far, from the derivations
                n_terms = term_all[der[:, :step].long()].sum(1)
            else:
                n_terms = n_terms + row[:, 3]
            over = n_terms > max_length
            if bool(over.any()):
                if on_limit == "raise":
                    raise _limit_error(f"max_length={max_length}")
                truncate(over)
                n_terms = torch.where(over, 0, n_terms)

    # Assemble the outputs in sample order.
    d_width = max((c[2].shape[1] for c in done_chunks), default=1)
    l_width = max((int(c[3].max()) for c in done_chunks if c[3].numel()), default=0)
    out_der = torch.full((n, d_width), -1, dtype=torch.long)
    out_sent = torch.full((n, l_width), -1, dtype=torch.long)
    out_len = torch.zeros(n, dtype=torch.long)
    out_trunc = torch.zeros(n, dtype=torch.bool)
    for cid, csent, cder, clen, ctr in done_chunks:
        out_der[cid, : cder.shape[1]] = cder
        w = min(l_width, csent.shape[1])
        out_sent[cid, :w] = csent[:, :w]
        out_len[cid] = clen
        out_trunc[cid] = ctr
    out_der = out_der[:, : max(step, 1)]
    return out_der, out_sent, out_len, out_trunc


def log_prob_counts(grammar_or_probs, counts: torch.Tensor) -> torch.Tensor:
    """log π(T) = Σ_r c_r log p_r for trees given by their production counts (eq. 5.2).

    ``grammar_or_probs`` is a :class:`~pgm.grammar.Grammar` or a probability tensor ``(P,)`` or
    ``(n, P)`` (in ``productions`` order; gradients flow through it, which gives the policy
    gradient of eq. 5.9).  ``counts`` is ``(n, P)`` or ``(P,)``.  A production used with
    probability zero gives ``-inf``; unused zero-probability productions contribute nothing.
    Returns float64 of shape ``counts.shape[:-1]``.
    """
    if isinstance(grammar_or_probs, Grammar):
        probs = grammar_or_probs.prob_tensor(torch.float64)
    else:
        probs = torch.as_tensor(grammar_or_probs)
        if not probs.is_floating_point():
            raise DataError("probs must be a floating-point tensor")
        probs = probs.to(torch.float64)
    counts = torch.as_tensor(counts)
    if counts.shape[-1] != probs.shape[-1]:
        raise DataError(f"counts have {counts.shape[-1]} columns but there are {probs.shape[-1]} productions")
    logp = probs.log()
    if probs.requires_grad or not bool(torch.isfinite(logp).all()):
        c = counts.to(torch.float64)
        terms = torch.where(counts > 0, c * logp, torch.zeros((), dtype=torch.float64))
        return terms.sum(-1)
    # The same terms without the masked select (c log p is finite; zero and negative counts
    # give ±0): the same sums, a zero made +0.0 as the select's would be.
    terms = counts.to(torch.float64).clamp_(min=0)
    if terms.shape == torch.broadcast_shapes(terms.shape, logp.shape):
        terms.mul_(logp)
    else:
        terms = terms * logp
    return terms.sum(-1).add_(0.0)
