"""Scene package: round trip, atomic writing, PLY output, and every validation error."""

import json
import math
import pathlib

import numpy as np
import pytest
import trimesh

from addon.core import scene_package as sp
from testing import packages as scenes


@pytest.fixture
def package_dir(tmp_path):
    return scenes.write(tmp_path / "pkg", scenes.glass_caustic)


def test_round_trip_keeps_every_field(tmp_path):
    package, meshes = scenes.glass_caustic()
    package.world = sp.World("constant", radiance=(0.1, 0.2, 0.3))
    package.lights.append(sp.Light("spot", "Spot", to_world=scenes.translate(0, 0.5, 0),
                                   intensity=(2, 2, 2), cutoff_deg=40.0, beam_width_deg=30.0))
    package.lights.append(sp.Light("point", "Bulb", position=(0.1, 0.2, 0.3), intensity=(1, 2, 3)))
    package.lights.append(sp.Light("sun", "Sun", direction=(0.6, 0.0, -0.8), irradiance=(3, 2, 1), angle_deg=2.0))
    package.camera.crop, package.camera.type, package.camera.ortho_scale = (1, 2, 10, 20), "orthographic", 2.5
    sp.write_package(tmp_path / "p", package, meshes)
    back = sp.load_package(tmp_path / "p")
    assert back.root == tmp_path / "p"
    back.root = package.root = None
    assert sp.to_dict(back) == sp.to_dict(package)
    assert back.materials["Glass"].ior == 1.5 and back.lights[-2].intensity == (1.0, 2.0, 3.0)
    assert back.lights[-1].irradiance == (3.0, 2.0, 1.0) and back.camera.crop == (1, 2, 10, 20)


def test_ply_round_trip_through_trimesh(tmp_path):
    rng = np.random.default_rng(0)
    pos, nrm, uv = rng.random((5, 3)), rng.random((5, 3)), rng.random((5, 2))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    sp.write_ply(tmp_path / "m.ply", pos, faces, nrm, uv)
    mesh = trimesh.load(tmp_path / "m.ply", process=False, force="mesh")
    raw = mesh.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(mesh.vertices, pos.astype(np.float32))
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_allclose(np.stack([raw["nx"], raw["ny"], raw["nz"]], 1), nrm, rtol=1e-6)
    np.testing.assert_allclose(np.stack([raw["u"], raw["v"]], 1), uv, rtol=1e-6)
    assert not list(tmp_path.glob(".*"))


@pytest.mark.parametrize("faces, normals, message", [
    ([[0, 1, 5]], None, "out of range"),
    ([[0, 1, 2]], np.ones((2, 3)), "rows for 3 vertices"),
])
def test_ply_writer_refuses_inconsistent_meshes(tmp_path, faces, normals, message):
    with pytest.raises(sp.ScenePackageError, match=message):
        sp.write_ply(tmp_path / "bad.ply", np.eye(3), faces, normals)


def test_empty_ply(tmp_path):
    sp.write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    assert len(trimesh.load(tmp_path / "e.ply", process=False, force="mesh").faces) == 0


def test_rewrite_replaces_and_a_failed_write_keeps_the_old_package(tmp_path):
    target = scenes.write(tmp_path / "pkg", scenes.cornell)
    scenes.write(target, scenes.glass_caustic)
    assert "Ball" in [s.name for s in sp.load_package(target).shapes]
    package, meshes = scenes.cornell()
    package.camera.fov_deg = math.nan
    with pytest.raises(sp.ScenePackageError, match="camera.fov_deg"):
        sp.write_package(target, package, meshes)
    assert "Ball" in [s.name for s in sp.load_package(target).shapes]
    assert [p.name for p in tmp_path.iterdir()] == ["pkg"]


def test_mesh_names_are_sanitised_and_collisions_refused(tmp_path):
    assert sp.mesh_path("a/b c") == "meshes/a_b_c.ply"
    package, _ = scenes.empty()
    quad = scenes.quad((0, 0, 0), (1, 0, 0), (0, 1, 0))
    with pytest.raises(sp.ScenePackageError, match="both map to"):
        sp.write_package(tmp_path / "p", package, {"a b": quad, "a_b": quad})


def _edit(package_dir, change):
    path = package_dir / sp.SCENE_FILE
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _set(*keys_value):
    *keys, value = keys_value

    def change(data):
        for k in keys[:-1]:
            data = data[k]
        data[keys[-1]] = value
    return change


