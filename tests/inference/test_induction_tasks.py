"""Grammar induction on the thesis' tasks (§4.7): scores, search results, baselines."""

import functools
import math
from collections import Counter

import pytest

from pgm.inference.induction import (BeamSearch, GrammarMH, GrammarScorer, prune_unused, readable_names)
from pgm.models.grammar_prior import GrammarPoissonPrior
from pgm.grammar import Grammar, Production, least_general_grammar
from pgm.parse import log_probability
from pgm.sim.demos import TICTACTOE_GRAMMAR, TICTACTOE_TURNS

# the thesis' 15 observations (GR 4.6: 5, 3, 4, 3), in that order
TTT = [turn for turn, count in TICTACTOE_TURNS for _ in range(count)]

G47 = Grammar.from_text(TICTACTOE_GRAMMAR)  # GR 4.7


def structure(g):
    return Grammar([Production(p.lhs, p.rhs, 1.0) for p in g.productions], g.start, normalize=True)


def size(g):
    return sum(len(p.rhs) for p in g.productions)


def language(g, max_len=12):
    """Every sentence of positive probability up to ``max_len`` symbols (brute force)."""
    out = set()

    def expand(form):
        if len(form) > max_len:
            return
        for i, s in enumerate(form):
            if s in g.rules:
                for p in g.rules[s]:
                    if p.prob > 0:
                        expand(form[:i] + p.rhs + form[i + 1:])
                return
        out.add(form)

    expand((g.start,))
    return out


def yields(g):
    """Nonterminal -> its single sentence, for nonterminals that produce exactly one."""
    out = {}
    for a in g.nonterminals:
        lang = language(Grammar([Production(p.lhs, p.rhs, p.prob) for p in g.productions], a, normalize=True), 60)
        if len(lang) == 1:
            out[a] = next(iter(lang))
    return out


# --- scores ---------------------------------------------------------------------------------
def test_inside_outside_parameters_of_gr46_are_relative_frequencies():
    sc = GrammarScorer(TTT, GrammarPoissonPrior(5, 2, 3))
    g, ll = sc.fitted(least_general_grammar(TTT))
    c = Counter(TTT)
    for p in g.rules["START"]:
        seq = g.rules[p.rhs[0]][0].rhs
        assert p.prob == pytest.approx(c[seq] / 15, abs=1e-9)
    assert ll == pytest.approx(sum(n * math.log(n / 15) for n in c.values()), abs=1e-9)


def test_worked_check_through_the_scorer():
    """THESIS-NOTES: GR 4.7 has about 2.3× the posterior of GR 4.6 (inside-outside parameters)."""
    sc = GrammarScorer(TTT, GrammarPoissonPrior(5, 2, 3))
    s46, s47 = sc.score(least_general_grammar(TTT)), sc.score(G47)
    assert math.exp(s47.log_posterior - s46.log_posterior) == pytest.approx(2.3, abs=0.1)
    # the cache is keyed by structure: a renamed copy costs no new evaluation
    n = sc.evaluations
    renamed = Grammar([Production({"MOVE": "M", "TO": "T"}.get(p.lhs, p.lhs),
                                  tuple({"MOVE": "M", "TO": "T"}.get(s, s) for s in p.rhs), p.prob)
                       for p in G47.productions], "START")
    assert sc.score(renamed).log_posterior == pytest.approx(s47.log_posterior, abs=1e-12)
    assert sc.evaluations == n


# A grammar that keeps near/far and left/right *dependent* (F and N are copies with their own
# parameters): it reaches the upper bounds of both factors of the posterior.
MEMORISE = Grammar.from_text("""
START -> pick_far F | pick_near N
F -> close place_right D | close place_left D
N -> close place_right D | close place_left D
D -> open home
""")


