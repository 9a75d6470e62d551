"""The architecture line: bpy only in addon/, addon/ only bpy + stdlib + numpy, addon/core/ no bpy.

Checked twice: statically (every import statement of every module, found with ast) and dynamically
(importing every trainer module with bpy unimportable, every addon.core module with the trainer's
heavy libraries unimportable).
"""
import ast
import pathlib
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
STDLIB = set(sys.stdlib_module_names)
HEAVY = ["bpy", "sklearn", "OpenEXR", "mitsuba", "drjit", "numba", "scipy", "trimesh", "dask", "matplotlib", "tqdm"]


def _imports(path):
    """(top-level module name or "." for relative, line) of every import in a file."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom):
            yield ("." if node.level else node.module.split(".")[0]), node.lineno


def _modules(folder):
    return sorted((ROOT / folder).rglob("*.py"))


def _offences(folder, allowed):
    return [f"{path.relative_to(ROOT)}:{line} imports {name}"
            for path in _modules(folder) for name, line in _imports(path) if name not in allowed]


def test_the_scan_finds_modules():
    assert len(_modules("trainer")) >= 5 and len(_modules("addon/core")) >= 3


def test_trainer_never_imports_bpy():
    offences = [f"{p.relative_to(ROOT)}:{line}" for p in _modules("trainer")
                for name, line in _imports(p) if name == "bpy"]
    assert not offences, "bpy imported in the trainer: " + ", ".join(offences)


def test_addon_imports_only_bpy_stdlib_numpy_and_itself():
    offences = _offences("addon", STDLIB | {"bpy", "numpy", "."})
    assert not offences, "\n".join(offences)


def test_addon_core_imports_only_stdlib_and_numpy():
    offences = _offences("addon/core", STDLIB | {"numpy", "."})
    assert not offences, "\n".join(offences)


def test_scan_catches_a_forbidden_import(tmp_path):
    module = tmp_path / "bad.py"
    module.write_text("import os\nfrom sklearn.tree import DecisionTreeRegressor\nfrom . import x\n")
    assert list(_imports(module)) == [("os", 1), ("sklearn", 2), (".", 3)]


_BLOCKER = """
import importlib.abc, importlib.util, pkgutil, sys
BLOCKED = set({blocked!r})
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is blocked in this test")
        return None
sys.meta_path.insert(0, Blocker())
import {package}
names = [m.name for m in pkgutil.walk_packages({package}.__path__, "{package}.")
         if not m.name.endswith("__main__")]
for name in names:
    importlib.import_module(name)
print(len(names))
"""


def _import_all(package, blocked):
    code = textwrap.dedent(_BLOCKER.format(blocked=sorted(blocked), package=package))
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_every_trainer_module_imports_without_bpy():
    done = _import_all("trainer", ["bpy"])
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) >= 5


def test_every_addon_core_module_imports_without_the_trainer_libraries():
    done = _import_all("addon.core", HEAVY)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) >= 3


def test_the_blocker_blocks():
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(_BLOCKER.format(blocked=["numpy"], package="addon.core"))],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "numpy is blocked" in done.stderr


def test_luxcore_side_imports_without_mitsuba():
    """Converting and rendering a scene for LuxCore needs no Dr.Jit: its geometry is shared through
    trainer/render/geometry.py, not the Mitsuba loader (pyluxcore's child must not load Mitsuba either)."""
    done = _import_all("trainer.render.luxcore", ["bpy", "mitsuba", "drjit"])
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) >= 2


# ---- one table of algorithms -----------------------------------------------------------------------

def _algorithm_lists(path, names):
    """(line, names) of every literal tuple, list, set or dict (its keys) naming 2+ algorithms."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        items = node.keys if isinstance(node, ast.Dict) else getattr(node, "elts", None)
        if not isinstance(node, (ast.Tuple, ast.List, ast.Set, ast.Dict)) or items is None:
            continue
        listed = {item.value for item in items if isinstance(item, ast.Constant) and item.value in names}
        if len(listed) >= 2:
            found.append((node.lineno, sorted(listed)))
    return found


def test_algorithms_py_is_the_only_table_of_algorithm_names():
    """No literal list, tuple, set or dict of two or more algorithm names outside trainer/algorithms.py
    (the add-on's pair table names one Mitsuba algorithm per pair: it may not import the trainer)."""
    from trainer.algorithms import names
    known = set(names())
    tables = {str(path.relative_to(ROOT)): hits
              for folder in ("trainer", "addon", "bench") for path in _modules(folder)
              if path != ROOT / "trainer" / "algorithms.py"
              for hits in [_algorithm_lists(path, known)] if hits}
    assert tables == {}, tables


def test_the_table_scan_finds_a_second_table(tmp_path):
    second = tmp_path / "second.py"
    second.write_text('ENGINES = {"lux_bdpt": 1, "lux_mlt": 2}\nONE = ("sppm",)\n')
    assert _algorithm_lists(second, {"lux_bdpt", "lux_mlt", "sppm"}) == [(1, ["lux_bdpt", "lux_mlt"])]
