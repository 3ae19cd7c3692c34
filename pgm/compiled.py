"""The compiled path: many parse trees at once.

:func:`sample` draws ``n`` trees from a grammar with a *batched stack machine* in torch: every
sample holds a stack of pending symbols, and at each step every unfinished sample expands its
leftmost nonterminal — one categorical draw per sample, no Python loop over samples.  It is the
vectorised twin of the Pyro program :func:`models.grammar_program` (which stays the definition):
the same distribution over trees (eq. 5.2), the same depth guard, the same truncation rule.
:func:`log_prob_counts` scores trees from their production counts, log π(T) = Σ_r c_r log p_r.

How a step works (shapes for the ``m`` samples still running):

* ``sym (m, S)`` is the symbol stack (terminals ``0..T-1``, nonterminal ``A`` as ``T + A``),
  ``H (m,)`` its height; ``nts (m, S2)`` lists the stack positions (and depths) of the pending
  nonterminals, so the leftmost one is ``sym[nts[top2 - 1]]``.
* The terminals above that nonterminal are the next words of the sentence: they are released in
  one gather, then the nonterminal is popped, a production drawn by inverse CDF from its row of
  cumulative probabilities, the production's leading terminals written to the sentence and the
  rest of its right-hand side pushed in reverse.
* A sentinel nonterminal at the bottom of every stack, with the production ``DEAD -> DEAD``,
  keeps finished samples inert without masks.

The number of steps is the largest number of nonterminal nodes in the batch; finished samples
are dropped from the working set, so the cost follows the total number of nodes.

Randomness does not depend on ``n``: one 63-bit seed is drawn from the caller's generator, and
samples ``bB .. bB + B - 1`` (``B =`` :data:`BLOCK`) read their uniforms from block ``b``'s own
generator, ``B`` per step while the block has a sample running; sample ``i``'s ``k``-th
expansion happens at step ``k`` and reads entry ``i mod B`` of that step's draw.  So the same
generator state gives the same first samples whatever ``n`` (``-n 1`` and ``-n 3`` agree).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .errors import DataError, RecursionLimitError
from .grammar import Grammar, production_probs, tree_from_derivation

DEFAULT_MAX_DEPTH = 200
DEFAULT_MAX_LENGTH = 10_000
#: samples per random stream: sample ``i`` reads its uniforms from stream ``i // BLOCK``
BLOCK = 4096
_MASK64 = (1 << 64) - 1


def _mix(x: int) -> int:
    """splitmix64's finaliser: well-spread 64-bit seeds for consecutive block numbers."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)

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
    """

    grammar: Grammar
    counts: torch.Tensor
    sentences: torch.Tensor
    lengths: torch.Tensor
    log_prob: torch.Tensor
    derivations: torch.Tensor
    truncated: torch.Tensor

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
        only on that number and ``i`` (the first samples are the same whatever ``n``).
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


def _sample(grammar, n, probs, generator, max_depth, max_length, on_limit) -> SampleBatch:
    if on_limit not in ("raise", "truncate"):
        raise DataError(f"on_limit must be 'raise' or 'truncate', not {on_limit!r}")
    n = int(n)
    if n < 0:
        raise DataError(f"n must be non-negative, got {n}")
    if max_depth < 1 or max_length < 1:
        raise DataError("max_depth and max_length must be at least 1")
    tab = _tables(grammar)
    pr = production_probs(grammar, None if probs is None else torch.as_tensor(probs).detach(), batch=n)
    per_sample = pr.dim() == 2
    T, V, P = tab.T, tab.V, tab.P
    # Cumulative probabilities per nonterminal row, (V+1, K) or (n, V+1, K); padding repeats the
    # row total, and the extra row V (finished samples) always picks the do-nothing row P.
    pad = tab.prod_of < 0
    cum = pr[..., tab.prod_of.clamp(min=0)].masked_fill(pad, 0.0).cumsum(-1)
    cum = cum / cum[..., -1:]  # the last entry (and the padding) is exactly 1.0
    cum = torch.cat([cum, torch.ones(cum.shape[:-2] + (1, cum.shape[-1]), dtype=torch.float64)], -2)
    K = cum.shape[-1]
    V1 = V + 1
    # Column-major, without the last column (a draw v in (0, 1] never exceeds it): the draw is
    # k = #{j : cum[j] < v}, computed column by column (much faster than an (m, K) compare).
    cum_cols = [cum.reshape(-1, K)[:, j].contiguous() for j in range(K - 1)]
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
    sym[:, 1] = T + grammar.nonterminal_index[grammar.start]
    H = torch.full((n,), 2, dtype=torch.long)
    # Pending nonterminals, innermost last: stack position | depth << 32 (the root has depth 1).
    nts = torch.zeros(n, 8 + kmax_nt, dtype=torch.long)
    nts[:, 1] = 1 | (1 << SHIFT)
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

    # One seed from the caller's generator; block b's stream is seeded from (seed, b).
    seed = int(torch.randint(0, 2**63 - 1, (1,), generator=generator))
    streams = [torch.Generator().manual_seed(_mix(seed ^ _mix(b)) >> 1) for b in range(-(-n // BLOCK))]

    def uniforms() -> torch.Tensor:
        """(m,) uniforms on [0, 1) for the rows in ``ids`` (ascending): BLOCK from the stream of
        each block that still has rows, entry ``i mod BLOCK`` for sample ``i``."""
        blk = torch.div(ids, BLOCK, rounding_mode="floor")
        b0, b1 = int(blk[0]), int(blk[-1])
        if b0 == b1:
            return torch.rand(BLOCK, dtype=torch.float64, generator=streams[b0])[ids - b0 * BLOCK]
        present, inverse = torch.unique_consecutive(blk, return_inverse=True)
        u = torch.stack([torch.rand(BLOCK, dtype=torch.float64, generator=streams[b]) for b in present.tolist()])
        return u[inverse, ids - blk * BLOCK]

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
            ids, sym, H, nts, top2, emitted, trunc, sent, der, slot, q, depth = (
                x.index_select(0, keep) for x in
                (ids, sym, H, nts, top2, emitted, trunc, sent, der, slot, q, depth))
            if n_terms is not None:
                n_terms = n_terms.index_select(0, keep)
        # Pop the nonterminal and draw its production by inverse CDF.
        A = sym.gather(1, q[:, None]).squeeze(1).long() - T
        at = ids * V1 + A if per_sample else A
        v = 1.0 - uniforms()
        k = A * K
        for col in cum_cols:
            k += col[at] < v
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
        nts.scatter_(1, slot[:, None] + ar_k, (q + ((depth + 1) << SHIFT))[:, None] + row[:, c_rel:])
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
    counts = torch.zeros(n, P + 1, dtype=torch.long)
    counts.scatter_add_(1, out_der + 1, torch.ones((), dtype=torch.long).expand(out_der.shape))
    counts = counts[:, 1:].contiguous()
    log_prob = log_prob_counts(pr, counts)
    return SampleBatch(grammar=grammar, counts=counts, sentences=out_sent, lengths=out_len,
                       log_prob=log_prob, derivations=out_der, truncated=out_trunc)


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
    c = counts.to(torch.float64)
    terms = torch.where(counts > 0, c * probs.log(), torch.zeros((), dtype=torch.float64))
    return terms.sum(-1)

