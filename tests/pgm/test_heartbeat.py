import io
import threading

from pgm.heartbeat import heartbeat


def test_heartbeat_reports_a_long_block_and_stays_quiet_otherwise(monkeypatch):
    import sys

    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    with heartbeat("pgm x", interval=3600):
        pass
    assert buf.getvalue() == ""
    done = threading.Event()
    with heartbeat("pgm x", interval=0.01):
        while "still running" not in buf.getvalue():  # waits for the beat (no wall-clock assertion)
            done.wait(0.01)
    assert buf.getvalue().startswith("pgm x: still running (")
    with heartbeat("pgm x", enabled=False, interval=0.01):
        done.wait(0.05)
    assert buf.getvalue().count("\n") == len(buf.getvalue().splitlines())
