"""The dependency direction between pgm's packages, checked on the source (DESIGN.md).

The repository's folders pgm/, models/, inference/ and sim/ are installed as ``pgm``,
``pgm.models``, ``pgm.inference`` and ``pgm.sim``.  Every import statement of every file is read
with :mod:`ast` (imports inside functions included; relative imports resolved against the
installed name; ``importlib.import_module("...")`` with a literal name counted as an import):

* ``pgm`` outside ``pgm/cli`` imports none of models, inference, sim (the CLI may see all);
* ``models`` imports only ``pgm`` (and itself);
* ``inference`` imports ``pgm`` and ``models``;
* ``sim`` imports ``pgm`` and ``models``;
* nothing imports the generic top-level names ``models``, ``inference``, ``sim`` or ``tests``,
  which a user's own modules of the same name would shadow.

Then the same property at run time: ``import pgm`` is cheap and gives the whole public API
lazily, and pgm works — every module, the documented imports and the CLI — from a directory that
holds a user's own ``models.py``, ``inference/`` package and ``sim.py`` (each raising on import),
from the editable install and from a non-editable wheel.
"""

from __future__ import annotations

import ast
import importlib
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: folder of the repository → the name it is installed as
INSTALLED = {"pgm": "pgm", "models": "pgm.models", "inference": "pgm.inference", "sim": "pgm.sim"}
SUBPACKAGES = ("models", "inference", "sim")
ALLOWED = {
    "pgm": {"pgm"},
    "models": {"pgm", "models"},
    "inference": {"pgm", "models", "inference"},
    "sim": {"pgm", "models", "sim"},
}
BARE = ("models", "inference", "sim", "tests")


def module_name(folder: str, path: Path) -> str:
    """The installed dotted name of ``path`` inside the repository folder ``folder``."""
    rel = path.relative_to(ROOT / folder).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join([INSTALLED[folder], *parts])


