"""Blender's spot light of radius > 0: the exporter's ``spot_sphere``, the
``autoblend_spot_sphere`` emitter (``trainer/render/mitsuba/spot.py``) and Cycles against Mitsuba.

The emitter on its own (no Blender): next-event samples carry eval / pdf, ``pdf_direction`` is their
density, and their mean is the radiance integrated over the sphere's visible cone, attenuated by
the direction of each ray (a quadrature written here); from a point near the light, where Cycles
samples the spot's cone of directions instead, too.  Photons carry the light's power (pi r^2 x
the attenuated radiance integrated over the cone) and start on the sphere's half facing their
direction; a ray that hits the sphere's shape reads the attenuation of its own direction.  Moment
checks allow 5 standard errors (false failure below 6e-7 each).

Agreement (``test_cycles_and_mitsuba_agree_on_a_spot_of_radius``): the Cornell box without its
ceiling light, a block, and a spot of radius 0.25 (Soft Falloff off, Spot Size 60 deg, Blend
0.15) 1.45 above the floor, tilted, its cone's edge across the floor and the block, 24x24 px,
path length 4 (``SPOT_LENGTH``), Cycles 6 runs x 384 spp against one tagged path tracer render of
12288 spp (``testing/agreement.py``: every 8x8 region and the image, per channel, z against
Student-t limits, false failure at most 1e-4), and every mean resolved to 0.2% within 1%
(``tests/test_principled_agreement.py``'s ``_check``: false failure below 2e-5).  Negative
control: Mitsuba given the spot of radius 0 of the same power (a sharper cone edge, no near
field) fails.  SPPM on the same package (6 runs of 4 iterations of 5000 photons) against that
tagged path tracer render, as ``tests/test_sppm.py`` judges it (consistent up to its BIAS of 2%,
false failure at most 1e-4).  Converged figures are in docs/conventions.md
(``tests/measure_spot_radius.py``).
"""

import json
import math
import shutil

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export import ExportError, export_scene  # noqa: E402
from testing import blender_parts as parts  # noqa: E402
from testing import blender_scenes  # noqa: E402
from testing import packages as scenes  # noqa: E402
from testing.agreement import MITSUBA_SEED, judge, render_both, summary  # noqa: E402
from tests.test_principled_agreement import CYCLES_SPP, MITSUBA_SPP, RESOLUTION, RUNS, _check  # noqa: E402
from tests.test_sppm import _excess, _sppm  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba import spot as _spot  # noqa: E402, F401  (registers autoblend_spot_sphere)
from trainer.render.mitsuba.scene import load_scene  # noqa: E402
from trainer.render.mitsuba.tagged_path import TaggedPath  # noqa: E402

RADIANCE = (2.0, 3.0, 4.0)
N = 1 << 18


def _beam_deg(cutoff_deg, blend):
    cos_c = math.cos(math.radians(cutoff_deg))
    return math.degrees(math.acos(cos_c + (1.0 - cos_c) * blend))


def _attenuation(cos_t, cutoff_deg, blend):
    """Cycles' ``spot_light_attenuation`` written out independently: smoothstep((cos t - cos c) x spot_smooth)."""
    cos_c = math.cos(math.radians(cutoff_deg))
    x = np.clip((cos_t - cos_c) / ((1.0 - cos_c) * blend), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ---- the emitter on its own ------------------------------------------------------------------
RADIUS, CUTOFF, BLEND = 0.25, 20.0, 0.4
AXIS = np.array([0.0, 0.0, -1.0])   # the emitter at the origin, shining down


def _emitter_props():
    return {"type": "autoblend_spot_sphere", "radius": RADIUS, "radiance": mi.ScalarColor3f(*RADIANCE),
            "cutoff_angle": CUTOFF, "beam_width": _beam_deg(CUTOFF, BLEND),
            "to_world": mi.ScalarTransform4f().look_at([0, 0, 0], AXIS.tolist(), [0, 1, 0])}


def _sampler(seed):
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, N)
    return sampler


def _np3(v):
    return np.stack([np.asarray(v[c]) for c in range(3)], 1)


def _within_five_standard_errors(samples, expected):
    samples = np.asarray(samples, np.float64)
    error = np.abs(samples.mean(axis=0) - expected)
    assert (error <= 5 * samples.std(axis=0) / math.sqrt(len(samples))).all(), (samples.mean(axis=0), expected)


