"""Converged figures of the Principled BSDF's partial transmission and Alpha (a measurement, not a
test: a few minutes; the figures go to docs/conventions.md's Principled row,
``tests/test_principled_alpha.py`` checks the same at fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_principled_alpha.py [--scale K] [boards]

Boards (``blend_files/material_board.py``, 24x24 px, path length 6): ``transmission_partial`` (its
block Transmission Weight 0.5 over Metallic 0.2, its panel the ``alpha`` board's material) and
``alpha`` (block and panel of Alpha 0.5).  For each: Cycles 6 runs x 2048 K spp against the tagged
path tracer at 32768 K spp (image mean ratio per channel, the largest |z| of the regions and the
image against its limit, ``testing/agreement.py``), the test's negative controls (Mitsuba at 1/8 the
samples: its z), and SPPM against the tagged path tracer (64 iterations of 20k photons; image
ratio), also on the board with every Alpha exported as 1 (SPPM's own bias at that photon count).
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
from tests.test_principled_alpha import CONTROLS  # noqa: E402
from tests.test_principled_coat import control_packages  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 2048, 32768, 6
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000
# The board materials each board's controls edit.
BOARD_CONTROLS = {"transmission_partial": ("Alpha", "Transmission_Partial"), "alpha": ("Alpha",)}


def measure(name, folder, scale):
    cycles, mitsuba = render_both(board(name, RESOLUTION), folder, RUNS, CYCLES_SPP * scale, MITSUBA_SPP * scale,
                                  LENGTH)
    ratio = cycles[0].mean(axis=(0, 1)) / mitsuba[0].mean(axis=(0, 1))
    z, limit = worst(judge(cycles, mitsuba))
    package = folder / "pkg"
    sppm_ratio = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / mitsuba[0].mean(axis=(0, 1))
    controls, opaque = [], None
    for copy in control_packages(package, BOARD_CONTROLS[name]):
        control = tagged_path(copy, MITSUBA_SPP * scale // 8)
        control_z, control_limit = worst(judge(cycles, control))
        control_ratio = cycles[0].mean(axis=(0, 1)) / control[0].mean(axis=(0, 1))
        controls.append(f"{copy.name}: image {np.round(control_ratio, 4).tolist()}, max |z| {control_z:.1f} "
                        f"(limit {control_limit:.2f})")
        if copy.name.endswith("-Alpha"):
            opaque = sppm_mean(copy, SPPM_PHOTONS, SPPM_ITERATIONS) / control[0].mean(axis=(0, 1))
    print(f"{name}: Cycles / Mitsuba image {np.round(ratio, 4).tolist()}, max |z| {z:.2f} (limit {limit:.2f}); "
          f"SPPM / path {np.round(sppm_ratio, 4).tolist()} (Alpha 1: {np.round(opaque, 4).tolist()}); "
          f"controls: {'; '.join(controls)}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply every sample count")
    parser.add_argument("boards", nargs="*", default=[*BOARD_CONTROLS])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.boards:
            measure(name, pathlib.Path(tmp) / name, args.scale)


if __name__ == "__main__":
    main()
