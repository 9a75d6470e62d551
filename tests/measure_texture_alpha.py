"""Converged figures of a Principled Alpha from an Image Texture's Alpha output (a measurement, not a
test: a few minutes; the figures go to docs/conventions.md's Principled Alpha row,
``tests/test_texture_alpha.py`` checks the same at fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_texture_alpha.py [--scale K]

The test's cut-out card in the Cornell box (24x24 px, path length 6): Cycles 6 runs x 2048 K spp
against the tagged path tracer at 32768 K spp (image mean ratio per channel, the largest |z| of the
regions and the image against its limit, ``testing/agreement.py``), the negative control (the alpha
ignored, Mitsuba at 1/8 the samples), and SPPM against the tagged path tracer (64 iterations of 20k
photons; image ratio), also with the card opaque (SPPM's own bias at that photon count).
"""

import argparse
import json
import pathlib
import shutil
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from addon.core import scene_package as sp  # noqa: E402
from testing.agreement import judge, render_both, sppm_mean, tagged_path, worst  # noqa: E402
from tests.test_texture_alpha import card_scene  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 2048, 32768, 6
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000


def _rounded(x):
    return np.round(x, 4).tolist()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply every sample count")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        cycles, mitsuba = render_both(card_scene(RESOLUTION, folder), folder, RUNS, CYCLES_SPP * args.scale,
                                      MITSUBA_SPP * args.scale, LENGTH)
        mean = mitsuba[0].mean(axis=(0, 1))
        z, limit = worst(judge(cycles, mitsuba))
        print(f"card: Cycles / Mitsuba image {_rounded(cycles[0].mean(axis=(0, 1)) / mean)}, max |z| {z:.2f} "
              f"(limit {limit:.2f})", flush=True)
        package, opaque = folder / "pkg", folder / "opaque"
        shutil.copytree(package, opaque)
        data = json.loads((opaque / sp.SCENE_FILE).read_text())
        data["materials"]["Card"].pop("opacity")
        (opaque / sp.SCENE_FILE).write_text(json.dumps(data))
        control = tagged_path(opaque, MITSUBA_SPP * args.scale // 8)
        z, limit = worst(judge(cycles, control))
        print(f"control (alpha ignored): image {_rounded(cycles[0].mean(axis=(0, 1)) / control[0].mean(axis=(0, 1)))}, "
              f"max |z| {z:.1f} (limit {limit:.2f})", flush=True)
        sppm = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / mean
        sppm_opaque = sppm_mean(opaque, SPPM_PHOTONS, SPPM_ITERATIONS) / control[0].mean(axis=(0, 1))
        print(f"SPPM / path: cut-out {_rounded(sppm)}, opaque card {_rounded(sppm_opaque)}", flush=True)


if __name__ == "__main__":
    main()
