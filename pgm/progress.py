"""Progress on stderr, switched on and off in one place.

Library code wraps long loops in :func:`progress`; what that shows depends on where stderr goes:

* a terminal: a tqdm bar that redraws in place;
* a Jupyter kernel: a notebook widget (``tqdm.auto``; plain text when ipywidgets is missing);
* anything else (a log file, a pipe, ``pgm demo > log 2>&1``, a script under cron): one plain
  text line every ``interval`` seconds (``PGM_PROGRESS_INTERVAL``, default 10 s) and a last line
  when the loop ends, so a quick loop prints nothing and a long one leaves a readable trace.

A loop that stops before its ``total`` (an optimiser that converged after 37 of at most 200
iterations) closes its bar at the count it reached: the bar ends full at ``37/37`` and the log
line says ``stopped early``, rather than a bar stuck at 18 %.

Switches: :func:`set_progress` (``True``: on, ``False``: off, ``None``: automatic, i.e. on),
the environment variable ``PGM_PROGRESS`` (``0``/``off``, ``1``/``on``, ``bar``, ``log``), and
the CLI (bars off under ``--json`` unless ``--progress``).
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager

from tqdm.std import tqdm as _std_tqdm

_ENABLED: bool | None = None  # None: automatic
_INTERVAL: float | None = None  # None: PGM_PROGRESS_INTERVAL or 10 s
_DEFAULT_INTERVAL = 10.0


def set_progress(enabled: bool | None, *, interval: float | None = None) -> None:
    """Force progress on (True), off (False) or back to automatic (None).

    ``interval`` (seconds) sets how often a log line is written when stderr is not a terminal.
    """
    global _ENABLED, _INTERVAL
    _ENABLED = enabled
    if interval is not None:
        if not interval > 0:
            raise ValueError(f"progress interval must be positive seconds, got {interval!r}")
        _INTERVAL = float(interval)


def progress_interval() -> float:
    """Seconds between two log lines when stderr is not a terminal."""
    if _INTERVAL is not None:
        return _INTERVAL
    raw = os.environ.get("PGM_PROGRESS_INTERVAL", "")
    try:
        value = float(raw)
    except ValueError:
        return _DEFAULT_INTERVAL
    return value if value > 0 else _DEFAULT_INTERVAL


def _in_kernel() -> bool:
    """stderr is a Jupyter kernel's output stream (shown under the cell)."""
    return type(sys.stderr).__module__.startswith("ipykernel")


def progress_mode() -> str:
    """``"off"``, ``"bar"`` (terminal), ``"notebook"`` (Jupyter kernel) or ``"log"`` (lines)."""
    env = os.environ.get("PGM_PROGRESS", "").strip().lower()
    if _ENABLED is False or (_ENABLED is None and env in ("0", "off", "false", "no")):
        return "off"
    if env in ("bar", "log"):
        return env
    if _in_kernel():
        return "notebook"
    return "bar" if bool(getattr(sys.stderr, "isatty", lambda: False)()) else "log"


def progress_enabled() -> bool:
    """Whether :func:`progress` shows anything at all."""
    return progress_mode() != "off"


@contextmanager
def progress_setting(enabled: bool | None, *, interval: float | None = None):
    """Temporarily change the progress setting (useful in tests and notebooks)."""
    global _INTERVAL
    old, old_interval = _ENABLED, _INTERVAL
    set_progress(enabled, interval=interval)
    try:
        yield
    finally:
        set_progress(old)
        _INTERVAL = old_interval


class _SizedMixin:
    """Close at the count reached: a loop that stops early ends as a full bar of what ran."""

    stopped_early = False

    def _shrink_to_count(self):
        if not getattr(self, "disable", True) and self.total and self.n < self.total:
            self.stopped_early = True
            self.total = self.n
            container = getattr(self, "container", None)  # tqdm.notebook widget
            if container is not None:
                try:
                    container.children[1].max = max(self.n, 1)
                except Exception:  # pragma: no cover - a widget layout we do not know
                    pass

    def close(self):
        self._shrink_to_count()
        super().close()


class _Bar(_SizedMixin, _std_tqdm):
    """A terminal bar."""


class _LogBar(_SizedMixin, _std_tqdm):
    """Plain lines on a non-terminal stream: one per interval, one at the end if any was written."""

    def __init__(self, *args, interval: float, **kwargs):
        self._lines = 0
        self._last_line = 0.0
        self._interval = interval
        kwargs.update(mininterval=interval, delay=interval, dynamic_ncols=False, ncols=None, ascii=True)
        super().__init__(*args, **kwargs)

    def _line(self, suffix: str = "") -> str:
        d = self.format_dict
        elapsed = d.get("elapsed", 0.0)
        desc = f"{self.desc}: " if self.desc else ""
        done = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total else ""
        rate = f", {self.n / elapsed:.3g} it/s" if elapsed > 0 and self.n else ""
        post = f", {self.postfix}" if self.postfix else ""
        return f"{desc}{done}{pct} after {elapsed:.1f} s{rate}{post}{suffix}\n"

    def refresh(self, nolock=False, lock_args=None):
        # set_postfix/set_description refresh on every call: keep to one line per interval
        if time.time() - max(self._last_line, self.start_t) < self._interval:
            return False
        return super().refresh(nolock=nolock, lock_args=lock_args)

    def display(self, msg=None, pos=None):
        if msg == "":  # a request to clear the line: nothing to clear in a log
            return False
        self.fp.write(self._line())
        self.fp.flush()
        self._lines += 1
        self._last_line = time.time()
        return True

    def close(self):
        if getattr(self, "disable", True):
            return
        self._shrink_to_count()
        if self._lines or (time.time() - self.start_t) >= self._interval:
            suffix = " (stopped early)" if self.stopped_early else " (done)"
            try:
                self.fp.write(self._line(suffix))
                self.fp.flush()
            except ValueError:  # stream already closed
                pass
        self.leave = False
        _std_tqdm.close(self)


def _notebook_class():
    try:
        import ipywidgets  # noqa: F401
        from tqdm.notebook import tqdm as nb_tqdm
    except Exception:
        return _Bar
    return type("_NotebookBar", (_SizedMixin, nb_tqdm), {})


def progress(iterable=None, *, total=None, desc=None, leave=False, **kwargs):
    """A progress bar over ``iterable`` on stderr (see the module docstring for what it shows).

    Returns a tqdm object: iterate over it, or call ``update``/``set_postfix``/``close``.  When
    progress is off it is a silent pass-through.
    """
    mode = progress_mode()
    if mode == "off":
        return _std_tqdm(iterable, total=total, desc=desc, leave=leave, disable=True, **kwargs)
    if mode == "log":
        kwargs.pop("dynamic_ncols", None)
        return _LogBar(iterable, total=total, desc=desc, leave=False, file=sys.stderr,
                       interval=progress_interval(), **kwargs)
    if mode == "notebook":
        cls = _notebook_class()
        if cls is not _Bar:
            return cls(iterable, total=total, desc=desc, leave=leave, **kwargs)
    kwargs.setdefault("dynamic_ncols", True)
    return _Bar(iterable, total=total, desc=desc, leave=leave, file=sys.stderr, **kwargs)
