"""Converged figures of the Principled BSDF's emission and coat (a measurement, not a test: a few
minutes; the figures go to docs/conventions.md's Principled row, ``tests/test_principled_coat.py``
checks the same at fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_principled_coat.py [--scale K] [boards]

Boards (``blend_files/material_board.py``, 24x24 px, path length 6): ``emission`` and ``coat`` (whose
panel glows as the emission board's does), and two variants of the coat board (``VARIANTS``): the coat
over a tinted metal, and a rough coat (0.6) with the GGX distribution (Cycles compensates the coat's
energy whatever the distribution).
For each: Cycles 6 runs x 2048 K spp against the tagged path tracer at 32768 K spp (image mean
ratio per channel, the largest |z| of the regions and the image against its limit,
``testing/agreement.py``), the test's negative controls (Mitsuba at 1/8 the samples: its z), and
SPPM against the tagged path tracer (64 iterations of 20k photons; image ratio).
"""

import argparse
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from blend_files.material_board import board  # noqa: E402
from testing.agreement import judge, render_both, sppm_mean, tagged_path, worst  # noqa: E402
from tests.test_principled_coat import BOARD_CONTROLS, control_packages  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 2048, 32768, 6
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000
# Variants of the coat board: (distribution, inputs of its block's Principled BSDF).
VARIANTS = {
    "coat_metal": ("MULTI_GGX", {"Metallic": 1.0, "Base Color": (0.9, 0.6, 0.3, 1.0), "Roughness": 0.35,
                                 "Specular Tint": (1.0, 0.8, 0.6, 1.0)}),
    "coat_rough_ggx": ("GGX", {"Coat Roughness": 0.6}),
}






def _board(name):
    if name not in VARIANTS:
        return board(name, RESOLUTION), name
    import bpy
    distribution, inputs = VARIANTS[name]
    scene = board("coat", RESOLUTION, distribution)
    node = bpy.data.materials["Coat"].node_tree.nodes["Principled BSDF"]
    for socket, value in inputs.items():
        node.inputs[socket].default_value = value
    return scene, "coat"


def measure(name, folder, scale):
    scene, kind = _board(name)
    cycles, mitsuba = render_both(scene, folder, RUNS, CYCLES_SPP * scale, MITSUBA_SPP * scale, LENGTH)
    ratio = cycles[0].mean(axis=(0, 1)) / mitsuba[0].mean(axis=(0, 1))
    z, limit = worst(judge(cycles, mitsuba))
    package = folder / "pkg"
    sppm_ratio = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / mitsuba[0].mean(axis=(0, 1))
    controls = []
    for copy in control_packages(package, BOARD_CONTROLS[kind]):
        control = tagged_path(copy, MITSUBA_SPP * scale // 8)
        control_z, control_limit = worst(judge(cycles, control))
        control_ratio = cycles[0].mean(axis=(0, 1)) / control[0].mean(axis=(0, 1))
        controls.append(f"{copy.name}: image {np.round(control_ratio, 4).tolist()}, max |z| {control_z:.1f} "
                        f"(limit {control_limit:.2f})")
    print(f"{name}: Cycles / Mitsuba image {np.round(ratio, 4).tolist()}, max |z| {z:.2f} (limit {limit:.2f}); "
          f"SPPM / path {np.round(sppm_ratio, 4).tolist()}; controls: {'; '.join(controls)}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply every sample count")
    parser.add_argument("boards", nargs="*", default=[*BOARD_CONTROLS, *VARIANTS])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.boards:
            measure(name, pathlib.Path(tmp) / name, args.scale)


if __name__ == "__main__":
    main()
