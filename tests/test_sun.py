"""Blender's sun light, Cycles against Mitsuba: parallel light of irradiance Strength x Color.

The scene: the Cornell room without its ceiling and front (``testing/blender_parts.py``), a
white block and a ball of Blender's default Principled BSDF (roughness 0.5), lit by a sun
through the open top and a dim world, 24x24 px; judged as the lights' tests
(``tests/test_lights_world_camera.py``: 6 Cycles runs against one tagged path tracer render,
z-test of every 8x8 region and the image with false failure at most 1e-4, resolved means within 1%).
Blender's default sun has Angle 0.526 deg: Cycles renders a cone of that angle, the exporter a
parallel light (``addon/export/gather.py``, ``sun_angle_problem``); angle 0 is exact.
Negative control: Mitsuba from the sun turned by 3 deg does not agree with Cycles.
"""

import math

import pytest

from testing import blender_parts as parts
from testing.agreement import judge, render_both, summary
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check

pytestmark = pytest.mark.slow

DEFAULT_ANGLE = math.radians(0.526)


def sun_scene(angle=DEFAULT_ANGLE, tilt_deg=35.0, ball=None):
    scene = parts.new_scene(RESOLUTION)
    white = parts.diffuse("White", (0.8, 0.8, 0.8))
    materials = {"floor": white, "back": white, "left": parts.diffuse("Red", (0.8, 0.1, 0.1)),
                 "right": parts.diffuse("Green", (0.1, 0.7, 0.1))}
    parts.room(scene, "Walls", (2, 2, 2), materials, omit=("front", "ceiling"))
    parts.camera(scene, (0, -3.6, 1.0), (90, 0, 0))
    parts.box(scene, "Block", (0.6, 0.6, 0.6), (0.3, 0.2, 0.302), white, rotation_deg=(0, 0, 25))
    parts.sphere(scene, "Ball", 0.35, (-0.45, -0.2, 0.352), ball or parts.principled("Default"))
    parts.world_color(scene, (0.02, 0.025, 0.03))
    parts.light(scene, "SUN", "Sun", (0, 0, 5), 3.0, rotation_deg=(tilt_deg, 0, 20), color=(1.0, 0.9, 0.8),
                visible_camera=False, angle=angle)
    return scene


def _export(scene, folder):
    import bpy
    from addon.export import export_scene
    return export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder, LENGTH)


@pytest.mark.parametrize("angle", [DEFAULT_ANGLE, 0.0], ids=["default_angle", "angle_0"])
def test_sun_agrees(angle, tmp_path):
    _check(*render_both(sun_scene(angle), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH))


def test_sun_direction_matters(tmp_path):
    cycles, _ = render_both(sun_scene(), tmp_path / "sun", RUNS, CYCLES_SPP, 16, LENGTH)
    _, turned = render_both(sun_scene(tilt_deg=38.0), tmp_path / "turned", 2, 4, MITSUBA_SPP // 4, LENGTH)
    crossed = judge(cycles, turned)
    assert not crossed["agree"], summary(crossed)


def test_sun_package_entry(tmp_path):
    from addon.core import scene_package as sp
    package = sp.load_package(_export(sun_scene(), tmp_path / "pkg"))
    (sun,) = package.lights
    assert sun.type == "sun" and sun.irradiance == pytest.approx((3.0, 2.7, 2.4))
    tilt, turn = math.radians(35.0), math.radians(20.0)
    # Rz(20) Rx(35) applied to Blender's emitting axis, local -Z.
    expected = (-math.sin(turn) * math.sin(tilt), math.cos(turn) * math.sin(tilt), -math.cos(tilt))
    assert sun.direction == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("change, message", [
    (lambda s: setattr(s.objects["Sun"], "visible_camera", True), "visible to the camera"),
    (lambda s: setattr(s.objects["Sun"].data, "normalize", False), "Normalize off"),
    (lambda s: s.objects["Ball"].material_slots[0].__setattr__("material", parts.glass("Glass")),
     "smooth mirror or glass material"),
    (lambda s: s.objects["Ball"].material_slots[0].__setattr__("material", parts.metal("Sharp", (0.9,) * 3, 0.3)),
     r"sharper than roughness 0\.38"),
], ids=["visible", "not_normalized", "smooth_glass", "sharp_glossy"])
def test_sun_that_is_not_parallel_light_is_refused(change, message, tmp_path):
    from addon.export.gather import ExportError
    scene = sun_scene()
    change(scene)
    with pytest.raises(ExportError, match=message):
        _export(scene, tmp_path / "pkg")
    scene.objects["Sun"].data.angle = 0.0   # a parallel sun is exact with any material
    scene.objects["Sun"].visible_camera = False
    _export(scene, tmp_path / "parallel")
