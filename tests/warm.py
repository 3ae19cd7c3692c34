"""A warm launcher for the tests that run code in separate processes.

Every documentation snippet used to start a new interpreter that imported torch, Pyro and pgm
again: about 4 seconds of the 5-10 each snippet took, for 47 snippets and the ~45 ``pgm`` calls
inside the bash ones.  This module keeps one *server* process per test worker that has imported
those libraries once, and gives every run a process of its own by forking it:

* the server (``python tests/warm.py serve SOCKET``) imports the heavy modules, then accepts
  connections on a Unix socket.  For each request it forks a *manager*, which forks the *worker*,
  waits for it and sends its exit status back.  The server itself stays single-threaded and
  never runs a torch operation, so nothing it forks holds a lock or a thread pool;
* the worker receives the client's stdin/stdout/stderr as file descriptors, its working
  directory, environment and argv, and runs either a script (as ``python script.py`` would, with
  ``__name__ == "__main__"``) or the ``pgm`` command line (as the installed console script);
  it runs the ``atexit`` handlers and exits with the script's status;
* :func:`shim_dir` writes a ``pgm`` executable that forwards its argv, environment and file
  descriptors to the server, so the bash snippets' ``pgm ...`` lines run warm as well.  Without
  the server (``PGM_WARM_SOCKET`` unset or dead) the shim executes the real ``pgm``.

What a run shares with the server is exactly what a fresh process would have after importing
the same modules: module state as left by import, before any snippet code ran.  A run cannot
see another run's state, because each is forked from the untouched server.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
from pathlib import Path

PRELOAD = ("numpy", "scipy.linalg", "scipy.stats", "torch", "pyro", "pyro.distributions",
           "matplotlib", "matplotlib.pyplot", "pgm", "pgm.cli", "pgm.models", "pgm.inference",
           "pgm.sim", "pgm.plots")
_HEADER = struct.Struct("!I")


def _send_msg(sock: socket.socket, payload: dict, fds=()) -> None:
    data = json.dumps(payload).encode()
    msg = _HEADER.pack(len(data)) + data
    if fds:
        socket.send_fds(sock, [msg], list(fds))
    else:
        sock.sendall(msg)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            raise ConnectionError("warm server closed the connection")
        out += chunk
    return out


def _recv_request(sock: socket.socket) -> tuple[dict, list[int]]:
    msg, fds, _flags, _addr = socket.recv_fds(sock, 1 << 16, 3)
    (n,) = _HEADER.unpack(msg[:4])
    body = msg[4:]
    if len(body) < n:
        body += _recv_exact(sock, n - len(body))
    return json.loads(body), list(fds)


# ----------------------------------------------------------------------------- server side

def _run_worker(req: dict, fds: list[int]) -> None:
    """In the forked worker: become the requested process, run it, exit with its status."""
    for target, fd in zip((0, 1, 2), fds):
        os.dup2(fd, target)
        os.close(fd)
    # fresh Python text streams on the new descriptors
    sys.stdin = open(0, "r", closefd=False)
    sys.stdout = open(1, "w", closefd=False, buffering=1 if os.isatty(1) else -1)
    sys.stderr = open(2, "w", closefd=False, buffering=1)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    sys.argv = list(req["argv"])
    threads = os.environ.get("OMP_NUM_THREADS")
    code = 0
    try:
        import torch

        if threads and threads.isdigit():
            torch.set_num_threads(int(threads))
        if req["kind"] == "script":
            import runpy

            sys.path[0] = os.path.dirname(os.path.abspath(req["argv"][0]))
            runpy.run_path(req["argv"][0], run_name="__main__")
        else:
            from pgm.cli import main

            sys.path[0] = os.path.dirname(req["argv"][0])
            code = main(sys.argv[1:])
    except SystemExit as e:
        code = e.code
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    try:
        import atexit

        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code & 0xFF)


def _manage(conn: socket.socket) -> None:
    """In the forked manager: fork the worker, wait for it, report its status, exit."""
    req, fds = _recv_request(conn)
    pid = os.fork()
    if pid == 0:
        conn.close()
        os.setpgid(0, 0)
        _run_worker(req, fds)
    for fd in fds:
        os.close(fd)
    _send_msg(conn, {"pid": pid})
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    _send_msg(conn, {"code": code})
    conn.close()
    os._exit(0)


def serve(path: str) -> None:
    import signal

    os.environ.setdefault("MPLBACKEND", "Agg")
    import importlib

    # started as ``python tests/warm.py``: tests/ is sys.path[0], and tests/pgm would shadow pgm
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
    sys.path.insert(0, "")
    for name in PRELOAD:
        importlib.import_module(name)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # managers are reaped by the kernel
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(16)
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    while True:
        conn, _ = server.accept()
        if os.fork() == 0:
            server.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            _manage(conn)
        conn.close()


# ----------------------------------------------------------------------------- client side

class WarmServer:
    """One warm server process; :meth:`run` runs a script or a ``pgm`` command line in a fork."""

    def __init__(self, workdir: Path, env: dict):
        self.socket_path = str(workdir / "warm.sock")
        self.proc = subprocess.Popen([sys.executable, __file__, "serve", self.socket_path], env=env, cwd=workdir,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"warm server did not start: {self.proc.stderr.read()[-2000:]}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def run(self, argv, *, cwd, env, kind="script", timeout=180.0):
        """Run and return ``(exit code, stdout text, stderr text)``."""
        import tempfile

        with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err, \
                open(os.devnull) as devnull:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.connect(self.socket_path)
            sock.settimeout(timeout)
            _send_msg(sock, {"kind": kind, "argv": [str(a) for a in argv], "cwd": str(cwd), "env": env},
                      [devnull.fileno(), out.fileno(), err.fileno()])
            pid = json.loads(_read_msg(sock))["pid"]
            try:
                code = json.loads(_read_msg(sock))["code"]
            except (socket.timeout, TimeoutError):
                _kill_group(pid)
                raise subprocess.TimeoutExpired(argv, timeout) from None
            finally:
                sock.close()
            out.seek(0)
            err.seek(0)
            return code, out.read(), err.read()

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        try:
            os.unlink(self.socket_path)
        except FileNotFoundError:
            pass


def _read_msg(sock: socket.socket) -> bytes:
    (n,) = _HEADER.unpack(_recv_exact(sock, 4))
    return _recv_exact(sock, n)


def _kill_group(pid: int) -> None:
    import signal

    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


SHIM = '''#!{python} -S
# pgm, forwarded to the test suite's warm server (tests/warm.py); falls back to the real pgm
import os, sys
sys.path.insert(0, {tests!r})
sock_path = os.environ.get("PGM_WARM_SOCKET")
if sock_path and os.path.exists(sock_path):
    import warm
    sys.exit(warm.forward(sock_path, {real!r}))
os.execv({real!r}, [{real!r}] + sys.argv[1:])
'''


def forward(sock_path: str, real: str) -> int:
    """Client side of the ``pgm`` shim: run this process's command line in the warm server."""
    import signal

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(sock_path)
    except OSError:
        os.execv(real, [real] + sys.argv[1:])
    env = dict(os.environ)
    _send_msg(sock, {"kind": "pgm", "argv": [real] + sys.argv[1:], "cwd": os.getcwd(), "env": env},
              [0, 1, 2])
    pid = json.loads(_read_msg(sock))["pid"]
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, f: (_kill_group(pid), os._exit(128 + s)))
    code = json.loads(_read_msg(sock))["code"]
    return 128 - code if code < 0 else code


def shim_dir(workdir: Path) -> Path:
    """A folder holding the ``pgm`` shim, to put first on PATH."""
    real = str(Path(sys.executable).parent / "pgm")
    d = workdir / "warm-bin"
    d.mkdir(exist_ok=True)
    shim = d / "pgm"
    shim.write_text(SHIM.format(python=sys.executable, tests=str(Path(__file__).parent), real=real))
    shim.chmod(0o755)
    return d


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "serve":
        serve(sys.argv[2])
    else:
        sys.exit("usage: python tests/warm.py serve SOCKET")
