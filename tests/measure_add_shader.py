"""Converged figures of Blender's Add Shader (a measurement, not a test: about a minute; the figures
go to docs/conventions.md's Add Shader row, ``tests/test_add_shader.py`` checks the same at fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_add_shader.py [--scale K]

Scenes (24x24 px, path length 6): ``rough``, the test's block of diffuse + rough Multiscatter
Glossy; ``delta``, the same with a ball of smooth Glossy + smooth Glass (both delta) in front;
``nested``, a block of Principled BSDF + (Mix Shader 0.3 of a diffuse and a rough Glass).
For each: Cycles 6 runs x 2048 K spp against the tagged path tracer at 32768 K spp (image mean
ratio per channel, the largest |z| of the regions and the image against its limit,
``testing/agreement.py``), the negative control (the Add as a Mix Shader at 0.5 in Mitsuba, same
samples: its z), and SPPM against the tagged path tracer (64 iterations of 20k photons; image ratio),
beside the same ratio with the Add replaced by its first layer: SPPM's own bias at this photon count.
"""

import argparse
import json
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testing import blender_parts as parts  # noqa: E402
from testing.agreement import judge, render_both, sppm_mean, tagged_path, worst  # noqa: E402
from tests.test_add_shader import DIFFUSE, add_material, add_scene  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 2048, 32768, 6
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000


def delta_scene(resolution):
    scene = add_scene(resolution)
    ball = add_material("Shine", ("ShaderNodeBsdfGlossy", {"Color": (0.3, 0.3, 0.25, 1.0), "Roughness": 0.0}),
                        ("ShaderNodeBsdfGlass", {"Color": (0.9, 0.9, 1.0, 1.0), "Roughness": 0.0, "IOR": 1.5}))
    parts.sphere(scene, "Ball", 0.3, (0.5, -0.4, 0.3), ball, subdivisions=2)
    return scene


def nested_scene(resolution):
    import bpy
    scene = parts.new_scene(resolution)
    parts.cornell_box(scene, 40.0, light_size=0.6)
    material = bpy.data.materials.new("Layered")
    tree = material.node_tree
    tree.nodes.clear()
    add, mix = tree.nodes.new("ShaderNodeAddShader"), tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.3
    principled = tree.nodes.new("ShaderNodeBsdfPrincipled")
    principled.inputs["Base Color"].default_value = (0.3, 0.35, 0.5, 1.0)
    matte = tree.nodes.new("ShaderNodeBsdfDiffuse")
    matte.inputs["Color"].default_value = DIFFUSE[1]["Color"]
    frosted = tree.nodes.new("ShaderNodeBsdfGlass")
    frosted.inputs["Roughness"].default_value = 0.5
    tree.links.new(matte.outputs[0], mix.inputs[1])
    tree.links.new(frosted.outputs[0], mix.inputs[2])
    tree.links.new(principled.outputs[0], add.inputs[0])
    tree.links.new(mix.outputs[0], add.inputs[1])
    tree.links.new(add.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    parts.box(scene, "Block", (0.9, 0.9, 0.9), (-0.1, 0.0, 0.452), material, rotation_deg=(0, 0, 25))
    return scene


SCENES = {"rough": (add_scene, "Sum"), "delta": (delta_scene, "Sum"), "nested": (nested_scene, "Layered")}






def measure(name, folder, scale):
    build, material = SCENES[name]
    cycles, mitsuba = render_both(build(RESOLUTION), folder, RUNS, CYCLES_SPP * scale, MITSUBA_SPP * scale, LENGTH)
    ratio = cycles[0].mean(axis=(0, 1)) / mitsuba[0].mean(axis=(0, 1))
    z, limit = worst(judge(cycles, mitsuba))
    package = folder / "pkg"
    sppm_ratio = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / mitsuba[0].mean(axis=(0, 1))
    scene_json = package / "scene.json"
    data = json.loads(scene_json.read_text())
    added = data["materials"][material]
    data["materials"][material] = added["layers"][0]
    scene_json.write_text(json.dumps(data))
    baseline = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / tagged_path(package, MITSUBA_SPP * scale // 4)[0].mean(axis=(0, 1))
    data["materials"][material] = dict(added, type="mix", factor=0.5)
    scene_json.write_text(json.dumps(data))
    control_z, control_limit = worst(judge(cycles, tagged_path(package, MITSUBA_SPP * scale // 8)))
    print(f"{name}: Cycles / Mitsuba image {np.round(ratio, 4).tolist()}, max |z| {z:.2f} (limit {limit:.2f}); "
          f"SPPM / path {np.round(sppm_ratio, 4).tolist()} (first layer alone: {np.round(baseline, 4).tolist()}); "
          f"Mix 0.5 instead: max |z| {control_z:.1f} (limit {control_limit:.2f})", flush=True)




def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply every sample count")
    parser.add_argument("scenes", nargs="*", default=list(SCENES))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            measure(name, pathlib.Path(tmp) / name, args.scale)


if __name__ == "__main__":
    main()