def test_the_posterior_mode_of_eq_4_8_does_not_generalise():
    """Why GR 4.7 is not the MAP grammar: p(G) ≤ max_n Pois(n | η_R) · max_A γ_A (eq. 4.8 is an
    average of γ times Pois(|R|)/|R|·|R|), and p(D | G) ≤ the empirical distribution's likelihood.
    MEMORISE attains both bounds, so it is a global maximum of the posterior, 0.091 nats above GR 4.7."""
    from pgm.models.grammar_prior import poisson_log_pmf

    pri = GrammarPoissonPrior(5, 2, 3)
    sc = GrammarScorer(TTT, pri)
    m, g47 = sc.score(MEMORISE), sc.score(G47)
    gamma_max = max(poisson_log_pmf(k, 2) for k in range(1, 6)) + max(poisson_log_pmf(k, 3) for k in range(1, 9))
    prior_bound = max(poisson_log_pmf(n, 5) for n in range(1, 12)) + gamma_max
    c = Counter(TTT)
    lik_bound = sum(n * math.log(n / 15) for n in c.values())
    assert m.log_prior == pytest.approx(prior_bound, abs=1e-9)
    assert m.log_likelihood == pytest.approx(lik_bound, abs=1e-6)
    assert g47.log_likelihood < lik_bound - 0.02 and g47.log_prior < prior_bound - 0.06
    assert m.log_posterior > g47.log_posterior
    assert language(MEMORISE) == language(G47) == set(TTT)
    assert size(MEMORISE) > size(G47)


def test_occam_select_picks_the_smallest_grammar_inside_the_window():
    from pgm.inference.induction import occam_select
    from pgm.models.grammar_prior import description_length

    sc = GrammarScorer(TTT, GrammarPoissonPrior(5, 2, 3))
    flat = Grammar.from_text("START -> P close L open home\nP -> pick_far | pick_near\nL -> place_left | place_right")
    scores = [sc.score(g) for g in (MEMORISE, G47, flat, least_general_grammar(TTT))]
    lp = [s.log_posterior for s in scores]
    assert occam_select(scores, 0.0) is scores[0]                      # the MAP grammar
    assert occam_select(scores, 0.1) is scores[1]                      # GR 4.7 is 0.09 nats below
    for w in (0.0, 0.05, 0.1, 0.5, 1.0, 3.0):
        ch = occam_select(scores, w)
        inside = [s for s in scores if s.log_posterior >= max(lp) - w]
        assert ch in inside
        assert description_length(ch.grammar) == min(description_length(s.grammar) for s in inside)
    with pytest.raises(Exception):
        occam_select(scores, -1.0)


def test_mh_result_is_consistent_with_its_history():
    res = GrammarMH(GrammarPoissonPrior(5, 2, 3), steps=60).fit(TTT, seed=2)
    assert len(res.history) == 60 and res.steps == 60
    assert res.accepted == sum(r.accepted for r in res.history)
    assert res.map.log_posterior >= res.initial.log_posterior
    assert res.map.log_posterior - res.occam_window <= res.log_posterior <= res.map.log_posterior
    assert bool((log_probability(res.grammar, TTT) > -math.inf).all())
    assert res.log_likelihood == pytest.approx(float(log_probability(res.grammar, TTT).sum()), abs=1e-6)
    # the chain's current posterior changes only on accepted steps
    prev = res.initial.log_posterior
    for r in res.history:
        if not r.accepted:
            assert r.current_log_posterior == prev
        else:
            assert r.current_log_posterior == r.log_posterior
        prev = r.current_log_posterior


def test_prune_unused_keeps_the_likelihood():
    g = Grammar.from_text("S -> A [1.0] | B [0.0]\nA -> a b [1.0]\nB -> b [1.0]")
    p = prune_unused(g)
    assert set(p.nonterminals) == {"S", "A"}
    assert float(log_probability(p, [("a", "b")])[0]) == pytest.approx(0.0)


