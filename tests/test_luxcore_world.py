"""LuxCore environment maps and lights hidden from the camera against Mitsuba's tagged path tracer.

Three small scenes: a random map seen directly (every texel's place), a room open to the bundled
sky (``blend_files/sky.exr``, an azimuth-dependent map, rotated about the world's Z) with a mirror
ball, and a Cornell box whose ceiling light is hidden from the camera and reflected by a mirror back
wall.  Each is judged with the project's region-mean statistic (``testing.agreement.judge``: every
8x8 region and the whole image, per channel, Student t with Welch-Satterthwaite degrees of freedom,
Bonferroni): a render that agrees fails it with probability at most 1e-4 per test
(``testing.agreement.FALSE_FAILURE``).  Every render is a fixed amount of work (LuxCore: 16 chunks
halted at a sample count, whose spread gives each pixel's variance with 15 degrees of freedom;
Mitsuba: a fixed number of samples), never a time budget.  Each agreement has negative controls
that must fail the same judge: the map mirrored, upside down or turned by 90 degrees, the hidden
light shown to the camera.  BIDIRCPU under an infinite light has a small bias of LuxCore's own: it
is held to a measured bound instead (``test_bdpt_infinite_light_bias_is_bounded``)."""

import dataclasses
import pathlib

import numpy as np
import pytest

from addon.core import scene_package as sp
from testing import packages as scenes
from testing.agreement import judge, summary, tagged_path
from trainer import algorithms
from trainer.data.exr import read_exr, rgb, write_exr
from trainer.render.luxcore import render as lux
from trainer.render.luxcore import scene as lux_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]
SKY = ROOT / "blend_files" / "sky.exr"
RES = 32
# algorithm -> (samples per pixel per chunk, chunks).  PATHCPU is not a project algorithm; the
# tests register it (``lux_path``) as the plainest LuxCore estimator of the same image.
RUNS = {"lux_path": (64, 16), "lux_bdpt": (32, 16)}
MITSUBA_SPP = 4096
INFINITE_LIGHT_BIAS_BOUND = 0.01
SKY_ROTATION = 0.6   # radians about world Z (Blender's Mapping node)
# LuxCore's path depths do not match Mitsuba's max_depth at short lengths, whatever the light
# (docs/luxcore.md, "Path depth"); at the package's longest paths these scenes agree within the
# noise (the room and the box lose most of their light through their open sides).
MAX_PATH_LENGTH = 24


