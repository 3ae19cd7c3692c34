"""One memory budget: estimate what a request needs before allocating it, and refuse it past
the budget with a clear error instead of exhausting the machine.

The budget is :data:`DEFAULT_BUDGET` (2 GiB) unless the environment variable
``PGM_MEMORY_BUDGET`` or the command-line option ``pgm --memory-budget SIZE`` sets another
(``SIZE`` in bytes or with a suffix ``K``, ``M``, ``G``, ``T``, powers of 1024: ``512M``,
``8G``).  Callers estimate the bytes a request needs from its sizes -- a deliberately simple
upper-bound-ish formula next to the code that allocates -- and call :func:`check`::

    from pgm.budget import check
    check(n * per_item_bytes, f"sampling {n} trees", "lower -n")

which raises :class:`pgm.errors.BudgetError` naming the request, the estimate, the budget and
how to raise it.  :func:`read_limit` bounds how much of an input file is read.
"""

from __future__ import annotations

import math
import os
import re
from contextlib import contextmanager

from .errors import BudgetError, ConfigError

__all__ = ["DEFAULT_BUDGET", "ENV_VAR", "parse_size", "format_size", "budget_bytes", "set_budget",
           "budget_setting", "check", "read_limit"]

DEFAULT_BUDGET = 2 * 1024 ** 3
"""The default memory budget in bytes (2 GiB)."""

ENV_VAR = "PGM_MEMORY_BUDGET"

_UNITS = {"": 1, "B": 1, "K": 1024, "M": 1024 ** 2, "G": 1024 ** 3, "T": 1024 ** 4}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(?:I?B)?\s*$", re.IGNORECASE)
_OVERRIDE: int | None = None


def parse_size(text) -> int:
    """``"512M"`` -> 536870912; plain integers are bytes.  Bad or non-positive sizes raise
    :class:`pgm.errors.ConfigError`."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    else:
        m = _SIZE.match(str(text))
        if not m:
            raise ConfigError(f"memory budget {text!r} is not a size (examples: 500000000, 512M, 8G)")
        value = float(m.group(1)) * _UNITS[m.group(2).upper()]
        if not math.isfinite(value):
            raise ConfigError(f"memory budget {text!r} is not a size")
        value = int(value)
    if value <= 0:
        raise ConfigError(f"memory budget must be positive, got {text!r}")
    return value


def format_size(n: float) -> str:
    """Bytes as a short human string (``"1.5 GiB"``)."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def budget_bytes() -> int:
    """The budget in force: :func:`set_budget`'s value, else ``$PGM_MEMORY_BUDGET``, else
    :data:`DEFAULT_BUDGET`."""
    if _OVERRIDE is not None:
        return _OVERRIDE
    env = os.environ.get(ENV_VAR)
    if env:
        return parse_size(env)
    return DEFAULT_BUDGET


def set_budget(size) -> None:
    """Set the budget for this process (a size as in :func:`parse_size`), or ``None`` to go
    back to the environment variable / default."""
    global _OVERRIDE
    _OVERRIDE = None if size is None else parse_size(size)


@contextmanager
def budget_setting(size):
    """Temporarily use another budget (tests, notebooks)."""
    global _OVERRIDE
    old = _OVERRIDE
    set_budget(size)
    try:
        yield
    finally:
        _OVERRIDE = old


def check(nbytes, what: str, hint: str | None = None) -> None:
    """Raise :class:`pgm.errors.BudgetError` if ``nbytes`` (an estimate) exceeds the budget.

    ``what`` names the request ("sampling 10^9 trees"), ``hint`` how to make it smaller."""
    limit = budget_bytes()
    try:
        nbytes = float(nbytes)
    except (TypeError, ValueError, OverflowError):
        nbytes = math.inf
    if not (nbytes <= limit):  # also catches NaN and inf
        size = "an unbounded amount" if not math.isfinite(nbytes) else f"about {format_size(nbytes)}"
        tip = f"; {hint}" if hint else ""
        raise BudgetError(f"{what} would need {size} of memory, more than the budget of {format_size(limit)}"
                          f"{tip} (or raise the budget with {ENV_VAR} / pgm --memory-budget)")


def read_limit() -> int:
    """The most bytes an input text file may have (the memory budget / 16: parsed text takes
    many times its size in Python objects)."""
    return max(1, budget_bytes() // 16)


# --------------------------------------------------------------------------------------------
# estimates of the big allocations (constants measured with peak RSS on small cases; see
# docs/reliability.md).  They are meant to catch requests that are orders of magnitude too big.
# --------------------------------------------------------------------------------------------

def segmentation_bytes(demos, candidates, max_span=None, max_skip=None) -> float:
    """Memory of segmenting ``demos`` (T_i x D) with ``candidates`` (one index list per demo):
    about 80 bytes per (segment, sample, DoF) of the segment graphs, counted exactly with the
    ``max_span`` / ``max_skip`` limits (``O(|C|)`` work per demonstration)."""
    import torch

    total = 0.0
    for x, c in zip(demos, candidates):
        T, D = int(x.shape[0]), int(x.shape[1]) if len(x.shape) > 1 else 1
        b = torch.cat([torch.zeros(1), torch.as_tensor(c, dtype=torch.float64).reshape(-1), torch.tensor([T - 1.0])])
        b = b.to(torch.float64)
        M = b.shape[0] - 1
        j = torch.arange(1, M + 1)
        lo = torch.zeros(M, dtype=torch.long)
        if max_span is not None:
            lo = torch.searchsorted(b, b[1:] - float(max_span), right=False)
        if max_skip is not None:
            lo = torch.maximum(lo, j - (int(max_skip) + 1))
        lo = torch.minimum(lo.clamp(min=0), j - 1)  # adjacent boundaries always stay
        prefix = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(b, 0)])
        count = (j - lo).to(torch.float64)
        length = count * b[1:] - (prefix[j] - prefix[lo])  # sum of b_j - b_i over the allowed i
        total += float(length.sum()) * D * 80 + float(count.sum()) * 2000
    return total


def induction_bytes(sequences) -> float:
    """Memory of grammar induction on ``sequences``: about 5 bytes per (length^3) of each
    distinct sequence (its parse charts; a repeated sequence is parsed once), measured as peak
    RSS at lengths 100, 300 and 600.  A worst-case bound: an ambiguous proposal (``S -> S S``)
    has a packed forest of ~L^3/6 edges, while the chains measured on random 150-600 symbol
    sequences stay within ~20 MB above the interpreter."""
    return float(sum(5.0 * len(s) ** 3 for s in {tuple(s) for s in sequences}))
