"""Attribute grammars (thesis §2.2) and the movement-primitive evaluation scheme (§4.6).

Part 1, the core: an :class:`AttributeGrammar` is a :class:`~pgm.grammar.Grammar` whose
productions carry :class:`Semantics` written in Python.  An attribute set is a plain ``dict``
(never changed in place; every step builds a new one).  Evaluating a production of ``A`` with
the attribute set ``attrs`` of ``A``:

1. ``condition(attrs)`` is the production's ``assert`` on what ``A`` inherited; a production
   whose condition fails is removed from consideration before anything is drawn;
2. the right-hand side is evaluated symbol by symbol, left to right (sequentially): child ``i``
   starts from ``inherit(attrs, i)`` and, when it returns its attribute set ``out``, ``A``
   continues with ``receive(attrs, i, out)``;
3. ``finish(attrs)`` gives the attribute set ``A`` returns (its synthesized attributes).

``receive``/``finish`` may return ``None``: an ``assert`` on synthesized attributes failed.  A
terminal is evaluated by the grammar's ``terminal(symbol, attrs)`` (default: it returns
``attrs``), which may fail the same way.

It is a stochastic program like :func:`pgm.models.grammar_program`: each expansion is a
categorical site over the productions of ``A`` (value = the index in ``grammar.rules[A]``), with
probability zero for the productions whose conditions fail, so the site's distribution is the
PCFG restricted to those alternatives.  When an alternative fails later (a synthesized assert
or an unproducible child), the next one is drawn from the remaining alternatives (site
``"<address>#<attempt>"``): the alternatives are tried in a random order weighted by their
probabilities, the thesis' parallel attribute sets (§4.6.3).  A nonterminal hands its
attribute sets to the production that uses it one at a time, in that order: when a later
symbol of that production fails, the nonterminal's next attribute set is tried (a
backtracking search whose first success is the sample).  When producibility is decided by
the conditions (a failing alternative fails whatever is drawn below it; GR 2.2 and aⁿbⁿcⁿ
below), the production that finally succeeds is distributed as ``p_k / Σ_{j producible} p_j``:
the PCFG restricted to the producible alternatives.  :meth:`AttributeGrammar.derivations` and
:meth:`AttributeGrammar.sentence_probability` compute that distribution exactly by enumeration;
:meth:`AttributeGrammar.program` is the Pyro program; :meth:`AttributeGrammar.sample` the same
evaluator drawing from a ``torch.Generator`` (no Pyro).

Part 2, :func:`movement_grammar`: any PCFG whose terminals name primitives of a
:class:`~pgm.promp.Library`, plus ``keywords`` per terminal, becomes an attribute grammar with
the attributes ``transition``, ``viapoints`` and ``targets`` (§4.6.1-4.6.2, GR 4.2-4.5); the
terminals synthesize ``endpoint`` and their conditioned ProMP.  ``produce(targets)`` returns a
:class:`Production`: the sequence, the conditioned ProMPs, one continuous trajectory through all
of them, the attributed parse tree, and when nothing is producible an empty sequence with a
message naming the target that could not be met.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import torch

from pgm.errors import ConfigError, DataError, RecursionLimitError
from pgm.grammar import Grammar
from pgm.tree import Tree

DTYPE = torch.float64
#: default depth guard of the evaluator (nonterminal levels, root = 1)
DEFAULT_MAX_DEPTH = 150
#: the largest jump (max-norm, state-space units) allowed between consecutive primitives
JUMP_TOLERANCE = 1e-3
#: variance given to the state dimensions a target leaves free (conditioning ignores them)
_FREE_VARIANCE = 1e8

__all__ = [
    "Semantics", "AttrNode", "AttributeGrammar", "depth_grammar", "anbncn_grammar", "builtin",
    "BUILTINS", "in_anbncn", "MovementGrammar", "Production", "movement_grammar", "reachable",
    "JUMP_TOLERANCE", "sample_builtin",
]


# --------------------------------------------------------------------------------------------
# the core
# --------------------------------------------------------------------------------------------

@contextlib.contextmanager
def _one_thread():
    """Run many small tensor operations on one thread (restores the setting afterwards)."""
    old = torch.get_num_threads()
    if old == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _pass(attrs, i=None, out=None):
    return attrs


@dataclass(frozen=True)
class Semantics:
    """The attribute rules of one production (see the module docstring).

    ``condition(attrs) -> bool`` the assert on the left side's inherited attributes;
    ``inherit(attrs, i) -> dict`` the attribute set child ``i`` starts with;
    ``receive(attrs, i, out) -> dict | None`` the left side's attributes after child ``i``;
    ``finish(attrs) -> dict | None`` what the left side returns.  Defaults: always true, pass
    the attributes down unchanged, ignore the child, return the attributes.
    """

    condition: Callable[[dict], bool] | None = None
    inherit: Callable[[dict, int], dict] | None = None
    receive: Callable[[dict, int, dict], dict | None] | None = None
    finish: Callable[[dict], dict | None] | None = None


_DEFAULT = Semantics()


@dataclass(frozen=True, eq=False)
class AttrNode:
    """A node of an attributed parse tree.

    ``symbol``; ``production`` (index into ``grammar.productions``; ``None`` for a terminal);
    ``inherited`` and ``synthesized`` attribute sets; ``children`` (``AttrNode``s); ``prob`` the
    probability the sampler gave the chosen production at its last draw, among the alternatives
    still allowed (1 for terminals); ``attempts`` how many alternatives were tried (the last one
    succeeded); ``grammar_prob`` the production's probability in the grammar.
    """

    symbol: str
    production: int | None
    inherited: dict
    synthesized: dict
    children: tuple = ()
    prob: float = 1.0
    attempts: int = 1
    grammar_prob: float = 1.0

    @property
    def is_terminal(self) -> bool:
        return self.production is None

    def leaves(self) -> tuple["AttrNode", ...]:
        """The terminal nodes, left to right."""
        out, stack = [], [self]
        while stack:
            node = stack.pop()
            if node.is_terminal:
                out.append(node)
            else:
                stack.extend(reversed(node.children))
        return tuple(out)

    def sentence(self) -> tuple[str, ...]:
        return tuple(n.symbol for n in self.leaves())

    def to_tree(self) -> Tree:
        """The plain parse tree (:class:`pgm.tree.Tree`)."""
        def build(node):
            return Tree(node.symbol, tuple(c.symbol if c.is_terminal else build(c) for c in node.children))
        return build(self)

    def nodes(self):
        """``(path, node)`` pairs in pre-order."""
        stack = [((), self)]
        while stack:
            path, node = stack.pop()
            yield path, node
            stack.extend((path + (i,), c) for i, c in reversed(list(enumerate(node.children))))


class _Uniforms:
    """Uniform numbers from a ``torch.Generator``, drawn in blocks (one call per block)."""

    def __init__(self, generator, block: int = 4096):
        self.generator, self.block, self.buf, self.pos = generator, block, [], 0

    def __call__(self) -> float:
        if self.pos >= len(self.buf):
            self.buf = torch.rand(self.block, generator=self.generator, dtype=DTYPE).tolist()
            self.pos = 0
        self.pos += 1
        return self.buf[self.pos - 1]


def _site(symbol: str, path: tuple[int, ...], attempt: int) -> str:
    from pgm.models.program import address

    name = address(symbol, path)
    return name if attempt == 0 else f"{name}#{attempt}"


class AttributeGrammar:
    """A grammar with attribute rules per production (module docstring).

    ``grammar`` a :class:`~pgm.grammar.Grammar`; ``semantics`` maps productions to
    :class:`Semantics`, each production named by its index, its ``(lhs, rhs)`` key or the text
    ``"A -> a A b"`` (unnamed productions get the defaults); ``terminal(symbol, attrs)`` evaluates
    terminals (``None`` = failed assert); ``accept(attrs)`` is a final assert on what the start
    symbol returns (a failing root alternative is retried like any other); ``max_depth`` the
    depth guard (:class:`~pgm.errors.RecursionLimitError`).
    """

    def __init__(self, grammar: Grammar, semantics: Mapping | None = None, *,
                 terminal: Callable[[str, dict], dict | None] | None = None,
                 accept: Callable[[dict], bool] | None = None, max_depth: int = DEFAULT_MAX_DEPTH):
        if not isinstance(grammar, Grammar):
            raise DataError(f"an attribute grammar needs a pgm.grammar.Grammar, got {type(grammar).__name__}")
        if max_depth < 1:
            raise DataError("max_depth must be at least 1")
        self.grammar = grammar
        self.max_depth = int(max_depth)
        self.terminal = terminal
        self.accept = accept
        prods = grammar.productions
        keys = {p.key: i for i, p in enumerate(prods)}
        text = {f"{p.lhs} -> {' '.join(p.rhs)}": i for i, p in enumerate(prods)}
        self.semantics = [_DEFAULT] * len(prods)
        for name, sem in (semantics or {}).items():
            if isinstance(name, int) and 0 <= name < len(prods):
                i = name
            elif isinstance(name, tuple) and (name[0], tuple(name[1])) in keys:
                i = keys[(name[0], tuple(name[1]))]
            elif isinstance(name, str) and " ".join(name.split()) in text:
                i = text[" ".join(name.split())]
            else:
                raise ConfigError(f"semantics given for {name!r}, which is not a production of the grammar")
            if not isinstance(sem, Semantics):
                raise ConfigError(f"semantics of {name!r} must be a Semantics object")
            self.semantics[i] = sem
        self._first = {}
        for i, p in enumerate(prods):
            self._first.setdefault(p.lhs, i)
        self._probs = {a: [p.prob for p in grammar.rules[a]] for a in grammar.nonterminals}

    # ---- one production ------------------------------------------------------------------

    def _allowed(self, symbol: str, attrs: dict) -> list[int]:
        """The alternatives of ``symbol`` with non-zero probability whose condition holds."""
        first = self._first[symbol]
        out = []
        for k, p in enumerate(self._probs[symbol]):
            cond = self.semantics[first + k].condition
            if p > 0 and (cond is None or cond(attrs)):
                out.append(k)
        return out

    def _terminal(self, symbol: str, attrs: dict) -> AttrNode | None:
        out = attrs if self.terminal is None else self.terminal(symbol, attrs)
        return None if out is None else AttrNode(symbol, None, attrs, out)

    def _check_depth(self, path) -> None:
        if len(path) + 1 > self.max_depth:
            raise RecursionLimitError(f"attribute evaluation exceeded max_depth={self.max_depth} "
                                      f"(the grammar may recurse forever); raise max_depth")

    # ---- evaluation: one backtracking search, in a random or a fixed order -----------------

    def _gen(self, symbol, attrs, path, choose, budget):
        """The successful evaluations of ``symbol`` from ``attrs``, lazily: yields ``(node,
        n_terminals)``.  With ``choose`` the alternatives are taken in the order it draws
        (a weighted random order; the first yield is the sample), without it in grammar order
        (enumeration).  The sets of a child are consumed one after the other: when a later
        symbol of the production fails, the next attribute set of the earlier one is tried
        (§4.6.3).  ``budget`` bounds the terminals (``None``: no bound)."""
        if not self.grammar.is_nonterminal(symbol):
            if budget is None or budget >= 1:
                node = self._terminal(symbol, attrs)
                if node is not None:
                    yield node, 1
            return
        if len(path) + 1 > self.max_depth:
            if choose is not None:
                self._check_depth(path)
            return
        remaining = self._allowed(symbol, attrs)
        probs = self._probs[symbol]
        attempt = 0
        while remaining:
            if choose is None:
                k, prob = remaining[0], 1.0
            else:
                k = choose(symbol, path, attempt, remaining, probs)
                prob = probs[k] / sum(probs[j] for j in remaining)
            remaining = [j for j in remaining if j != k]
            attempt += 1
            i_prod = self._first[symbol] + k
            sem = self.semantics[i_prod]
            rhs = self.grammar.productions[i_prod].rhs
            if budget is not None and len(rhs) > budget:
                continue
            for cur, children, used in self._gen_rhs(sem, rhs, 0, attrs, (), 0, path, choose, budget):
                out = cur if sem.finish is None else sem.finish(cur)
                if out is None or (not path and self.accept is not None and not self.accept(out)):
                    continue
                yield AttrNode(symbol, i_prod, attrs, out, children, prob, attempt, probs[k]), used

    def _gen_rhs(self, sem, rhs, i, cur, children, used, path, choose, budget):
        if i == len(rhs):
            yield cur, children, used
            return
        inherit, receive = sem.inherit or _pass, sem.receive or _pass
        room = None if budget is None else budget - used - (len(rhs) - i - 1)
        for node, n in self._gen(rhs[i], inherit(cur, i), path + (i,), choose, room):
            nxt = receive(cur, i, node.synthesized)
            if nxt is not None:
                yield from self._gen_rhs(sem, rhs, i + 1, nxt, children + (node,), used + n, path, choose, budget)

    def _first_success(self, symbol, attrs, choose):
        try:
            found = next(self._gen(symbol, attrs, (), choose, None), None)
        except RecursionError:  # long right-hand sides nest deeper than max_depth suggests
            raise RecursionLimitError("attribute evaluation exceeded Python's recursion limit (the "
                                      "grammar may recurse forever); lower max_depth") from None
        return None if found is None else found[0]

    def program(self, attrs: Mapping | None = None) -> Callable[[], AttrNode | None]:
        """The Pyro program: a callable returning the attributed tree (``None``: the start symbol
        is not producible).  Each draw is ``pyro.sample(site, Categorical(p))`` with ``p`` the
        production probabilities of the symbol, zero outside the remaining alternatives; the
        first draw at a node has the grammar program's address, retries ``"<address>#<n>"``."""
        import pyro
        import pyro.distributions as dist

        def choose(symbol, path, attempt, remaining, probs):
            p = torch.zeros(len(probs), dtype=DTYPE)
            p[remaining] = torch.tensor([probs[k] for k in remaining], dtype=DTYPE)
            return int(pyro.sample(_site(symbol, path, attempt), dist.Categorical(probs=p / p.sum())))

        start = dict(attrs or {})
        return lambda: self._first_success(self.grammar.start, start, choose)

    def sample(self, n: int, attrs: Mapping | None = None, generator: torch.Generator | None = None,
               symbol: str | None = None) -> list[AttrNode | None]:
        """``n`` attributed trees drawn with uniforms from ``generator`` (same evaluator and
        distribution as :meth:`program`, without Pyro's tracing); ``None`` where unproducible."""
        if int(n) < 0:
            raise DataError(f"n must be >= 0, got {n}")
        uniform = _Uniforms(generator if generator is not None else torch.Generator().manual_seed(0))

        def choose(symbol, path, attempt, remaining, probs):
            total = sum(probs[k] for k in remaining)
            u, acc = uniform() * total, 0.0
            for k in remaining:
                acc += probs[k]
                if u < acc:
                    return k
            return remaining[-1]

        start = dict(attrs or {})
        root = symbol or self.grammar.start
        return [self._first_success(root, start, choose) for _ in range(int(n))]

    # ---- exact distribution (enumeration) ------------------------------------------------

    def producible(self, symbol: str, attrs: Mapping | None = None, budget: int = 10_000) -> bool:
        """Whether ``symbol`` has a successful derivation from ``attrs`` (depth-first search,
        within ``max_depth`` levels and ``budget`` terminals)."""
        return next(self._gen(symbol, dict(attrs or {}), (), None, budget), None) is not None

    def _producible_alts(self, node: AttrNode, path) -> list[int]:
        first = self._first[node.symbol]
        prods = self.grammar.productions
        out = []
        for k in self._allowed(node.symbol, node.inherited):
            sem = self.semantics[first + k]
            rhs = prods[first + k].rhs
            for cur, _, _ in self._gen_rhs(sem, rhs, 0, node.inherited, (), 0, path, None, 10_000):
                out_attrs = cur if sem.finish is None else sem.finish(cur)
                if out_attrs is not None and (path or self.accept is None or self.accept(out_attrs)):
                    out.append(k)
                    break
        return out

    def log_prob(self, tree: AttrNode) -> float:
        """log of the restricted-PCFG probability of an attributed tree: the sum over its nodes
        of ``log p_k - log Σ_{j producible} p_j`` (producibility by exhaustive search)."""
        total = 0.0
        for path, node in tree.nodes():
            if node.is_terminal:
                continue
            probs = self._probs[node.symbol]
            alts = self._producible_alts(node, path)
            k = node.production - self._first[node.symbol]
            if k not in alts:
                return -math.inf
            total += math.log(probs[k]) - math.log(sum(probs[j] for j in alts))
        return total

    def derivations(self, attrs: Mapping | None = None, max_terminals: int = 20) -> list[tuple[AttrNode, float]]:
        """Every successful derivation of the start symbol with at most ``max_terminals``
        terminals and its restricted-PCFG probability (brute-force enumeration)."""
        start = dict(attrs or {})
        return [(node, math.exp(self.log_prob(node)))
                for node, _ in self._gen(self.grammar.start, start, (), None, int(max_terminals))]

    def sentence_probability(self, words: Sequence[str], attrs: Mapping | None = None) -> float:
        """Probability of a sentence: the sum over its successful derivations (0 for a sentence
        outside the attribute grammar's language, also for symbols that are not terminals)."""
        words = tuple(words)
        if not words:
            return 0.0
        return sum(p for node, p in self.derivations(attrs, len(words)) if node.sentence() == words)


