"""Converged Cycles vs Mitsuba on the roughness-ramp panel of tests/test_texture_roughness.py (the
figures of docs/conventions.md's textured-roughness row), a Glossy node's and a Principled BSDF's
(Metallic 1): per-channel image mean ratio, worst |z| and its limit, for the ramp and for the
negative control (the ramp's mean, 0.5, as a constant).

    PYTHONPATH=. .venv/bin/python tests/measure_texture_roughness.py [cycles_spp] [mitsuba_spp]
"""

import json
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from test_texture_roughness import ramp_panel_scene  # noqa: E402
from testing.agreement import judge, render_both, tagged_path, worst  # noqa: E402


def report(name, cycles, mitsuba):
    ratio = cycles[0].mean(axis=(0, 1)) / mitsuba[0].mean(axis=(0, 1))
    z, limit = worst(judge(cycles, mitsuba))
    print(f"{name}: Cycles / Mitsuba {', '.join(f'{r:.4f}' for r in ratio)}, max |z| {z:.2f} (limit {limit:.2f})")


def main(cycles_spp=1024, mitsuba_spp=8192):
    for node in ("ShaderNodeBsdfGlossy", "ShaderNodeBsdfPrincipled"):
        measure(node, cycles_spp, mitsuba_spp)


def measure(node, cycles_spp, mitsuba_spp):
    folder = pathlib.Path(tempfile.mkdtemp())
    cycles, mitsuba = render_both(ramp_panel_scene(folder, node), folder, 6, cycles_spp, mitsuba_spp, 4)
    report(f"{node} ramp 0.2 -> 0.8", cycles, mitsuba)
    scene_json = folder / "pkg" / "scene.json"
    data = json.loads(scene_json.read_text())
    data["materials"]["RampMetal"]["roughness"] = 0.5
    scene_json.write_text(json.dumps(data))
    report(f"{node} constant 0.5 (negative control)", cycles, tagged_path(folder / "pkg", mitsuba_spp))


if __name__ == "__main__":
    main(*map(int, sys.argv[1:]))
