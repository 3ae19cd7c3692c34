"""A Pyro distribution over the sentences of a grammar (issue 11, item 2).

:class:`SentenceDistribution` is a ``TorchDistribution`` whose value is a *sentence* — the
terminal string a grammar derives — with the parse tree summed out:

* ``log_prob(s)`` is the inside probability ``log Σ_T π(T)`` over every parse tree ``T`` of
  ``s`` (eq. 4.5), computed by the semiring core over the sentence's packed Earley forest
  (:func:`pgm.parse.compile_forests`), and differentiable in the production probabilities;
* ``sample()`` draws sentences with the compiled tree sampler :func:`pgm.compiled.sample`.

Because the tree is marginalised inside the distribution (as Pyro's ``DiscreteHMM`` hides its
forward algorithm), a model has one sample site per sentence set, whatever the trees are.  So a
Bayesian PCFG — Dirichlet priors on each nonterminal's production probabilities, sentences
observed — is a short Pyro model that SVI, NUTS and ``pyro.infer.Predictive`` handle as usual
(``docs/bayesian-pcfg.md``).  The tree-addressed grammar program
(:func:`pgm.models.grammar_program`) cannot be used that way: its site names depend on the tree.

Representation of values
------------------------
A sentence is a 1-D ``LongTensor`` of terminal indices in ``grammar.terminals`` order.  A batch
of sentences of different lengths is one ``LongTensor`` ``(..., W)`` padded on the right with
``-1``: row ``i`` holds sentence ``i`` followed by ``W - len_i`` entries ``-1``.
``log_prob`` accepts any padding width ``W`` (at least the longest sentence), so observed data
can be padded to their own longest sentence; :meth:`SentenceDistribution.encode` builds such a
tensor from terminal strings and :meth:`SentenceDistribution.decode` turns one back.
``log_prob`` also accepts one sentence as a list of terminal strings, and a list of sentences
(each a list of strings or of indices).

``event_shape`` is ``(max_length,)``: :meth:`sample` always returns exactly ``max_length``
columns, so that samples of different draws stack (``Predictive`` stacks the values of its
draws).  A draw whose sentence would be longer than ``max_length`` terminals (or whose tree
would be deeper than ``max_depth``) is never cut short: by default (``on_limit="mark"``) its row
is all ``-1``, the empty sentence, which no grammar derives (there are no ε-productions), so it
cannot be mistaken for a sentence; ``log_prob`` rejects it (or gives ``-inf``, see below).  So
``sample`` draws exactly from the sentence distribution with every draw beyond the guards
(sentences longer than ``max_length``, trees deeper than ``max_depth``) — and, for an
inconsistent grammar (e.g. ``S -> S S`` with probability above
1/2), the mass of the infinite trees — lumped into that one marker outcome.  ``on_limit="raise"``
raises :class:`~pgm.errors.RecursionLimitError` instead.  Marking is the default because Pyro
samples from the prior where one does not expect it: ``Predictive`` first runs the model once
with every latent drawn from the prior (to learn the shapes), and a Dirichlet prior on a
recursive production puts positive mass on grammars whose trees are infinite with positive
probability.

Support and validation
----------------------
The support — the context-free language of the grammar — is not a torch constraint.
:attr:`SentenceDistribution.support` is a discrete constraint with ``event_dim = 1`` whose
``check`` tests only the encoding (integer entries in ``[-1, T)``, padding only at the end, at
least one terminal); membership in the language needs a parse.  Always, whatever
``validate_args`` says, malformed values raise :class:`~pgm.errors.DataError` (floating-point
entries, indices that are not terminals, ``-1`` before a terminal, a plain string instead of a
sequence of terminals) and unknown terminal strings raise
:class:`~pgm.errors.UnknownTerminalError`; malformed ``probs`` (wrong shape, negative or
non-finite entries, a nonterminal whose entries do not sum to one within 1e-6) raise
:class:`~pgm.errors.DataError` at construction.  With ``validate_args`` true (torch's and
Pyro's default), ``log_prob`` of a sentence that has no parse tree at all (an empty sentence,
or a string outside the language) raises :class:`~pgm.errors.DataError`; with
``validate_args=False`` it is ``-inf``.  A sentence whose only trees use zero-probability
productions is in the support and gets ``-inf`` either way.

Batch shape
-----------
``probs`` has shape ``(P,)`` (one grammar for every sentence) or ``batch_shape + (P,)`` (e.g.
several posterior draws at once); ``expand`` (used by ``pyro.plate``) broadcasts the batch.
``log_prob(value)`` returns ``broadcast(value.shape[:-1], batch_shape)``.  Each distinct
sentence is parsed once per grammar; the compiled forests of a value tensor are cached on the
grammar (a few entries), so calling ``log_prob`` on the same observed data with new
probabilities, as SVI does at every step, reuses them.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from pyro.distributions import TorchDistribution, constraints

from pgm.compiled import DEFAULT_MAX_DEPTH, sample as compiled_sample
from pgm.errors import DataError, RecursionLimitError
from pgm.grammar import SUM_TOLERANCE, Grammar
from pgm.parse import compile_forests

__all__ = ["SentenceDistribution", "DEFAULT_SENTENCE_LENGTH"]

DEFAULT_SENTENCE_LENGTH = 100
_CACHE_ENTRIES = 8
PAD = -1


class _SentenceEncoding(constraints.Constraint):
    """Padded terminal-index rows: the encoding of sentences, not the language itself.

    ``check`` is true for integer rows with entries in ``[-1, n_terminals)``, ``-1`` only as
    trailing padding and at least one terminal.  Whether such a row is a sentence of the
    grammar needs a parse (``SentenceDistribution.log_prob`` with ``validate_args``).
    """

    is_discrete = True
    event_dim = 1

    def __init__(self, n_terminals: int):
        self.n_terminals = int(n_terminals)
        super().__init__()

    def check(self, value):
        value = torch.as_tensor(value)
        if value.is_floating_point() or value.is_complex() or value.dim() < 1:
            return torch.zeros(value.shape[:-1] if value.dim() else (), dtype=torch.bool)
        ok = ((value >= PAD) & (value < self.n_terminals)).all(-1)
        ok &= ~((value[..., 1:] >= 0) & (value[..., :-1] < 0)).any(-1)
        return ok & (value >= 0).any(-1)

    def __repr__(self) -> str:
        return f"SentenceEncoding(n_terminals={self.n_terminals})"


def _check_probs(grammar: Grammar, probs) -> torch.Tensor:
    """``probs`` as a float64 tensor ``(..., P)``, validated (gradients kept)."""
    P = len(grammar.productions)
    if probs is None:
        return grammar.prob_tensor(torch.float64)
    if not torch.is_tensor(probs):
        try:
            probs = torch.tensor(probs, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"probs must be a float tensor of shape ({P},): {exc}") from None
    if not probs.is_floating_point():
        raise DataError(f"probs must be a floating-point tensor, got dtype {probs.dtype}")
    if probs.dim() < 1 or probs.shape[-1] != P:
        raise DataError(f"probs has shape {tuple(probs.shape)}, expected ({P},) or batch_shape + ({P},): "
                        f"one entry per production in grammar.productions order")
    probs = probs.to(torch.float64)
    raw = probs.detach()
    if not bool(torch.isfinite(raw).all()) or bool((raw < 0).any()):
        raise DataError("probs must be finite and non-negative")
    lhs = grammar.lhs_tensor()
    V = len(grammar.nonterminals)
    totals = torch.zeros(raw.shape[:-1] + (V,), dtype=torch.float64).index_add_(-1, lhs, raw)
    bad = (totals - 1.0).abs() > SUM_TOLERANCE
    if bool(bad.any()):
        a = int(bad.reshape(-1, V).any(0).nonzero()[0])
        worst = totals.reshape(-1, V)[:, a]
        worst = float(worst[(worst - 1.0).abs().argmax()])
        raise DataError(f"probs of nonterminal {grammar.nonterminals[a]!r} sum to {worst:.9g}, not 1 "
                        f"(each nonterminal's production probabilities must be normalised)")
    return probs


class SentenceDistribution(TorchDistribution):
    """The distribution over the sentences of ``grammar`` (parse trees summed out).

    Args:
        grammar: a :class:`~pgm.grammar.Grammar`.
        probs: production probabilities, a float tensor ``(P,)`` in ``grammar.productions`` order
            (or ``batch_shape + (P,)``); each nonterminal's entries must sum to one.  ``None``
            uses the grammar's own.  ``log_prob`` is differentiable with respect to it; its
            gradient times ``probs`` is the posterior expected production counts.
        max_length: the width of sampled values (``event_shape == (max_length,)``) and the
            sampler's length guard.
        max_depth: the sampler's depth guard (see :func:`pgm.compiled.sample`).
        on_limit: what :meth:`sample` does with a draw beyond the guards: ``"mark"`` (default)
            returns the all ``-1`` row, ``"raise"`` raises
            :class:`~pgm.errors.RecursionLimitError` (see the module docstring).
        generator: a ``torch.Generator`` used by :meth:`sample` (default: torch's global
            generator, which ``pyro.set_rng_seed`` seeds).
        validate_args: see the module docstring (``log_prob`` of a string with no parse tree
            raises when true, is ``-inf`` when false).

    See the module docstring for the value encoding (padded ``LongTensor``, ``-1`` padding).

    Example::

        >>> import torch, pyro
        >>> from pgm import Grammar
        >>> from pgm.models.sentence import SentenceDistribution
        >>> g = Grammar.from_text("S -> S S [0.3] | a [0.7]")
        >>> d = SentenceDistribution(g)
        >>> round(float(d.log_prob(["a", "a", "a"]).exp()), 6)  # two trees: 2 * 0.3^2 * 0.7^3
        0.06174
    """

    arg_constraints: dict = {}
    has_rsample = False
    has_enumerate_support = False

    def __init__(self, grammar: Grammar, probs=None, *, max_length: int = DEFAULT_SENTENCE_LENGTH,
                 max_depth: int = DEFAULT_MAX_DEPTH, on_limit: str = "mark",
                 generator: torch.Generator | None = None, validate_args=None):
        if not isinstance(grammar, Grammar):
            raise DataError(f"grammar must be a pgm.Grammar, got {type(grammar).__name__}")
        if int(max_length) < 1 or int(max_depth) < 1:
            raise DataError("max_length and max_depth must be at least 1")
        if on_limit not in ("mark", "raise"):
            raise DataError(f"on_limit must be 'mark' or 'raise', not {on_limit!r}")
        self.on_limit = on_limit
        self.grammar = grammar
        self.probs = _check_probs(grammar, probs)
        self.max_length = int(max_length)
        self.max_depth = int(max_depth)
        self.generator = generator
        super().__init__(batch_shape=self.probs.shape[:-1], event_shape=torch.Size((self.max_length,)),
                         validate_args=validate_args)

    # -- shapes -----------------------------------------------------------------------------
    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        try:
            torch.broadcast_shapes(self.batch_shape, batch_shape)
        except RuntimeError:
            raise DataError(f"cannot expand batch shape {tuple(self.batch_shape)} to {tuple(batch_shape)}") from None
        new = self._get_checked_instance(SentenceDistribution, _instance)
        new.grammar = self.grammar
        new.probs = self.probs if self.probs.dim() == 1 else self.probs.expand(batch_shape + self.probs.shape[-1:])
        new.max_length = self.max_length
        new.max_depth = self.max_depth
        new.on_limit = self.on_limit
        new.generator = self.generator
        super(SentenceDistribution, new).__init__(batch_shape, self.event_shape, validate_args=False)
        new._validate_args = self._validate_args
        return new

    @property
    def support(self):
        return _SentenceEncoding(len(self.grammar.terminals))

    # -- encoding ---------------------------------------------------------------------------
    def encode(self, sentences, width: int | None = None) -> torch.Tensor:
        """Sentences (terminal strings or indices) as a padded ``LongTensor``.

        ``sentences`` is one sentence (a sequence of terminal strings) or a sequence of them;
        the result is ``(len,)`` or ``(n, width)`` with ``-1`` padding, ``width`` defaulting to
        the longest sentence.  Unknown terminals raise
        :class:`~pgm.errors.UnknownTerminalError`.
        """
        return _encode(self.grammar, sentences, width)

    def decode(self, value) -> tuple[str, ...] | list:
        """A value back as terminal strings: a tuple for a 1-D value, else nested lists of
        tuples following ``value.shape[:-1]``."""
        value = self._as_value(value)
        terms = self.grammar.terminals

        def row(r):
            return tuple(terms[i] for i in r if i >= 0)

        if value.dim() == 1:
            return row(value.tolist())
        out: list = [row(r) for r in value.reshape(-1, value.shape[-1]).tolist()]
        for size in reversed(value.shape[1:-1]):
            out = [out[i:i + size] for i in range(0, len(out), size)]
        return out

    def _as_value(self, value) -> torch.Tensor:
        """Validate and convert a value to a LongTensor ``(..., W)`` (see the module docstring)."""
        if isinstance(value, str):
            raise DataError(f"a sentence is a sequence of terminals, not a string: use {value!r}.split() "
                            f"or a LongTensor of terminal indices")
        if not torch.is_tensor(value):
            if hasattr(value, "__array__") and not isinstance(value, (list, tuple)):
                value = torch.as_tensor(value)   # a NumPy array of indices
            else:
                value = _encode(self.grammar, value, None)
        if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
            raise DataError(f"a sentence tensor must hold integer terminal indices, got dtype {value.dtype}")
        if value.dim() < 1:
            raise DataError("a sentence tensor must have at least one dimension (the positions)")
        value = value.to(torch.long)
        T = len(self.grammar.terminals)
        if value.numel():
            lo, hi = int(value.min()), int(value.max())
            if lo < PAD or hi >= T:
                bad = lo if lo < PAD else hi
                raise DataError(f"terminal index {bad} out of range: the grammar has {T} terminals "
                                f"(indices 0..{T - 1}; -1 pads)")
            if bool(((value[..., 1:] >= 0) & (value[..., :-1] < 0)).any()):
                raise DataError("padding (-1) is only allowed at the end of a sentence")
        return value

    # -- scores -----------------------------------------------------------------------------
    def log_prob(self, value) -> torch.Tensor:
        """``log P(sentence)``, the log of the sum over its parse trees, float64 with shape
        ``broadcast(value.shape[:-1], batch_shape)``; differentiable in ``probs``."""
        value = self._as_value(value)
        vshape = value.shape[:-1]
        try:
            out_shape = torch.broadcast_shapes(vshape, self.batch_shape)
        except RuntimeError:
            raise DataError(f"value batch shape {tuple(vshape)} does not broadcast with the "
                            f"distribution's batch shape {tuple(self.batch_shape)}") from None
        corpus, inverse = _corpus(self.grammar, value)
        if self._validate_args and not bool(corpus.parsable.all()):
            s = corpus.sentences[int((~torch.as_tensor(corpus.parsable)).nonzero()[0])]
            what = "the empty sentence" if not s else f"the sentence {' '.join(s)!r}"
            raise DataError(f"{what} has no parse tree in the grammar (outside the support); "
                            f"pass validate_args=False to get -inf instead")
        if self.probs.dim() == 1:
            table = _log_likelihoods(corpus, self.probs.log())     # (S,)
            return table[inverse].reshape(vshape).expand(out_shape)
        # Batched probabilities: one pass per distinct probability vector of the batch.
        pshape = self.probs.shape[:-1]
        rows = self.probs.reshape(-1, self.probs.shape[-1])
        table = torch.stack([_log_likelihoods(corpus, r.log()) for r in rows])   # (R, S)
        r_idx = torch.arange(rows.shape[0]).reshape(pshape).expand(out_shape)
        s_idx = inverse.reshape(vshape).expand(out_shape)
        return table[r_idx, s_idx]

    # -- sampling ---------------------------------------------------------------------------
    def sample(self, sample_shape=torch.Size(), generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw sentences: a LongTensor ``sample_shape + batch_shape + (max_length,)`` padded
        with ``-1`` (a row of ``-1`` only: a draw beyond the guards, see ``on_limit``).
        ``generator`` (or the one given at construction) makes draws reproducible."""
        shape = torch.Size(sample_shape) + self.batch_shape
        n = shape.numel()
        probs = self.probs.detach()
        if probs.dim() > 1:
            probs = probs.expand(shape + probs.shape[-1:]).reshape(n, probs.shape[-1])
        mark = self.on_limit == "mark"
        try:
            batch = compiled_sample(self.grammar, n, probs=probs,
                                    generator=generator if generator is not None else self.generator,
                                    max_depth=self.max_depth, max_length=self.max_length,
                                    on_limit="truncate" if mark else "raise")
        except RecursionLimitError as exc:
            raise RecursionLimitError(
                f"a sampled sentence exceeded SentenceDistribution's guard ({exc}); sentences are "
                f"at most max_length={self.max_length} terminals (the width of a sample): "
                f"pass a larger max_length (or max_depth), or on_limit='mark'") from None
        out = torch.full((n, self.max_length), PAD, dtype=torch.long)
        w = min(batch.sentences.shape[1], self.max_length)
        out[:, :w] = batch.sentences[:, :w]
        if mark:
            out[batch.truncated] = PAD
        return out.reshape(shape + (self.max_length,))

    def __repr__(self) -> str:
        return (f"SentenceDistribution({self.grammar!r}, batch_shape={tuple(self.batch_shape)}, "
                f"max_length={self.max_length})")


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _encode(grammar: Grammar, sentences, width: int | None) -> torch.Tensor:
    if isinstance(sentences, str):
        raise DataError(f"a sentence is a sequence of terminals, not a string: use {sentences!r}.split()")
    if torch.is_tensor(sentences):
        return sentences
    items = list(sentences)
    index = grammar.terminal_index

    def codes(s) -> list[int]:
        if isinstance(s, str):
            raise DataError(f"a sentence is a sequence of terminals, not a string: use {s!r}.split()")
        if torch.is_tensor(s):
            if s.dim() != 1:
                raise DataError(f"a sentence tensor inside a list must be 1-D, got shape {tuple(s.shape)}")
            return [int(x) for x in s.tolist() if int(x) != PAD]
        out = []
        for x in s:
            if isinstance(x, str):
                out.append(index[grammar.check_sentence((x,))[0]])
            elif isinstance(x, int) or (hasattr(x, "__index__") and not isinstance(x, float)):
                out.append(int(x))
            else:
                raise DataError(f"a sentence holds terminal strings or integer indices, got {x!r}")
        return out

    single = not items or all(isinstance(x, str) for x in items)
    rows = [codes(items)] if single else [codes(s) for s in items]
    longest = max((len(r) for r in rows), default=0)
    w = longest if width is None else int(width)
    if w < longest:
        raise DataError(f"width {w} is shorter than the longest sentence ({longest} terminals)")
    out = torch.full((len(rows), w), PAD, dtype=torch.long)
    for i, r in enumerate(rows):
        if r:
            out[i, : len(r)] = torch.tensor(r, dtype=torch.long)
    return out[0] if single else out