# --------------------------------------------------------------------------------------------
# built-in attribute grammars: GR 2.2 and a^n b^n c^n
# --------------------------------------------------------------------------------------------

def depth_grammar(p_stop: float = 0.7) -> AttributeGrammar:
    """GR 2.2: ``A1 -> a b (p_stop), A1.depth = 1 | a A2 b, A1.depth = A2.depth + 1,
    A2.max_depth = A1.max_depth - 1, assert A1.max_depth > 0``, with ``START -> A``.

    Start it with ``{"max_depth": m}``: ``START`` passes ``m - 1`` to ``A`` (``A``'s
    ``max_depth`` counts the recursions still allowed), so a sentence has at most ``m`` a's and
    ``m`` b's, and the synthesized ``depth`` of the root is its number of a's.
    """
    g = Grammar.from_text(f"START -> A [1.0]\nA -> a b [{p_stop!r}] | a A b [{1 - p_stop!r}]")
    sem = {
        "START -> A": Semantics(inherit=lambda s, i: {"max_depth": s["max_depth"] - 1},
                                receive=lambda s, i, out: {**s, "depth": out["depth"]}),
        "A -> a b": Semantics(finish=lambda a: {**a, "depth": 1}),
        "A -> a A b": Semantics(condition=lambda a: a["max_depth"] > 0,
                                inherit=lambda a, i: {"max_depth": a["max_depth"] - 1} if i == 1 else {},
                                receive=lambda a, i, out: {**a, "depth": out["depth"] + 1} if i == 1 else a),
    }
    return AttributeGrammar(g, sem)


