"""Readable nonterminal names that say what each nonterminal produces.

Induced grammars come with arbitrary nonterminal names (``N4``, or whatever a merge kept).
:func:`readable_names` renames every nonterminal but the start after a description of its yield,
read off its rules:

* a fixed sentence: its terminals (``CLOSE_PLACE_LEFT_OPEN``), a nonterminal repeated in a row
  once with ``TWICE`` or ``3_TIMES`` …;
* alternatives: their common prefix and suffix, and between them the differing parts joined by
  ``OR`` (``PICK_NEAR_OR_PICK_FAR``, ``U_P_OR_Q_V``), marked ``ALT`` when a part has several
  words (``ALT_A_OR_B_C``), and ``OPT`` when one alternative lacks the middle part
  (``B -> b C | C`` is ``OPT_B_...``);
* a recursion ``A -> X A | Y`` (any number of ``X`` then ``Y``): ``X_REPEAT`` when ``X`` and ``Y``
  are the same, else ``X_REPEAT_THEN_Y`` (``N -> b a N | b`` is ``B_A_REPEAT_THEN_B``); the
  left recursion ``A -> A X | Y`` is ``Y_THEN_X_REPEAT``;
* anything else (a centre recursion, a mutual recursion that inlining the single-rule
  nonterminals does not resolve): ``LIKE_`` and the nonterminal's shortest yield.

Single-rule nonterminals are read through (``L -> I L | I`` with ``I -> u P v`` is the repeat of
``U_P_OR_Q_V``).  A description longer than ``max_len`` characters first drops the context its
alternatives share (``PICK_NEAR_OR_PICK_FAR_ETC``), then is elided in the middle with ``ETC``
(``TAKE_BOARD_ETC_HOME``); descriptions that elide alike keep a middle word that tells them apart
(``PICK_NEAR_ETC_PLACE_LEFT_ETC``), and words are cut if even that is too long.  Names are unique
(``_2``, ``_3`` … where nothing else tells them apart), at most ``max_len`` characters, made of ``[A-Za-z0-9_]``, and never
equal a terminal or the start symbol.  Renaming changes nothing else: the same productions and
probabilities under the new names, so every sentence keeps its probability.

::

    from pgm.grammar import Grammar
    from pgm.inference.naming import readable_names

    g = readable_names(Grammar.from_text("S -> s N2 e\\nN2 -> b a N2 | b"))
    print(g.to_text())          # S -> s B_A_REPEAT_THEN_B e ...
"""

from __future__ import annotations

import itertools
import re

from pgm.grammar import Grammar, Production

__all__ = ["readable_names", "describe_nonterminals", "shortest_yields"]

_BAD = re.compile(r"[^A-Za-z0-9_]+")
_EXPAND_CAP = 48          # symbols a read-through right-hand side may grow to
_UNIT_CAP = 24            # words a description may hold before it is cut (elision bounds it anyway)


_KEYWORDS = frozenset({"ETC", "OR", "ALT", "OPT", "REPEAT", "THEN", "TWICE", "LIKE"})


def _word(t: str) -> str:
    return _BAD.sub("_", t).strip("_").upper() or "T"


def shortest_yields(grammar: Grammar) -> dict[str, tuple[str, ...] | None]:
    """Each nonterminal's shortest terminal yield (ties: the first found), ``None`` if it derives
    no finite sentence.  A fixed point over the productions (Knuth's shortest-derivation idea with
    lengths as costs)."""
    nts = grammar.nonterminal_index
    best: dict[str, tuple[str, ...] | None] = {a: None for a in grammar.nonterminals}
    changed = True
    while changed:
        changed = False
        for p in grammar.productions:
            parts = []
            for s in p.rhs:
                if s in nts:
                    if best[s] is None:
                        break
                    parts.extend(best[s])
                else:
                    parts.append(s)
            else:
                cur = best[p.lhs]
                if cur is None or len(parts) < len(cur):
                    best[p.lhs] = tuple(parts)
                    changed = True
    return best