def _corpus(grammar: Grammar, value: torch.Tensor):
    """The compiled forests of ``value``'s distinct sentences (cached on the grammar) and, for
    each row of ``value``, the index of its sentence."""
    flat = value.reshape(value.shape[:-1].numel(), value.shape[-1])
    key = (tuple(flat.shape), flat.contiguous().numpy().tobytes())
    cache = grammar.__dict__.setdefault("_sentence_corpora", OrderedDict())
    hit = cache.get(key)
    if hit is not None:
        cache.move_to_end(key)
        return hit
    if flat.shape[0] == 0 or flat.shape[1] == 0:   # no sentence, or only empty ones
        uniq = flat[:1]
        inverse = torch.zeros(flat.shape[0], dtype=torch.long)
    else:
        uniq, inverse = torch.unique(flat, dim=0, return_inverse=True)
    terms = grammar.terminals
    sentences = [tuple(terms[i] for i in row if i >= 0) for row in uniq.tolist()]
    # keep_zero: the forests must hold every production, since probs may differ from the grammar's.
    corpus = compile_forests(grammar, sentences, keep_zero=True)
    # compile_forests merges equal sentences; map our rows onto its distinct ones.
    inverse = torch.as_tensor(corpus.inverse, dtype=torch.long)[inverse] if len(sentences) else inverse
    hit = (corpus, inverse)
    cache[key] = hit
    while len(cache) > _CACHE_ENTRIES:
        cache.popitem(last=False)
    return hit


def _log_likelihoods(corpus, log_probs: torch.Tensor) -> torch.Tensor:
    """(S,) log-likelihood of each distinct sentence of ``corpus`` (differentiable)."""
    if not corpus.sentences:
        return torch.zeros(0, dtype=torch.float64)
    return corpus.log_likelihoods(log_probs)