def anbncn_grammar(p_stop: float = 0.5) -> AttributeGrammar:
    """aⁿbⁿcⁿ (n ≥ 1; not context-free): ``START -> A B C`` where ``A`` synthesizes its count
    ``n`` (``A -> a (p_stop) | a A``) and ``B``, ``C`` inherit it (``B -> b`` asserts ``n == 1``,
    ``B -> b B`` asserts ``n > 1`` and passes ``n - 1``; the same for ``C``).  So
    P(aⁿbⁿcⁿ) = p_stop (1 - p_stop)ⁿ⁻¹ and every other sentence has probability 0."""
    q = 1 - p_stop
    g = Grammar.from_text(f"START -> A B C [1.0]\nA -> a [{p_stop!r}] | a A [{q!r}]\n"
                          f"B -> b [{p_stop!r}] | b B [{q!r}]\nC -> c [{p_stop!r}] | c C [{q!r}]")
    count = Semantics(inherit=lambda s, i: {"n": s["n"]} if i else {},
                      receive=lambda s, i, out: {**s, "n": out["n"]} if i == 0 else s)
    sem = {"START -> A B C": count,
           "A -> a": Semantics(finish=lambda a: {"n": 1}),
           "A -> a A": Semantics(receive=lambda a, i, out: {"n": out["n"] + 1} if i == 1 else a)}
    for x, X in (("b", "B"), ("c", "C")):
        sem[f"{X} -> {x}"] = Semantics(condition=lambda a: a["n"] == 1)
        sem[f"{X} -> {x} {X}"] = Semantics(condition=lambda a: a["n"] > 1,
                                           inherit=lambda a, i: {"n": a["n"] - 1} if i == 1 else {})
    return AttributeGrammar(g, sem)


