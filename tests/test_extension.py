"""The extension builds and validates with Blender's own tool, installs headless, enables, and
disabling it leaves nothing behind; the zip is self-contained (bpy, numpy, stdlib, relative imports).
"""

import ast
import json
import os
import pathlib
import subprocess
import sys
import textwrap
import zipfile

import pytest

pytest.importorskip("bpy")

from addon import build_extension  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
MODULE = "bl_ext.user_default.autoblend"


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    return build_extension.build(tmp_path_factory.mktemp("ext") / "autoblend.zip")


def test_zip_has_the_addon_at_its_root(extension_zip):
    names = set(zipfile.ZipFile(extension_zip).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "core/paths.py", "core/blend.py",
                     "operators.py", "ui.py", "pipeline.py", "compositor.py", "batch.py"):
        assert required in names
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc") or n.startswith("addon/")]
    assert "build_extension.py" not in names and "bench.py" not in names  # benches live in bench/


def _absolute_imports(source):
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            yield node.module.split(".")[0]


def test_zip_is_self_contained(extension_zip):
    """An installed extension is the package ``bl_ext.user_default.autoblend``: an absolute
    ``import addon...`` would fail there, and Blender ships only bpy (with its own modules) and numpy."""
    allowed = set(sys.stdlib_module_names) | {"numpy"}
    blender = {"bpy", "bmesh", "mathutils", "bpy_extras"}
    bad = []
    with zipfile.ZipFile(extension_zip) as zf:
        for name in (n for n in zf.namelist() if n.endswith(".py")):
            ok = allowed if name.startswith("core/") else allowed | blender
            bad += [f"{name}: import {m}" for m in _absolute_imports(zf.read(name).decode()) if m not in ok]
    assert not bad, "\n".join(bad)


def test_validate_rejects_a_broken_manifest(tmp_path):
    source = build_extension.stage(tmp_path / "pkg")
    manifest = source / "blender_manifest.toml"
    manifest.write_text(manifest.read_text().replace('blender_version_min = "5.0.0"', ""))
    with pytest.raises(build_extension.BuildError, match="blender_version_min"):
        build_extension._tool(build_extension.find_blender_ext(), "validate", str(source))


_INSTALL_SCRIPT = textwrap.dedent('''
    import json, sys
    import bpy
    zip_path, missing = sys.argv[1], sys.argv[2]
    module = "%s"
    prefs = bpy.context.preferences

    def handlers():
        return {name: len(getattr(bpy.app.handlers, name)) for name in dir(bpy.app.handlers)
                if isinstance(getattr(bpy.app.handlers, name), list)}

    def leftovers():
        names = [n for n in dir(bpy.types) if n.startswith(("AUTOBLEND_", "Autoblend"))]
        return names + (["Scene.autoblend"] if hasattr(bpy.types.Scene, "autoblend") else [])

    report = {"before": leftovers()}
    baseline = handlers()
    bpy.ops.extensions.package_install_files(filepath=missing, repo="user_default", enable_on_install=True)
    report["after_missing_install"] = module in prefs.addons
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    report["enabled"] = module in prefs.addons
    report["registered"] = leftovers()
    report["operators"] = [hasattr(bpy.ops.autoblend, n) for n in
                           ("render_and_blend", "add_to_training", "train_model", "show_weights", "cancel")]
    addon_prefs = prefs.addons[module].preferences
    addon_prefs.workdir = "/tmp/somewhere-else"
    settings = sys.modules[module + ".preferences"].settings(bpy.context)
    report["prefs_workdir"] = settings.workdir
    report["scene_default_pair"] = bpy.context.scene.autoblend.algorithms
    for cycle in range(2):
        bpy.ops.preferences.addon_disable(module=module)
        report[f"disabled_{cycle}"] = leftovers()
        report[f"handlers_{cycle}"] = handlers() == baseline
        bpy.ops.preferences.addon_enable(module=module)
    report["re_enabled"] = module in prefs.addons and hasattr(bpy.types.Scene, "autoblend")
    print("REPORT" + json.dumps(report))
''' % MODULE)


def test_install_enable_disable_leave_nothing_behind(extension_zip, tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender-user"))
    answer = subprocess.run(
        [sys.executable, "-c", _INSTALL_SCRIPT, str(extension_zip), str(tmp_path / "no-such.zip")],
        env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [line for line in answer.stdout.splitlines() if line.startswith("REPORT")]
    assert lines, answer.stdout + answer.stderr
    report = json.loads(lines[-1][len("REPORT"):])
    assert report["before"] == []
    assert report["after_missing_install"] is False  # FINISHED, yet nothing installed
    assert report["enabled"] is True
    assert "AUTOBLEND_PT_render" in report["registered"] and "Scene.autoblend" in report["registered"]
    assert all(report["operators"])
    assert report["prefs_workdir"] == "/tmp/somewhere-else"
    assert report["scene_default_pair"] == "PATH_SPPM"
    for cycle in range(2):
        assert report[f"disabled_{cycle}"] == []
        assert report[f"handlers_{cycle}"] is True
    assert report["re_enabled"] is True
