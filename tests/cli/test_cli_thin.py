"""The CLI is a thin shell: argparse -> library calls -> a dict (DESIGN.md, issue 11 item 4).

An AST scan of every ``pgm/cli/*.py`` checks what "thin" means here:

* no classes but the argparse glue and the demo's context object;
* no function longer than MAX_FUNCTION_LINES lines and no module longer than MAX_MODULE_LINES;
* no module-level dict (task settings and other data live in the registry, pgm.sim.tasks);
* no numerics or plotting libraries imported (numpy, scipy, matplotlib, pyro: figures are
  pgm.plots, computations the library's);
* every subcommand module imports from the library (pgm outside pgm.cli) what it runs.

A second group checks that the registry feeds the CLI: ``--task`` offers exactly the
registry's names, and the library entry points are exported where the docs say.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CLI = Path(__file__).resolve().parents[2] / "pgm" / "cli"
MODULES = sorted(CLI.glob("*.py"))
ALLOWED_CLASSES = {"CliError", "_Parser", "DemoContext"}
MAX_FUNCTION_LINES = 40
MAX_MODULE_LINES = 250
FORBIDDEN_IMPORTS = {"numpy", "scipy", "matplotlib", "pyro"}


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imported_modules(tree: ast.Module, path: Path) -> set[str]:
    """Absolute names of every module imported anywhere in the file (function-local too)."""
    package = "pgm.cli"  # every scanned file sits in pgm/cli
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                out.add(".".join(base + ([node.module] if node.module else [])))
            else:
                out.add(node.module)
    return out


def test_the_scan_sees_every_cli_module():
    names = {p.stem for p in MODULES}
    assert {"__init__", "segment", "induce", "learn", "fit", "parse", "sample", "sim", "demo"} <= names


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_classes_but_argparse_glue(path):
    classes = {n.name for n in ast.walk(_tree(path)) if isinstance(n, ast.ClassDef)}
    assert classes <= ALLOWED_CLASSES, f"{path.name} defines {sorted(classes - ALLOWED_CLASSES)}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_functions_and_modules_are_short(path):
    tree = _tree(path)
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, f"{path.name}: functions longer than {MAX_FUNCTION_LINES} lines: {long}"
    n_lines = len(path.read_text().splitlines())
    assert n_lines <= MAX_MODULE_LINES, f"{path.name} has {n_lines} lines"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_module_level_settings(path):
    for node in _tree(path).body:
        value = getattr(node, "value", None)
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and value is not None:
            is_dict = isinstance(value, (ast.Dict, ast.DictComp)) or (
                isinstance(value, ast.Call) and getattr(value.func, "id", None) == "dict")
            assert not is_dict, f"{path.name}:{node.lineno} holds a module-level dict (settings go to pgm.sim.tasks)"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_numerics_or_plotting_imports(path):
    roots = {m.split(".")[0] for m in _imported_modules(_tree(path), path)}
    assert not roots & FORBIDDEN_IMPORTS, f"{path.name} imports {sorted(roots & FORBIDDEN_IMPORTS)}"


def test_every_subcommand_calls_into_the_library():
    from pgm.cli import COMMAND_MODULES

    for name in COMMAND_MODULES:
        if name == "pgm.cli.demo":  # the pipeline entry point runs the other modules' stages
            continue
        path = CLI / f"{name.rsplit('.', 1)[1]}.py"
        library = {m for m in _imported_modules(_tree(path), path)
                   if m.startswith("pgm.") and not m.startswith("pgm.cli")}
        assert library, f"{path.name} imports nothing from the library"


def test_the_scan_would_catch_a_fat_module():
    """The rules can fail: a module with a task class, a settings dict and numpy is rejected."""
    fat = ast.parse("import numpy as np\nSETTINGS = {'a': 1}\nclass InductionTask:\n    pass\n")
    assert any(isinstance(n, ast.ClassDef) and n.name not in ALLOWED_CLASSES for n in ast.walk(fat))
    assert isinstance(fat.body[1].value, ast.Dict)
    assert "numpy" in _imported_modules(fat, CLI / "x.py")


# --- the registry feeds the CLI ---------------------------------------------------------------
def _task_choices(argv_prefix):
    from pgm.cli import build_parser

    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices
    p = sub[argv_prefix[0]]
    for part in argv_prefix[1:]:
        p = p._subparsers._group_actions[0].choices[part]
    (action,) = [a for a in p._actions if "--task" in a.option_strings]
    return action.choices


@pytest.mark.parametrize("argv, kind", [(["segment"], "segmentation"), (["induce"], "induction"),
                                        (["learn"], "rl"), (["sim", "demos"], "demos")])
def test_task_choices_come_from_the_registry(argv, kind):
    from pgm.sim import tasks

    assert list(_task_choices(argv)) == tasks.names(kind)


def test_registry_holds_every_kind_and_its_settings():
    from pgm.sim import tasks

    assert tasks.names("segmentation") == ["chair", "lasa", "letters", "table-tennis"]
    assert tasks.names("induction") == ["tictactoe", "toolbox"]
    assert tasks.names("rl") == ["anbn", "tictactoe", "cleaning"]
    for name in tasks.names("rl"):
        st = tasks.get(name, "rl").settings
        assert {"iterations", "samples", "trials", "npg", "reinforce"} <= set(st)
        assert st["npg"]["rate_init"] > 0 and st["npg"]["rate_max"] >= st["npg"]["rate_init"]
    assert tasks.get("toolbox", "induction").settings["init"] == "beam"
    with pytest.raises(Exception, match="name the kind"):
        tasks.get("tictactoe")


def test_library_entry_points_are_exported():
    import pgm.inference as inf
    from pgm.inference import tasks as lib

    for name in ("segment", "induce", "learn"):
        assert getattr(inf, name) is getattr(lib, name)