#: the built-in attribute grammars: name -> (factory, start attributes)
BUILTINS = {"depth": (depth_grammar, {"max_depth": 3}), "anbncn": (anbncn_grammar, {})}


def builtin(name: str) -> tuple[AttributeGrammar, dict]:
    """A built-in attribute grammar and its start attributes: ``"depth"`` (GR 2.2,
    max_depth 3) or ``"anbncn"``."""
    if name not in BUILTINS:
        raise ConfigError(f"unknown built-in attribute grammar {name!r} (known: {', '.join(BUILTINS)})")
    factory, attrs = BUILTINS[name]
    return factory(), dict(attrs)


def in_anbncn(words: Sequence[str]) -> bool:
    """Whether ``words`` is aⁿbⁿcⁿ for some n ≥ 1 (the language's definition, for tests)."""
    n = len(words) // 3
    return n >= 1 and len(words) == 3 * n and tuple(words) == ("a",) * n + ("b",) * n + ("c",) * n



# --------------------------------------------------------------------------------------------
# the evaluation scheme for movement-primitive sequencing (§4.6)
# --------------------------------------------------------------------------------------------

_STATE = ("transition", "viapoints", "targets", "_log")


def _down(attrs, i):
    return {k: attrs[k] for k in _STATE}


def _up(attrs, i, out):
    return {**attrs, **{k: out[k] for k in _STATE}}


