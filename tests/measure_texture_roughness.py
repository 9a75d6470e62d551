"""Converged Cycles vs Mitsuba on the ramp panels of tests/test_texture_roughness.py (the figures
of docs/conventions.md's textured roughness / metallic row): a Glossy node's and a Principled
BSDF's (Metallic 1) roughness ramp, with the ramp's mean as a constant for a negative control, and a
Principled BSDF's Metallic ramp, with the ramp reversed (the mix's layers swapped).  Per case: the
per-channel image mean ratio and the worst |z| against its limit.

    PYTHONPATH=. .venv/bin/python tests/measure_texture_roughness.py [cycles_spp] [mitsuba_spp]
"""

import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from test_texture_roughness import mean_roughness, ramp_judgements  # noqa: E402
from testing.agreement import worst  # noqa: E402


def swapped_layers(material):
    material["layers"] = material["layers"][::-1]


CASES = (("ShaderNodeBsdfGlossy", "Roughness", mean_roughness), ("ShaderNodeBsdfPrincipled", "Roughness", mean_roughness),
         ("ShaderNodeBsdfPrincipled", "Metallic", swapped_layers))


def main(cycles_spp=1024, mitsuba_spp=8192):
    for node, socket, wrong in CASES:
        judged, control = ramp_judgements(pathlib.Path(tempfile.mkdtemp()), node, socket, wrong, cycles_spp,
                                          mitsuba_spp)
        print(f"{node} {socket} ramp: max |z| {worst(judged)[0]:.2f} (limit {worst(judged)[1]:.2f}); "
              f"{wrong.__name__}: max |z| {worst(control)[0]:.2f} (limit {worst(control)[1]:.2f})")


if __name__ == "__main__":
    main(*map(int, sys.argv[1:]))
