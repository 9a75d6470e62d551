"""The sky emitter (``trainer/render/mitsuba/sky.py``): the world and Cycles' sun cones as one emitter.

On its own: its direction samples carry eval / pdf, ``pdf_direction`` is the density they were
drawn from (their mean weight is the radiance integrated over the sphere, 4 pi L_world + the cones'
2 pi (1 - cos a) L_sun), and its photons carry that integral times the bounding disk's area.  In
a render: a room open to an environment map and a 12 deg sun, tagged path tracing of the sky
equals the sum of the map alone and the sun alone (mixture sampling and MIS exact), and SPPM
agrees with the tagged path tracer as in ``tests/test_sppm.py`` (its ``_excess``: consistent up to
its BIAS, false failure at most 1e-4).  Statistical checks use fixed seeds and sample counts; the
moment checks allow 5 standard errors (false failure below 6e-7 each).
"""

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from addon.core import scene_package as sp
from testing import packages as scenes
from testing.agreement import judge, summary
from trainer.render.mitsuba import sky as _sky  # noqa: F401  (registers autoblend_sky)
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath
from tests.test_sppm import RES, RUNS, _excess, _sppm

WORLD = 0.2
SUNS = ((math.radians(10.0), (30.0, 20.0, 10.0), (0.0, 0.6, 0.8)),
        (math.radians(30.0), (2.0, 3.0, 4.0), (0.8, 0.0, -0.6)))
N = 1 << 18


def _sky_emitter():
    props = {"type": "autoblend_sky", "world": {"type": "constant", "radiance": WORLD},
             "world_weight": math.pi * WORLD, "suns": len(SUNS)}
    for i, (half, radiance, towards) in enumerate(SUNS):
        props.update({f"sun{i}_to": mi.ScalarVector3f(*towards), f"sun{i}_cos": math.cos(half),
                      f"sun{i}_radiance": mi.ScalarColor3f(*radiance)})
    emitter = mi.load_dict(props)
    emitter.set_bounds(mi.ScalarBoundingBox3f([-1, -1, -1], [1, 1, 1]))
    return emitter


def _integral():
    """Radiance integrated over the sphere, per channel."""
    return 4 * math.pi * WORLD + sum(2 * math.pi * (1 - math.cos(h)) * np.array(r) for h, r, _ in SUNS)


def _sampler(seed=3):
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, N)
    return sampler


def _within_five_standard_errors(samples, expected):
    samples = np.asarray(samples, np.float64)
    error = np.abs(samples.mean(axis=0) - expected)
    assert (error <= 5 * samples.std(axis=0) / math.sqrt(len(samples))).all(), (samples.mean(axis=0), expected)


def test_direction_samples_carry_eval_over_their_pdf():
    emitter = _sky_emitter()
    it = dr.zeros(mi.Interaction3f)
    it.p = mi.Point3f(0.1, -0.2, 0.3)
    ds, weight = emitter.sample_direction(it, _sampler().next_2d())
    np.testing.assert_allclose(np.asarray(emitter.pdf_direction(it, ds)), np.asarray(ds.pdf), rtol=1e-5)
    value = np.asarray(emitter.eval_direction(it, ds))
    np.testing.assert_allclose(np.asarray(weight), value / np.asarray(ds.pdf)[None], rtol=1e-4)
    _within_five_standard_errors(np.asarray(weight).T, _integral())
    assert np.asarray(ds.delta).sum() == 0 and np.asarray(ds.dist).min() > 2.0


def test_photons_carry_the_radiance_over_the_bounding_disk():
    emitter = _sky_emitter()
    sampler = _sampler(5)
    ray, weight = emitter.sample_ray(0.0, sampler.next_1d(), sampler.next_2d(), sampler.next_2d())
    radius = math.sqrt(3.0) * (1 + float(mi.math.RayEpsilon))
    _within_five_standard_errors(np.asarray(weight).T, math.pi * radius ** 2 * _integral())
    origin = np.stack([np.asarray(ray.o[c]) for c in range(3)], 1)
    direction = np.stack([np.asarray(ray.d[c]) for c in range(3)], 1)
    np.testing.assert_allclose((origin * direction).sum(1), -radius, rtol=1e-4)  # on the disk, facing in
    assert (np.linalg.norm(origin, axis=1) <= math.sqrt(2) * radius * (1 + 1e-5)).all()


# ---- in a render -------------------------------------------------------------------------------

SUN = sp.Light("sun", "Sun", direction=tuple(np.array([0.3, -0.9, -0.2]) / np.linalg.norm([0.3, -0.9, -0.2])),
               irradiance=(6.0, 5.4, 4.5), angle_deg=12.0)


def _room(world=True, sun=True):
    package, meshes, textures = scenes.sky_room(res=RES, window=False)
    package.lights = [SUN] if sun else []
    if not world:
        package.world = None
    return package, meshes, textures


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    return {name: load_scene(scenes.write(tmp_path_factory.mktemp(name), lambda **o: _room(**o), **options))
            for name, options in (("both", {}), ("map", {"sun": False}), ("sun", {"world": False}))}


def _tagged(loaded, seed, spp=4096):
    path = TaggedPath(loaded, seed, spp_per_pass=256)
    while path.samples < spp:
        path.step()
    channels = path.result()
    return tuple(np.stack([channels[p + c] for c in "RGB"], -1).astype(np.float64) for p in ("", "variance.")) \
        + (path.samples - 1,)


@pytest.mark.slow
def test_sky_is_the_sum_of_its_map_and_its_sun(rooms):
    both = _tagged(rooms["both"], 1)
    parts = [_tagged(rooms[name], seed) for name, seed in (("map", 2), ("sun", 3))]
    summed = (parts[0][0] + parts[1][0], parts[0][1] + parts[1][1], min(parts[0][2], parts[1][2]))
    judged = judge(both, summed)
    assert judged["agree"], summary(judged)
    assert parts[1][0].mean() > 0.2 * parts[0][0].mean()   # the sun matters in the image


@pytest.mark.slow
def test_sppm_agrees_with_the_tagged_path_tracer_under_the_sky(rooms):
    loaded = rooms["both"]
    sppm_runs = [_sppm(loaded, seed).result() for seed in range(RUNS)]
    references = []
    for seed in range(4):
        path = TaggedPath(loaded, 100 + seed, spp_per_pass=384)
        path.step()
        references.append(path.result())
    excess, limit = _excess(sppm_runs, references)
    assert (excess <= limit).all(), (excess.max(), limit.min())
