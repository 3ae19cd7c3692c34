"""Progress bars on stderr (tqdm), switched on and off in one place.

Library code wraps long loops in :func:`progress`.  By default a bar is shown only when stderr
is a terminal; the CLI turns bars off under ``--json`` unless ``--progress`` is given.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager

from tqdm.auto import tqdm

_ENABLED: bool | None = None  # None: automatic (stderr is a tty)


def set_progress(enabled: bool | None) -> None:
    """Force progress bars on (True), off (False) or back to automatic (None)."""
    global _ENABLED
    _ENABLED = enabled


def progress_enabled() -> bool:
    if _ENABLED is None:
        return bool(getattr(sys.stderr, "isatty", lambda: False)())
    return _ENABLED


@contextmanager
def progress_setting(enabled: bool | None):
    """Temporarily change the progress setting (useful in tests and notebooks)."""
    old = _ENABLED
    set_progress(enabled)
    try:
        yield
    finally:
        set_progress(old)


def progress(iterable=None, *, total=None, desc=None, leave=False, **kwargs):
    """A tqdm bar on stderr, or a silent pass-through when progress is disabled."""
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        leave=leave,
        file=sys.stderr,
        disable=not progress_enabled(),
        dynamic_ncols=True,
        **kwargs,
    )