def _seen_from(p, n=512):
    """Radiance arriving at ``p`` from the sphere integrated over solid angle, by a midpoint rule over
    its visible cone: each direction attenuated by the angle of the ray leaving the sphere."""
    towards = -np.asarray(p, np.float64)
    d = np.linalg.norm(towards)
    half = math.asin(RADIUS / d)
    theta = (np.arange(n) + 0.5) / n * half
    phi = (np.arange(n) + 0.5) / n * 2 * math.pi
    theta, phi = (a.ravel() for a in np.meshgrid(theta, phi, indexing="ij"))
    axis = towards / d
    u = np.cross(axis, (1.0, 0.0, 0.0) if abs(axis[0]) < 0.9 else (0.0, 1.0, 0.0))
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    rays = (np.cos(theta)[:, None] * axis + np.sin(theta)[:, None] * (np.cos(phi)[:, None] * u
                                                                       + np.sin(phi)[:, None] * v))
    weight = np.sin(theta) * (half / n) * (2 * math.pi / n)
    return (weight * _attenuation(-rays @ AXIS, CUTOFF, BLEND)).sum() * np.array(RADIANCE)


@pytest.mark.parametrize("point", [(0.3, 0.1, -2.0), (0.4, 0.0, -1.2), (0.05, 0.1, -0.5)],
                         ids=["far_inside_cone", "far_penumbra", "near_cone_strategy"])
def test_direction_samples_carry_eval_over_their_pdf(point):
    emitter = mi.load_dict(_emitter_props())
    it = dr.zeros(mi.Interaction3f, N)
    it.p = mi.Point3f(*point)
    ds, weight = emitter.sample_direction(it, _sampler(3).next_2d())
    pdf = np.asarray(ds.pdf)
    hit = pdf > 0
    np.testing.assert_allclose(np.asarray(emitter.pdf_direction(it, ds))[hit], pdf[hit], rtol=1e-5)
    value = np.asarray(emitter.eval_direction(it, ds))
    np.testing.assert_allclose(np.asarray(weight)[:, hit], value[:, hit] / pdf[hit], rtol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(_np3(ds.p)[hit], axis=1), RADIUS, rtol=1e-5)  # on the sphere
    _within_five_standard_errors(np.asarray(weight).T, _seen_from(point))


def test_photons_carry_the_power_and_leave_the_half_facing_their_direction():
    emitter = mi.load_dict(_emitter_props())
    sampler = _sampler(5)
    ray, weight = emitter.sample_ray(0.0, sampler.next_1d(), sampler.next_2d(), sampler.next_2d())
    mu = 1.0 - (np.arange(1 << 16) + 0.5) / (1 << 16) * (1.0 - math.cos(math.radians(CUTOFF)))
    cone = 2 * math.pi * _attenuation(mu, CUTOFF, BLEND).mean() * (1.0 - math.cos(math.radians(CUTOFF)))
    _within_five_standard_errors(np.asarray(weight).T, math.pi * RADIUS ** 2 * cone * np.array(RADIANCE))
    origin, direction = _np3(ray.o), _np3(ray.d)
    np.testing.assert_allclose(np.linalg.norm(origin, axis=1), RADIUS, rtol=1e-5)
    assert ((origin * direction).sum(1) >= -1e-6).all()
    assert (direction @ AXIS >= math.cos(math.radians(CUTOFF)) - 1e-6).all()


def test_a_ray_that_hits_the_sphere_reads_the_attenuation_of_its_own_direction():
    """Rays from a ring of points 1.5 below the light towards points spread over the sphere: what the
    shape's emitter gives each hit is the radiance times the attenuation of that ray's direction
    (not of the direction from the centre); a ray from inside the sphere gets nothing."""
    scene = mi.load_dict({"type": "scene", "lamp": {"type": "sphere", "radius": RADIUS, "bsdf": {"type": "null"},
                                                    "emitter": _emitter_props()}})
    rng = np.random.default_rng(4)
    origins = np.concatenate([rng.normal(size=(512, 2)) * 0.25, np.full((512, 1), -1.5)], 1)
    targets = rng.normal(size=(512, 3))
    targets *= RADIUS * 0.9 / np.linalg.norm(targets, axis=1, keepdims=True)   # inside the sphere
    directions = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    directions[:8] = -directions[:8]
    origins[:8] = 0.0                                       # from the centre, outwards
    ray = mi.Ray3f(mi.Point3f(*origins.T), mi.Vector3f(*directions.T))
    si = scene.ray_intersect(ray)
    value = np.asarray(si.emitter(scene).eval(si))
    expected = _attenuation(-directions @ AXIS, CUTOFF, BLEND)[None] * np.array(RADIANCE)[:, None]
    expected[:, :8] = 0.0
    assert np.asarray(si.is_valid()).all()
    np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-4)   # float32 smoothstep
    lit = expected[0, 8:]
    assert ((lit > 0.0) & (lit < 0.5 * RADIANCE[0])).sum() > 20   # rays in the penumbra


