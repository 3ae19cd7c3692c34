"""pgm.progress: lines on a non-terminal stderr, bars on a terminal, bars closed at the count reached."""

import io
import sys
import time

import pytest
from hypothesis import given, settings, strategies as st

from pgm.progress import progress, progress_enabled, progress_mode, progress_setting, set_progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture(autouse=True)
def _automatic(monkeypatch):
    monkeypatch.delenv("PGM_PROGRESS", raising=False)
    monkeypatch.delenv("PGM_PROGRESS_INTERVAL", raising=False)
    with progress_setting(None):
        yield


def test_non_terminal_gets_plain_lines_every_interval(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    assert progress_mode() == "log"
    with progress_setting(None, interval=0.05):
        out = []
        for i in progress(range(30), desc="work"):
            time.sleep(0.01)
            out.append(i)
    assert out == list(range(30))
    text = err.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert len(lines) >= 2  # at least one progress line and the closing line
    assert all(line.startswith("work: ") for line in lines)
    assert lines[-1].startswith("work: 30/30 (100%)") and lines[-1].endswith("(done)")


def test_quick_loop_on_non_terminal_prints_nothing(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress_setting(None, interval=60):
        assert sum(progress(range(100), desc="quick")) == sum(range(100))
    assert err.getvalue() == ""


def test_postfix_updates_do_not_flood_the_log(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress_setting(None, interval=60):
        bar = progress(total=50, desc="manual")
        for _ in range(50):
            bar.update()
            bar.set_postfix(ll=-1.0)
        bar.close()
    assert err.getvalue() == ""


def test_early_stop_closes_log_line_at_the_count_reached(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress_setting(None, interval=0.02):
        bar = progress(range(1, 101), desc="fit")
        for it in bar:
            time.sleep(0.01)
            if it == 10:
                break
    assert bar.total == bar.n == 9 and bar.stopped_early
    last = err.getvalue().splitlines()[-1]
    assert last.startswith("fit: 9/9 (100%)") and last.endswith("(stopped early)")


def test_terminal_gets_a_bar_sized_to_what_ran(monkeypatch):
    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert progress_mode() == "bar"
    bar = progress(range(200), desc="ProbS", mininterval=0)
    for i in bar:
        if i == 37:
            break
    assert bar.total == bar.n == 37 and bar.stopped_early
    assert "ProbS" in tty.getvalue()


def test_off_is_silent_and_passes_everything_through(monkeypatch):
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    set_progress(False)
    assert not progress_enabled() and progress_mode() == "off"
    assert list(progress(range(5), total=5, desc="x")) == list(range(5))
    assert err.getvalue() == ""


def test_environment_switches(monkeypatch):
    monkeypatch.setattr(sys, "stderr", _Tty())
    monkeypatch.setenv("PGM_PROGRESS", "off")
    assert progress_mode() == "off"
    monkeypatch.setenv("PGM_PROGRESS", "log")
    assert progress_mode() == "log"
    set_progress(False)  # an explicit setting wins over the environment's "log"
    assert progress_mode() == "off"
    set_progress(None)
    monkeypatch.setenv("PGM_PROGRESS", "0")
    set_progress(True)  # ... and an explicit "on" wins over the environment's "off"
    assert progress_mode() == "bar"


def test_setting_is_restored():
    set_progress(False)
    with progress_setting(True, interval=3):
        assert progress_enabled()
    assert not progress_enabled()


@settings(max_examples=30, deadline=None)
@given(bad=st.one_of(st.just(0.0), st.floats(max_value=0.0), st.just(float("nan"))))
def test_bad_interval_is_refused(bad):
    with pytest.raises(ValueError, match="interval"):
        set_progress(None, interval=bad)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 30), stop=st.integers(0, 31), tty=st.booleans())
def test_any_stop_point_closes_at_the_count(n, stop, tty):
    stream = _Tty() if tty else io.StringIO()
    old = sys.stderr
    sys.stderr = stream
    try:
        bar = progress(range(n), desc="p")
        seen = []
        for i in bar:
            seen.append(i)
            if i == stop:
                break
    finally:
        sys.stderr = old
    assert seen == list(range(min(n, stop + 1)))
    done = stop if stop < n else n  # the item at which we broke was yielded, not counted
    assert bar.n == done
    assert bar.total == (done if stop < n and n else n)
    assert bar.stopped_early == (stop < n)
