"""Cycles and Mitsuba path tracing agree on Blender's lights and camera: a spot with Spot Blend, an
elliptic area light, depth of field.

Each scene is the open Cornell box (``testing/blender_parts.py``) with a white block, 24x24 px,
judged as in ``tests/test_principled_agreement.py`` (its ``_check``: here 6 Cycles runs x 1536 spp
against one tagged path tracer render of 24576 spp, the samples the image mean needs to be
resolved to 0.2%; every 8x8 region and the image by z against
Student-t limits with false failure at most 1e-4, and every mean resolved to 0.2% within 1%,
false failure below 2e-5).

Negative controls: the same Cycles render against Mitsuba rendered from a changed export (the spot
with a hard edge; the ellipse with its axes swapped; the camera without depth of field) must not agree.
"""

import math

import pytest

from testing import blender_parts as parts
from testing.agreement import judge, render_both, render_mitsuba, summary
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check

pytestmark = pytest.mark.slow


def _room():
    scene = parts.new_scene(RESOLUTION)
    white = parts.cornell_box(scene, None)
    parts.box(scene, "Block", (0.6, 0.6, 0.6), (0.2, 0.1, 0.302), white, rotation_deg=(0, 0, 25))
    return scene


def spot_scene(blend):
    """A downward spot of Spot Size 80 deg whose edge falls across the floor and the block."""
    scene = _room()
    parts.light(scene, "SPOT", "Spot", (-0.2, 0.0, 1.9), 150.0, rotation_deg=(15, 0, 0), spot_size=math.radians(80),
                spot_blend=blend, shadow_soft_size=0.0)
    return scene


def ellipse_scene(size_x, size_y):
    """An elliptic ceiling light, rotated about the vertical, seen by the camera."""
    scene = _room()
    parts.light(scene, "AREA", "Oval", (0.0, 0.0, 1.98), 60.0, rotation_deg=(0, 0, 30), shape="ELLIPSE",
                size=size_x, size_y=size_y)
    return scene


def dof_scene(use_dof=True, focus_object=False):
    """The Cornell box lit from the ceiling (the light hidden from the camera, as Blender creates
    it: a blurred light is too noisy to resolve the image mean), seen at f/0.06 (a 29 cm lens
    radius) focused 1.2 m away, in front of everything (a blur of several pixels), or on the block."""
    scene = _room()
    parts.area_light(scene, "Key", (0.0, 0.0, 1.98), 40.0, 0.6).visible_camera = False
    dof = scene.camera.data.dof
    dof.use_dof, dof.aperture_fstop, dof.focus_distance = use_dof, 0.06, 1.2
    dof.focus_object = scene.objects["Block"] if focus_object else None
    return scene


def _render(scene, tmp_path):
    return render_both(scene, tmp_path, RUNS, 4 * CYCLES_SPP, 4 * MITSUBA_SPP, LENGTH)


def _mitsuba(scene, tmp_path):
    """The Mitsuba side alone, for a control scene whose Cycles render the test never uses."""
    return render_mitsuba(scene, tmp_path, 4 * MITSUBA_SPP, LENGTH)


def test_spot_blend_agrees_and_a_hard_edge_does_not(tmp_path):
    soft = _render(spot_scene(0.6), tmp_path / "soft")
    _check(*soft)
    hard = _render(spot_scene(0.0), tmp_path / "hard")
    _check(*hard)
    crossed = judge(soft[0], hard[1])
    assert not crossed["agree"], summary(crossed)


def test_elliptic_area_light_agrees_and_its_axes_matter(tmp_path):
    oval = _render(ellipse_scene(1.0, 0.3), tmp_path / "oval")
    _check(*oval)
    swapped = _mitsuba(ellipse_scene(0.3, 1.0), tmp_path / "swapped")
    crossed = judge(oval[0], swapped)
    assert not crossed["agree"], summary(crossed)


def test_depth_of_field_agrees_and_a_pinhole_does_not(tmp_path):
    blurred = _render(dof_scene(), tmp_path / "dof")
    _check(*blurred)
    sharp = _mitsuba(dof_scene(use_dof=False), tmp_path / "pinhole")
    crossed = judge(blurred[0], sharp)
    assert not crossed["agree"], summary(crossed)