def test_readable_names_are_unique_and_parseable():
    g = readable_names(G47)
    assert g.start == "START" and len(set(g.nonterminals)) == len(g.nonterminals)
    assert "CLOSE_PLACE_LEFT_OPEN" in g.nonterminals and "CLOSE_PLACE_RIGHT_OPEN" in g.nonterminals
    assert "PICK_NEAR_OR_PICK_FAR_ETC" in g.nonterminals      # the move, then a turn (elided context)
    assert Grammar.from_text(g.to_text()) == g
    assert structure(g).isomorphic(structure(G47))


def test_beam_search_improves_on_the_least_general_grammar():
    res = BeamSearch(GrammarPoissonPrior(5, 2, 3), width=2, max_evaluations=150).fit(TTT)
    assert res.log_posterior > res.initial.log_posterior
    assert bool((log_probability(res.grammar, TTT) > -math.inf).all())


# --- the thesis' tasks on the simulated demonstrations --------------------------------------
@functools.lru_cache(maxsize=None)
def _task(name):
    from pgm.sim.tasks import load_induction_task

    return load_induction_task(name, seed=0)


def tictactoe_outcome(res, task):
    """``(structural, as_good)`` for one run.

    structural (the reported, Occam-selected grammar): GR 4.7 up to names, or a grammar of GR 4.7's
    fit (same likelihood: near/far and left/right chosen independently) with no more symbols that
    produces exactly the four turns.
    as_good (the MAP grammar of the run): produces exactly the four observed turns and scores at
    least GR 4.7's posterior.
    """
    sc = GrammarScorer(task.sequences, GrammarPoissonPrior(5, 2, 3))
    ref = sc.score(G47)
    g = res.grammar
    exact = language(g) == set(task.sequences)
    structural = exact and (structure(g).isomorphic(structure(G47))
                            or (abs(res.log_likelihood - ref.log_likelihood) < 1e-6 and size(g) <= size(G47)))
    m = res.map if res.map is not None else res
    as_good = language(m.grammar) == set(task.sequences) and m.log_posterior >= ref.log_posterior - 1e-9
    return structural, as_good


@pytest.mark.slow
def test_tictactoe_finds_gr47_or_an_equal_fit_smaller_grammar_in_most_seeds():
    from pgm.inference.tasks import induce

    task = _task("tictactoe")
    assert len(task.sequences) == 15 and len(set(task.sequences)) == 4
    bound = GrammarScorer(task.sequences, GrammarPoissonPrior(5, 2, 3)).score(MEMORISE).log_posterior
    outcomes = []
    for seed in range(3):   # the seeds share one corpus, so their inside-outside fits are shared
        res, _ = induce(task, task.primitive_connectivity.connectivity, seed=seed)
        assert res.map.log_posterior <= bound + 1e-9          # MEMORISE is a global maximum
        assert res.log_posterior >= res.map.log_posterior - 1.0 - 1e-12   # inside the Occam window
        outcomes.append(tictactoe_outcome(res, task))
    print("tictactoe (structural, MAP as good as GR 4.7) per seed:", outcomes)
    # The MAP grammar of most runs produces exactly the four turns and beats GR 4.7's posterior
    # (the posterior mode does not generalise, test above).  The reported grammar (task default:
    # 8 chains of 400 steps, the smallest within 1 nat of the MAP) meets the structural criterion
    # in most seeds (measured at e637ae4, seeds 0-4: MAP as good in 5 of 5, structural in seeds 0,
    # 2 and 4; the first three seeds are tested: every MAP as good, at least 2 of 3 structural).
    assert task.chains == 8
    assert sum(a for _, a in outcomes) == 3, outcomes
    assert sum(s for s, _ in outcomes) >= 2, outcomes


BOARD = ("take_board", "close_board", "give_board", "open_board", "home")
SCREW = ("take_screw", "close_screw", "give_screw", "open_screw", "home")