def _rz(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def sky_ball(rotation=SKY_ROTATION):
    """A room without ceiling and left wall under the sky turned by ``rotation``, a mirror ball."""
    package, meshes, _ = scenes.sky_room(RES, window=False, max_path_length=MAX_PATH_LENGTH)
    package.materials["Gold"] = sp.Material("conductor", (0.9, 0.7, 0.4))
    meshes["Ball"] = scenes.sphere((0.1, -0.55, -0.3), 0.4)
    package.shapes.append(sp.Shape("Ball", sp.mesh_path("Ball"), "Gold"))
    # The exporter's to_world for a Mapping-node rotation r: Rz(-r) @ ENVMAP_TO_WORLD.
    to_world = _rz(-rotation) @ np.asarray(scenes.BLENDER_ENVMAP, float)
    package.world = sp.World("envmap", texture="textures/sky.exr", strength=1.5,
                             to_world=tuple(map(tuple, to_world)))
    return package, meshes, {"textures/sky.exr": SKY}


def texels():
    """Only a camera, looking 37 degrees up with a 100-degree view, and a random 16 x 8 map turned by
    ``SKY_ROTATION`` (each texel's colour drawn independently)."""
    texture = np.random.default_rng(1).uniform(0.1, 2.0, (8, 16, 3)).astype(np.float32)
    tilt = ((1, 0, 0, 0), (0, 0.8, -0.6, 0), (0, 0.6, 0.8, 0), (0, 0, 0, 1))
    to_world = _rz(-SKY_ROTATION) @ np.asarray(scenes.BLENDER_ENVMAP, float)
    package = sp.ScenePackage(scenes.camera(16, fov=100.0, to_world=tilt), max_path_length=2,
                              world=sp.World("envmap", texture="textures/t.exr", strength=1.5,
                                             to_world=tuple(map(tuple, to_world))))
    return package, {}, {"textures/t.exr": texture}


def hidden_mirror(visible_camera=False):
    """The Cornell box with a mirror back wall and its ceiling light hidden from the camera (the
    mirror shows it, about 10 degrees above the image centre)."""
    package, meshes = scenes.cornell(RES, max_path_length=MAX_PATH_LENGTH)
    package.materials["Mirror"] = sp.Material("conductor", (0.9, 0.9, 0.9))
    package.shapes = [dataclasses.replace(s, material="Mirror") if s.name == "Back" else s
                      for s in package.shapes]
    package.lights[0].visible_camera = visible_camera
    return package, meshes, {}


def _write(folder, builder, **options):
    package, meshes, textures = builder(**options)
    files = {}
    for name, texture in textures.items():   # a path, or an image to write first
        if isinstance(texture, np.ndarray):
            files[name] = folder.with_name(folder.name + "_" + pathlib.Path(name).name)
            write_exr(files[name], {c: texture[..., k] for k, c in enumerate("RGB")})
        else:
            files[name] = texture
    sp.write_package(folder, package, meshes, textures=files)
    return folder


@pytest.fixture(scope="module", autouse=True)
def lux_path():
    """Register PATHCPU as ``lux_path`` for this module (the child only sees the engine settings)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(algorithms.ALGORITHMS, "lux_path", algorithms.Algorithm(
            "lux_path", "luxcore", "none", "LuxCore PATHCPU (tests only)", 1,
            settings={"renderengine.type": "PATHCPU", "sampler.type": "SOBOL"}))
        yield


@pytest.fixture(scope="module")
def packages(tmp_path_factory):
    root = tmp_path_factory.mktemp("luxworld")
    return {"texels": _write(root / "texels", texels),
            "sky": _write(root / "sky", sky_ball),
            "sky_turned": _write(root / "sky_turned", sky_ball, rotation=SKY_ROTATION + np.pi / 2),
            "hidden": _write(root / "hidden", hidden_mirror),
            "shown": _write(root / "shown", hidden_mirror, visible_camera=True)}


@pytest.fixture(scope="module")
def reference(packages):
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = tagged_path(packages[name], MITSUBA_SPP)
        return cache[name]
    return get


def render_lux(package, algorithm, out, seed=3):
    """``from_runs``' triple (mean, variance of the mean, degrees of freedom) of a LuxCore render."""
    spp, chunks = RUNS[algorithm]
    lux.render(package, algorithm, None, seed, out, chunks=chunks, spp=spp)
    image = read_exr(out)
    return rgb(image).astype(np.float64), rgb(image, "variance.").astype(np.float64), chunks - 1


# ---- environment map --------------------------------------------------------------------------

def test_envmap_transformation_mirrors_blenders_lookup():
    """Blender's orientation without rotation is LuxCore's lookup mirrored in x (column-major)."""
    m = np.asarray(lux_scene.envmap_transformation(scenes.BLENDER_ENVMAP)).reshape(4, 4).T
    np.testing.assert_allclose(m, np.diag([-1.0, 1.0, 1.0, 1.0]), atol=1e-12)
    # A texel's Blender direction: u = 0.5 - atan2(y, x) / 2pi, v = acos(z) / pi.  LuxCore looks
    # up inverse(m) x d with u = atan2(y, x) / 2pi (mod 1), v = acos(z) / pi: the same texel.
    rotation = _rz(-SKY_ROTATION) @ np.asarray(scenes.BLENDER_ENVMAP, float)
    m = np.asarray(lux_scene.envmap_transformation(rotation)).reshape(4, 4).T[:3, :3]
    d = np.random.default_rng(0).normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    blender = d @ _rz(SKY_ROTATION)[:3, :3].T          # the Mapping node turns the lookup by +r
    local = d @ np.linalg.inv(m).T
    u_blender = np.mod(0.5 - np.arctan2(blender[:, 1], blender[:, 0]) / (2 * np.pi), 1.0)
    u_lux = np.mod(np.arctan2(local[:, 1], local[:, 0]) / (2 * np.pi), 1.0)
    np.testing.assert_allclose(np.minimum(abs(u_blender - u_lux), 1 - abs(u_blender - u_lux)), 0, atol=1e-9)
    np.testing.assert_allclose(np.arccos(local[:, 2]), np.arccos(blender[:, 2]), atol=1e-9)


def test_envmap_properties(packages):
    props = lux_scene.convert(packages["sky"]).props
    assert props["scene.lights.world.type"] == "infinite"
    assert props["scene.lights.world.gamma"] == 1.0          # LuxCore's default 2.2 decodes the EXR
    assert props["scene.lights.world.gain"] == [1.5] * 3
    assert pathlib.Path(props["scene.lights.world.file"]).is_absolute()


def test_envmap_texels_are_where_blender_puts_them(packages, reference, tmp_path, monkeypatch):
    """The camera sees a random map (no two texels alike) directly, up and to the side of a
    rotated frame: PATHCPU against the tagged path tracer, false-failure rate <= 1e-4 (``judge``).
    Negative controls, which must fail the same judge: the map mirrored (LuxCore's lookup without
    the x mirror) and upside down.  (The bundled sky varies with azimuth only and is nearly
    symmetric about its sun's column: it cannot show either.)"""
    ref = reference("texels")
    judged = judge(render_lux(packages["texels"], "lux_path", tmp_path / "texels.exr"), ref)
    assert judged["agree"], summary(judged)
    for name, wrong in (("mirrored", np.eye(3)), ("upside down", np.diag([-1.0, 1.0, -1.0]))):
        monkeypatch.setattr(lux_scene, "LUXCORE_FROM_BLENDER", wrong)
        image = render_lux(packages["texels"], "lux_path", tmp_path / "wrong.exr")
        assert not judge(image, ref)["agree"], f"a map {name} was not detected"


def test_envmap_lights_the_room_as_in_mitsuba(packages, reference, tmp_path):
    """The sky room (strength, rotation, light through bounces and the mirror ball): PATHCPU against
    the tagged path tracer, false-failure rate <= 1e-4 (``judge``).  Negative control, which must
    fail the same judge: the map turned 90 degrees further about Z."""
    ref = reference("sky")
    judged = judge(render_lux(packages["sky"], "lux_path", tmp_path / "sky.exr"), ref)
    assert judged["agree"], summary(judged)
    turned = render_lux(packages["sky_turned"], "lux_path", tmp_path / "turned.exr")
    assert not judge(turned, ref)["agree"], "a map turned by 90 degrees was not detected"


def test_bdpt_infinite_light_bias_is_bounded(packages, reference, tmp_path):
    """BIDIRCPU comes out slightly dark under any infinite light (constant or map: image mean
    0.9953-0.9964 here, z about -9; docs/luxcore.md), so its envmap render is held to a bound on
    the image mean, not to the noise.  The bound is measured, not derived (no false-failure rate:
    the ratio's own noise is ~0.05%).  If this fails because the ratio reached 1, LuxCore's bias
    is gone and the test can become ``judge`` agreement."""
    ref = reference("sky")
    image = render_lux(packages["sky"], "lux_bdpt", tmp_path / "bdpt.exr")
    ratio = image[0].mean() / ref[0].mean()
    assert 1 - INFINITE_LIGHT_BIAS_BOUND < ratio < 1.002, ratio


# ---- area light hidden from the camera --------------------------------------------------------

def test_hidden_light_is_camera_invisible_only(packages):
    props = lux_scene.convert(packages["hidden"]).props
    assert props["scene.objects.l0.camerainvisible"] is True
    assert "scene.objects.l0.camerainvisible" not in lux_scene.convert(packages["shown"]).props


@pytest.mark.parametrize("algorithm", ["lux_path", "lux_bdpt"])
def test_hidden_light_agrees_with_mitsuba(algorithm, packages, reference, tmp_path):
    """False-failure rate <= 1e-4 (``judge``).  The mirror must show the light: the reference's
    brightest pixels (its reflection; the camera sees no light directly) agree pixel by pixel
    within 6 standard deviations (t with LuxCore's 15 dof: ~1e-5 each).  Negative control, which
    must fail the same judge (PATHCPU; BIDIRCPU's own agreement shows its light tracing does not
    splat the hidden light onto the film): the light shown to the camera."""
    ref = reference("hidden")
    lux_image = render_lux(packages["hidden"], algorithm, tmp_path / "hidden.exr")
    judged = judge(lux_image, ref)
    assert judged["agree"], f"{algorithm}: {summary(judged)}"
    reflection = ref[0].max(axis=-1) > 2.0     # the walls stay below 1, the light's radiance is 8-12
    assert 2 <= reflection.sum() <= 40, reflection.sum()
    z = (lux_image[0] - ref[0])[reflection] / np.sqrt(lux_image[1] + ref[1])[reflection]
    assert np.abs(z).max() < 6.0, z
    if algorithm == "lux_path":
        shown = render_lux(packages["shown"], algorithm, tmp_path / "shown.exr")
        assert not judge(shown, ref)["agree"], "a light shown to the camera was not detected"