#: the same rules for every production (GR 4.2-4.5): each symbol starts with the attributes the
#: previous one left (sequential), and the left side takes over what its last child returned
_SCHEME = Semantics(inherit=_down, receive=_up)


def reachable(promp, point, phase: float | None = None, n_std: float = 2.0, dofs=None,
              n_phases: int = 101) -> tuple[bool, float, float]:
    """The ``reachable`` condition: is ``point`` within ``n_std`` standard deviations of the
    primitive's trajectory distribution (per state dimension, the marginal of eq. 2.1 including
    the observation noise)?

    ``phase`` a phase in [0, 1], or ``None``: the phase where the point is closest (in standard
    deviations, the largest over the dimensions; ties go to the later phase).  ``dofs``: the
    state dimensions ``point`` gives (default all).  Returns ``(ok, phase, distance_in_std)``.
    """
    z = torch.linspace(0.0, 1.0, n_phases, dtype=DTYPE) if phase is None else torch.tensor([float(phase)], dtype=DTYPE)
    mu = promp.mean_at(z)
    sd = promp.cov_at(z).diagonal(dim1=-2, dim2=-1).clamp_min(1e-300).sqrt()
    if dofs is not None:
        mu, sd = mu[:, list(dofs)], sd[:, list(dofs)]
    d = ((torch.as_tensor(point, dtype=DTYPE) - mu).abs() / sd).amax(-1)
    j = int(d.numel() - 1 - torch.argmin(d.flip(0)))
    return bool(d[j] <= n_std), float(z[j]), float(d[j])


def _condition(promp, z: float, point: torch.Tensor, dofs):
    """Condition ``promp`` to pass ``point`` at phase ``z`` (only the dimensions ``dofs``)."""
    t = torch.tensor([z], dtype=DTYPE)
    if dofs is None:
        return promp.condition(t, point)
    y = promp.mean_at(t)[0].clone()
    y[list(dofs)] = point
    var = torch.full((promp.n_dof,), _FREE_VARIANCE, dtype=DTYPE)
    var[list(dofs)] = 0.0
    return promp.condition(t, y, y_cov=torch.diag(var))


def _fmt(point) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in torch.as_tensor(point).tolist()) + "]"


