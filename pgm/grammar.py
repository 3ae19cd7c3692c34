"""Probabilistic context-free grammars.

A :class:`Grammar` is immutable: a start symbol and productions ``A -> β [p]`` grouped by their
left-hand side.  Symbols that appear on a left-hand side are nonterminals; all others are
terminals.  The text format (NLTK's PCFG strings are accepted as they are)::

    # comment
    START -> MOVE [1.0]
    MOVE -> pick_near TO [0.4] | pick_far TO [0.6]
    TO -> 'place left' [1.0]

The first rule's left side is the start symbol.  Probabilities may use exponents; omitted ones
share the remaining mass of their left side uniformly; a left side whose probabilities do not
sum to one (±1e-6) is an error naming the line.  A line that starts with ``|`` continues the
previous rule.  Arrows may be written ``->`` or ``→``; probabilities ``[p]`` or ``(p)``.
NLTK's ``%start SYMBOL`` directive names the start symbol explicitly.

The parameter form shared by the parser, the sampler, the grammar program, inside-outside, the
policy gradient and the induction scorer: a grammar's production probabilities are a float64
tensor of shape ``(P,)`` (or ``(n, P)``, one row per sample or trial) in ``grammar.productions``
order — :meth:`Grammar.prob_tensor` gives the grammar's own, :func:`production_probs` validates
and normalises user-given ones — and the integer layout they are read with is one cached
:class:`GrammarIndex` per grammar (``grammar.index``): the left side of every production, each
nonterminal's production indices (padded), the right-hand sides as integer codes.

Isomorphism (equality up to renaming nonterminals) is decided from one canonical form,
:func:`canonical_form`: colour refinement plus individualisation gives a key equal for grammars
that differ only in their nonterminals' names; :meth:`Grammar.isomorphic` compares keys and then
matches the probabilities.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import torch

from .errors import DataError, GrammarError, UnknownTerminalError

SUM_TOLERANCE = 1e-6

_TOKEN = re.compile(
    r"""\s*(?:
        (?P<arrow>->|→)
      | (?P<bar>\|)
      | \[(?P<pb>[^\]]*)\]
      | \((?P<pp>[^)]*)\)
      | '(?P<sq>(?:[^'\\]|\\.)*)'
      | "(?P<dq>(?:[^"\\]|\\.)*)"
      | (?P<sym>[^\s\[\]()|'"]+)
    )""",
    re.VERBOSE,
)
_PLAIN_SYMBOL = re.compile(r"^[^\s\[\]()|'\"#]+$")


class _KeyOnce:
    """``Production.key``, ``(lhs, rhs)``: computed on first use and kept in the instance's
    ``__dict__`` (a non-data descriptor, so later reads are plain attribute lookups; productions
    are immutable)."""

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        key = obj.__dict__["key"] = (obj.lhs, obj.rhs)
        return key


@dataclass(frozen=True)
class Production:
    """One production ``lhs -> rhs`` with probability ``prob``."""

    lhs: str
    rhs: tuple[str, ...]
    prob: float = 1.0

    def __post_init__(self):
        if not isinstance(self.rhs, tuple):
            object.__setattr__(self, "rhs", tuple(self.rhs))
        try:
            object.__setattr__(self, "prob", float(self.prob))
        except (TypeError, ValueError):
            raise GrammarError(f"production {self.lhs} -> {' '.join(map(str, self.rhs))}: probability {self.prob!r} is not a number") from None

    key = _KeyOnce()

    def __str__(self) -> str:
        return f"{self.lhs} -> {' '.join(self.rhs)} [{self.prob!r}]"


def _production(lhs: str, rhs: tuple, prob: float, _new=object.__new__) -> Production:
    """``Production(lhs, rhs, prob)`` without the checks, for a tuple ``rhs`` and a float
    ``prob`` (a grammar renormalising or re-weighting productions it has already checked)."""
    p = _new(Production)
    d = p.__dict__
    d["lhs"] = lhs
    d["rhs"] = rhs
    d["prob"] = prob
    return p


class GrammarIndex:
    """The integer layout of a grammar, shared by every tensor computation on its parameters.

    Built once per grammar (``grammar.index``).  Symbols are coded ``0 .. T-1`` for the terminals
    (``grammar.terminals`` order) and ``T + A`` for nonterminal ``A`` (``grammar.nonterminals``
    order).  Productions are numbered in ``grammar.productions`` order, where each left side's
    productions are contiguous.  Attributes (long tensors unless noted; treat them as
    read-only):

    * ``n_terminals`` T, ``n_nonterminals`` V, ``n_productions`` P (ints);
    * ``lhs (P,)`` — the left side of each production (nonterminal index);
    * ``position (P,)`` — its place among its left side's productions (``grammar.rules`` order),
      the value of that nonterminal's site in the grammar program;
    * ``first (V,)``, ``count (V,)`` — each nonterminal's first production and number of
      productions (production ``first[A] + k`` is ``A``'s ``k``-th);
    * ``prods (V, K)`` — each nonterminal's production indices, padded with −1
      (K = the most productions of one nonterminal);
    * ``rhs (P, L)`` — right-hand sides as symbol codes, padded with −1; ``rhs_len (P,)``;
      ``n_rhs_terminals (P,)`` — terminals on each right-hand side.
    """

    def __init__(self, grammar: "Grammar"):
        T, V, P = len(grammar.terminals), len(grammar.nonterminals), len(grammar.productions)
        self.n_terminals, self.n_nonterminals, self.n_productions = T, V, P
        code = {t: i for i, t in enumerate(grammar.terminals)}
        code.update({a: T + i for i, a in enumerate(grammar.nonterminals)})
        nt = grammar.nonterminal_index
        lhs = [nt[p.lhs] for p in grammar.productions]
        counts = [len(grammar.rules[a]) for a in grammar.nonterminals]
        firsts, pos, acc = [], [], 0
        for c in counts:
            firsts.append(acc)
            pos.extend(range(c))
            acc += c
        self.lhs = torch.tensor(lhs, dtype=torch.long)
        self.position = torch.tensor(pos, dtype=torch.long)
        self.first = torch.tensor(firsts, dtype=torch.long)
        self.count = torch.tensor(counts, dtype=torch.long)
        K = max(counts)
        k = torch.arange(K)
        self.prods = torch.where(k < self.count[:, None], self.first[:, None] + k, torch.full((), -1))
        L = max(len(p.rhs) for p in grammar.productions)
        pad = [-1] * L
        rhs = torch.tensor([[code[s] for s in p.rhs] + pad[len(p.rhs):] for p in grammar.productions],
                           dtype=torch.long)
        self.rhs = rhs
        self.rhs_len = torch.tensor([len(p.rhs) for p in grammar.productions], dtype=torch.long)
        self.n_rhs_terminals = ((rhs >= 0) & (rhs < T)).sum(1)

    def __repr__(self) -> str:
        return (f"GrammarIndex({self.n_terminals} terminals, {self.n_nonterminals} nonterminals, "
                f"{self.n_productions} productions)")


def production_probs(grammar: "Grammar", probs=None, *, batch: bool | int = False,
                     normalize: bool = True) -> torch.Tensor:
    """User-given production probabilities, checked, as a float64 tensor in
    ``grammar.productions`` order (the shared parameter form; see the module docstring).

    ``probs`` is ``None`` (the grammar's own), a sequence or a tensor of shape ``(P,)``; with
    ``batch=True`` also ``(n, P)`` for any n, with ``batch=n`` (an int) ``(n, P)`` for that n.
    Entries must be finite and non-negative.  With ``normalize=True`` each left side's entries
    are rescaled to sum to one (every nonterminal needs a positive entry), as
    ``pyro.distributions.Categorical`` does; ``normalize=False`` returns them as given.  The
    conversion keeps the autograd graph of a tensor that requires grad.  Raises
    :class:`~pgm.errors.DataError` naming the problem.
    """
    P = len(grammar.productions)
    if probs is None:
        return grammar.prob_tensor(torch.float64)
    if torch.is_tensor(probs):
        if not (probs.is_floating_point() or probs.dtype in (torch.long, torch.int, torch.bool)):
            raise DataError(f"probs must be a real tensor, got dtype {probs.dtype}")
        probs = probs.to(torch.float64)
    else:
        try:
            probs = torch.as_tensor(probs, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise DataError(f"probs must be numbers in productions order: {exc}") from None
    if batch is False or batch is None:
        ok, want = probs.shape == (P,), f"({P},)"
    elif batch is True:
        ok, want = probs.dim() in (1, 2) and probs.shape[-1] == P, f"({P},) or (n, {P})"
    else:
        n = int(batch)
        ok, want = probs.shape in ((P,), (n, P)), f"({P},) or ({n}, {P})"
    if not ok:
        raise DataError(f"probs has shape {tuple(probs.shape)}, expected {want}")
    if not bool(torch.isfinite(probs).all()) or bool((probs < 0).any()):
        raise DataError("probs must be finite and non-negative")
    if not normalize:
        return probs
    lhs = grammar.index.lhs
    totals = torch.zeros(probs.shape[:-1] + (len(grammar.nonterminals),), dtype=torch.float64)
    totals = totals.index_add(-1, lhs, probs)
    if bool((totals <= 0).any()):
        raise DataError("every nonterminal needs a production with positive probability")
    return probs / totals[..., lhs]


def _format_symbol(symbol: str, terminal: bool) -> str:
    if _PLAIN_SYMBOL.match(symbol) and not symbol.startswith(("->", "→")):
        return symbol
    if not terminal:
        raise GrammarError(f"nonterminal {symbol!r} cannot be written in the text format")
    return "'" + symbol.replace("\\", "\\\\").replace("'", "\\'") + "'"


class Grammar:
    """An immutable PCFG.

    Parameters
    ----------
    productions:
        :class:`Production` objects or ``(lhs, rhs, prob)`` / ``(lhs, rhs)`` tuples; ``rhs`` a
        sequence of symbols (a string is split on whitespace).
    start:
        The start symbol; defaults to the first production's left side.
    normalize:
        Rescale each left side's probabilities to sum to one instead of checking them.

    Useful attributes: ``start``, ``nonterminals`` (start first, then in order of first
    appearance), ``terminals`` (order of first appearance), ``productions`` (grouped by left side
    in ``nonterminals`` order), ``rules[lhs]`` (that left side's productions), and the index maps
    ``nonterminal_index``, ``terminal_index``, ``production_index[(lhs, rhs)]``.
    """

    def __init__(
        self,
        productions: Iterable[Production | tuple],
        start: str | None = None,
        *,
        normalize: bool = False,
        source: str | None = None,
        lines: Mapping[str, int] | None = None,
        terminal_hint: Iterable[str] = (),
    ):
        prods: list[Production] = []
        for p in productions:
            if isinstance(p, Production):
                prods.append(p)
            else:
                lhs, rhs, *rest = p
                if isinstance(rhs, str):
                    rhs = tuple(rhs.split())
                prods.append(Production(lhs, tuple(rhs), rest[0] if rest else 1.0))
        if not prods:
            raise GrammarError("a grammar needs at least one production", source=source)
        lines = dict(lines or {})
        order: list[str] = []
        groups: dict[str, list[Production]] = {}
        for p in prods:
            if p.lhs not in groups:
                groups[p.lhs] = []
                order.append(p.lhs)
            groups[p.lhs].append(p)
        start = order[0] if start is None else start
        if start not in groups:
            raise GrammarError(f"start symbol {start!r} has no production", source=source)
        order.remove(start)
        order.insert(0, start)
        forced_terminals = set(terminal_hint)
        clash = forced_terminals & set(groups)
        if clash:
            sym = sorted(clash)[0]
            raise GrammarError(f"quoted terminal {sym!r} also appears on a left-hand side",
                               line=lines.get(sym), source=source)
        final: list[Production] = []
        grouped: dict[str, tuple[Production, ...]] = {}
        for lhs in order:
            group = groups[lhs]
            seen = set()
            for p in group:
                if not p.rhs:
                    raise GrammarError(
                        f"empty right-hand side for {lhs!r}: epsilon productions are not supported",
                        line=lines.get(lhs), source=source)
                if p.rhs in seen:
                    raise GrammarError(f"duplicate production {lhs} -> {' '.join(p.rhs)}",
                                       line=lines.get(lhs), source=source)
                seen.add(p.rhs)
                if not (math.isfinite(p.prob) and p.prob >= 0.0):
                    raise GrammarError(f"invalid probability {p.prob!r} in {lhs} -> {' '.join(p.rhs)}",
                                       line=lines.get(lhs), source=source)
            total = math.fsum(p.prob for p in group)
            if normalize:
                if total <= 0.0:
                    raise GrammarError(f"probabilities of {lhs!r} sum to zero", line=lines.get(lhs), source=source)
                # an already normalised production keeps its (immutable) object
                group = [p if (q := p.prob / total) == p.prob else _production(p.lhs, p.rhs, q) for p in group]
            elif abs(total - 1.0) > SUM_TOLERANCE:
                raise GrammarError(f"probabilities of {lhs!r} sum to {total:.9g}, not 1",
                                   line=lines.get(lhs), source=source)
            grouped[lhs] = group = tuple(group)
            final.extend(group)
        self._start = start
        self._productions = tuple(final)
        self._nonterminals = tuple(order)
        nts = set(order)
        terms: list[str] = []
        tseen = set()
        for p in final:
            for s in p.rhs:
                if s not in nts and s not in tseen:
                    tseen.add(s)
                    terms.append(s)
        self._terminals = tuple(terms)
        self._rules = grouped      # each left side's productions, in ``nonterminals`` order
        self.nonterminal_index = {a: i for i, a in enumerate(self._nonterminals)}
        self.terminal_index = {a: i for i, a in enumerate(self._terminals)}
        self.production_index = {(p.lhs, p.rhs): i for i, p in enumerate(final)}

    # -- basic views -----------------------------------------------------------------------
    @property
    def start(self) -> str:
        return self._start

    @property
    def productions(self) -> tuple[Production, ...]:
        return self._productions

    @property
    def nonterminals(self) -> tuple[str, ...]:
        return self._nonterminals

    @property
    def terminals(self) -> tuple[str, ...]:
        return self._terminals

    @property
    def rules(self) -> Mapping[str, tuple[Production, ...]]:
        return self._rules

    def is_terminal(self, symbol: str) -> bool:
        return symbol in self.terminal_index

    def is_nonterminal(self, symbol: str) -> bool:
        return symbol in self.nonterminal_index

    def prob(self, lhs: str, rhs: Sequence[str]) -> float:
        """Probability of ``lhs -> rhs`` (0.0 if the grammar has no such production)."""
        i = self.production_index.get((lhs, tuple(rhs)))
        return 0.0 if i is None else self._productions[i].prob

    def probs(self, lhs: str, dtype=torch.float64) -> torch.Tensor:
        """The probabilities of ``lhs``'s productions, in order, as a tensor."""
        return torch.tensor([p.prob for p in self._rules[lhs]], dtype=dtype)

    def prob_tensor(self, dtype=torch.float64) -> torch.Tensor:
        """All production probabilities in ``productions`` order."""
        return torch.tensor([p.prob for p in self._productions], dtype=dtype)

    def lhs_tensor(self) -> torch.Tensor:
        """For each production, the index of its left side in ``nonterminals`` (equal to
        ``index.lhs``; read from it when the index exists, else without building the whole index,
        since the inside-outside fits of an MH chain need only this column)."""
        idx = self.__dict__.get("_index")
        if idx is not None:
            return idx.lhs.clone()
        nt = self.nonterminal_index
        return torch.tensor([nt[p.lhs] for p in self._productions], dtype=torch.long)

    @property
    def index(self) -> "GrammarIndex":
        """The grammar's integer layout (:class:`GrammarIndex`), built on first use and cached."""
        idx = self.__dict__.get("_index")
        if idx is None:
            idx = self.__dict__["_index"] = GrammarIndex(self)
        return idx

    def check_sentence(self, sentence: Sequence[str]) -> tuple[str, ...]:
        """Return ``sentence`` as a tuple, or raise :class:`UnknownTerminalError` naming the symbol."""
        sentence = tuple(sentence)
        for s in sentence:
            if s not in self.terminal_index:
                known = ", ".join(self._terminals)
                raise UnknownTerminalError(f"unknown terminal {s!r} (the grammar's terminals: {known})")
        return sentence

    # -- derived grammars ------------------------------------------------------------------
    def with_probs(self, probs: Sequence[float] | torch.Tensor | Mapping, *, normalize: bool = False) -> "Grammar":
        """A new grammar with the same productions and new probabilities.

        ``probs`` is a sequence in ``productions`` order or a mapping ``(lhs, rhs) -> p``.
        """
        if isinstance(probs, Mapping):
            values = [float(probs.get(p.key, 0.0)) for p in self._productions]
        else:
            values = [float(v) for v in (probs.tolist() if torch.is_tensor(probs) else probs)]
            if len(values) != len(self._productions):
                raise GrammarError(f"expected {len(self._productions)} probabilities, got {len(values)}")
        # the same productions: only the probabilities are checked (as the constructor does)
        # and renormalised; the layout (symbols, order, index maps) is the parent's
        final: list[Production] = []
        rules = {}
        i = 0
        for lhs, group in self._rules.items():
            vals = values[i:i + len(group)]
            i += len(group)
            for p, v in zip(group, vals):
                if not (math.isfinite(v) and v >= 0.0):
                    raise GrammarError(f"invalid probability {v!r} in {lhs} -> {' '.join(p.rhs)}")
            total = math.fsum(vals)
            if normalize:
                if total <= 0.0:
                    raise GrammarError(f"probabilities of {lhs!r} sum to zero")
                # as the constructor does, a production whose probability stays keeps its object
                new = tuple([p if (q := v / total) == p.prob else _production(lhs, p.rhs, q)
                             for p, v in zip(group, vals)])
            elif abs(total - 1.0) > SUM_TOLERANCE:
                raise GrammarError(f"probabilities of {lhs!r} sum to {total:.9g}, not 1")
            else:
                new = tuple([p if v == p.prob else _production(lhs, p.rhs, v) for p, v in zip(group, vals)])
            rules[lhs] = new
            final.extend(new)
        g = Grammar.__new__(Grammar)
        g.__dict__["_structure_token"] = structure_token(self)      # the same productions, in order
        g._start = self._start
        g._productions = tuple(final)
        g._nonterminals = self._nonterminals
        g._terminals = self._terminals
        g._rules = rules
        g.nonterminal_index = dict(self.nonterminal_index)
        g.terminal_index = dict(self.terminal_index)
        g.production_index = dict(self.production_index)
        return g

    @classmethod
    def _from_groups(cls, groups: Mapping[str, Sequence[Production]], start: str) -> "Grammar":
        """``Grammar([p for ps in groups.values() for p in ps], start, normalize=True)`` for
        productions the caller has already checked (the operators of grammar induction build
        their results from a validated parent): each left side's productions in one group, tuple
        right-hand sides that are non-empty and distinct within the group, finite non-negative
        float probabilities.  The same normalisation (the same floats, an unchanged production
        keeps its object), order, symbols and index maps as the constructor; only its checks
        are skipped (a test compares every attribute with the constructor's)."""
        if start not in groups:
            raise GrammarError(f"start symbol {start!r} has no production")
        order = [start] + [a for a in groups if a != start]
        final: list[Production] = []
        grouped: dict[str, tuple[Production, ...]] = {}
        for lhs in order:
            group = groups[lhs]
            total = math.fsum([p.prob for p in group])
            if total <= 0.0:
                raise GrammarError(f"probabilities of {lhs!r} sum to zero")
            grouped[lhs] = group = tuple([p if (q := p.prob / total) == p.prob else _production(p.lhs, p.rhs, q)
                                          for p in group])
            final.extend(group)
        g = cls.__new__(cls)
        g._start = start
        g._productions = tuple(final)
        g._nonterminals = tuple(order)
        terms: list[str] = []
        seen = set(grouped)
        for p in final:
            for x in p.rhs:
                if x not in seen:
                    seen.add(x)
                    terms.append(x)
        g._terminals = tuple(terms)
        g._rules = grouped
        g.nonterminal_index = {a: i for i, a in enumerate(order)}
        g.terminal_index = {a: i for i, a in enumerate(g._terminals)}
        g.production_index = {(p.lhs, p.rhs): i for i, p in enumerate(final)}
        return g

    # -- text ------------------------------------------------------------------------------
    @classmethod
    def from_text(cls, text: str, *, source: str | None = None) -> "Grammar":
        """Read the text format (see the module docstring); errors name the line."""
        entries: list[tuple[str, tuple[str, ...], float | None, int]] = []
        quoted: set[str] = set()
        current: str | None = None
        start_directive: tuple[str, int] | None = None
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = _strip_comment(raw).strip()
            if not line:
                continue
            if line.startswith("%"):
                # NLTK's directive: ``%start SYMBOL`` names the start symbol.
                parts = line.split()
                if parts[0] != "%start" or len(parts) != 2:
                    raise GrammarError(f"unknown directive {line!r} (only '%start SYMBOL' is supported)",
                                       line=lineno, source=source)
                if start_directive is not None:
                    raise GrammarError("a second %start directive", line=lineno, source=source)
                start_directive = (parts[1], lineno)
                continue
            tokens = _tokenize(line, lineno, source)
            if tokens[0][0] == "bar":
                if current is None:
                    raise GrammarError("continuation line without a rule", line=lineno, source=source)
                lhs = current
                body = tokens
            elif tokens[0][0] == "arrow":
                if current is None:
                    raise GrammarError("arrow without a left-hand side", line=lineno, source=source)
                lhs = current
                body = [("bar", "|")] + tokens[1:]
            else:
                if len(tokens) < 2 or tokens[0][0] != "sym" or tokens[1][0] != "arrow":
                    raise GrammarError("expected 'LHS -> RHS [p] | ...'", line=lineno, source=source)
                lhs = tokens[0][1]
                body = [("bar", "|")] + tokens[2:]
            current = lhs
            alt: list[str] | None = None
            prob: float | None = None
            closed = False
            for kind, value in body + [("bar", "|")]:
                if kind == "bar":
                    if alt is not None:
                        if not alt:
                            raise GrammarError(
                                f"empty right-hand side for {lhs!r}: epsilon productions are not supported",
                                line=lineno, source=source)
                        entries.append((lhs, tuple(alt), prob, lineno))
                    alt, prob, closed = [], None, False
                elif kind == "prob":
                    if closed:
                        raise GrammarError("two probabilities for one production", line=lineno, source=source)
                    try:
                        prob = float(value)
                    except ValueError:
                        raise GrammarError(f"not a probability: {value!r}", line=lineno, source=source) from None
                    if not (math.isfinite(prob) and 0.0 <= prob <= 1.0 + SUM_TOLERANCE):
                        raise GrammarError(f"probability out of [0, 1]: {value!r}", line=lineno, source=source)
                    closed = True
                elif kind == "arrow":
                    raise GrammarError("unexpected '->'", line=lineno, source=source)
                else:
                    if closed:
                        raise GrammarError("symbol after a probability; separate productions with '|'",
                                           line=lineno, source=source)
                    if kind == "quoted":
                        quoted.add(value)
                    alt.append(value)
        if not entries:
            raise GrammarError("no productions found", source=source)
        first_line: dict[str, int] = {}
        seen_rules: dict[tuple[str, tuple[str, ...]], int] = {}
        for lhs, rhs, _, ln in entries:
            first_line.setdefault(lhs, ln)
            if (lhs, rhs) in seen_rules:
                raise GrammarError(f"duplicate production {lhs} -> {' '.join(rhs)} "
                                   f"(first given on line {seen_rules[(lhs, rhs)]})", line=ln, source=source)
            seen_rules[(lhs, rhs)] = ln
        # Fill omitted probabilities with the remaining mass of their left side.
        by_lhs: dict[str, list[int]] = {}
        for i, (lhs, *_rest) in enumerate(entries):
            by_lhs.setdefault(lhs, []).append(i)
        probs: list[float] = [0.0] * len(entries)
        for lhs, idx in by_lhs.items():
            given = [entries[i][2] for i in idx if entries[i][2] is not None]
            missing = [i for i in idx if entries[i][2] is None]
            rest = 1.0 - math.fsum(given)
            if missing:
                if rest < -SUM_TOLERANCE or (rest <= SUM_TOLERANCE and given):
                    raise GrammarError(f"probabilities of {lhs!r} leave no mass for the productions without one",
                                       line=first_line[lhs], source=source)
                for i in missing:
                    probs[i] = max(rest, 0.0) / len(missing)
            for i in idx:
                if entries[i][2] is not None:
                    probs[i] = float(entries[i][2])
        prods = [Production(lhs, rhs, p) for (lhs, rhs, _, _), p in zip(entries, probs)]
        start = entries[0][0]
        if start_directive is not None:
            start = start_directive[0]
            if start not in first_line:
                raise GrammarError(f"%start symbol {start!r} has no production", line=start_directive[1],
                                   source=source)
        return cls(prods, start, source=source, lines=first_line, terminal_hint=quoted)

    fromstring = from_text

    def to_text(self) -> str:
        """The text format; ``Grammar.from_text(g.to_text()) == g`` exactly."""
        out = []
        for lhs in self._nonterminals:
            alts = []
            for p in self._rules[lhs]:
                rhs = " ".join(_format_symbol(s, s in self.terminal_index) for s in p.rhs)
                alts.append(f"{rhs} [{p.prob!r}]")
            out.append(f"{_format_symbol(lhs, False)} -> " + " | ".join(alts))
        return "\n".join(out) + "\n"

    def to_nltk_string(self) -> str:
        """An NLTK PCFG string (terminals quoted).  NLTK's format has no escapes, so a terminal
        with both quote characters or a line break, or a nonterminal name NLTK does not read as
        one, raises :class:`GrammarError` rather than writing another grammar."""
        out = []
        for p in self._productions:
            rhs = " ".join(_nltk_terminal(s) if s in self.terminal_index else _nltk_nonterminal(s) for s in p.rhs)
            out.append(f"{_nltk_nonterminal(p.lhs)} -> {rhs} [{p.prob!r}]")
        return "\n".join(out)

    def to_nltk(self):
        """The equivalent ``nltk.PCFG`` (NLTK is a test dependency, imported lazily)."""
        import nltk

        return nltk.PCFG.fromstring(self.to_nltk_string())

    @classmethod
    def from_nltk(cls, pcfg) -> "Grammar":
        """The same PCFG from an ``nltk.PCFG``; never a different language.

        NLTK tells terminals (``str``) from nonterminals (``Nonterminal``) by type, pgm by name,
        so what NLTK allows and pgm cannot say is refused with :class:`GrammarError`, with the
        message :meth:`from_text` gives for the same string: a terminal named like a nonterminal
        (``S -> A 'A'`` with rules for ``A``), an epsilon production; and a nonterminal without
        productions (pgm would read that name as a terminal).
        """
        prods, quoted, used = [], set(), {}
        for p in pcfg.productions():
            lhs = str(p.lhs())
            if not p.rhs():
                raise GrammarError(f"empty right-hand side for {lhs!r}: epsilon productions are not supported")
            for s in p.rhs():
                if isinstance(s, str):
                    quoted.add(s)
                else:
                    used.setdefault(str(s), lhs)
            prods.append(Production(lhs, tuple(str(s) for s in p.rhs()), p.prob()))
        lhs_names = {p.lhs for p in prods}
        dead = [n for n in used if n not in lhs_names]
        if dead:
            raise GrammarError(f"nonterminal {dead[0]!r} (used by {used[dead[0]]!r}) has no production")
        return cls(prods, str(pcfg.start()), normalize=False, terminal_hint=quoted)

    # -- comparisons -----------------------------------------------------------------------
    def isomorphic(self, other: "Grammar", tol: float = 1e-9) -> bool:
        """True if ``other`` equals this grammar up to renaming nonterminals.

        The start symbols must correspond, the terminals must be identical, every production
        must have a counterpart under the renaming, and corresponding probabilities may differ
        by at most ``tol``.  (``==`` is the stricter test: same names, same probabilities.)
        """
        return _isomorphism(self, other, tol) is not None

    def isomorphism(self, other: "Grammar", tol: float = 1e-9) -> "dict[str, str] | None":
        """The renaming ``{our nonterminal: other's nonterminal}`` behind :meth:`isomorphic`,
        or ``None`` if there is none."""
        return _isomorphism(self, other, tol)

    def canonical_form(self, *, with_probs: bool = False):
        """``(key, labels)`` of :func:`canonical_form`: equal keys for grammars equal up to
        renaming nonterminals."""
        return canonical_form(self, with_probs=with_probs)

    def pretty(self, digits: int = 2) -> str:
        """The grammar in the thesis' notation (as GR 4.7)::

            START → MOVE           (1.00)
            MOVE  → pick_near TO   (0.40)
                  → pick_far TO    (0.60)

        One line per production, aligned columns, alternatives on continuation lines,
        probabilities rounded to ``digits`` decimals in parentheses.  ``Grammar.from_text`` reads
        it back (it accepts ``→``, ``(p)`` and continuation lines) up to that rounding.
        """
        return _pretty(self, digits)

    def _canonical(self):
        return self._start, tuple(sorted((p.lhs, p.rhs, p.prob) for p in self._productions))

    def __eq__(self, other) -> bool:
        return isinstance(other, Grammar) and self._canonical() == other._canonical()

    def __hash__(self) -> int:
        # immutable: hashed once (the MH chain's domain cache hashes each grammar several times)
        h = self.__dict__.get("_hash")
        if h is None:
            h = self.__dict__["_hash"] = hash(self._canonical())
        return h

    def __repr__(self) -> str:
        return (f"Grammar(start={self._start!r}, {len(self._nonterminals)} nonterminals, "
                f"{len(self._terminals)} terminals, {len(self._productions)} productions)")

    def __str__(self) -> str:
        return self.to_text()


_NLTK_NONTERMINAL = re.compile(r"^[\w/][\w/^<>-]*$")


def _nltk_terminal(symbol: str) -> str:
    if "\n" in symbol or "\r" in symbol:
        raise GrammarError(f"terminal {symbol!r} contains a line break; NLTK's format cannot hold it")
    if "'" not in symbol:
        return f"'{symbol}'"
    if '"' not in symbol:
        return f'"{symbol}"'
    raise GrammarError(f"terminal {symbol!r} contains both quote characters; NLTK's format cannot hold it")


def _nltk_nonterminal(symbol: str) -> str:
    if not _NLTK_NONTERMINAL.match(symbol):
        raise GrammarError(f"nonterminal {symbol!r} is not a name NLTK reads as a nonterminal")
    return symbol


def _strip_comment(line: str) -> str:
    # '#' starts a comment unless it is inside quotes.
    quote = None
    escaped = False
    for i, ch in enumerate(line):
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#":
            return line[:i]
    return line


def _tokenize(line: str, lineno: int, source: str | None) -> list[tuple[str, str]]:
    tokens: list[tuple[str, str]] = []
    pos = 0
    while pos < len(line):
        if line[pos].isspace():
            pos += 1
            continue
        m = _TOKEN.match(line, pos)
        if not m or m.end() == pos:
            raise GrammarError(f"cannot read {line[pos:]!r}", line=lineno, source=source)
        pos = m.end()
        if m.group("arrow"):
            tokens.append(("arrow", "->"))
        elif m.group("bar"):
            tokens.append(("bar", "|"))
        elif m.group("pb") is not None:
            tokens.append(("prob", m.group("pb").strip()))
        elif m.group("pp") is not None:
            tokens.append(("prob", m.group("pp").strip()))
        elif m.group("sq") is not None:
            tokens.append(("quoted", m.group("sq").replace("\\'", "'").replace("\\\\", "\\")))
        elif m.group("dq") is not None:
            tokens.append(("quoted", m.group("dq").replace('\\"', '"').replace("\\\\", "\\")))
        else:
            tokens.append(("sym", m.group("sym")))
    return tokens


# ---------------------------------------------------------------------------------------------
# Thesis-style printing, isomorphism, the least-general grammar, derivations
# ---------------------------------------------------------------------------------------------

def _pretty(grammar: "Grammar", digits: int = 2) -> str:
    rows: list[tuple[str, str, str]] = []
    for lhs in grammar.nonterminals:
        for j, p in enumerate(grammar.rules[lhs]):
            rhs = " ".join(_format_symbol(s, grammar.is_terminal(s)) for s in p.rhs)
            rows.append((lhs if j == 0 else "", rhs, f"({p.prob:.{digits}f})"))
    wl = max(len(r[0]) for r in rows)
    wr = max(len(r[1]) for r in rows)
    return "\n".join(f"{a:<{wl}} → {b:<{wr}}  {c}" for a, b, c in rows) + "\n"


def canonical_form(grammar: "Grammar", *, with_probs: bool = False):
    """A hashable key equal for grammars that differ only in their nonterminals' names.

    Returns ``(key, labels)``: ``labels`` maps each nonterminal to its canonical label (the start
    symbol gets 0; terminals keep their identity), and ``key`` is ``(start, rules)`` with every
    rule written in those labels.  With ``with_probs`` the probabilities (rounded to 9 decimals)
    are part of the key; otherwise only the rule structure is.

    Method: colour refinement — a nonterminal's colour is refined by the sorted multiset of its
    right-hand sides written in the current colours, until the partition is stable — then, while
    a colour class holds several nonterminals, each member of the first such class is
    individualised in turn and the lexicographically smallest key wins (exact canonical labelling
    for the small grammars of an induction run; the search stops individualising below depth 6,
    where the key stays an invariant of the grammar).  Equal keys with injective labels give the
    renaming ``labels_h⁻¹ ∘ labels_g``.

    The structural form (``with_probs=False``) is computed once per grammar object and kept on it
    (grammars are immutable; an MH step asks for the same grammar's form several times); each
    call returns a fresh copy of ``labels``.
    """
    if not with_probs:
        memo = grammar.__dict__.get("_canonical_form")
        if memo is None:
            memo = grammar.__dict__["_canonical_form"] = _canonical_form(grammar, False)
        return memo[0], dict(memo[1])
    return _canonical_form(grammar, True)


class _StructureToken:
    """The identity of a grammar's structure as :func:`structure_token` hands it out."""

    __slots__ = ()


def structure_token(grammar: "Grammar") -> object:
    """An object shared by ``grammar`` and the grammars :meth:`Grammar.with_probs` derives from
    it (and from those): the same start symbol and productions in the same order, only other
    probabilities.  A cache of what depends on the structure alone (the MH operators' domains,
    :class:`inference.operators.ProposalSpace`) is keyed by it: one hash by identity, and a
    fitted copy finds what its unfitted original stored.  Grammars built separately get
    separate tokens even when their structures are equal."""
    tok = grammar.__dict__.get("_structure_token")
    if tok is None:
        tok = grammar.__dict__["_structure_token"] = _StructureToken()
    return tok


def structure_invariant(grammar: "Grammar"):
    """A hashable value that is a function of the structural :func:`canonical_form` key, and
    cheap: the start symbol, the number of nonterminals and the multiset of productions written
    with the start symbol as ``0``, every other nonterminal as ``1`` and terminals as they are
    (the left side as whether it is the start symbol).  Grammars with equal keys have equal
    invariants (the key labels the start 0 and every other nonterminal with a positive colour),
    so a table of structures need canonicalise only grammars whose invariants meet
    (:class:`StructureTable`).  Kept on the grammar object, as the canonical form is."""
    memo = grammar.__dict__.get("_invariant")
    if memo is None:
        start = grammar._start
        nts = grammar.nonterminal_index
        isdisjoint = nts.keys().isdisjoint
        rows: dict = {}
        for p in grammar._productions:
            rhs = p.rhs
            if not isdisjoint(rhs):
                rhs = tuple([(0 if s == start else 1) if s in nts else s for s in rhs])
            row = (p.lhs == start, rhs)
            rows[row] = rows.get(row, 0) + 1
        memo = grammar.__dict__["_invariant"] = (start, len(nts), frozenset(rows.items()))
    return memo


def _structure_key(grammar: "Grammar"):
    """The structural :func:`canonical_form` key (memoised on the grammar; no labels copy)."""
    memo = grammar.__dict__.get("_canonical_form")
    if memo is None:
        memo = grammar.__dict__["_canonical_form"] = _canonical_form(grammar, False)
    return memo[0]


class StructureTable:
    """Values per grammar structure up to renaming nonterminals, in insertion order: two
    grammars are one entry exactly when their structural :func:`canonical_form` keys are equal
    (as a dict keyed by ``canonical_form(g)[0]``), but a grammar is canonicalised only when a
    stored grammar has its :func:`structure_invariant` (most grammars an MH chain proposes are
    new structures: they are stored and found without a canonical form).

    ``find(g)``: ``(stored grammar, value)`` or ``None``; ``add(g, value)`` for a structure not
    stored; ``setdefault(g, value)`` the stored value (storing ``value`` first if absent)."""

    __slots__ = ("_buckets", "_entries")

    def __init__(self):
        self._buckets: dict = {}          # invariant -> [(grammar, value)]
        self._entries: list = []          # every (grammar, value), in insertion order

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._buckets.clear()
        self._entries.clear()

    def find(self, grammar: "Grammar"):
        bucket = self._buckets.get(structure_invariant(grammar))
        if not bucket:
            return None
        for entry in bucket:
            if entry[0] is grammar:
                return entry
        key = _structure_key(grammar)
        for entry in bucket:
            if _structure_key(entry[0]) == key:
                return entry
        return None

    def add(self, grammar: "Grammar", value) -> None:
        entry = (grammar, value)
        self._buckets.setdefault(structure_invariant(grammar), []).append(entry)
        self._entries.append(entry)

    def setdefault(self, grammar: "Grammar", value):
        entry = self.find(grammar)
        if entry is not None:
            return entry[1]
        self.add(grammar, value)
        return value

    def values(self) -> list:
        return [v for _, v in self._entries]


_TERMINAL_LABELS: dict = {}
"""All-terminal right-hand side -> its canonical labelling ``(("T", s), ...)`` (the same tuple in
every grammar where none of its symbols is a nonterminal); shared across grammars, since an MH
chain re-labels the same unchanged productions at every step.  Bounded (cleared when full)."""
_TERMINAL_LABELS_MAX = 200_000


def _prepared_rules(grammar: "Grammar", with_probs: bool) -> dict:
    """Per nonterminal, its right-hand sides as ``(fixed labels or None, rhs, p)``: an
    all-terminal right-hand side has labels that no colouring changes, computed once."""
    nts = grammar.nonterminal_index
    isdisjoint = nts.keys().isdisjoint
    cache = _TERMINAL_LABELS
    if len(cache) > _TERMINAL_LABELS_MAX:
        cache.clear()
        _T_LABEL.clear()
    label = _t_label
    out = {}
    for a, prods in grammar.rules.items():
        row = []
        for p in prods:
            rhs = p.rhs
            fixed = None
            if isdisjoint(rhs):
                fixed = cache.get(rhs)
                if fixed is None:
                    fixed = cache[rhs] = tuple([label(s) for s in rhs])
            row.append((fixed, rhs, round(p.prob, 9) if with_probs else 0.0))
        out[a] = row
    return out, {t: label(t) for t in grammar.terminals}


_T_LABEL: dict = {}
"""terminal -> its label ``("T", terminal)``, one object per terminal: equal labels are the same
object, so comparing labelled right-hand sides (the refinement's sorts) skips equal prefixes by
identity.  Cleared with :data:`_TERMINAL_LABELS`."""


def _t_label(s):
    lab = _T_LABEL.get(s)
    if lab is None:
        lab = _T_LABEL[s] = ("T", s)
    return lab


_LAST_PREP: list = [None, None]
"""``[grammar, prepared rows]`` of the last :func:`_canonical_form` (one grammar held): the MH
chain asks for the canonical production keys of the grammar it has just canonicalised."""


def canonical_production_keys(grammar: "Grammar", colour) -> list:
    """Each production of ``grammar`` (in order) written in the labels ``colour`` of
    :func:`canonical_form`: ``(label of lhs, (("N", label) or ("T", terminal), ...))``."""
    last, prep = _LAST_PREP
    if last is grammar:
        # the rows canonical_form just prepared: their all-terminal labels, in production order
        # (productions are grouped by left side in ``nonterminals`` order)
        rows, terminal_labels = prep
        get = _getter(colour, terminal_labels)
        out = []
        for a, row in rows.items():
            c = colour[a]
            for fixed, rhs, _ in row:
                out.append((c, fixed if fixed is not None else tuple(map(get, rhs))))
        return out
    get = _getter(colour, {t: ("T", t) for t in grammar.terminals})
    isdisjoint = grammar.nonterminal_index.keys().isdisjoint
    cache = _TERMINAL_LABELS
    out = []
    for p in grammar.productions:
        rhs = p.rhs
        if isdisjoint(rhs):
            fixed = cache.get(rhs)
            if fixed is None:
                fixed = cache[rhs] = tuple([("T", s) for s in rhs])
        else:
            fixed = tuple(map(get, rhs))
        out.append((colour[p.lhs], fixed))
    return out


def _labelled(row, get):
    """The sorted labelled alternatives of one nonterminal (``get``: symbol -> label)."""
    if len(row) == 1:
        fixed, rhs, p = row[0]
        return ((fixed if fixed is not None else tuple(map(get, rhs)), p),)
    return tuple(sorted([(fixed if fixed is not None else tuple(map(get, rhs)), p) for fixed, rhs, p in row]))


def _getter(colour, terminal_labels):
    """symbol -> canonical label under ``colour``: nonterminals ``("N", colour)``, terminals
    ``("T", s)`` (``terminal_labels``: every terminal's label)."""
    labels = dict(terminal_labels)
    shared = {c: ("N", c) for c in set(colour.values())}       # one label object per colour
    labels.update({s: shared[c] for s, c in colour.items()})
    return labels.__getitem__


def _canonical_form(grammar: "Grammar", with_probs: bool):
    start = grammar.start
    nts = [a for a in grammar.nonterminals if a != start]
    prep = _prepared_rules(grammar, with_probs)
    _LAST_PREP[:] = (grammar, prep)
    key, colour = _canonical_search(grammar, nts, start, prep, with_probs, _initial_colouring(nts, start), 0)
    return (start, key), colour


def _canonical_search(grammar, nts, start, prep, with_probs, colour, depth):
    """The individualisation search of :func:`_canonical_form`: refine ``colour``; while a class
    is tied, individualise each member of the first tied class in turn and keep the smallest key
    (a module function, not a closure that calls itself: such a closure is a reference cycle,
    left for the cyclic garbage collector with the grammar it holds)."""
    colour = _refine(nts, start, None, colour, with_probs, prep=prep)
    classes: dict[int, list[str]] = {}
    for a in nts:
        classes.setdefault(colour[a], []).append(a)
    tied = [members for _, members in sorted(classes.items()) if len(members) > 1]
    if not tied or depth > 6:
        rows, terminal_labels = prep
        get = _getter(colour, terminal_labels)
        return tuple(sorted((colour[a], _labelled(rows[a], get)) for a in grammar.nonterminals)), colour
    best = None
    for a in tied[0]:
        c2 = {x: 2 * v for x, v in colour.items()}
        c2[a] = 2 * colour[a] - 1
        cand = _canonical_search(grammar, nts, start, prep, with_probs, c2, depth + 1)
        if best is None or cand[0] < best[0]:
            best = cand
    return best


def _initial_colouring(nts, start) -> dict[str, int]:
    init = {a: 1 for a in nts}
    init[start] = 0
    return init


def _refine(nts, start, rules, colour, with_probs, *, prep=None) -> dict[str, int]:
    """Colour refinement to the stable partition; the new colours are ranks of sorted
    signatures, so they are canonical (equal for isomorphic inputs).  ``rules``: per
    nonterminal ``[(rhs, p)]`` (``p`` counts only ``with_probs``), or ``prep`` as made by
    :func:`_prepared_rules`.

    A round ranks the signatures ``(colour, sorted labelled right-hand sides)``; since the old
    colour comes first, a nonterminal alone in its colour class has the rank that follows the
    distinct signatures of the smaller classes, whatever its right-hand sides: only the members
    of shared classes are labelled (the same colours as ranking every signature)."""
    if prep is None:
        rows = {a: [(None, rhs, p if with_probs else 0.0) for rhs, p in rules[a]] for a in nts}
        terminal_labels = {s: ("T", s) for a in nts for rhs, _ in rules[a] for s in rhs if s not in colour}
    else:
        rows, terminal_labels = prep
    n_colours = len(set(colour.values()))
    while True:
        classes: dict[int, list[str]] = {}
        for a in nts:
            classes.setdefault(colour[a], []).append(a)
        get = None
        rank: dict[str, int] = {}
        following = 1
        for c in sorted(classes):
            members = classes[c]
            if len(members) == 1:
                rank[members[0]] = following
                following += 1
                continue
            if get is None:
                get = _getter(colour, terminal_labels)
            sigs = {a: _labelled(rows[a], get) for a in members}
            order = {sig: following + i for i, sig in enumerate(sorted(set(sigs.values())))}
            following += len(order)
            for a in members:
                rank[a] = order[sigs[a]]
        new = {a: rank[a] for a in nts}
        new[start] = 0
        n_new = len(set(new.values()))
        if n_new == n_colours:
            return new
        colour, n_colours = new, n_new


def _isomorphism(g: "Grammar", h: "Grammar", tol: float) -> dict[str, str] | None:
    """A renaming of ``g``'s nonterminals onto ``h``'s (start onto start) under which the two
    grammars have the same productions with probabilities within ``tol``; ``None`` if none.

    The structures must have equal canonical forms (:func:`canonical_form`); then the canonical
    renaming is tried, and if the probabilities do not match under it (a grammar with symmetric
    nonterminals has several renamings of its structure), the renamings that respect the stable
    colours of the refinement are searched with backtracking."""
    if (len(g.nonterminals) != len(h.nonterminals) or len(g.productions) != len(h.productions)
            or set(g.terminals) != set(h.terminals)):
        return None
    (kg, lg), (kh, lh) = canonical_form(g), canonical_form(h)
    if kg != kh:
        return None
    h_rules = {b: {p.rhs: p.prob for p in h.rules[b]} for b in h.nonterminals}

    def rule_ok(a: str, mapping: dict[str, str]) -> bool:
        target = h_rules[mapping[a]]
        for p in g.rules[a]:
            rhs = tuple(mapping.get(s, s) if g.is_nonterminal(s) else s for s in p.rhs)
            q = target.get(rhs)
            if q is None or abs(q - p.prob) > tol:
                return False
        return True

    inverse = {v: b for b, v in lh.items()}
    if len(inverse) == len(lh) and len(set(lg.values())) == len(lg):
        mapping = {a: inverse[lg[a]] for a in g.nonterminals}
        if all(rule_ok(a, mapping) for a in g.nonterminals):
            return mapping
    # Backtracking over nonterminals of equal stable colour, breadth-first from the start symbol.
    colours = []
    for gram in (g, h):
        nts = [a for a in gram.nonterminals if a != gram.start]
        rules = {a: [(p.rhs, 0.0) for p in gram.rules[a]] for a in gram.nonterminals}
        colours.append(_refine(nts, gram.start, rules, _initial_colouring(nts, gram.start), False))
    cg, ch = colours
    order: list[str] = []
    seen: set[str] = set()
    queue = [g.start]
    while queue:
        a = queue.pop(0)
        if a in seen:
            continue
        seen.add(a)
        order.append(a)
        for p in g.rules[a]:
            queue.extend(s for s in p.rhs if g.is_nonterminal(s) and s not in seen)
    order += [a for a in g.nonterminals if a not in seen]
    candidates = {a: [b for b in h.nonterminals if ch[b] == cg[a]] for a in order}
    # A rule of g can be checked once its left side and all nonterminals of its right sides are mapped.
    needs = {a: {a} | {s for p in g.rules[a] for s in p.rhs if g.is_nonterminal(s)} for a in g.nonterminals}
    position = {a: i for i, a in enumerate(order)}
    check_at: dict[str, list[str]] = {a: [] for a in order}
    for a, need in needs.items():
        check_at[max(need, key=position.__getitem__)].append(a)
    mapping: dict[str, str] = {}
    used: set[str] = set()

    def extend(i: int) -> bool:
        if i == len(order):
            return True
        a = order[i]
        for b in candidates[a]:
            if b in used:
                continue
            mapping[a] = b
            used.add(b)
            if all(rule_ok(r, mapping) for r in check_at[a]) and extend(i + 1):
                return True
            del mapping[a]
            used.discard(b)
        return False

    return dict(mapping) if extend(0) else None


def least_general_grammar(sequences: Iterable[Sequence[str]], start: str = "START",
                          prefix: str = "DEMO") -> Grammar:
    """The least-general conforming grammar of a set of sequences (GR 4.6, §4.5.1).

    ``START → DEMO1 | DEMO2 | ...`` with one nonterminal per *unique* sequence (numbered in order of
    first appearance), each producing its sequence with probability one; the probability of
    ``START → DEMOi`` is the relative frequency of that sequence among ``sequences``.  Nonterminal
    names that would clash with a terminal get a trailing ``_``.
    """
    seqs = [tuple(s) for s in sequences]
    if not seqs:
        raise GrammarError("least_general_grammar needs at least one sequence")
    for i, s in enumerate(seqs):
        if not s:
            raise GrammarError(f"sequence {i} is empty: epsilon productions are not supported")
        for sym in s:
            if not isinstance(sym, str) or not sym:
                raise GrammarError(f"sequence {i} contains {sym!r}, not a terminal name")
    counts: dict[tuple[str, ...], int] = {}
    for s in seqs:
        counts[s] = counts.get(s, 0) + 1
    terminals = {sym for s in counts for sym in s}

    def fresh(name: str) -> str:
        while name in terminals:
            name += "_"
        return name

    start = fresh(start)
    names = [fresh(f"{prefix}{i}") for i in range(1, len(counts) + 1)]
    total = len(seqs)
    prods = [Production(start, (name,), c / total) for name, c in zip(names, counts.values())]
    prods += [Production(name, s, 1.0) for name, s in zip(names, counts)]
    return Grammar(prods, start, normalize=True)


def derivation_from_tree(grammar: Grammar, tree) -> list[int]:
    """The derivation of ``tree``: its productions in pre-order, as indices into
    ``grammar.productions``.  Raises :class:`~pgm.errors.DataError` if the tree uses a production
    the grammar lacks, or :class:`~pgm.errors.UnknownTerminalError` for an unknown leaf."""
    from .errors import DataError
    from .tree import Tree

    out: list[int] = []
    stack = [tree]
    while stack:
        node = stack.pop()
        if not isinstance(node, Tree):
            raise DataError(f"not a tree node: {node!r}")
        if not grammar.is_nonterminal(node.label):
            raise DataError(f"tree node {node.label!r} is not a nonterminal of the grammar")
        for c in node.children:
            if not isinstance(c, Tree) and not grammar.is_terminal(c):
                if grammar.is_nonterminal(c):
                    raise DataError(f"tree leaf {c!r} is a nonterminal: the tree is not complete")
                raise UnknownTerminalError(f"unknown terminal {c!r} in tree")
        i = grammar.production_index.get(node.production)
        if i is None:
            raise DataError(f"production {node.label} -> {' '.join(node.rhs)} is not in the grammar")
        out.append(i)
        stack.extend(c for c in reversed(node.children) if isinstance(c, Tree))
    return out


def tree_from_derivation(grammar: Grammar, derivation, *, partial: bool = False):
    """The parse tree of a derivation (pre-order production indices into ``grammar.productions``).

    ``derivation`` may be a list or a 1-d integer tensor; trailing negative entries are padding
    and ignored.  The first production must expand the start symbol and each next one the
    leftmost unexpanded nonterminal.  With ``partial=True`` a derivation that stops early is
    allowed: unexpanded nonterminals stay as leaves (the shape of a truncated sample); otherwise
    it is a :class:`~pgm.errors.DataError`.
    """
    from .errors import DataError
    from .tree import Tree

    steps = derivation.tolist() if torch.is_tensor(derivation) else list(derivation)
    while steps and steps[-1] < 0:
        steps.pop()
    prods = grammar.productions
    if not steps:
        raise DataError("empty derivation")
    # Each frame: [label, children list, index of the next child to fill].
    root_children: list = [None]
    stack: list[tuple[list, int, str]] = [(root_children, 0, grammar.start)]  # (slot list, slot, expected)
    for k, i in enumerate(steps):
        if not stack:
            raise DataError(f"derivation has {len(steps) - k} production(s) after the tree is complete")
        if not (0 <= int(i) < len(prods)):
            raise DataError(f"derivation step {k}: {i} is not a production index")
        slot_list, slot, expected = stack.pop()
        p = prods[int(i)]
        if p.lhs != expected:
            raise DataError(f"derivation step {k}: production {p.lhs} -> {' '.join(p.rhs)} "
                            f"cannot expand {expected!r}")
        children = list(p.rhs)
        slot_list[slot] = (p.lhs, children)
        for j in reversed(range(len(children))):
            if grammar.is_nonterminal(children[j]):
                stack.append((children, j, children[j]))
    if stack and not partial:
        raise DataError(f"derivation is incomplete: {len(stack)} nonterminal(s) left unexpanded")

    # Iterative build (derivations can be deep).
    def build_iter(root):
        out_stack = []
        work = [(root, False)]
        while work:
            node, done = work.pop()
            if not isinstance(node, tuple):
                out_stack.append(node)
            elif done:
                label, children = node
                kids = out_stack[len(out_stack) - len(children):]
                del out_stack[len(out_stack) - len(children):]
                out_stack.append(Tree(label, tuple(kids)))
            else:
                work.append((node, True))
                work.extend((c, False) for c in reversed(node[1]))
        return out_stack[0]

    return build_iter(root_children[0])


def enumerate_trees(grammar: Grammar, max_productions: int):
    """Every complete parse tree with at most ``max_productions`` nonterminal nodes, as
    ``(Tree, log π(T))`` pairs (a brute-force oracle for tests of samplers and parsers).

    Leftmost derivations are expanded depth-first; a partial derivation is cut as soon as it
    plus one production per pending nonterminal exceeds the budget.  The mass missing from the
    enumeration, ``1 - Σ π(T)``, is that of the larger trees (for a consistent grammar).
    """
    prods = grammar.productions
    logs = [math.log(p.prob) if p.prob > 0 else -math.inf for p in prods]
    idx = {a: [grammar.production_index[p.key] for p in rules] for a, rules in grammar.rules.items()}
    nts = [[s for s in p.rhs if grammar.is_nonterminal(s)] for p in prods]
    work: list[tuple[tuple[str, ...], tuple[int, ...], float]] = [((grammar.start,), (), 0.0)]
    while work:
        pending, derivation, lp = work.pop()
        if not pending:
            yield tree_from_derivation(grammar, derivation), lp
            continue
        head, rest = pending[-1], pending[:-1]
        for i in reversed(idx[head]):
            if logs[i] == -math.inf:
                continue
            new_pending = rest + tuple(reversed(nts[i]))
            if len(derivation) + 1 + len(new_pending) > max_productions:
                continue
            work.append((new_pending, derivation + (i,), lp + logs[i]))
