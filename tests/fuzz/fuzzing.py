"""Shared settings and helpers of the property suite (tests/fuzz).

Examples per property: ``PGM_FUZZ_EXAMPLES`` (default 200 per loader, an eighth of that for
CLI properties, which run commands); ``PGM_FUZZ_LONG=1`` multiplies both by 25 (the long run of
docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import io
import os

from hypothesis import HealthCheck, settings

LONG = os.environ.get("PGM_FUZZ_LONG", "") not in ("", "0")
EXAMPLES = int(os.environ.get("PGM_FUZZ_EXAMPLES", "200")) * (25 if LONG else 1)

LOADER = settings(max_examples=EXAMPLES, deadline=None, derandomize=not LONG, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CLI = settings(max_examples=max(EXAMPLES // 8, 10), deadline=None, derandomize=not LONG, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def run_cli(argv) -> tuple[int, str, str]:
    """``pgm ARGV`` in this process: (exit code, stdout, stderr).  An exception other than the
    CLI's own handling escapes (so a traceback fails the test)."""
    from pgm.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def assert_clean_outcome(rc: int, out: str, err: str, as_json: bool = True) -> None:
    """The CLI contract: exit 0 with one JSON object on stdout (with --json), or exit 2 with
    one line on stderr naming the problem and nothing on stdout; never a traceback."""
    import json

    assert "Traceback" not in err and "Traceback" not in out, err
    if rc == 0:
        if as_json:
            lines = [ln for ln in out.splitlines() if ln.strip()]
            assert len(lines) == 1, out[:500]
            assert isinstance(json.loads(lines[0]), dict)
    else:
        assert rc == 2, (rc, err)
        assert out == "", out[:500]
        lines = [ln for ln in err.splitlines() if ln.startswith("pgm: error: ")]
        assert len(lines) == 1 and len(lines[0]) > len("pgm: error: ") + 3, err


def snapshot(folder) -> dict:
    """{relative path: bytes} of every file under ``folder`` (to check nothing changed)."""
    from pathlib import Path

    root = Path(folder)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}
