"""Converged figures of Blender's spot light of radius > 0 (a measurement, not a test: a few minutes;
the figures go to docs/conventions.md's spot rows, ``tests/test_spot_radius.py`` checks the same at
fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_spot_radius.py [--scale K]

Scenes (24x24 px, path length 4 unless ``--length``; ``tests/test_spot_radius.py``'s ``spot_scene``): ``lit``, the test's
spot of radius 0.25 (Spot Size 60 deg, Blend 0.15, Soft Falloff off) hidden from the camera, its
cone's edge across the floor and the block; ``seen``, the same spot turned towards the camera and
seen by it, the camera 29 deg off its axis, in the cone's blend (27.6-30 deg): the camera's rays
leave the sphere at 25-33 deg, so the sphere's image is graded by the direction of each ray.  For each: Cycles 6 runs x 2048 K spp
against the tagged path tracer at 32768 K spp (image mean ratio per channel, the largest |z| of
the regions and the image against its limit, ``testing/agreement.py``), the negative control (the
spot of radius 0 of the same power in Mitsuba, 1/8 of the samples: its z), and SPPM against the
tagged path tracer (64 iterations of 20k photons; image ratio), beside the same ratio for that
radius-0 spot: SPPM's own bias at this photon count.
"""

import argparse
import pathlib
import shutil
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from testing.agreement import judge, render_both, sppm_mean, tagged_path, worst  # noqa: E402
from tests.test_spot_radius import SPOT_LENGTH, as_point_spot, spot_scene  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP = 24, 6, 2048, 32768
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000
SCENES = {"lit": {}, "seen": {"tilt_deg": (-54, 0, 0), "visible_camera": True}}








def measure(name, folder, scale, length):
    cycles, mitsuba = render_both(spot_scene(RESOLUTION, **SCENES[name]), folder, RUNS, CYCLES_SPP * scale,
                                  MITSUBA_SPP * scale, length)
    ratio = cycles[0].mean(axis=(0, 1)) / mitsuba[0].mean(axis=(0, 1))
    z, limit = worst(judge(cycles, mitsuba))
    package = folder / "pkg"
    sppm_ratio = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / mitsuba[0].mean(axis=(0, 1))
    point = shutil.copytree(package, folder / "point")
    as_point_spot(point)
    point_mitsuba = tagged_path(point, MITSUBA_SPP * scale // 8)
    control_z, control_limit = worst(judge(cycles, point_mitsuba))
    baseline = sppm_mean(point, SPPM_PHOTONS, SPPM_ITERATIONS) / point_mitsuba[0].mean(axis=(0, 1))
    print(f"{name}, length {length}: Cycles / Mitsuba image {np.round(ratio, 4).tolist()}, max |z| {z:.2f} (limit {limit:.2f}); "
          f"SPPM / path {np.round(sppm_ratio, 4).tolist()} (radius-0 spot: {np.round(baseline, 4).tolist()}); "
          f"radius-0 spot in Mitsuba: max |z| {control_z:.1f} (limit {control_limit:.2f})", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply every sample count")
    parser.add_argument("--length", type=int, default=SPOT_LENGTH, help="path length (the test's by default)")
    parser.add_argument("scenes", nargs="*", default=list(SCENES))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            measure(name, pathlib.Path(tmp) / name, args.scale, args.length)


if __name__ == "__main__":
    main()