def test_focus_object_sets_the_focus_distance_along_the_view_axis(tmp_path):
    import bpy
    from addon.core import scene_package as sp
    from addon.export import export_scene
    scene = dof_scene(focus_object=True)
    scene.objects["Block"].location = (0.7, 0.5, 0.3)  # off the view axis: only its depth counts
    package = sp.load_package(export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg"))
    assert package.camera.focus_distance == pytest.approx(0.5 + 3.6)  # the camera at y = -3.6 looks along +y
    assert package.camera.aperture_radius == pytest.approx(35e-3 / (2 * 0.06))


# ---- the spot emitter plugin on its own (no Blender) -------------------------------------------

def _spot(cutoff_deg, blend):
    import mitsuba as mi
    from trainer.render.mitsuba import spot  # noqa: F401  (registers autoblend_spot)
    cos_c = math.cos(math.radians(cutoff_deg))
    beam = min(math.degrees(math.acos(cos_c + (1.0 - cos_c) * blend)), cutoff_deg)
    return mi.load_dict({"type": "autoblend_spot", "intensity": mi.ScalarColor3f(2.0, 3.0, 4.0),
                         "cutoff_angle": cutoff_deg, "beam_width": beam,
                         "to_world": mi.ScalarTransform4f().look_at([0, 0, 1], [0, 0, 0], [0, 1, 0])})


def _cycles_attenuation(cos_t, cutoff_deg, blend):
    """Cycles' ``spot_light_attenuation`` written out independently."""
    import numpy as np
    cos_c = math.cos(math.radians(cutoff_deg))
    if blend == 0.0:
        return (cos_t > cos_c).astype(float)
    x = np.clip((cos_t - cos_c) / ((1.0 - cos_c) * blend), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@pytest.mark.parametrize("blend", [0.0, 0.15, 1.0])
def test_spot_next_event_weight_is_intensity_times_cycles_attenuation_over_d2(blend):
    import drjit as dr
    import mitsuba as mi
    import numpy as np
    emitter = _spot(40.0, blend)
    x = np.linspace(-1.2, 1.2, 97)
    it = dr.zeros(mi.Interaction3f, len(x))
    it.p = mi.Point3f(x, 0.3 * x, np.zeros_like(x))  # a floor one unit below the spot
    ds, weight = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
    d2 = x * x * 1.09 + 1.0
    expected = np.array([2.0, 3.0, 4.0])[:, None] * _cycles_attenuation(1.0 / np.sqrt(d2), 40.0, blend) / d2
    np.testing.assert_allclose(np.asarray(weight), expected, rtol=1e-5, atol=1e-6)
    assert np.asarray(ds.delta).all()


@pytest.mark.parametrize("blend", [0.0, 0.4])
def test_spot_photons_carry_its_power(blend):
    """Mean photon weight = the spot's power int I a(cos) d omega (quadrature); 2^18 samples with a
    fixed seed; limit 5 standard errors and float32 rounding (false failure 6e-7)."""
    import mitsuba as mi
    import numpy as np
    emitter, n = _spot(35.0, blend), 1 << 18
    rng = np.random.default_rng(5)
    ray, weight = emitter.sample_ray(0.0, 0.5, mi.Point2f(0.5, 0.5), mi.Point2f(rng.random(n), rng.random(n)))
    cos = np.linspace(math.cos(math.radians(35.0)), 1.0, 200001)
    power = 2 * math.pi * np.trapz(_cycles_attenuation(cos, 35.0, blend), cos) * np.array([2.0, 3.0, 4.0])
    samples = np.asarray(weight)
    assert np.all(np.abs(samples.mean(axis=1) - power) <= 5 * samples.std(axis=1) / math.sqrt(n) + 1e-4 * power)
    assert (np.asarray(ray.d.z) <= -math.cos(math.radians(35.0)) + 1e-6).all()  # inside the cone, downwards


def test_luxcore_refuses_depth_of_field(tmp_path):
    from addon.core import scene_package as sp
    from testing import packages as scenes
    from trainer.render.luxcore.scene import convert
    package, meshes = scenes.cornell(res=8)
    package.camera.aperture_radius, package.camera.focus_distance = 0.05, 2.0
    sp.write_package(tmp_path / "p", package, meshes)
    with pytest.raises(sp.ScenePackageError, match=r"camera: depth of field"):
        convert(tmp_path / "p")


# ---- world ------------------------------------------------------------------------------------

def rotated_sky_scene(tmp_dir, degrees, vector_type="POINT"):
    """``envmap`` (objects under an azimuth-dependent sky), its ball flat-shaded, with the map
    turned by a Mapping node and the Background's Strength 1.7."""
    from testing import blender_scenes
    scene = blender_scenes.build("envmap", RESOLUTION, tmp_dir)
    scene.objects["Ball"].data.shade_flat()  # smooth shading has its own open question (docs/conventions.md)
    tree = scene.world.node_tree
    coords, mapping = tree.nodes.new("ShaderNodeTexCoord"), tree.nodes.new("ShaderNodeMapping")
    mapping.vector_type = vector_type
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(degrees))
    tree.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    environment = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeTexEnvironment")
    tree.links.new(mapping.outputs["Vector"], environment.inputs["Vector"])
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.7
    return scene


def test_rotated_hdri_world_agrees_and_the_sense_of_rotation_matters(tmp_path):
    turned = render_both(rotated_sky_scene(tmp_path / "a", 60.0), tmp_path / "a", RUNS, CYCLES_SPP, MITSUBA_SPP,
                         LENGTH)
    _check(*turned)
    # Texture mapping applies the inverse rotation: the same sky turned the other way.
    inverse = render_both(rotated_sky_scene(tmp_path / "b", 60.0, "TEXTURE"), tmp_path / "b", RUNS, CYCLES_SPP,
                          MITSUBA_SPP, LENGTH)
    _check(*inverse)
    crossed = judge(turned[0], inverse[1])
    assert not crossed["agree"], summary(crossed)


def test_sky_texture_and_other_world_mappings_are_refused_clearly(tmp_path):
    import bpy
    from addon.export import ExportError, export_scene
    scene = rotated_sky_scene(tmp_path, 30.0)
    scene.world.node_tree.nodes["Mapping"].inputs["Rotation"].default_value = (0.2, 0.0, 0.5)
    with pytest.raises(ExportError, match="may only rotate about Z"):
        export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg")
    tree = scene.world.node_tree
    tree.links.new(tree.nodes.new("ShaderNodeTexSky").outputs["Color"], tree.nodes["Background"].inputs["Color"])
    with pytest.raises(ExportError, match="Sky Texture"):
        export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg")