class _Describer:
    """Word lists describing each nonterminal's yield (one pass per nonterminal, memoised)."""

    def __init__(self, grammar: Grammar):
        self.g = grammar
        self.nts = grammar.nonterminal_index
        self.start = grammar.start
        self.shortest = shortest_yields(grammar)
        self.memo: dict[str, list[str] | None] = {}
        self.busy: set[str] = set()

    def expand(self, rhs, stack) -> tuple:
        """``rhs`` with every single-rule non-start nonterminal not on ``stack`` read through."""
        out: list = []
        for s in rhs:
            rules = self.g.rules.get(s, ()) if s in self.nts else ()
            if len(rules) == 1 and s != self.start and s not in stack:
                inner = self.expand(rules[0].rhs, stack | {s})
                if len(out) + len(inner) <= _EXPAND_CAP:
                    out.extend(inner)
                    continue
            out.append(s)
        return tuple(out)

    def fallback(self, a) -> list[str]:
        y = self.shortest[a]
        return [("NO_YIELD", False)] if y is None else [("LIKE", False)] + [(_word(t), False) for t in y[:_UNIT_CAP]]

    def describe(self, a) -> list[tuple[str, bool]] | None:
        """The words describing ``a`` (each with a flag: context shared by all alternatives, which
        elision drops first), or ``None`` where only the shortest yield describes it (then
        any description that contains ``a`` falls back too: ``LIKE_`` names a whole nonterminal)."""
        if a in self.memo:
            return self.memo[a]
        if a in self.busy:             # a cycle not resolved by reading through
            return None
        self.busy.add(a)
        try:
            out = self._describe(a)
        finally:
            self.busy.discard(a)
        if out is not None and len(out) > _UNIT_CAP:  # keep both ends
            out = out[:_UNIT_CAP // 2] + _kw("ETC") + out[len(out) + 1 - _UNIT_CAP // 2:]
        self.memo[a] = out
        return out

    def _describe(self, a):
        alts = [self.expand(p.rhs, frozenset({a})) for p in self.g.rules[a]]
        rec = [r for r in alts if a in r]
        base = [r for r in alts if a not in r]
        rec = [r for r in rec if r != (a,)]          # A -> A adds no sentence
        if not rec and len(self.g.rules[a]) == 1:    # one sentence form: read its parts (runs of one part)
            return self.sequence(self.g.rules[a][0].rhs)
        if not rec:
            return self.alternatives(base)
        if not base:
            return None
        if all(r.count(a) == 1 and r[-1] == a for r in rec):        # A -> X A | Y : X* Y
            x, y = self.alternatives([r[:-1] for r in rec]), self.alternatives(base)
            if x is None or y is None:
                return None
            return x + _kw("REPEAT") if _same(x, y) else x + _kw("REPEAT", "THEN") + y
        if all(r.count(a) == 1 and r[0] == a for r in rec):         # A -> A X | Y : Y X*
            x, y = self.alternatives([r[1:] for r in rec]), self.alternatives(base)
            if x is None or y is None:
                return None
            return x + _kw("REPEAT") if _same(x, y) else y + _kw("THEN") + x + _kw("REPEAT")
        return None

    def sequence(self, rhs):
        out: list[tuple[str, bool]] = []
        runs = [(s, len(list(grp))) for s, grp in itertools.groupby(rhs)]
        for s, k in runs:
            if s in self.nts and k > 1:                # Y Y Y: Y's description, 3_TIMES
                d = self.describe(s)
                if d is None:
                    return None
                out.extend(d + _kw("TWICE" if k == 2 else f"{k}_TIMES"))
            elif s in self.nts:
                d = self.describe(s)
                if d is None:
                    return None
                out.extend(d)
            else:
                out.extend([(_word(s), False)] * k)
        return out

    def alternatives(self, rows):
        rows = list(dict.fromkeys(rows))
        if not rows:
            return None
        if len(rows) == 1:
            return self.sequence(rows[0])
        n = min(len(r) for r in rows)
        p = 0
        while p < n and len({r[p] for r in rows}) == 1:
            p += 1
        q = 0
        while q < n - p and len({r[len(r) - 1 - q] for r in rows}) == 1:
            q += 1
        mids = [r[p:len(r) - q] for r in rows]
        optional = any(not m for m in mids)
        parts = [self.sequence(m) for m in mids if m]
        if any(x is None for x in parts):
            return None
        parts = list(map(list, dict.fromkeys(map(tuple, parts))))
        core = parts[0] if len(parts) == 1 else sum((_kw("OR") + x for x in parts[1:]), list(parts[0]))
        if len(parts) > 1 and any(len(x) > 1 for x in parts):
            core = _kw("ALT") + core
        if optional:
            core = _kw("OPT") + core
        pre, suf = self.sequence(rows[0][:p]), self.sequence(rows[0][len(rows[0]) - q:])
        if pre is None or suf is None:
            return None
        return [(w, True) for w, _ in pre] + core + [(w, True) for w, _ in suf]


def _kw(*words) -> list[tuple[str, bool]]:
    return [(w, False) for w in words]


def _same(x, y) -> bool:
    return [w for w, _ in x] == [w for w, _ in y]


def _candidates(flagged: list[tuple[str, bool]], max_len: int) -> list[str]:
    """Names for one description, best first, each within ``max_len``: in full; else without the
    context the alternatives share, marked ``ETC`` (``PICK_NEAR_OR_PICK_FAR_ETC``) or unmarked; else
    elided in the middle with ``ETC`` (``TAKE_BOARD_ETC_HOME``); then, to tell apart descriptions
    that elide alike, ones that keep one middle word (``PICK_NEAR_ETC_PLACE_LEFT_ETC``); last the
    ends cut."""
    words = [w for w, _ in flagged]
    full = "_".join(words)
    if len(full) <= max_len:
        return [full]
    out = []
    core = [w for w, ctx in flagged if not ctx]
    if core and len(core) < len(words):
        out += ["_".join(core + ["ETC"]), "_".join(core)]
    out += ["_".join(words[:i] + ["ETC"] + words[-k:]) for i in range(len(words) - 2, 0, -1)
            for k in (1, 2) if i + k < len(words)]
    for m in range(1, len(words) - 1):
        if words[m] in _KEYWORDS or words[m].endswith("_TIMES"):
            continue
        out += ["_".join([words[0], "ETC", words[m], "ETC", words[-1]]), "_".join([words[0], "ETC", words[m], "ETC"]),
                "_".join(["ETC", words[m], "ETC", words[-1]])]
    budget = max(1, (max_len - 5) // 2)        # FIRST_ETC_LAST with both words cut
    out += [f"{words[0][:budget].rstrip('_')}_ETC_{words[-1][:budget].strip('_')}", full[:max_len].rstrip("_")]
    return list(dict.fromkeys(c for c in out if len(c) <= max_len))


def describe_nonterminals(grammar: Grammar, max_len: int = 28) -> dict[str, list[str]]:
    """``{nonterminal: candidate names, best first}`` for every nonterminal but the start (not yet
    made unique)."""
    d = _Describer(grammar)
    return {a: _candidates(d.describe(a) or d.fallback(a), max_len) for a in grammar.nonterminals
            if a != grammar.start}


def readable_names(grammar: Grammar, max_len: int = 28) -> Grammar:
    """``grammar`` with every nonterminal but the start renamed after what it produces (module
    docstring); the productions and probabilities are unchanged."""
    if max_len < 8:
        raise ValueError(f"max_len must be at least 8, got {max_len}")
    start = grammar.start
    taken = set(grammar.terminals) | {start}
    names = {start: start}
    cands = describe_nonterminals(grammar, max_len)
    firsts: dict[str, int] = {}
    holders: dict[str, int] = {}            # candidate -> how many nonterminals list it
    for c in cands.values():
        firsts[c[0]] = firsts.get(c[0], 0) + 1
        for x in set(c):
            holders[x] = holders.get(x, 0) + 1
    for a, mine in cands.items():
        cand = mine[0]
        if firsts[cand] > 1 or cand in taken:       # elides like another: the first candidate no other has
            # another nonterminal lists c too (was the set of all other lists' candidates: quadratic)
            cand = next((c for c in mine if holders[c] == 1 and c not in taken), cand)
        if cand in taken:
            k = 2
            while True:
                tail = f"_{k}"
                c = cand[:max_len - len(tail)].rstrip("_") + tail
                if c not in taken:
                    break
                k += 1
            cand = c
        taken.add(cand)
        names[a] = cand
    ren = names.get
    return Grammar([Production(ren(p.lhs), tuple(ren(s, s) for s in p.rhs), p.prob) for p in grammar.productions],
                   start, normalize=True)