def imported_names(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of everything ``source`` (the module ``module``) imports.

    ``from a import b`` yields both ``a`` and ``a.b`` (b may be a submodule); relative imports
    are resolved against ``module``; ``importlib.import_module("x")`` / ``__import__("x")`` with
    a literal string count as imports of ``x``."""
    out = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                if node.level - 1 >= len(parts):
                    raise AssertionError(f"{module}:{node.lineno}: relative import above the top package")
                base = parts[: len(parts) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.append((node.lineno, name))
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names if a.name != "*"]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if fname in ("import_module", "__import__"):
                out.append((node.lineno, node.args[0].value))
    return out


def package_of(name: str) -> str | None:
    """Which of our packages ``name`` belongs to: 'pgm', 'models', 'inference', 'sim', or
    'bare:<top>' for the shadowable top-level names; None for everything else."""
    parts = name.split(".")
    if parts[0] == "pgm":
        return parts[1] if len(parts) > 1 and parts[1] in SUBPACKAGES else "pgm"
    if parts[0] in BARE:
        return f"bare:{parts[0]}"
    return None


def source_files():
    """(folder, path, installed module name, is_package) for every .py file of the four packages."""
    for folder in INSTALLED:
        for path in sorted((ROOT / folder).rglob("*.py")):
            yield folder, path, module_name(folder, path), path.name == "__init__.py"


def scan():
    """(direction violations, bare-name imports, number of files read)."""
    wrong, bare, n, seen = [], [], 0, set()
    for folder, path, module, is_pkg in source_files():
        n += 1
        cli = folder == "pgm" and path.relative_to(ROOT).parts[:2] == ("pgm", "cli")
        for line, name in imported_names(path.read_text(encoding="utf-8"), module, is_pkg):
            where = f"{path.relative_to(ROOT)}:{line}: {name}"
            target = package_of(name)
            if target is None or (path, line, target) in seen:
                continue
            seen.add((path, line, target))
            if target.startswith("bare:"):
                bare.append(where)
            elif not cli and target not in ALLOWED[folder]:
                wrong.append(f"{where} ({folder} may import only {sorted(ALLOWED[folder])})")
    return wrong, bare, n


def test_the_scanner_sees_every_kind_of_import():
    src = '''
import os, pgm.sim as s
from pgm.inference.npg import NPG
from pgm import models
from . import task
from .. import grammar
from ..sim import scenes
import importlib

def f():
    import inference.npg
    from sim import robots
    return importlib.import_module("models.program")
'''
    names = {n for _, n in imported_names(src, "pgm.models.anbn")}
    assert {"pgm.sim", "pgm.inference.npg", "pgm.models", "pgm.models.task", "pgm.grammar",
            "pgm.sim.scenes", "inference.npg", "sim", "models.program"} <= names
    kinds = {package_of(n) for n in names}
    assert kinds == {None, "pgm", "models", "inference", "sim", "bare:inference", "bare:sim", "bare:models"}
    # relative imports inside a package's __init__ resolve against the package itself
    assert (1, "pgm.models.task") in imported_names("from .task import Task", "pgm.models", True)


def test_dependency_direction():
    wrong, _, n = scan()
    assert n > 50, f"only {n} source files found under {ROOT}"
    assert not wrong, f"{len(wrong)} imports against the dependency direction:\n" + "\n".join(wrong)


def test_no_import_of_shadowable_top_level_names():
    _, bare, _ = scan()
    assert not bare, ("imports of the generic top-level names models/inference/sim/tests (use "
                      "pgm.models, pgm.inference, pgm.sim):\n" + "\n".join(bare))


@pytest.mark.parametrize("folder", list(INSTALLED))
def test_lazy_export_tables_name_installed_modules(folder):
    """The lazy tables of the package roots name modules by their installed pgm.* path."""
    tree = ast.parse((ROOT / folder / "__init__.py").read_text(encoding="utf-8"))
    tables = [node.value for node in ast.walk(tree) if isinstance(node, ast.Assign)
              and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets)]
    for table in tables:
        for key, value in zip(table.keys, table.values):
            assert isinstance(value, ast.Constant) and value.value.startswith("pgm."), \
                f"{folder}/__init__.py exports {ast.literal_eval(key)!r} from {ast.unparse(value)}"
            assert package_of(value.value) in ALLOWED[folder] or folder == "pgm", value.value


# ---------------------------------------------------------------------------------------------
# the public API of ``import pgm``
# ---------------------------------------------------------------------------------------------
def test_import_pgm_is_cheap():
    """``import pgm`` loads no submodule but the lazy table, and neither torch nor numpy nor pyro."""
    code = ("import json, sys, pgm; print(json.dumps(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('pgm', 'torch', 'numpy', 'pyro'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT.parent)
    assert json.loads(out.stdout) == ["pgm", "pgm._lazy"]


def test_every_public_name_resolves():
    """Every name in the export tables of pgm and its subpackages resolves; pgm exports every
    name of the subpackages, as the same object."""
    import pgm

    missing = []
    for package in ("pgm", "pgm.models", "pgm.inference", "pgm.sim"):
        mod = importlib.import_module(package)
        for name in mod.__all__:
            try:
                getattr(mod, name)
            except AttributeError as e:
                missing.append(f"{package}.{name}: {e}")
    assert not missing, "names exported but not defined:\n" + "\n".join(missing)
    for package in ("pgm.models", "pgm.inference", "pgm.sim"):
        mod = importlib.import_module(package)
        assert set(mod.__all__) <= set(pgm.__all__), f"pgm lacks {sorted(set(mod.__all__) - set(pgm.__all__))} of {package}"
        for name in mod.__all__:
            assert getattr(pgm, name) is getattr(mod, name), name
    assert pgm.models is importlib.import_module("pgm.models")
    assert set(dir(pgm)) >= set(pgm.__all__) | {"models", "inference", "sim"}
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        pgm.no_such_name


# ---------------------------------------------------------------------------------------------
# imports that cannot be shadowed
# ---------------------------------------------------------------------------------------------
GRAMMAR = "START -> A [1.0]\nA -> a b [0.7]\n  | a A b [0.3]\n"

#: run in a subprocess from the shadowing directory: the documented imports, every module of
#: pgm and its subpackages, one computation; prints where things came from
API_SCRIPT = textwrap.dedent("""
    import importlib, json, pkgutil, sys
    import pgm
    from pgm import Grammar, ProbS, grammar_program, NPG, TicTacToeTask, log_probability
    from pgm.models import grammar_program as grammar_program_2
    from pgm.inference import ProbS as ProbS_2
    import pgm.models, pgm.inference, pgm.sim
    assert grammar_program is grammar_program_2 and ProbS is ProbS_2
    names = set()
    for package in (pgm, pgm.models, pgm.inference, pgm.sim):
        names |= {m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")}
    names.discard("pgm.__main__")   # running it would start the command line
    for name in sorted(names):
        importlib.import_module(name)
    g = Grammar.from_text(open("g.txt").read())
    print(json.dumps({
        "files": {m: sys.modules[m].__file__ for m in ("pgm", "pgm.models", "pgm.inference", "pgm.sim")},
        "modules": sorted(names),
        "log_probability": float(log_probability(g, [["a", "a", "b", "b"]])[0]),
        "bare": sorted(m for m in ("models", "inference", "sim") if m in sys.modules),
    }))
""")


@pytest.fixture
def shadowing_dir(tmp_path):
    """A directory like a user's ML project: its own models.py, inference/ and sim.py, each of
    which leaves a marker file and raises when imported; and a grammar file."""
    d = tmp_path / "project"
    (d / "inference").mkdir(parents=True)
    for name, path in (("models", d / "models.py"), ("inference", d / "inference" / "__init__.py"),
                       ("sim", d / "sim.py")):
        path.write_text(f"import pathlib\npathlib.Path({str(d)!r}, 'IMPORTED-{name}').touch()\n"
                        f"raise ImportError('the user\\'s own {name} was imported')\n")
    (d / "g.txt").write_text(GRAMMAR)
    return d


def _run(argv, cwd, env=None):
    res = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, f"{argv} failed in {cwd}:\n{res.stderr[-3000:]}"
    return res.stdout


def _env(pythonpath=None):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.setdefault("MPLBACKEND", "Agg")
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return env


def _check_shadowed_run(d, env, cli):
    """Run the API script and the CLI (``parse`` and ``sample`` with ``--json``, through the
    first command of ``cli``; ``parse`` through the others) in ``d``; return the API's report."""
    # the trap is armed: in this directory the bare names are the user's modules
    res = subprocess.run([sys.executable, "-c", "import models"], cwd=d, capture_output=True, text=True, env=env)
    assert res.returncode != 0 and "the user's own models was imported" in res.stderr
    (d / "IMPORTED-models").unlink()

    api = json.loads(_run([sys.executable, "-c", API_SCRIPT], d, env))
    assert api["bare"] == []
    assert {"pgm.models.tictactoe", "pgm.models.task", "pgm.inference.npg", "pgm.sim.collision",
            "pgm.cli.parse"} <= set(api["modules"])
    g_prob = 1.0 * 0.3 * 0.7  # START -> A, A -> a A b, A -> a b
    assert api["log_probability"] == pytest.approx(math.log(g_prob), rel=1e-12)
    for i, argv in enumerate(cli):
        parsed = json.loads(_run([*argv, "parse", "g.txt", "a", "a", "b", "b", "--json"], d, env))
        assert parsed["probability"] == pytest.approx(g_prob, rel=1e-12)
        assert parsed["n_trees"] == 1
        if i:
            continue  # one command is enough for the second way of starting the CLI
        sampled = json.loads(_run([*argv, "sample", "g.txt", "-n", "5", "--seed", "1", "--json"], d, env))
        assert len(sampled["samples"]) == 5
        for smp in sampled["samples"]:
            n = len(smp["sentence"]) // 2
            assert smp["sentence"] == ["a"] * n + ["b"] * n
    assert sorted(p.name for p in d.glob("IMPORTED-*")) == []
    return api


def test_pgm_runs_from_a_directory_with_its_own_models_inference_and_sim(shadowing_dir):
    """Editable install: the API (every module imported) and the CLI, both as ``python -m pgm``
    (the current directory first on sys.path) and as the ``pgm`` console script."""
    script = Path(sys.executable).with_name("pgm")
    cli = [[sys.executable, "-m", "pgm"]] + ([[str(script)]] if script.exists() else [])
    api = _check_shadowed_run(shadowing_dir, _env(), cli)
    for name, file in api["files"].items():
        assert not Path(file).is_relative_to(shadowing_dir), (name, file)


@pytest.mark.slow
def test_pgm_from_a_non_editable_wheel_cannot_be_shadowed(shadowing_dir, tmp_path):
    """Build a wheel from a copy of the sources, install it with ``pip --target`` and run the same
    checks with only that directory on PYTHONPATH: pgm and its subpackages come from the wheel."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in INSTALLED:
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    for f in ("pyproject.toml", "README.md", "LICENSE"):
        if (ROOT / f).exists():
            shutil.copy(ROOT / f, src / f)
    dist, site = tmp_path / "dist", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    _run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)], tmp_path, _env())
    (wheel,) = dist.glob("pgm-*.whl")
    _run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], tmp_path, _env())
    api = _check_shadowed_run(shadowing_dir, _env(site), [[sys.executable, "-m", "pgm"]])
    for name, file in api["files"].items():
        assert Path(file).resolve().is_relative_to(site.resolve()), (name, file)
