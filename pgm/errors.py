"""Project exceptions.

Every *expected* bad input (a malformed file, an unknown terminal, a NaN trajectory, a shape
mismatch, an impossible target, ...) raises a subclass of :class:`PgmError`.  The CLI turns
these into one line on stderr and exit code 2; library users can catch them by type.
"""

from __future__ import annotations


class PgmError(Exception):
    """Base class of all errors that describe bad input rather than a bug."""


class DataError(PgmError, ValueError):
    """Input data is malformed: NaN values, wrong shapes, too-short trajectories, bad files."""


class FileFormatError(DataError):
    """A file could not be read; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class GrammarError(PgmError, ValueError):
    """A grammar is malformed (bad syntax, probabilities that do not sum to one, ...)."""

    def __init__(self, message: str, line: int | None = None, source: str | None = None):
        self.line = line
        self.source = source
        where = ""
        if source is not None and line is not None:
            where = f"{source}:{line}: "
        elif source is not None:
            where = f"{source}: "
        elif line is not None:
            where = f"line {line}: "
        super().__init__(where + message)


class UnknownTerminalError(GrammarError):
    """A sentence uses a symbol that is not a terminal of the grammar."""


class RecursionLimitError(PgmError, RuntimeError):
    """Sampling from a grammar exceeded the depth guard (the grammar may recurse forever)."""


class InfeasibleError(PgmError, ValueError):
    """A request cannot be satisfied: an unreachable target, an unproducible sequence, ..."""


class ConfigError(PgmError, ValueError):
    """Invalid options: unknown task, method, prior or heuristic; inconsistent arguments."""


class OutputPathError(PgmError, ValueError):
    """An output path cannot be written safely: a directory, a FIFO, a device node, a socket,
    a folder that is not a folder, or a figure name without a known format; the message names it."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class BudgetError(PgmError, ValueError):
    """A request would need more memory than the budget allows (see :mod:`pgm.budget`)."""
