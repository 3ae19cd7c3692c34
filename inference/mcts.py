"""Monte Carlo tree search over grammar rewrites (issue 15; the thesis' future work, §4.8).

The thesis closes its induction chapter by noting that what grammar induction wants is the best
grammar, not a sample of the posterior, and names Monte Carlo tree search as the way to look for
it.  :class:`MCTSearch` is that search: a tree whose root is the start grammar (the
least-general grammar, GR 4.6, unless given) and whose edges are operator applications from a
node's grammar — the compound rewrites of :func:`pgm.inference.search.neighbours` (chunk, merge,
insert, abstract, generalise, prefix/suffix factoring, repeat; the thesis' merge, chunk and
insert among them).  Each iteration

1. *selects* a path from the root by UCT (Kocsis & Szepesvári 2006): at an expanded node, the
   child maximising ``Q + c · sqrt(ln N / n)``, where ``Q`` is the child's best (``backup="max"``)
   or mean return rescaled to [0, 1] between the start grammar's log posterior (returns below it
   count as it) and the highest return so far (log posteriors differ by hundreds of nats under
   the MDL priors, so a fixed scale would not do), ``n`` its visits and ``N`` those of its
   siblings together; a subtree with nothing left to expand is skipped;
2. *expands* the unexpanded node it reached: every move of its grammar is scored and becomes a
   child with one visit worth its own log posterior (a move to a grammar already in the tree, or
   to one that loses an observed sequence, is dropped) — scoring all moves at once, rather than
   one random move per iteration, is what let the search find the repeat family's recursion in
   a few iterations instead of not at all in 40;
3. *rolls out* ``rollout_depth`` random moves (the seed's stream) from the best new child;
4. *backs up* the return — the highest log posterior on that child and its rollout — to every
   node on the path.

Grammars are scored like the chain's proposals (inside–outside parameters, the prior, one shared
:class:`pgm.inference.induction.GrammarScorer` cache, unused productions pruned).  The search
reports the grammar of every scored one that :func:`pgm.inference.induction.occam_select`
picks (window ``occam_window``; 0 = the best grammar seen); ``result.map`` is the best grammar
seen, which is never worse than the start grammar.  The budget is ``iterations`` and/or
``time_limit`` seconds (whichever ends first); with an iteration budget alone a seed gives the
same search every time.  Progress goes to stderr (:mod:`pgm.progress`).

::

    from pgm.corpora import induction_families
    from pgm.inference.mcts import MCTSearch
    from pgm.models.grammar_prior import MDLPrior

    fam = induction_families()["repeat"]
    res = MCTSearch(MDLPrior(), iterations=5, progress_bar=False).fit(fam.sequences, seed=0)
    print(res.grammar.pretty(), res.map.log_posterior)
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field

from pgm.connectivity import UNRESTRICTED, Connectivity
from pgm.errors import ConfigError
from pgm.grammar import Grammar, canonical_form, least_general_grammar
from pgm.progress import progress

from .induction import GrammarMH, GrammarScorer, InductionResult, Score, _prepare, step_record
from .search import neighbours, search_result

__all__ = ["MCTSearch"]


@dataclass(eq=False)
class _Node:
    score: Score
    parent: "_Node | None"
    move: str
    expanded: bool = False               # its moves were listed and scored
    children: list = field(default_factory=list)
    done: bool = False                   # nothing left to expand in this subtree
    visits: int = 0
    total: float = 0.0                   # sum of the returns backed up through this node
    best: float = -math.inf              # the highest return backed up through it


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    return value


class MCTSearch:
    """UCT over grammar rewrites with random rollouts scored by the posterior (module doc).

    ``iterations``: most tree iterations (``None``: only ``time_limit`` bounds the search);
    ``time_limit``: seconds (``None``: none); at least one of them must be given.
    ``rollout_depth``: random moves per rollout (0: none, the return is the new node's own
    posterior); ``exploration``: the UCT constant ``c``; ``backup``: ``"max"`` (a child's ``Q`` is
    the best return below it, as suits a search for one best grammar) or ``"mean"`` (textbook
    UCT).  The defaults (``c = 0.1``, ``"max"``) were chosen on three family cases (factor under
    MDL and Grammar Poisson, nested under MDL; seed 0, 8 iterations): ``c = 0.7`` with either
    backup stalled 40 nats below the factor grammar under MDL, expanding the symmetric
    one-position abstractions side by side instead of going deeper; ``occam_window``: as in
    :class:`pgm.inference.induction.GrammarMH`; ``chunk_limit``: chunk candidates per grammar
    (:func:`pgm.inference.search.chunk_candidates`).
    """

    def __init__(self, prior, *, iterations: int | None = 200, time_limit: float | None = None,
                 rollout_depth: int = 3, exploration: float = 0.1, connectivity: Connectivity = UNRESTRICTED,
                 occam_window: float = 1.0, chunk_limit: int = 40, progress_bar: bool = True,
                 backup: str = "max"):
        if backup not in ("max", "mean"):
            raise ConfigError(f"backup must be 'max' or 'mean', got {backup!r}")
        self.backup = backup
        if iterations is None and time_limit is None:
            raise ConfigError("MCTS needs a budget: iterations, a time limit in seconds, or both")
        self.iterations = None if iterations is None else _positive_int("iterations", iterations)
        if time_limit is not None:
            if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or \
                    not (math.isfinite(time_limit) and time_limit > 0):
                raise ConfigError(f"the time limit must be a positive finite number of seconds, got {time_limit!r}")
            time_limit = float(time_limit)
        self.time_limit = time_limit
        if isinstance(rollout_depth, bool) or not isinstance(rollout_depth, int) or rollout_depth < 0:
            raise ConfigError(f"rollout_depth must be an integer >= 0, got {rollout_depth!r}")
        self.rollout_depth = rollout_depth
        if not (isinstance(exploration, (int, float)) and math.isfinite(exploration) and exploration >= 0):
            raise ConfigError(f"the exploration constant must be finite and >= 0, got {exploration!r}")
        self.exploration = float(exploration)
        if not (isinstance(occam_window, (int, float)) and occam_window >= 0):
            raise ConfigError(f"the Occam window must be >= 0 nats, got {occam_window!r}")
        self.occam_window = float(occam_window)
        self.chunk_limit = _positive_int("chunk_limit", chunk_limit)
        self.prior = prior
        self.connectivity = connectivity
        self.progress_bar = progress_bar

    # -- the pieces of one iteration ------------------------------------------------------------
    def _moves(self, g: Grammar, rng: random.Random) -> list:
        moves = list(neighbours(g, self.connectivity, self.chunk_limit))
        rng.shuffle(moves)
        return moves

    def _uct(self, node: _Node, live: list, lo: float, hi: float) -> _Node:
        span = hi - lo if hi > lo else 1.0
        log_n = math.log(max(sum(c.visits for c in live), 1))

        def value(c: _Node) -> float:
            q = c.best if self.backup == "max" else c.total / c.visits
            return (q - lo) / span + self.exploration * math.sqrt(log_n / c.visits)
        return max(live, key=value)

    def _select(self, root: _Node, lo: float, hi: float) -> _Node | None:
        """The node to expand: down by UCT through expanded nodes; an expanded node with nothing
        left below it is marked done and skipped.  ``None`` when the whole tree is done."""
        while not root.done:
            node = root
            while True:
                if not node.expanded:
                    return node
                live = [c for c in node.children if not c.done]
                if not live:
                    node.done = True
                    break
                node = self._uct(node, live, lo, hi)
        return None

    def fit(self, sequences, init: Grammar | None = None, *, seed: int | None = None,
            scorer: GrammarScorer | None = None) -> InductionResult:
        """Search from ``init`` (default: the least-general grammar of ``sequences``); ``seed``
        seeds the rollouts (and the order of equal moves); ``scorer`` shares a score cache with
        other runs."""
        seqs = _prepare(sequences)
        rng = random.Random(0 if seed is None else int(seed))
        scorer = scorer or GrammarMH(self.prior).scorer(seqs)   # the chain's default: the incremental scorer
        start = init if init is not None else least_general_grammar(seqs)
        s0 = scorer.score(start)
        root = _Node(GrammarMH._pruned(scorer, s0), None, "start")
        visited: dict = {}                   # canonical key -> (Score, iteration first scored)
        state = {"it": 0, "best": root.score}

        def scored(g: Grammar, already: Score | None = None) -> Score:
            sc = already or GrammarMH._pruned(scorer, scorer.score(g))
            if sc.log_posterior > -math.inf:
                visited.setdefault(canonical_form(sc.grammar)[0], (sc, state["it"]))
                if sc.log_posterior > state["best"].log_posterior:
                    state["best"] = sc
            return sc

        scored(start, s0)
        scored(root.score.grammar, root.score)
        in_tree = {canonical_form(root.score.grammar)[0]}
        lo = hi = root.score.log_posterior   # returns below the start count as the start's
        root.visits, root.total = 1, lo
        history = []
        deadline = None if self.time_limit is None else time.perf_counter() + self.time_limit

        def out_of_time() -> bool:
            return deadline is not None and time.perf_counter() >= deadline

        bar = progress(total=self.iterations, desc="MCTS") if self.progress_bar else None
        try:
            while (self.iterations is None or state["it"] < self.iterations) and not out_of_time():
                node = self._select(root, lo, hi)
                if node is None:
                    break                                # every grammar reachable was expanded
                state["it"] += 1
                node.expanded = True                     # expansion: every move of the node, scored
                for label, g in self._moves(node.score.grammar, rng):
                    key = canonical_form(g)[0]
                    if key in in_tree:
                        continue
                    in_tree.add(key)
                    sc = scored(g)
                    if sc.log_posterior > -math.inf:
                        in_tree.add(canonical_form(sc.grammar)[0])
                        v = max(sc.log_posterior, lo)
                        node.children.append(_Node(sc, node, label, visits=1, total=v, best=v))
                    if out_of_time():
                        break
                if not node.children:
                    node.done = True
                    lead, ret = node, node.score.log_posterior
                else:
                    lead = max(node.children, key=lambda c: c.score.log_posterior)
                    ret, g = lead.score.log_posterior, lead.score.grammar
                    for _ in range(self.rollout_depth):  # rollout from the best new child
                        moves = list(neighbours(g, self.connectivity, self.chunk_limit))
                        if not moves or out_of_time():
                            break
                        sc = scored(moves[rng.randrange(len(moves))][1])
                        if sc.log_posterior == -math.inf:
                            break
                        ret, g = max(ret, sc.log_posterior), sc.grammar
                    lead.total = lead.best = max(ret, lo)
                hi = max(hi, ret)
                n = node
                while n is not None:                     # back-up
                    n.visits += 1
                    n.total += max(ret, lo)
                    n.best = max(n.best, ret)
                    n = n.parent
                history.append(step_record(state["it"], lead.move.split(" ", 1)[0], lead is not node,
                                           lead.score.log_posterior, lead.score.log_likelihood,
                                           lead.score.log_prior, 0.0, 0.0, 1.0, lead.score.grammar,
                                           state["best"].log_posterior))
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
        expanded = sum(r.accepted for r in history)
        visited = visited or {canonical_form(root.score.grammar)[0]: (root.score, 0)}
        return search_result(visited, s0, "mcts", expanded, history, self.occam_window, steps=state["it"])
