"""Grammar.from_nltk / from_text never change the language of an NLTK PCFG string.

NLTK tells terminals from nonterminals by type (a quoted ``'A'`` is a terminal even when ``A``
has rules); pgm tells them by name.  What pgm cannot express is refused, with the same message
on both paths; everything else reads to the same grammar on both paths, with NLTK's own
classification of every symbol.
"""

import re

import pytest
from hypothesis import given, settings, strategies as st

nltk = pytest.importorskip("nltk")

from pgm.errors import GrammarError  # noqa: E402
from pgm.grammar import Grammar  # noqa: E402

NTS = ("S", "A", "B")
TERMS = ("a", "b", "c")


def _message(exc: GrammarError) -> str:
    """The message without the location prefix (from_text names a line, from_nltk has none)."""
    return re.sub(r"^line \d+: ", "", str(exc))


def _both(text: str):
    """(result or GrammarError) of from_text and of from_nltk(nltk.PCFG.fromstring)."""
    out = []
    for read in (Grammar.from_text, lambda t: Grammar.from_nltk(nltk.PCFG.fromstring(t))):
        try:
            out.append(read(text))
        except GrammarError as exc:
            out.append(exc)
    return out


def test_quoted_terminal_named_like_a_nonterminal_is_refused_on_both_paths():
    text = "S -> A 'A' [1.0]\nA -> 'a' [1.0]"
    a, b = _both(text)
    assert isinstance(a, GrammarError) and isinstance(b, GrammarError)
    assert _message(a) == _message(b) == "quoted terminal 'A' also appears on a left-hand side"


def test_epsilon_is_refused_with_one_message_on_both_paths():
    a, b = _both("S -> A 'b' [0.5] | [0.5]\nA -> 'a' [1.0]")
    assert isinstance(a, GrammarError) and isinstance(b, GrammarError)
    assert _message(a) == _message(b)
    assert "epsilon productions are not supported" in _message(a)


def test_nltk_nonterminal_without_rules_is_not_read_as_a_terminal():
    with pytest.raises(GrammarError, match="nonterminal 'B' .* has no production"):
        Grammar.from_nltk(nltk.PCFG.fromstring("S -> B 'b' [1.0]"))


def test_quoted_terminal_that_names_no_nonterminal_stays_a_terminal():
    g = Grammar.from_nltk(nltk.PCFG.fromstring("S -> A 'B' [1.0]\nA -> 'a' [1.0]"))
    assert g.terminals == ("B", "a") and g.nonterminals == ("S", "A")


@st.composite
def nltk_grammars(draw):
    """An NLTK PCFG string over nonterminals S, A, B (each with rules) and terminals a, b, c,
    as a list of (lhs, [(rhs symbols, weight)]) with rhs symbols tagged ("nt"|"t", name)."""
    n = draw(st.integers(1, len(NTS)))
    nts = NTS[:n]
    sym = st.one_of(st.sampled_from(nts).map(lambda s: ("nt", s)), st.sampled_from(TERMS).map(lambda s: ("t", s)))
    rules = []
    for lhs in nts:
        rhss = draw(st.lists(st.lists(sym, min_size=1, max_size=3).map(tuple), min_size=1, max_size=3,
                             unique=True))
        weights = draw(st.lists(st.integers(1, 5), min_size=len(rhss), max_size=len(rhss)))
        rules.append((lhs, list(zip(rhss, weights))))
    return rules


def _render(rules) -> str:
    lines = []
    for lhs, alts in rules:
        total = sum(w for _, w in alts)
        parts = []
        for rhs, w in alts:
            body = " ".join(f"'{name}'" if kind == "t" else name for kind, name in rhs)
            parts.append(f"{body} [{w / total!r}]".strip())
        lines.append(f"{lhs} -> " + " | ".join(parts))
    return "\n".join(lines)


@settings(max_examples=60, deadline=None)
@given(rules=nltk_grammars())
def test_generated_grammars_read_the_same_on_both_paths(rules):
    text = _render(rules)
    pcfg = nltk.PCFG.fromstring(text)
    a, b = _both(text)
    assert a == b and a.to_text() == b.to_text()
    # every symbol is classified as NLTK classifies it
    for p in pcfg.productions():
        for s in p.rhs():
            assert b.is_terminal(str(s)) == isinstance(s, str)
    assert {(str(p.lhs()), tuple(map(str, p.rhs())), p.prob()) for p in pcfg.productions()} == \
        {(p.lhs, p.rhs, p.prob) for p in b.productions}
    # and pgm's NLTK export reads back to the same grammar
    assert Grammar.from_nltk(b.to_nltk()) == b


@settings(max_examples=60, deadline=None)
@given(rules=nltk_grammars(), data=st.data())
def test_quoting_a_nonterminal_is_refused_identically(rules, data):
    nts = [lhs for lhs, _ in rules]
    victim = data.draw(st.sampled_from(nts))
    i = data.draw(st.integers(0, len(rules) - 1))
    j = data.draw(st.integers(0, len(rules[i][1]) - 1))
    rhs, w = rules[i][1][j]
    rules[i][1][j] = (rhs + (("t", victim),), w)
    if len(set(tuple(name for _, name in r) for r, _ in rules[i][1])) < len(rules[i][1]):
        return  # the mutation duplicated a production once quotes are read away; not this test's subject
    a, b = _both(_render(rules))
    assert isinstance(a, GrammarError) and isinstance(b, GrammarError)
    assert _message(a) == _message(b)
    assert "also appears on a left-hand side" in _message(a)


@settings(max_examples=60, deadline=None)
@given(rules=nltk_grammars(), data=st.data(), weight=st.integers(1, 5))
def test_an_epsilon_production_is_refused_identically(rules, data, weight):
    i = data.draw(st.integers(0, len(rules) - 1))
    rules[i][1].append(((), weight))
    a, b = _both(_render(rules))
    assert isinstance(a, GrammarError) and isinstance(b, GrammarError)
    assert _message(a) == _message(b) == f"empty right-hand side for {rules[i][0]!r}: epsilon productions are not supported"


@settings(max_examples=60, deadline=None)
@given(terms=st.lists(st.text("ab '\"->[]|#()x", min_size=1, max_size=4).filter(lambda t: t.strip() == t and t),
                      min_size=1, max_size=3, unique=True),
       lhs=st.sampled_from(["S", "S1", "NP/VP", "a-b", "S S", "'S'", "[S]"]))
def test_export_to_nltk_reads_back_to_the_same_grammar_or_refuses(terms, lhs):
    """Any terminal strings and start names: to_nltk_string either round-trips exactly through
    NLTK (and through from_text) or raises GrammarError; it never writes another grammar."""
    p = 1.0 / len(terms)
    g = Grammar([(lhs, (t,), p) for t in terms])
    try:
        text = g.to_nltk_string()
    except GrammarError as exc:
        assert ("both quote characters" in str(exc) and any("'" in t and '"' in t for t in terms)) \
            or "not a name NLTK reads" in str(exc)
        return
    assert Grammar.from_nltk(nltk.PCFG.fromstring(text)) == g
    assert Grammar.from_text(text) == g