# ---- the package and the exporter ------------------------------------------------------------
def _lamp(radius=0.1):
    return sp.Light("spot_sphere", "Lamp", to_world=scenes.translate(0, 0.5, 1.5), radius=radius,
                    radiance=(20.0, 20.0, 20.0), cutoff_deg=30.0, beam_width_deg=25.0, visible_camera=False)


def test_the_package_round_trips_a_spot_sphere_and_refuses_radius_0(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.lights.append(_lamp())
    sp.write_package(tmp_path / "ok", package, meshes)
    lamp = sp.load_package(tmp_path / "ok").lights[-1]
    assert (lamp.type, lamp.radius, lamp.cutoff_deg, lamp.beam_width_deg, lamp.visible_camera) == \
        ("spot_sphere", 0.1, 30.0, 25.0, False)
    package.lights[-1] = _lamp(radius=0.0)
    with pytest.raises(sp.ScenePackageError, match=r"light 'Lamp'.radius.*a light of radius 0 is a spot light"):
        sp.write_package(tmp_path / "bad", package, meshes)


def test_luxcore_refuses_a_spot_sphere(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.lights.append(_lamp())
    sp.write_package(tmp_path / "p", package, meshes)
    with pytest.raises(sp.ScenePackageError, match=r"light 'Lamp': spot light of radius > 0.*LuxCore backend"):
        luxcore_convert(tmp_path / "p")


def _export(scene, folder):
    return sp.load_package(export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder))


def _spot_entry(scene, folder):
    (lamp,) = [light for light in _export(scene, folder).lights if light.name == "Spot"]
    return lamp


def test_blenders_new_spot_and_one_of_radius_are_exported(tmp_path):
    """A spot made by ``bpy.data.lights.new`` or by Add > Light > Spot (``object.light_add``) has, in
    bpy 5.0.1, Radius 0, Spot Size 45 deg, Blend 0.15, Soft Falloff and Multiple Importance on: a
    ``spot``.  Given the factory point light's Radius 0.1 it is a ``spot_sphere``, 32 radii from
    geometry, refused nearer (Soft Falloff's disk differs from a sphere there), exact with Soft
    Falloff off."""
    scene = blender_scenes.build("cornell", 16, tmp_path)
    bpy.ops.object.light_add(type="SPOT", location=(0.0, -6.0, 1.0))
    added = bpy.context.object.data
    data = bpy.data.lights.new("Spot", "SPOT")
    for light in (added, data):
        assert (light.shadow_soft_size, light.spot_blend, light.use_soft_falloff, light.normalize) == \
            (0.0, pytest.approx(0.15), True, True)
        assert light.spot_size == pytest.approx(math.radians(45.0)) and light.cycles.use_multiple_importance_sampling
    bpy.data.objects.remove(bpy.context.object)
    obj = bpy.data.objects.new("Spot", data)
    obj.location = (0.0, -5.0, 1.0)                      # 4 in front of the box's open side: 40 radii of 0.1
    obj.rotation_euler = (math.radians(90.0), 0.0, 0.0)  # shining into the box
    scene.collection.objects.link(obj)
    assert _spot_entry(scene, tmp_path / "new").type == "spot"
    data.shadow_soft_size = 0.1
    lamp = _spot_entry(scene, tmp_path / "far")
    assert (lamp.type, lamp.cutoff_deg, lamp.visible_camera) == ("spot_sphere", pytest.approx(22.5), obj.visible_camera)
    assert lamp.radius == pytest.approx(0.1) and lamp.beam_width_deg == pytest.approx(_beam_deg(22.5, 0.15))
    # Power = pi x sphere area x radiance, as for a point light of that radius.
    np.testing.assert_allclose(lamp.radiance, data.energy / (4 * math.pi ** 2 * 0.1 ** 2), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lamp.to_world)[:3, 2], (0.0, -1.0, 0.0), atol=1e-6)  # local -Z: +y
    obj.location = (0.0, -2.5, 1.0)                      # sqrt(1.5^2 + 1) = 1.8 from the box's front edges: 18 radii
    with pytest.raises(ExportError, match=r"light 'Spot': Soft Falloff is on and geometry lies 1.8 from it"):
        _export(scene, tmp_path / "near")
    data.use_soft_falloff = False
    assert _spot_entry(scene, tmp_path / "exact").type == "spot_sphere"
    data.normalize = False                               # Cycles' area is then 1
    np.testing.assert_allclose(_spot_entry(scene, tmp_path / "raw").radiance, data.energy / math.pi, rtol=1e-6)