def _parse_keyword(spec: str, terminal: str) -> tuple[str, float | None]:
    key, sep, phase = str(spec).partition("@")
    if not key or (sep and not phase):
        raise ConfigError(f"bad keyword {spec!r} of {terminal!r} (expected KEY or KEY@PHASE)")
    if not sep:
        return key, 1.0
    if phase == "best":
        return key, None
    try:
        z = float(phase)
    except ValueError:
        raise ConfigError(f"bad phase in keyword {spec!r} of {terminal!r} (a number in [0, 1] or 'best')") from None
    if not 0.0 <= z <= 1.0:
        raise ConfigError(f"phase of keyword {spec!r} of {terminal!r} must lie in [0, 1]")
    return key, z


@dataclass(frozen=True, eq=False)
class Production:
    """What :meth:`MovementGrammar.produce` returns.

    ``sequence`` the primitive names; ``promps`` their conditioned ProMPs; ``trajectory (T, D)``
    the concatenated mean trajectories (each primitive's first sample, equal to the previous
    one's last up to ``max_jump``, appears once; ``(0, D)`` when unproducible); ``boundaries``
    the index where each later primitive starts; ``tree`` the attributed parse tree
    (:class:`AttrNode`, ``None`` when unproducible); ``producible``; ``message`` (``None`` when
    producible, else which target could not be met); ``max_jump`` the largest max-norm gap
    between the end of a primitive and the start of the next; ``targets_used`` per primitive
    ``{key: {"point", "phase", "std"}}``.
    """

    sequence: tuple
    promps: tuple
    trajectory: torch.Tensor
    boundaries: torch.Tensor
    tree: AttrNode | None
    producible: bool
    message: str | None
    max_jump: float
    targets_used: tuple = ()

    def to_dict(self) -> dict:
        """The JSON form: ``sequence``, ``tree`` (bracket text or null), ``producible``,
        ``message``, ``max_jump``, ``targets_used``, ``n_samples``."""
        return {"sequence": list(self.sequence), "tree": None if self.tree is None else str(self.tree.to_tree()),
                "producible": self.producible, "message": self.message, "max_jump": self.max_jump,
                "targets_used": [{k: {"point": v["point"], "phase": v["phase"], "std": v["std"]} for k, v in u.items()}
                                 for u in self.targets_used],
                "n_samples": int(self.trajectory.shape[0])}