SINGULAR = [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
BAD_CASES = {
    "version": (_set("version", sp.VERSION + 1), "unsupported version"),
    "format": (_set("format", "other"), "format"),
    "unknown top key": (_set("extra", 1), "top level: unknown key"),
    "unknown material key": (_set("materials", "Glass", "sheen", 1), "material 'Glass'"),
    "material type": (_set("materials", "Glass", {"type": "sheen"}),
                      "material 'Glass': unsupported material type 'sheen' .*used by "
                      "shape 'Ball'"),
    "ior 1": (_set("materials", "Glass", "ior", 1.0), "material 'Glass'.ior"),
    "roughness": (_set("materials", "Glass", "roughness", 2.0), "'Glass'.roughness"),
    "unknown material": (_set("shapes", 0, "material", "Nope"), "shape 'Floor'"),
    "missing mesh": (_set("shapes", 0, "mesh", "meshes/none.ply"), "missing file"),
    "escaping path": (_set("shapes", 0, "mesh", "../x.ply"), "stay inside"),
    "nan transform": (_set("shapes", 0, "to_world", [[math.nan] * 4] * 4), "shape 'Floor'"),
    "singular transform": (_set("shapes", 0, "to_world", SINGULAR), "singular"),
    "zero-area light": (_set("lights", 0, "size", [0.0, 0.5]), "light 'Key': zero-area"),
    "light shape": (_set("lights", 0, "shape", "sphere"), "light 'Key'.shape"),
    "negative radiance": (_set("lights", 0, "radiance", [1, -1, 1]), "light 'Key'.radiance"),
    "visible_camera": (_set("lights", 0, "visible_camera", "no"), "light 'Key'.visible_camera"),
    "fov": (_set("camera", "fov_deg", 180), "camera.fov_deg"),
    "resolution": (_set("camera", "resolution", [0, 4]), "camera.resolution"),
    "crop outside": (_set("camera", "crop", [30, 0, 4, 4]), "camera.crop"),
    "empty crop": (_set("camera", "crop", [0, 0, 0, 4]), "camera.crop"),
    "camera type": (_set("camera", "type", "panoramic"), "camera.type"),
    "ortho scale": (lambda d: d["camera"].update(type="orthographic", ortho_scale=0.0), "camera.ortho_scale"),
    "sun direction": (lambda d: d["lights"].append({"type": "sun", "name": "Sun", "direction": [0, 0, -2],
                                                     "irradiance": [1, 1, 1], "angle_deg": 0.5}),
                      "light 'Sun'.direction"),
    "sun angle": (lambda d: d["lights"].append({"type": "sun", "name": "Sun", "direction": [0, 0, -1],
                                                 "irradiance": [1, 1, 1], "angle_deg": 180}), "light 'Sun'.angle_deg"),
    "filter": (_set("film", "filter", "gaussian"), "box filter"),
    "path length": (_set("render", "max_path_length", 0), "max_path_length"),
    "world": (_set("world", {"type": "sky"}), "world.type"),
    "duplicate shape": (lambda d: d["shapes"].append(d["shapes"][0]), "duplicate shape"),
}


@pytest.mark.parametrize("case", BAD_CASES, ids=list(BAD_CASES))
def test_validation_errors_name_file_and_entry(package_dir, case):
    change, message = BAD_CASES[case]
    _edit(package_dir, change)
    with pytest.raises(sp.ScenePackageError, match=message) as err:
        sp.load_package(package_dir)
    assert str(package_dir / sp.SCENE_FILE) in str(err.value)


def test_version_1_package_loads_with_lights_seen_by_the_camera(package_dir):
    """Version 1 had no ``visible_camera``: its lights are visible, as Mitsuba drew them then."""
    def version_1(data):
        data["version"] = 1
        for light in data["lights"]:
            light.pop("visible_camera")
    _edit(package_dir, version_1)
    assert [light.visible_camera for light in sp.load_package(package_dir).lights] == [True]


def test_unreadable_or_absent_description(tmp_path):
    with pytest.raises(sp.ScenePackageError, match="not a scene package"):
        sp.load_package(tmp_path)
    (tmp_path / sp.SCENE_FILE).write_text("{nope")
    with pytest.raises(sp.ScenePackageError, match="cannot read JSON"):
        sp.load_package(tmp_path)


def test_smooth_threshold_on_alpha():
    edge = math.sqrt(sp.SMOOTH_ALPHA)
    assert sp.Material("conductor", roughness=edge * 0.99).alpha() == 0.0
    assert sp.Material("conductor", roughness=edge * 1.01).alpha() == pytest.approx(
        (edge * 1.01) ** 2)


def test_light_area_follows_transform_and_shape():
    light = sp.Light("area", "L", to_world=np.diag([2.0, 3.0, 1.0, 1.0]), size=(0.5, 0.5))
    assert light.area() == pytest.approx(6 * 0.25)
    disk = sp.Light("area", "D", shape="disk", size=(2.0,))
    assert disk.area() == pytest.approx(math.pi)


def test_package_is_importable_without_trainer_modules():
    source = pathlib.Path(sp.__file__).read_text()
    imports = {line.split()[1] for line in source.splitlines()
               if line.startswith(("import ", "from "))}
    assert imports <= {"json", "math", "os", "pathlib", "re", "shutil", "tempfile",
                       "dataclasses", "numpy", ".atomic"}  # .atomic: addon/core, stdlib only
