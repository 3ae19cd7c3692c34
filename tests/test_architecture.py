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
"""

from __future__ import annotations

import ast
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
    wrong, bare, n = [], [], 0
    for folder, path, module, is_pkg in source_files():
        n += 1
        cli = folder == "pgm" and path.relative_to(ROOT).parts[:2] == ("pgm", "cli")
        for line, name in imported_names(path.read_text(encoding="utf-8"), module, is_pkg):
            where = f"{path.relative_to(ROOT)}:{line}: {name}"
            target = package_of(name)
            if target is None:
                continue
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
