"""A heartbeat on stderr for long runs whose progress is otherwise quiet.

``pgm ... --json`` keeps stdout for the one JSON object and shows progress sparingly; a step
that runs for minutes inside one loop iteration (or outside any loop) would still be silent.
:func:`heartbeat` writes ``pgm COMMAND: still running (N s)`` to stderr every ``interval``
seconds (``PGM_HEARTBEAT_INTERVAL``, default 60) until the block ends; a run shorter than the
interval prints nothing.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager

DEFAULT_INTERVAL = 60.0


def heartbeat_interval() -> float:
    try:
        value = float(os.environ.get("PGM_HEARTBEAT_INTERVAL", DEFAULT_INTERVAL))
    except ValueError:
        return DEFAULT_INTERVAL
    return value if value > 0 else DEFAULT_INTERVAL


@contextmanager
def heartbeat(label: str, enabled: bool = True, interval: float | None = None):
    """While the block runs, a line ``LABEL: still running (N s)`` on stderr every ``interval`` s."""
    if not enabled:
        yield
        return
    interval = heartbeat_interval() if interval is None else float(interval)
    stream = sys.stderr
    stop = threading.Event()
    start = time.monotonic()

    def beat():
        while not stop.wait(interval):
            try:
                stream.write(f"{label}: still running ({time.monotonic() - start:.0f} s)\n")
                stream.flush()
            except (OSError, ValueError):
                return

    thread = threading.Thread(target=beat, name="pgm-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=1.0)
