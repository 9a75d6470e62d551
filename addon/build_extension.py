"""Build (and validate) the extension zip with Blender's own extension tool.

The repository keeps the manifest at its root and the add-on in ``addon/``; an extension zip needs
the manifest and the add-on's ``__init__.py`` side by side at its root.  This stages the two into a
temporary folder (the manifest's ``paths_exclude_pattern`` then drops caches, this file and
``bench.py``, which needs the repository) and runs ``blender_ext.py build --source-dir`` and
``validate`` on it.

    python addon/build_extension.py [--out build/<id>-<version>.zip] [--blender-ext PATH]

Exit codes: 0 built; 2 a bad option (``--out`` a folder or not a .zip, a missing ``--blender-ext``),
one line on stderr; 1 Blender's tool refused the package (its output follows the error).

The tool ships with Blender (and the bpy wheel) as
``<scripts>/addons_core/bl_pkg/cli/blender_ext.py``; it is found without importing bpy.
"""

import argparse
import glob
import importlib.util
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import tomllib

ADDON_DIR = pathlib.Path(__file__).resolve().parent
REPO = ADDON_DIR.parent
MANIFEST = REPO / "blender_manifest.toml"
_TOOL = os.path.join("addons_core", "bl_pkg", "cli", "blender_ext.py")


class BuildError(RuntimeError):
    """The extension tool could not be found or refused the package; the message has its output."""


def find_blender_ext():
    """Path of blender_ext.py: from the running Blender if any, else from the installed bpy wheel."""
    if "bpy" in sys.modules:
        return os.path.join(sys.modules["bpy"].utils.system_resource("SCRIPTS"), _TOOL)
    spec = importlib.util.find_spec("bpy")
    for location in (spec.submodule_search_locations or []) if spec else []:
        found = sorted(glob.glob(os.path.join(location, "*", "scripts", _TOOL)))
        if found:
            return found[-1]
    raise BuildError("blender_ext.py not found: install the bpy wheel or pass --blender-ext")


def stage(target):
    """Copy the manifest and the add-on's files into ``target`` (the package root)."""
    target = pathlib.Path(target)
    shutil.copytree(ADDON_DIR, target, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy2(MANIFEST, target / "blender_manifest.toml")
    return target


def _tool(blender_ext, *args):
    answer = subprocess.run([sys.executable, blender_ext, *args], capture_output=True, text=True)
    if answer.returncode != 0:
        raise BuildError(f"blender_ext {args[0]} failed ({answer.returncode}):\n{answer.stdout}{answer.stderr}")
    return answer.stdout


def build(out_zip, blender_ext=None):
    """Stage, build ``out_zip`` and validate it; return its path."""
    blender_ext = blender_ext or find_blender_ext()
    out_zip = pathlib.Path(out_zip).resolve()
    out_zip.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="autoblend-ext-") as tmp:
        source = stage(pathlib.Path(tmp) / "autoblend")
        _tool(blender_ext, "build", "--source-dir", str(source), "--output-filepath", str(out_zip))
    _tool(blender_ext, "validate", str(out_zip))
    return out_zip


def default_zip():
    """``build/<id>-<version>.zip`` from the manifest."""
    manifest = tomllib.loads(MANIFEST.read_text("utf-8"))
    return REPO / "build" / f"{manifest['id']}-{manifest['version']}.zip"


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _usage_problem(args):
    """What is wrong with the options, checked before staging anything; None when they are fine."""
    out = pathlib.Path(args.out)
    if out.suffix != ".zip" or out.is_dir():
        return f"--out {out} must be a .zip file path, not a folder"
    if out.parent.exists() and not out.parent.is_dir():
        return f"--out {out}: {out.parent} is not a folder"
    if args.blender_ext and not pathlib.Path(args.blender_ext).is_file():
        return f"--blender-ext {args.blender_ext}: no such file"
    return None


def main(argv=None):
    parser = _OneLineParser(prog="build_extension.py", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(default_zip()), help="zip to write")
    parser.add_argument("--blender-ext", help="path of Blender's blender_ext.py")
    args = parser.parse_args(argv)
    problem = _usage_problem(args)
    if problem:
        parser.error(problem)
    try:
        print(build(args.out, args.blender_ext))
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BuildError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