# GR 4.8 written for the three handover orders of the simulation (B = board turn, S = screw turn):
# B B S B S B S S, B S B S B S B S and S B S B S B S B.
GR48 = """
START -> ASSEMBLE_SB | ASSEMBLE_BB
ASSEMBLE_SB -> SBS BOARD SCREW BSB | BOARD SBS BOARD SBS
ASSEMBLE_BB -> BOARD BOARD SBS BOARD SCREW SCREW
BSB -> BOARD SCREW BOARD
SBS -> SCREW BOARD SCREW
BOARD -> take_board GIVE_B home
SCREW -> take_screw GIVE_S home
GIVE_B -> close_board give_board open_board
GIVE_S -> close_screw give_screw open_screw
"""


def test_gr48_abstracts_the_turns_and_produces_the_simulated_orders():
    g = Grammar.from_text(GR48)
    ys = yields(g)
    assert ys["BOARD"] == BOARD and ys["SCREW"] == SCREW
    from pgm.sim.demos import make_demos, sequences

    assert language(g, 40) == set(sequences(make_demos("toolbox", seed=0)))


@pytest.mark.slow
def test_toolbox_abstracts_both_turns_and_beats_gr48():
    """GR 4.8's claims on the simulated demonstrations (η = 9, 2, 2, inside-outside parameters).

    Plain MH from GR 4.6 (``init="lgg"``, the thesis): its MAP grammar reaches at least GR 4.8's
    posterior in 400 steps, but does not abstract the turns (measured: board turn 1 of 6 seeds,
    screw turn 0 of 6; README).  The task default (``init="beam"``: MH from the beam-search grammar)
    reports a grammar in which nonterminals produce exactly the full board turn and the full
    screw turn, with a MAP posterior at least GR 4.8's (measured: both turns in 5 of 6 seeds, seeds
    0-5; seed 3 keeps only the board turn)."""
    from pgm.inference.tasks import induce

    task = _task("toolbox")
    assert len(task.sequences) == 3 and all(len(s) == 40 for s in task.sequences)
    assert task.init == "beam"
    ref = GrammarScorer(task.sequences, GrammarPoissonPrior(9, 2, 2)).score(Grammar.from_text(GR48))
    conn = task.primitive_connectivity.connectivity
    plain, _ = induce(task, conn, seed=0, init="lgg")
    assert plain.map.log_posterior >= ref.log_posterior
    assert bool((log_probability(plain.grammar, task.sequences) > -math.inf).all())
    from pgm.inference.operators import is_connected

    for seed in range(2):
        res, _ = induce(task, conn, seed=seed)
        assert language(res.grammar, 40) == set(task.sequences)
        assert is_connected(res.grammar, conn)
        ys = set(yields(res.grammar).values())
        print(f"toolbox seed {seed}: log posterior {res.log_posterior:.3f} (MAP {res.map.log_posterior:.3f}, "
              f"GR 4.8: {ref.log_posterior:.3f}), board turn abstracted: {BOARD in ys}, screw turn: {SCREW in ys}")
        assert res.map.log_posterior >= ref.log_posterior
        assert res.log_posterior >= res.map.log_posterior - 1.0 - 1e-12
        assert BOARD in ys and SCREW in ys


def test_posterior_traces_rescore_the_accepted_grammars():
    """Under the run's own prior the trace is the chain's recorded log posterior; every prior's
    trace is log-likelihood + that prior's log p(G)."""
    from pgm.connectivity import UNRESTRICTED
    from pgm.inference.tasks import induce, posterior_traces
    from pgm.models.grammar_prior import PRIOR_NAMES, make_prior
    from pgm.sim.tasks import induction_task

    task = induction_task(TTT)
    res, _ = induce(task, UNRESTRICTED, steps=25, seed=2, chains=1)
    tr = posterior_traces(res, task)
    acc = [r for r in res.history if r.accepted and r.grammar is not None]
    assert tr["step"] == [r.step for r in acc] and len(acc) > 0
    assert tr["grammar-poisson"] == pytest.approx([r.log_posterior for r in acc])
    for name in PRIOR_NAMES:
        p = make_prior(name, eta_rules=5.0, eta_productions=2.0, eta_length=3.0)
        assert tr[name] == pytest.approx([r.log_likelihood + p.log_prob(r.grammar) for r in acc])