class MovementGrammar:
    """A PCFG over primitives with the attribute scheme of §4.6 (build with :func:`movement_grammar`).

    Attributes: ``grammar``, ``library``, ``keywords`` (terminal -> tuple of ``(key, phase)``),
    ``n_std``, ``target_dofs``, ``n_samples``, ``attribute_grammar`` (the
    :class:`AttributeGrammar` that evaluates it).
    """

    def __init__(self, grammar: Grammar, library, keywords: Mapping | None = None, *, n_std: float = 2.0,
                 target_dofs=None, n_samples=50, max_depth: int = DEFAULT_MAX_DEPTH):
        if not isinstance(grammar, Grammar):
            raise DataError(f"movement_grammar needs a pgm.grammar.Grammar, got {type(grammar).__name__}")
        names = tuple(getattr(library, "names", None) or ())
        if not names:
            raise ConfigError("the library's primitives need names (the grammar's terminals)")
        missing = [t for t in grammar.terminals if t not in names]
        if missing:
            raise ConfigError(f"primitive {missing[0]!r} of the grammar is not in the library "
                              f"(library has: {', '.join(names)})")
        if not (math.isfinite(n_std) and n_std > 0):
            raise ConfigError(f"n_std must be positive, got {n_std!r}")
        self.grammar, self.library, self.n_std = grammar, library, float(n_std)
        self.n_dof = int(library.n_dof)
        if target_dofs is not None:
            target_dofs = tuple(int(d) for d in target_dofs)
            if not target_dofs or any(not 0 <= d < self.n_dof for d in target_dofs) or len(set(target_dofs)) != len(target_dofs):
                raise ConfigError(f"target_dofs must be distinct state dimensions in [0, {self.n_dof})")
        self.target_dofs = target_dofs
        self.keywords = {}
        for terminal, specs in (keywords or {}).items():
            if terminal not in grammar.terminals:
                raise ConfigError(f"keywords given for {terminal!r}, which is not a terminal of the grammar "
                                  f"(terminals: {', '.join(grammar.terminals)})")
            specs = (specs,) if isinstance(specs, str) else tuple(specs)
            self.keywords[terminal] = tuple(_parse_keyword(s, terminal) for s in specs)
        self.keys = sorted({k for specs in self.keywords.values() for k, _ in specs})
        self.n_samples = n_samples
        self._promps = {t: library[t] for t in grammar.terminals}
        self.attribute_grammar = AttributeGrammar(grammar, {i: _SCHEME for i in range(len(grammar.productions))},
                                                  terminal=self._terminal, accept=self._accept, max_depth=max_depth)

    # ---- GR 4.5 --------------------------------------------------------------------------

    def _terminal(self, a: str, attrs: dict) -> dict | None:
        # Every condition is checked against the primitive's own (learned) distribution, then
        # the primitive is conditioned on all the points at once (in sequence, which for a
        # Gaussian is the same).  Checking a target against the distribution already conditioned
        # on the start would judge it by correlations a few demonstrations cannot pin down.
        log = attrs["_log"]
        own = self._promps[a]
        promp = own
        transition = attrs["transition"]
        if transition is not None:  # assert: reachable(a, A.transition), then start there
            ok, _, d = reachable(own, transition, 0.0, self.n_std)
            if not ok:
                log.append({"kind": "transition", "primitive": a, "std": d})
                return None
            promp = promp.condition(torch.zeros(1, dtype=DTYPE), transition)
        targets, used = attrs["targets"], {}
        for key, phase in self.keywords.get(a, ()):  # for key in a.keywords
            points = targets.get(key, ())
            if not points:  # assert: key in A.targets
                log.append({"kind": "missing", "primitive": a, "key": key})
                return None
            ok, z, d = reachable(own, points[0], phase, self.n_std, self.target_dofs)
            if not ok:  # assert: traverse(a, A.targets[key][0])
                log.append({"kind": "target", "primitive": a, "key": key, "point": points[0], "std": d})
                return None
            log.append({"kind": "reached", "primitive": a, "key": key})
            promp = _condition(promp, z, points[0], self.target_dofs)
            used[key] = {"point": points[0].tolist(), "phase": z, "std": d}
            targets = {**targets, key: points[1:]}
        viapoints = attrs["viapoints"]
        if viapoints:  # traverse(a, A.viapoints)
            ok, z, d = reachable(own, viapoints[0], None, self.n_std)
            if ok:
                promp = _condition(promp, z, viapoints[0], None)
                viapoints = viapoints[1:]
        endpoint = promp.mean_at(torch.ones(1, dtype=DTYPE))[0]
        return {"transition": endpoint, "viapoints": viapoints, "targets": targets, "_log": log,
                "endpoint": endpoint, "promp": promp, "used": used,
                "keywords": tuple(k for k, _ in self.keywords.get(a, ()))}

    def _accept(self, attrs: dict) -> bool:
        left = [k for k, pts in attrs["targets"].items() if pts]
        if attrs["viapoints"] or left:
            attrs["_log"].append({"kind": "leftover", "keys": left, "viapoints": len(attrs["viapoints"])})
            return False
        return True

    # ---- inputs --------------------------------------------------------------------------

    def _point(self, value, what: str, dim: int) -> torch.Tensor:
        try:
            t = torch.as_tensor(value, dtype=DTYPE).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise DataError(f"{what} is not a list of numbers") from None
        if t.numel() != dim:
            raise DataError(f"{what} has {t.numel()} coordinates, expected {dim}")
        if not bool(torch.isfinite(t).all()):
            raise DataError(f"{what} contains NaN or inf")
        return t

    def _targets(self, targets) -> dict:
        dim = self.n_dof if self.target_dofs is None else len(self.target_dofs)
        out = {}
        for key, value in (targets or {}).items():
            if key not in self.keys:
                raise ConfigError(f"unknown keyword {key!r}: no terminal has it "
                                  f"(keywords: {', '.join(self.keys) or 'none'})")
            t = torch.as_tensor(value, dtype=DTYPE) if not isinstance(value, torch.Tensor) else value.to(DTYPE)
            pts = [t] if t.ndim <= 1 else list(t)
            out[key] = tuple(self._point(p, f"target {key!r}", dim) for p in pts)
        return out

    # ---- production ----------------------------------------------------------------------

    def produce(self, targets: Mapping | None = None, start=None, viapoints=(), generator=None,
                n_samples=None) -> Production:
        """Produce a primitive sequence for ``targets`` (``{key: point or (M, dim) points}``,
        points in the primitives' state space, or its ``target_dofs``).

        ``start`` the current state (the root's ``transition``; ``None``: the first primitive
        starts at its own mean); ``viapoints`` points any primitive may traverse;
        ``generator`` a ``torch.Generator`` for the weighted random order of the alternatives;
        ``n_samples`` samples per primitive (an int or ``{name: int}``; default the grammar's).
        Unproducible targets give ``producible=False``, an empty sequence and a message.
        """
        attrs = {"transition": None if start is None else self._point(start, "start", self.n_dof),
                 "viapoints": tuple(self._point(v, f"viapoint {i}", self.n_dof) for i, v in enumerate(viapoints)),
                 "targets": self._targets(targets), "_log": []}
        with _one_thread():  # many tiny solves: the intra-op thread pool costs far more than it saves
            root = self.attribute_grammar.sample(1, attrs, generator)[0]
        if root is None:
            return Production((), (), torch.zeros(0, self.n_dof, dtype=DTYPE), torch.zeros(0, dtype=torch.long),
                              None, False, self._message(attrs["_log"]), 0.0)
        leaves = root.leaves()
        counts = self._counts(leaves, self.n_samples if n_samples is None else n_samples)
        with _one_thread():
            pieces = [leaf.synthesized["promp"].mean(n) for leaf, n in zip(leaves, counts)]
        jumps = [float((b[0] - a[-1]).abs().max()) for a, b in zip(pieces, pieces[1:])]
        x = torch.cat([pieces[0]] + [p[1:] for p in pieces[1:]])
        bounds = torch.cumsum(torch.tensor([n - 1 for n in counts]), 0)[:-1]
        return Production(tuple(n.symbol for n in leaves), tuple(n.synthesized["promp"] for n in leaves), x,
                          bounds, root, True, None, max(jumps, default=0.0),
                          tuple(n.synthesized["used"] for n in leaves))

    @staticmethod
    def _counts(leaves, n_samples) -> list[int]:
        counts = [n_samples.get(leaf.symbol, 50) if isinstance(n_samples, Mapping) else n_samples for leaf in leaves]
        if any(isinstance(c, bool) or int(c) != c or c < 2 for c in counts):
            raise DataError("n_samples per primitive must be integers >= 2")
        return [int(c) for c in counts]

    def _message(self, log: list) -> str:
        limit = f"the limit is {self.n_std:g} std"
        by_key: dict = {}
        for e in log:
            if e["kind"] == "target":
                by_key.setdefault(e["key"], {"point": e["point"], "tries": {}})["tries"].setdefault(e["primitive"], e["std"])
        reached = {e["key"] for e in log if e["kind"] == "reached"}
        if set(by_key) - reached:  # name the targets no primitive reached at all
            by_key = {k: v for k, v in by_key.items() if k not in reached}
        if by_key:
            parts = [f"target {k!r} = {_fmt(v['point'])} is not reachable by "
                     + ", ".join(f"{p} ({d:.1f} std)" for p, d in v["tries"].items()) for k, v in by_key.items()]
            return "no sequence meets the targets: " + "; ".join(parts) + f" ({limit})"
        missing = sorted({e["key"] for e in log if e["kind"] == "missing"})
        if missing:
            return "no sequence meets the targets: no target given for keyword(s) " + ", ".join(map(repr, missing))
        trans = [e for e in log if e["kind"] == "transition"]
        if trans:
            return ("no sequence connects: " + ", ".join(f"{e['primitive']} cannot start where the previous "
                                                         f"primitive ended ({e['std']:.1f} std)" for e in trans[:3]) + f" ({limit})")
        left = sorted({k for e in log if e["kind"] == "leftover" for k in e["keys"]})
        if left:
            return "no sequence traverses every target: " + ", ".join(map(repr, left)) + " left over"
        return "no sequence traverses every via-point" if log else "the grammar produces no sequence"

    def __repr__(self) -> str:
        return f"movement_grammar({self.grammar!r}, keywords={ {t: [k for k, _ in v] for t, v in self.keywords.items()} })"


