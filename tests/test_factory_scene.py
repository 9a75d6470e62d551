"""A user's first try: ``addon/batch.py`` on Blender's factory startup scene, saved as it comes, and
on one whose every material is a node as Blender creates it (Principled, Glass, Glossy).

The scene has a cube with Blender's default Principled BSDF (Multiscatter GGX), a 1000 W point
light of radius 0.1 with Soft Falloff, hidden from the camera, and a grey world.  Only the
resolution is shrunk (48 x 27 keeps its 16:9 aspect) so that the job takes seconds.  Before the
Principled BSDF and sphere lights were exported, the job failed at the export.

The agreement check is not asserted: SPPM at 8 iterations blurs light across the cube's edges
(1.27x in one region here, and the same with a diffuse cube), which the job reports as a warning;
``tests/test_principled_agreement.py`` compares Cycles with Mitsuba path tracing on this scene.
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import bpy
from testing.blender_parts import factory_startup
from trainer.data.exr import read_exr, rgb

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUTPUTS = ("A.exr", "B.exr", "weights.exr", "blended.exr", "blended.png", "summary.json", "features.npz",
           "disagreement.exr", "disagreement.png", "factory_blended.blend")
pytestmark = pytest.mark.slow


def _default_nodes_scene():
    """The factory scene whose cube keeps its default Principled BSDF, beside a ball and a ring whose
    materials are a Glass and a Glossy BSDF node exactly as Blender creates them (Multiscatter GGX;
    the glass smooth, Roughness 0; the glossy at Roughness 0.5)."""
    scene = factory_startup(48, 27)
    for kind, location, add in (("Glass", (-2.2, 0.5, 0.0), bpy.ops.mesh.primitive_uv_sphere_add),
                                ("Glossy", (2.2, 0.5, 0.0), bpy.ops.mesh.primitive_torus_add)):
        add(location=location)
        material = bpy.data.materials.new(kind)
        tree = material.node_tree
        tree.nodes.remove(tree.nodes["Principled BSDF"])
        node = tree.nodes.new(f"ShaderNodeBsdf{kind}")
        tree.links.new(node.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
        bpy.context.active_object.data.materials.append(material)
    return scene


@pytest.mark.parametrize("build", [lambda: factory_startup(48, 27), _default_nodes_scene],
                         ids=["factory_startup", "default_nodes"])
def test_batch_job_on_blenders_defaults(tmp_path, build):
    build()
    blend = tmp_path / "factory.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    answer = subprocess.run([sys.executable, str(ROOT / "addon" / "batch.py"), str(blend), "--samples", "8",
                             "--out", str(out)], capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    assert [name for name in OUTPUTS if not (out / name).is_file()] == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pixels"]["total"] == 48 * 27 and summary["samples"] == 8
    for name in ("A.exr", "B.exr", "blended.exr"):
        image = rgb(read_exr(out / name))
        assert image.shape == (27, 48, 3) and np.isfinite(image).all() and image.mean() > 0.01