def test_a_spot_sphere_without_multiple_importance_is_refused(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    spot = parts.light(scene, "SPOT", "Spot", (0, 0, 1.5), 50.0, shadow_soft_size=0.1, use_soft_falloff=False)
    spot.data.cycles.use_multiple_importance_sampling = False
    with pytest.raises(ExportError, match=r"light 'Spot': spot light 'Spot' of radius 0.1 has Multiple Importance off"):
        _export(scene, tmp_path / "pkg")


# ---- Cycles against Mitsuba ------------------------------------------------------------------
def spot_scene(resolution=RESOLUTION, radius=0.25, tilt_deg=(-10, 5, 0), visible_camera=False):
    """The Cornell box without its ceiling light, a block, and a tilted spot of ``radius``."""
    scene = parts.new_scene(resolution)
    white = parts.cornell_box(scene, None)
    parts.box(scene, "Block", (0.6, 0.6, 0.6), (0.2, 0.1, 0.302), white, rotation_deg=(0, 0, 25))
    parts.light(scene, "SPOT", "Spot", (-0.3, -0.2, 1.45), 150.0, rotation_deg=tilt_deg, color=(1.0, 0.9, 0.8),
                visible_camera=visible_camera, spot_size=math.radians(60.0), spot_blend=0.15,
                shadow_soft_size=radius, use_soft_falloff=False)
    return scene


def as_point_spot(package_dir):
    """The package's spot of radius > 0 turned into the spot of radius 0 of the same power."""
    scene_json = package_dir / "scene.json"
    data = json.loads(scene_json.read_text())
    (lamp,) = data["lights"]
    radius = lamp.pop("radius")
    lamp.pop("visible_camera")
    lamp.update(type="spot", intensity=[c * math.pi * radius ** 2 for c in lamp.pop("radiance")])
    scene_json.write_text(json.dumps(data))


# Path length 4, not the other agreement tests' 6: Cycles counts every pass through a light as a
# transparent bounce and ends the path at its transparent limit (``integrator_shade_light``; the
# Cycles driver sets that limit to the path length - 2), which the package's pass-through lights
# do not count.  At length 3 the limit of 1 ended every path through this large sphere (Cycles
# 0.99x Mitsuba, z -13); at 4 and more a path must pass through it twice to be cut.
SPOT_LENGTH = 4
# Twice the tagged path tracer's samples of the other agreement tests: at 6144 the image mean was
# resolved to 0.21% only (Mitsuba's standard error 0.18%, Cycles' 0.11%).
SPOT_MITSUBA_SPP = 2 * MITSUBA_SPP


@pytest.fixture(scope="module")
def agreement(tmp_path_factory):
    folder = tmp_path_factory.mktemp("spot_radius")
    return folder, render_both(spot_scene(), folder, RUNS, CYCLES_SPP, SPOT_MITSUBA_SPP, SPOT_LENGTH)


@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_a_spot_of_radius(agreement):
    folder, (cycles, mitsuba) = agreement
    _check(cycles, mitsuba)
    control = shutil.copytree(folder / "pkg", folder / "point")
    as_point_spot(control)
    # 1024 spp: the radius-0 spot is 2% brighter in the image (its cone's edge is sharper), |z| 6.8 at
    # 512 spp and 11 at 2048 against a limit of 4.7.
    tracer = TaggedPath(load_scene(control), MITSUBA_SEED, spp_per_pass=512)
    tracer.step()
    tracer.step()
    channels = tracer.result()
    point = tuple(np.stack([channels[p + c] for c in "RGB"], -1).astype(np.float64) for p in ("", "variance."))
    crossed = judge(cycles, (*point, tracer.samples - 1))
    assert not crossed["agree"], summary(crossed)


@pytest.mark.slow
def test_sppm_agrees_with_the_tagged_path_tracer_on_a_spot_of_radius(agreement):
    folder, (_, (mean, variance, _)) = agreement
    sppm_runs = [_sppm(load_scene(folder / "pkg"), seed).result() for seed in range(6)]
    # The agreement's tagged path render is the reference (its variance is that of its mean).
    reference = {**{c: mean[..., k] for k, c in enumerate("RGB")},
                 **{f"variance.{c}": variance[..., k] for k, c in enumerate("RGB")}}
    excess, limit = _excess(sppm_runs, [reference])
    assert len(excess) >= 6 and (excess <= limit).all(), (excess.max(), limit.min())
