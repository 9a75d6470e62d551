"""Scene package -> Mitsuba scene: conversions checked on renders that have exact answers.

Emitters seen directly (path length 1) need no randomness beyond the pixel position, and a box
filter over a fully covered pixel gives the radiance exactly, so most checks here are equalities.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from addon.core import scene_package as sp
from testing import packages as scenes
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.sppm import SPPM
from trainer.render.mitsuba.tagged_path import TaggedPath


def _render(loaded, spp=4, depth=None, integrator="path"):
    depth = depth or loaded.max_depth
    if integrator == "path":
        method = mi.load_dict({"type": "path", "max_depth": depth})
        return np.array(mi.render(loaded.mi_scene, integrator=method, spp=spp, seed=1))
    algo = TaggedPath(loaded, 1, spp_per_pass=spp)
    algo.step()
    r = algo.result()
    return np.stack([r[c] for c in "RGB"], -1)


def _panel_scene(tmp_path, material, camera_z=2.0, extra_shapes=(), lights=(), depth=1):
    """A 2x2 panel at the origin facing +Z, filling the view of a camera on the Z axis."""
    materials = {"Panel": material, "Glow": sp.Material("emission", radiance=(0.5, 0.5, 0.5))}
    meshes = {"Panel": scenes.quad((0, 0, 0), (1, 0, 0), (0, 1, 0))}
    shapes = [sp.Shape("Panel", sp.mesh_path("Panel"), "Panel")]
    for name, mesh in extra_shapes:
        meshes[name] = mesh
        shapes.append(sp.Shape(name, sp.mesh_path(name), "Glow"))
    cam = scenes.camera(8, z=camera_z, fov=20.0)
    if camera_z < 0:
        cam.to_world = ((-1, 0, 0, 0), (0, 1, 0, 0), (0, 0, -1, camera_z), (0, 0, 0, 1))
    package = sp.ScenePackage(cam, materials, shapes, list(lights), None, depth)
    sp.write_package(tmp_path / "p", package, meshes)
    return load_scene(tmp_path / "p")


@pytest.mark.parametrize("camera_z", [2.0, -2.0], ids=["front", "back"])
def test_mesh_emission_is_two_sided(tmp_path, camera_z):
    loaded = _panel_scene(tmp_path, sp.Material("emission", radiance=(3.0, 2.0, 1.0)), camera_z)
    np.testing.assert_allclose(_render(loaded), np.broadcast_to([3.0, 2.0, 1.0], (8, 8, 3)),
                               rtol=1e-6)


def test_one_sided_emission_is_dark_from_behind(tmp_path):
    front = _panel_scene(tmp_path / "f", sp.Material("emission", radiance=(1, 1, 1),
                                                      two_sided=False), 2.0)
    back = _panel_scene(tmp_path / "b", sp.Material("emission", radiance=(1, 1, 1),
                                                     two_sided=False), -2.0)
    assert _render(front).min() == pytest.approx(1.0) and _render(back).max() == 0.0


@pytest.mark.parametrize("integrator", ["path", "tagged"])
def test_light_object_does_not_block_and_emits_down(tmp_path, integrator):
    # A rectangle light between the camera and an emissive panel, emitting towards the camera
    # (its local -Z is world +Z here): the camera sees both radiances added.
    facing_camera = ((1, 0, 0, 0), (0, -1, 0, 0), (0, 0, -1, 1), (0, 0, 0, 1))
    light = sp.Light("area", "Key", to_world=facing_camera, size=(4.0, 4.0),
                     radiance=(2.0, 2.0, 2.0))
    loaded = _panel_scene(tmp_path, sp.Material("emission", radiance=(1, 1, 1)), 2.0,
                          lights=[light], depth=3)
    np.testing.assert_allclose(_render(loaded, integrator=integrator), 3.0, rtol=1e-5)


def _sppm_image(loaded):
    sppm = SPPM(loaded, seed=1, photons_per_iter=1000)
    sppm.step()
    r = sppm.result()
    return np.stack([r[c] for c in "RGB"], -1)


@pytest.mark.parametrize("integrator", ["tagged", "sppm"])
def test_light_hidden_from_camera_is_left_out_of_camera_rays_only(tmp_path, integrator):
    # Facing the camera in front of an emissive panel (1.0): hidden, the camera sees the panel
    # alone.  Facing a mirror panel (reflectance 0.5) under it: the camera meets its dark back,
    # then sees it in the mirror (0.5 x 2.0), as Cycles does for a reflected ray.
    render = _sppm_image if integrator == "sppm" else lambda loaded: _render(loaded, integrator=integrator)
    facing_camera = ((1, 0, 0, 0), (0, -1, 0, 0), (0, 0, -1, 1), (0, 0, 0, 1))
    hidden = sp.Light("area", "Key", to_world=facing_camera, size=(4.0, 4.0), radiance=(2.0, 2.0, 2.0),
                      visible_camera=False)
    seen = _panel_scene(tmp_path / "a", sp.Material("emission", radiance=(1, 1, 1)), lights=[hidden], depth=3)
    np.testing.assert_allclose(render(seen), 1.0, rtol=1e-5)
    facing_down = sp.Light("area", "Key", to_world=scenes.translate(0, 0, 1), size=(4.0, 4.0),
                           radiance=(2.0, 2.0, 2.0), visible_camera=False)
    mirror = sp.Material("conductor", (0.5, 0.5, 0.5), roughness=0.0)
    reflected = _panel_scene(tmp_path / "b", mirror, lights=[facing_down], depth=3)
    np.testing.assert_allclose(render(reflected), 1.0, rtol=1e-5)


def test_camera_orientation_and_fov_axis(tmp_path):
    # Glowing squares left (-X) and up (+Y) of a black panel land left and at the top.
    left = scenes.quad((-0.3, 0, 0.01), (0.1, 0, 0), (0, 0.1, 0))
    up = scenes.quad((0, 0.3, 0.01), (0.1, 0, 0), (0, 0.1, 0))
    loaded = _panel_scene(tmp_path, sp.Material("diffuse", (0, 0, 0)), 3.0,
                          extra_shapes=[("Left", left), ("Up", up)])
    img = _render(loaded, spp=16)[..., 0]
    rows, cols = np.nonzero(img > 0.25)
    assert set(zip(rows.tolist(), cols.tolist())) >= {(4, 1), (1, 4)}
    assert img[:, 5:].max() == 0.0 and img[5:, :].max() == 0.0


def test_degenerate_triangles_are_dropped_and_change_nothing(tmp_path):
    package, meshes = scenes.cornell(res=16)
    clean = {k: sp.MeshData(m.positions, m.faces, uvs=m.uvs) for k, m in meshes.items()}
    sp.write_package(tmp_path / "clean", package, clean)
    floor = meshes["Floor"]
    pos = np.vstack([floor.positions, [[0, -1, 0], [0.5, -1, 0], [0.2, -1, 0]]])
    uvs = np.vstack([floor.uvs, np.zeros((3, 2))])
    # A repeated index, three collinear points, and a needle of zero area.
    faces = np.vstack([floor.faces, [[0, 0, 1], [4, 5, 6], [1, 1, 1]]])
    meshes["Floor"] = sp.MeshData(pos, faces, uvs=uvs)
    sp.write_package(tmp_path / "dirty", package, meshes)
    dirty, ok = load_scene(tmp_path / "dirty"), load_scene(tmp_path / "clean")
    assert dirty.dropped_triangles["Floor"] == 3 and ok.dropped_triangles["Floor"] == 0
    np.testing.assert_array_equal(_render(dirty), _render(ok))


def test_all_degenerate_shape_is_skipped(tmp_path):
    package, meshes = scenes.cornell(res=8)
    meshes["Floor"] = sp.MeshData(np.zeros((3, 3)), [[0, 1, 2]])
    sp.write_package(tmp_path / "p", package, meshes)
    loaded = load_scene(tmp_path / "p")
    assert loaded.dropped_triangles["Floor"] == 1
    assert np.isfinite(_render(loaded)).all()


def test_non_finite_vertex_names_file_and_shape(tmp_path):
    package, meshes = scenes.cornell(res=8)
    meshes["Back"].positions[0, 1] = np.nan
    sp.write_package(tmp_path / "p", package, meshes)
    with pytest.raises(sp.ScenePackageError, match=r"Back\.ply: shape 'Back': non-finite"):
        load_scene(tmp_path / "p")


@pytest.mark.parametrize("builder", sorted(scenes.ALL))
def test_every_test_scene_loads(tmp_path, builder):
    loaded = load_scene(scenes.write(tmp_path / builder, scenes.ALL[builder]))
    assert loaded.max_depth == loaded.package.max_path_length
    assert loaded.resolution == tuple(loaded.package.camera.resolution)
    assert loaded.extent > 0 and np.isfinite(loaded.extent)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3], ids=["mm", "unit", "km"])
def test_scene_is_loaded_at_unit_size(tmp_path, scale):
    package, meshes = scenes.cornell(res=8)
    for shape in package.shapes:  # off the origin, so that the centring shows
        shape.to_world = scenes.translate(5.0, 0.0, 0.0)
    package.camera.to_world = scenes.translate(5.0, 0.0, 3.6)
    package.lights[0].to_world = tuple(map(tuple, np.asarray(scenes.translate(5.0, 0.0, 0.0))
                                           @ np.asarray(scenes.CEILING_LIGHT_DOWN, float)))
    sp.write_package(tmp_path / "p", scenes.scaled(package, scale), meshes)
    loaded = load_scene(tmp_path / "p")
    boxes = [shape.bbox() for shape in loaded.mi_scene.shapes()]  # the scene's bbox has the camera
    lo = np.min([np.array(b.min) for b in boxes], 0)
    hi = np.max([np.array(b.max) for b in boxes], 0)
    assert loaded.extent == 1.0 and np.linalg.norm(hi - lo) == pytest.approx(1.0, rel=1e-5)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-5)
    assert loaded.scale == pytest.approx(1.0 / (scale * 2 * np.sqrt(3)), rel=1e-6)
    np.testing.assert_allclose(loaded.center, (5.0 * scale, 0.0, 0.0), atol=1e-9 * scale)


def _in_units(builder, s):
    """``builder``'s scene with lengths times ``s`` and point intensities times s^2: the same
    physical scene in other units (irradiance I / d^2 stays), so it must render the same image."""
    package, meshes = builder(res=16)
    scenes.scaled(package, s)
    for light in package.lights:
        light.intensity = tuple(c * s * s for c in light.intensity)
    return package, meshes


@pytest.mark.parametrize("name", ["cornell", "rough_metal", "glass_caustic"])
@pytest.mark.parametrize("scale", [1e-3, 1e3], ids=["mm", "km"])
def test_image_does_not_depend_on_units(tmp_path, name, scale):
    # Area lights, a point light with a world, glass: at unit size on load, the Mitsuba scenes
    # differ by float rounding only, so with one seed the images agree far below their noise.
    images = []
    for s in (1.0, scale):
        sp.write_package(tmp_path / str(s), *_in_units(scenes.ALL[name], s))
        images.append(_render(load_scene(tmp_path / str(s)), spp=16))
    unit, scaled = images
    assert unit.mean() > 0
    assert scaled.mean() == pytest.approx(unit.mean(), rel=2e-3)
    assert np.mean(np.abs(scaled - unit) <= 1e-3 * unit.max()) >= 0.9


def test_texture_orientation_follows_blender_uvs(tmp_path):
    # Image row 0 is the top; Blender's v points up, so texel (row 0, col 0) lands top-left.
    tex = np.zeros((2, 2, 3), np.float32)
    tex[0, 0], tex[0, 1], tex[1, 0] = (1, 0, 0), (0, 1, 0), (0, 0, 1)
    mi.Bitmap(tex).write(str(tmp_path / "t.exr"))
    material = sp.Material("diffuse", sp.Texture("textures/t.exr", "linear"))
    package = sp.ScenePackage(scenes.camera(8, z=2.0, fov=20.0), {"P": material},
                              [sp.Shape("Panel", sp.mesh_path("Panel"), "P")], [],
                              sp.World("constant", radiance=(1, 1, 1)), 2)
    sp.write_package(tmp_path / "p", package,
                     {"Panel": scenes.quad((0, 0, 0), (1, 0, 0), (0, 1, 0))},
                     textures={"textures/t.exr": tmp_path / "t.exr"})
    img = _render(load_scene(tmp_path / "p"), spp=16, depth=2)
    assert np.argmax(img[1, 1]) == 0 and np.argmax(img[1, 6]) == 1 and np.argmax(img[6, 1]) == 2


def test_envmap_rows_are_looked_up_where_blender_puts_them(tmp_path):
    # Cycles interpolates an equirectangular map's rows at v H - 0.5 (v = polar angle / pi),
    # wrapping across the poles; Mitsuba's own envmap at v (H - 1), half a texel off.
    height, width = 8, 16
    rows = np.random.default_rng(3).uniform(0.1, 2.0, height).astype(np.float32)
    mi.Bitmap(np.repeat(rows[:, None, None], width, 1).repeat(3, 2)).write(str(tmp_path / "s.exr"))
    package = sp.ScenePackage(scenes.camera(8), world=sp.World("envmap", texture="textures/s.exr"))
    sp.write_package(tmp_path / "p", package, {}, textures={"textures/s.exr": tmp_path / "s.exr"})
    environment = load_scene(tmp_path / "p").mi_scene.environment()
    theta = np.linspace(1e-3, np.pi - 1e-3, 41)
    si = dr.zeros(mi.SurfaceInteraction3f, len(theta))
    si.wi = -mi.Vector3f(np.sin(theta) * 0.6, np.cos(theta), np.sin(theta) * 0.8)  # local +Y up
    looked_up = np.asarray(environment.eval(si)[0])
    periodic = np.concatenate([rows[-1:], rows, rows[:1]])
    expected = np.interp(theta / np.pi * height - 0.5, np.arange(-1, height + 1), periodic)
    np.testing.assert_allclose(looked_up, expected, rtol=1e-4)  # float32 acos near the poles
