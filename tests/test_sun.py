"""Blender's sun light, Cycles against Mitsuba: a cone of Cycles' radiance, or parallel light at Angle 0.

The scene: the Cornell room without its ceiling and front (``testing/blender_parts.py``), a
white block and a ball of Blender's default Principled BSDF (roughness 0.5), lit by a sun
through the open top and a dim world, 24x24 px; judged as the lights' tests
(``tests/test_lights_world_camera.py``: 6 Cycles runs against one tagged path tracer render,
z-test of every 8x8 region and the image with false failure at most 1e-4, resolved means within 1%).
Blender's default sun (Angle 0.526 deg) and a 10 deg sun over a rough-0.2 metal ball are cones
of the Mitsuba sky emitter (``trainer/render/mitsuba/sky.py``), Angle 0 Mitsuba's ``directional``.
Negative controls: Mitsuba from the sun turned by 3 deg, and the 10 deg sun rendered as
parallel light, do not agree with Cycles.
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
    parts.sphere(scene, "Ball", 0.35, (-0.45, -0.2, 0.352), ball() if ball else parts.principled("Default"))
    parts.world_color(scene, (0.02, 0.025, 0.03))
    parts.light(scene, "SUN", "Sun", (0, 0, 5), 3.0, rotation_deg=(tilt_deg, 0, 20), color=(1.0, 0.9, 0.8),
                visible_camera=False, angle=angle)
    return scene


def _export(scene, folder):
    import bpy
    from addon.export import export_scene
    return export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder, LENGTH)


WIDE = math.radians(10.0)


def wide_sun_scene(angle=WIDE):
    return sun_scene(angle, ball=lambda: parts.metal("Metal", (0.9, 0.7, 0.5), 0.2))


@pytest.mark.parametrize("angle", [DEFAULT_ANGLE, 0.0], ids=["default_angle", "angle_0"])
def test_sun_agrees(angle, tmp_path):
    _check(*render_both(sun_scene(angle), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH))


def test_wide_sun_is_a_cone_not_parallel_light(tmp_path):
    # 6x the samples: the sun's highlight on the metal leaves the image mean at 0.23% standard error with 4x.
    cone = render_both(wide_sun_scene(), tmp_path / "cone", RUNS, 6 * CYCLES_SPP, 6 * MITSUBA_SPP, LENGTH)
    _check(*cone)
    _, parallel = render_both(wide_sun_scene(0.0), tmp_path / "parallel", 2, 4, MITSUBA_SPP, LENGTH)
    crossed = judge(cone[0], parallel)
    assert not crossed["agree"], summary(crossed)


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
    assert sun.angle_deg == pytest.approx(0.526)
    tilt, turn = math.radians(35.0), math.radians(20.0)
    # Rz(20) Rx(35) applied to Blender's emitting axis, local -Z.
    expected = (-math.sin(turn) * math.sin(tilt), math.cos(turn) * math.sin(tilt), -math.cos(tilt))
    assert sun.direction == pytest.approx(expected, abs=1e-6)


def _facing_the_camera(scene):
    """The sun turned towards the camera, 10 deg above its view axis: its disk is in view."""
    scene.objects["Sun"].rotation_euler = (math.radians(-80.0), 0.0, 0.0)


@pytest.mark.parametrize("change, message", [
    (lambda s: setattr(s.objects["Sun"].data, "normalize", False), "Normalize off"),
    (lambda s: setattr(s.objects["Sun"].data.cycles, "use_multiple_importance_sampling", False),
     "Multiple Importance off"),
    (_facing_the_camera, "hidden from the camera but may be in view"),
], ids=["not_normalized", "no_mis", "hidden_in_view"])
def test_sun_that_cannot_be_exported_is_refused(change, message, tmp_path):
    from addon.export.gather import ExportError
    scene = sun_scene()
    change(scene)
    with pytest.raises(ExportError, match=message):
        _export(scene, tmp_path / "pkg")
    scene.objects["Sun"].data.angle = 0.0   # parallel light is never seen, its Normalize changes nothing
    _export(scene, tmp_path / "parallel")


def test_sun_in_view_is_accepted_when_the_camera_sees_it(tmp_path):
    scene = sun_scene()
    _facing_the_camera(scene)
    scene.objects["Sun"].visible_camera = True
    _export(scene, tmp_path / "pkg")
