"""Every code block of README.md and docs/*.md runs on its own.

Each ```python block runs in a fresh Python process, and each ```bash block with ``bash -e``,
both in an empty temporary directory with this environment's ``bin`` folder first on PATH (so
``pgm`` and ``python`` are the installed ones).  To spare each process the 4 s of importing torch
and Pyro, the Python blocks and the ``pgm`` lines of the bash blocks run in processes forked from
one warm interpreter that has imported them (``tests/warm.py``; each run still gets its own
process, directory and environment).  ``PGM_TEST_COLD=1`` runs every block in a new interpreter.  A block therefore cannot lean on an earlier
block or on files of the checkout: whatever it reads, it (or its own block) creates first.
A block directly preceded by the line ``<!-- no-test -->`` is skipped; the docs use that only
for the set-up commands (``make demo``, ``make test``, ``pip install``).  Blocks fenced as
```text (output, file formats) are not run.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
RUN = {"python", "bash"}
NO_TEST = "<!-- no-test -->"
FENCE = re.compile(r"^```\s*([A-Za-z0-9_+-]*)\s*$")
TIMEOUT = 180  # seconds per block; the docs aim at a few seconds each


@dataclass(frozen=True)
class Snippet:
    page: Path
    line: int          # 1-based line of the opening fence
    lang: str
    code: str
    skipped: bool

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def snippets(page: Path) -> list[Snippet]:
    """The fenced code blocks of one Markdown page, in order."""
    out, lines = [], page.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        lang, start = m.group(1).lower(), i
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        if j == len(lines):
            raise AssertionError(f"{page.relative_to(ROOT)}:{start + 1}: code block is never closed")
        prev = next((lines[k].strip() for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        out.append(Snippet(page, start + 1, lang, "\n".join(lines[start + 1:j]) + "\n", prev == NO_TEST))
        i = j + 1
    return out


ALL = [s for page in PAGES for s in snippets(page)]
RUNNABLE = [s for s in ALL if s.lang in RUN and not s.skipped]


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["MPLBACKEND"] = "Agg"
    env.setdefault("OMP_NUM_THREADS", "1")
    env.pop("PYTHONPATH", None)  # the snippets use the installed package, as a user does
    return env


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    """The warm server and the environment that routes ``pgm`` to it (None when cold)."""
    if os.environ.get("PGM_TEST_COLD") == "1":
        yield None, _env()
        return
    from warm import WarmServer, shim_dir

    base = tmp_path_factory.mktemp("warm")
    server = WarmServer(base, _env())
    env = _env()
    env["PATH"] = os.pathsep.join([str(shim_dir(base)), env["PATH"]])
    env["PGM_WARM_SOCKET"] = server.socket_path
    yield server, env
    server.close()


@pytest.mark.slow
@pytest.mark.parametrize("snippet", RUNNABLE, ids=[s.id for s in RUNNABLE])
def test_snippet_runs_on_its_own(snippet, tmp_path, warm):
    server, env = warm
    work = tmp_path / "work"
    work.mkdir()
    if snippet.lang == "python":
        script = tmp_path / "snippet.py"
        script.write_text(snippet.code)
        if server is not None and server.alive():
            code, out, err = server.run([script], cwd=work, env=_env(), timeout=TIMEOUT)
        else:
            r = subprocess.run([sys.executable, str(script)], cwd=work, env=env, capture_output=True,
                               text=True, timeout=TIMEOUT)
            code, out, err = r.returncode, r.stdout, r.stderr
    else:
        script = tmp_path / "snippet.sh"
        script.write_text(snippet.code)
        r = subprocess.run(["bash", "-e", str(script)], cwd=work, env=env, capture_output=True, text=True,
                           timeout=TIMEOUT)
        code, out, err = r.returncode, r.stdout, r.stderr
    assert code == 0, (f"{snippet.id} ({snippet.lang}) exited {code}\n"
                       f"--- stdout\n{out[-3000:]}\n--- stderr\n{err[-3000:]}")


def test_the_docs_have_many_runnable_snippets_and_skip_only_set_up_lines(capsys):
    by_lang = {lang: sum(s.lang == lang for s in RUNNABLE) for lang in sorted(RUN)}
    with capsys.disabled():
        print(f"\n[test_docs] {len(RUNNABLE)} doc snippets ({', '.join(f'{n} {lang}' for lang, n in by_lang.items())}) "
              f"from {len(PAGES)} pages, each executed by test_snippet_runs_on_its_own")
    assert len(RUNNABLE) > 20
    for s in ALL:
        if s.skipped:
            # only set-up commands may opt out of being run
            body = [ln.strip() for ln in s.code.splitlines() if ln.strip() and not ln.strip().startswith("#")]
            assert body and all(re.match(r"^(make (demo|test|bench|install)|(python -m )?pip install|git clone|cd )", ln)
                                for ln in body), f"{s.id}: only set-up lines may be marked {NO_TEST}"
        # an unlabelled fence would silently escape the test: every block names its language
        assert s.lang, f"{s.id}: a code block without a language (use ```text for output)"


def test_pages_do_not_refer_to_files_outside_the_repository():
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for name in ("DESIGN.md", "THESIS-NOTES"):
            assert name not in text, f"{page.name} refers to {name}, which is not in the repository"
        for target in re.findall(r"\]\(([^)#\s]+)", text):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to missing {target}"


CODE_REF = re.compile(r"`((?:pgm|models|inference|sim|benchmarks)/[\w/]+\.py)(?::([\w.]+))?`")
TEST_REF = re.compile(r"`(tests/[\w/]+\.py)(?:::(\w+))?`")


def _defined(path: Path) -> set[str]:
    """Qualified names of the functions and classes defined in a Python file."""
    import ast

    names: set[str] = set()

    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(prefix + child.name)
                walk(child, prefix + child.name + ".")
            elif isinstance(child, (ast.Assign, ast.AnnAssign)) and not prefix:
                # module-level constants (`sim/demos.py:COLUMNS`) are real names too
                targets = child.targets if isinstance(child, ast.Assign) else [child.target]
                names.update(t.id for t in targets if isinstance(t, ast.Name))
            elif not isinstance(child, (ast.Lambda,)):
                walk(child, prefix)

    walk(ast.parse(path.read_text(encoding="utf-8")), "")
    return names


def test_every_code_and_test_reference_in_the_docs_exists():
    """`file.py:function` and `tests/...py::test` references on every page name real things."""
    checked, missing = 0, []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for regex in (CODE_REF, TEST_REF):
            for path, name in regex.findall(text):
                checked += 1
                f = ROOT / path
                if not f.is_file():
                    missing.append(f"{page.name}: {path} (no such file)")
                elif name and name not in _defined(f):
                    missing.append(f"{page.name}: {path}:{name} (not defined there)")
    assert not missing, "\n".join(sorted(set(missing)))
    assert checked > 50


def test_every_figure_in_docs_img_is_shown_on_some_page():
    text = "\n".join(p.read_text(encoding="utf-8") for p in PAGES)
    unused = [f.name for f in sorted((ROOT / "docs" / "img").glob("*.png")) if f"img/{f.name}" not in text]
    assert not unused, f"figures no page shows: {unused}"