def movement_grammar(grammar: Grammar, library, keywords: Mapping | None = None, *, n_std: float = 2.0,
                     target_dofs=None, n_samples=50, max_depth: int = DEFAULT_MAX_DEPTH) -> MovementGrammar:
    """Enhance a PCFG with the attribute scheme of §4.6 for a named ProMP ``library``.

    ``keywords`` maps terminals to keys of the targets (``"stone"``; ``"stone@0.5"`` traverses at
    phase 0.5, ``"stone@best"`` at the phase of closest approach; default phase 1, the
    primitive's end); ``n_std`` the ``reachable`` limit; ``target_dofs`` the state dimensions
    the targets give (default all; e.g. the 7 arm joints of the Panda, leaving the fingers to
    the primitives); ``n_samples`` samples per primitive in the trajectory (int or
    ``{name: int}``).  Returns a :class:`MovementGrammar`; call ``.produce(targets, start)``.
    """
    return MovementGrammar(grammar, library, keywords, n_std=n_std, target_dofs=target_dofs,
                           n_samples=n_samples, max_depth=max_depth)


def sample_builtin(name: str, n: int, seed: int = 0, attrs: Mapping | None = None) -> dict:
    """``n`` samples of a built-in attribute grammar (:func:`builtin`) from a seed:
    ``{"builtin", "attributes", "samples": [{"sentence", "tree", "log_probability"}], "seed"}``
    with the exact restricted-PCFG log-probability of each tree; also ``"trees"`` (the
    :class:`AttrNode` objects, not JSON)."""
    ag, start = builtin(name)
    start.update(attrs or {})
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ConfigError(f"-n must be a non-negative integer, got {n!r}")
    trees = ag.sample(int(n), start, torch.Generator().manual_seed(int(seed)))
    samples = [None if t is None else {"sentence": list(t.sentence()), "tree": str(t.to_tree()),
                                       "log_probability": ag.log_prob(t)} for t in trees]
    return {"builtin": name, "attributes": start, "samples": samples, "seed": int(seed), "trees": trees}
