"""Tangent-space normal maps (a Normal Map node on a BSDF's Normal): what the exporter writes (the
material's ``normal_map``, the meshes' MikkTSpace tangents) and refuses, and a Cycles vs Mitsuba
agreement render of a diffuse and a glossy card under a strongly tilting map, with negative controls."""

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export import ExportError, export_scene  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from testing.blender_parts import area_light, camera, diffuse, mesh_object, new_scene, write_data_exr  # noqa: E402

SIZE = 16
# Cycles' bounces of the agreement scene (the package's path length): direct light and one bounce.
LENGTH = 4


def bumps_texels(tilt=0.7, waves=2):
    """(H, W, 4) Non-Color texels of a tangent-space normal map: the normal tilts by up to ``tilt``
    (tangent-plane length) along u and v in ``waves`` sine waves, encoded as (n + 1) / 2."""
    u = (np.arange(SIZE) + 0.5) / SIZE
    x = tilt * np.sin(2 * np.pi * waves * u)[None, :].repeat(SIZE, 0)
    y = tilt * np.cos(2 * np.pi * waves * u)[:, None].repeat(SIZE, 1)
    n = np.stack([x, y, np.ones_like(x)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rgba = np.ones((SIZE, SIZE, 4), np.float32)
    rgba[..., :3] = (n + 1.0) / 2.0
    return rgba


def normal_mapped(tmp_path, name, node="ShaderNodeBsdfDiffuse", strength=1.0, **inputs):
    """A material of one BSDF node whose Normal is a tangent-space Normal Map of ``bumps_texels``."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.clear()
    bsdf = tree.nodes.new(node)
    if "distribution" in bsdf.bl_rna.properties and node != "ShaderNodeBsdfPrincipled":
        bsdf.distribution = "GGX"
    for socket, value in inputs.items():
        bsdf.inputs[socket].default_value = value
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(write_data_exr(tmp_path / "bumps.exr", bumps_texels())),
                                         check_existing=True)
    texture.image.colorspace_settings.name = "Non-Color"
    normal_map = tree.nodes.new("ShaderNodeNormalMap")
    normal_map.inputs["Strength"].default_value = strength
    tree.links.new(texture.outputs["Color"], normal_map.inputs["Color"])
    tree.links.new(normal_map.outputs["Normal"], bsdf.inputs["Normal"])
    tree.links.new(bsdf.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def card(scene, name, material, x, uvs=True, smooth=False):
    """A 0.9 x 0.9 card standing in the XZ plane at ``x``, its UVs turned a quarter (u grows
    downwards, v to the left), so that a swapped or sign-flipped tangent frame shows."""
    corners = [(x - 0.45, 0.0, -0.45), (x + 0.45, 0.0, -0.45), (x + 0.45, 0.0, 0.45), (x - 0.45, 0.0, 0.45)]
    obj = mesh_object(scene, name, corners, [(0, 1, 2, 3)], material, smooth=smooth)
    if uvs:
        obj.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [1, 0, 1, 1, 0, 1, 0, 0])
    return obj


def cards_scene(tmp_path, resolution=24, behind=False):
    """A diffuse card (left) and a rough glossy card (right), both under the map, lit by one area
    light from above the camera; the camera looks along +Y.  ``behind``: both cards smooth-shaded,
    turned about Z by 180 deg (seen from their back, the glossy one now on the left), tilted 17 deg
    about X and scaled by 1.3 (the transforms the exporter allows)."""
    scene = new_scene(resolution)
    camera(scene, (0.0, -3.2, 0.0), (90.0, 0.0, 0.0), lens=40.0)
    cards = [card(scene, "Matte", normal_mapped(tmp_path, "MatteBumps", Color=(0.8, 0.6, 0.4, 1.0)), -0.5, smooth=behind),
             card(scene, "Metal", normal_mapped(tmp_path, "MetalBumps", "ShaderNodeBsdfGlossy",
                                                Color=(0.9, 0.9, 0.9, 1.0), Roughness=0.3), 0.5, smooth=behind)]
    if behind:
        for obj in cards:
            obj.rotation_euler, obj.scale = (0.3, 0.0, np.pi), (1.3, 1.3, 1.3)
    area_light(scene, "Lamp", (0.0, -1.6, 1.4), 60.0, 1.0, rotation_deg=(50.0, 0.0, 0.0))
    return scene


def export(scene, tmp_path):
    return export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg", LENGTH)


# ---- the exporter ------------------------------------------------------------------------------
@pytest.mark.parametrize("node, inputs, kind", [
    ("ShaderNodeBsdfDiffuse", {}, "diffuse"), ("ShaderNodeBsdfGlossy", {"Roughness": 0.3}, "conductor"),
    ("ShaderNodeBsdfGlass", {"Roughness": 0.0}, "dielectric"),
    ("ShaderNodeBsdfPrincipled", {"Specular IOR Level": 0.0}, "diffuse")])
def test_a_normal_map_is_exported_on_the_material(tmp_path, node, inputs, kind):
    new_scene(8)
    textures = {}
    material = gather_material(normal_mapped(tmp_path, "M", node, strength=0.6, **inputs), textures)
    assert material.type == kind and material.normal_map.strength == pytest.approx(0.6)
    assert material.normal_map.texture.colorspace == "linear" and material.normal_map.texture.path in textures
    assert material.normal_mapped() and material.textured()


def test_the_package_carries_the_tangents_and_loads_them_back(tmp_path):
    scene = cards_scene(tmp_path, 8)
    package = sp.load_package(export(scene, tmp_path))
    assert package.materials["MatteBumps"].normal_map.strength == 1.0
    from trainer.render.geometry import world_mesh
    mesh, _ = world_mesh(package.root / package.shapes[0].mesh, package.shapes[0])
    # The UVs turn a quarter: u grows downwards, so MikkTSpace's tangent (the direction of growing u) is -Z.
    assert mesh.tangents is not None and mesh.tangents.shape == (len(mesh.positions), 4)
    np.testing.assert_allclose(mesh.tangents[:, :3], np.tile([0.0, 0.0, -1.0], (len(mesh.positions), 1)), atol=1e-6)
    assert set(np.abs(mesh.tangents[:, 3])) == {1.0}
    data = json.loads((package.root / "scene.json").read_text())
    assert data["version"] == sp.VERSION == 13


def test_a_package_of_version_12_without_normal_maps_still_loads(tmp_path):
    scene = new_scene(8)
    card(scene, "Plain", bpy.data.materials.new("Plain"), 0.0)
    camera(scene, (0.0, -3.0, 0.0), (90.0, 0.0, 0.0))
    path = export(scene, tmp_path)
    data = json.loads((path / "scene.json").read_text())
    data["version"] = 12
    (path / "scene.json").write_text(json.dumps(data))
    assert sp.load_package(path).materials["Plain"].normal_map is None


def _wire(material, idname, output="Normal"):
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if "Normal" in n.inputs and n.bl_idname.startswith("ShaderNodeBsdf"))
    node = tree.nodes.new(idname)
    tree.links.new(node.outputs[output], bsdf.inputs["Normal"])
    return node


def _object_space(material):
    material.node_tree.nodes["Normal Map"].space = "OBJECT"


def _linked_strength(material):
    tree = material.node_tree
    tree.links.new(tree.nodes.new("ShaderNodeValue").outputs[0], tree.nodes["Normal Map"].inputs["Strength"])


def _bump(material):
    _wire(material, "ShaderNodeBump")


def _unlinked_color(material):
    tree = material.node_tree
    tree.links.remove(tree.nodes["Normal Map"].inputs["Color"].links[0])


def _principled_specular(material):
    material.node_tree.nodes["Principled BSDF"].inputs["Specular IOR Level"].default_value = 0.5


def _correction_off(material):
    material.cycles.use_bump_map_correction = False


@pytest.mark.parametrize("node, change, reason", [
    ("ShaderNodeBsdfDiffuse", _object_space, "space OBJECT"),
    ("ShaderNodeBsdfDiffuse", _linked_strength, "Strength linked"),
    ("ShaderNodeBsdfDiffuse", _bump, "Bump node 'Bump'"),
    ("ShaderNodeBsdfDiffuse", _unlinked_color, "Color not driven by an Image Texture"),
    ("ShaderNodeBsdfPrincipled", _principled_specular, "normal map and becomes a 'principled' material"),
    ("ShaderNodeBsdfDiffuse", _correction_off, "Bump Map Correction off"),
])
def test_normal_maps_it_cannot_reproduce_are_refused(tmp_path, node, change, reason):
    new_scene(8)
    material = normal_mapped(tmp_path, "M", node, **({"Specular IOR Level": 0.0} if "Principled" in node else {}))
    gather_material(material, {})   # negative control: exported before the change
    change(material)
    with pytest.raises(Unsupported, match=reason):
        gather_material(material, {})


def test_a_coat_normal_stays_refused(tmp_path):
    new_scene(8)
    material = normal_mapped(tmp_path, "M", "ShaderNodeBsdfPrincipled", **{"Specular IOR Level": 0.0})
    tree = material.node_tree
    tree.links.remove(tree.nodes["Principled BSDF"].inputs["Normal"].links[0])
    bsdf = tree.nodes["Principled BSDF"]
    bsdf.inputs["Coat Weight"].default_value, bsdf.inputs["Coat Roughness"].default_value = 0.5, 0.2
    gather_material(material, {})
    tree.links.new(tree.nodes["Normal Map"].outputs["Normal"], bsdf.inputs["Coat Normal"])
    with pytest.raises(Unsupported, match="Coat Normal linked"):
        gather_material(material, {})


def test_scene_problems_are_listed_together(tmp_path):
    """A mesh without UVs, a non-uniformly scaled object, a named UV map that is not the render one
    and an n-gon (no tangents): one ExportError naming each; the plain scene (negative control) exports."""
    scene = cards_scene(tmp_path, 8)
    export(scene, tmp_path)
    bare = card(scene, "Bare", bpy.data.materials["MatteBumps"], 1.5, uvs=False)
    bpy.data.objects["Metal"].scale = (1.0, 1.0, 2.0)
    other = bpy.data.materials["MatteBumps"].copy()
    other.node_tree.nodes["Normal Map"].uv_map = "Elsewhere"
    card(scene, "Named", other, -1.5)
    pentagon = mesh_object(scene, "Pentagon", [(np.cos(a), 0.5, np.sin(a)) for a in np.arange(5) * 2 * np.pi / 5],
                           [tuple(range(5))], bpy.data.materials["MatteBumps"])
    pentagon.data.uv_layers.new(name="UVMap")
    with pytest.raises(ExportError) as error:
        export(scene, tmp_path / "again")
    message = str(error.value)
    assert "4 problem(s)" in message and bare.name in message and "triangulate its n-gons" in message
    assert "textured but the mesh has no UV map" in message
    assert "scaled non-uniformly" in message and "UV map(s) Elsewhere" in message


# ---- Cycles against Mitsuba --------------------------------------------------------------------
def flat(material):
    material.pop("normal_map")


def test_normal_mapped_cards_agree_with_cycles_and_without_the_map_do_not(tmp_path):
    # judge's FALSE_FAILURE (1e-4, testing/agreement.py): pure noise fails with probability <= 1e-4
    # (Bonferroni over the 9 regions + image, 3 channels).  Negative controls at the same samples and
    # seeds: the map dropped, and Mitsuba's image 10% brighter, must each fail.
    cycles, mitsuba = render_both(cards_scene(tmp_path), tmp_path, 6, 32, 256, LENGTH)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    brighter = judge(cycles, (mitsuba[0] * 1.1, mitsuba[1] * 1.21, mitsuba[2]))
    assert not brighter["agree"], summary(brighter)
    scene_json = tmp_path / "pkg" / "scene.json"
    data = json.loads(scene_json.read_text())
    for name in ("MatteBumps", "MetalBumps"):
        flat(data["materials"][name])
    scene_json.write_text(json.dumps(data))
    unmapped = judge(cycles, tagged_path(tmp_path / "pkg", 256))
    assert not unmapped["agree"], summary(unmapped)


def glass_scene(tmp_path, roughness, resolution=32):
    """A Glass card (IOR 1.5) under the map in front of a grey wall, lit by the cards' area light."""
    scene = new_scene(resolution)
    camera(scene, (0.0, -3.2, 0.0), (90.0, 0.0, 0.0), lens=40.0)
    card(scene, "Pane", normal_mapped(tmp_path, "GlassBumps", "ShaderNodeBsdfGlass", Roughness=roughness, IOR=1.5), 0.0)
    mesh_object(scene, "Wall", [(-2, 1.0, -2), (2, 1.0, -2), (2, 1.0, 2), (-2, 1.0, 2)], [(0, 1, 2, 3)],
                diffuse("Wall", (0.7, 0.7, 0.7)))
    area_light(scene, "Lamp", (0.0, -1.6, 1.4), 60.0, 1.0, rotation_deg=(50.0, 0.0, 0.0))
    return scene


@pytest.mark.parametrize("roughness", [0.0, 0.2])
def test_a_normal_mapped_glass_card_agrees_and_without_the_map_does_not(tmp_path, roughness):
    # judge's FALSE_FAILURE 1e-4 (testing/agreement.py).  Smooth glass: delta lobes in the lifted
    # frame; rough: the microfacet closure.  Seen at these fixed samples and seeds: |z| 2.0 and 2.1
    # (limits 5.7, 4.8), the map dropped 23 and 24.  Converged (6 x 1024 vs 16384 spp): the card's
    # region 0.9962 and 1.0004 of Mitsuba, max |z| 2.3 and 1.8.
    cycles, mitsuba = render_both(glass_scene(tmp_path, roughness), tmp_path, 6, 128, 2048, 6)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    scene_json = tmp_path / "pkg" / "scene.json"
    data = json.loads(scene_json.read_text())
    flat(data["materials"]["GlassBumps"])
    scene_json.write_text(json.dumps(data))
    unmapped = judge(cycles, tagged_path(tmp_path / "pkg", 2048))
    assert not unmapped["agree"], summary(unmapped)


def test_tagged_classes_sum_to_the_total_and_sppm_sees_the_map(tmp_path):
    """On the cards' package: the tagged path tracer's per-class images sum to its total (float
    rounding), its letters are L, D and E only (the rough glossy lobe keeps its non-delta flag: no S), and
    SPPM (8 iterations of 20k photons, gathering through the plugin's ``eval``, its photons bouncing
    with the adjoint weight) stays within 15% of it on the diffuse card: a check against gross errors
    only.  Measured (256 iterations): SPPM / path 0.917 on that card with the map and 0.915 without
    (SPPM's own edge bias on a small card at 16 px), 1.02 on the glossy card (0.97 without), which
    converges too slowly to assert at a test's budget (1.33 at 64 iterations)."""
    from trainer.render.mitsuba.scene import load_scene
    from trainer.render.mitsuba.sppm import SPPM
    from trainer.render.mitsuba.tagged_path import TaggedPath
    loaded = load_scene(export(cards_scene(tmp_path, 16), tmp_path))
    path = TaggedPath(loaded, 7, spp_per_pass=64)
    path.step()
    result = path.result()
    total = np.stack([result[c] for c in "RGB"], -1)
    classes = {key.split(".")[1] for key in result if key.startswith("class.")}
    summed = sum(np.stack([result[f"class.{name}.{c}"] for c in "RGB"], -1) for name in classes)
    np.testing.assert_allclose(summed, total, rtol=1e-5, atol=1e-6 * total.max())
    assert classes and all(set(name) <= set("LDE") for name in classes), classes
    sppm = SPPM(loaded, seed=3, photons_per_iter=20000)
    for _ in range(8):
        sppm.step()
    matte = np.s_[:, : total.shape[1] // 2]
    sppm_mean = np.stack([sppm.result()[c] for c in "RGB"], -1)[matte].mean(axis=(0, 1))
    np.testing.assert_allclose(sppm_mean, total[matte].mean(axis=(0, 1)), rtol=0.15)


def test_the_lifted_normal_reflects_just_above_the_surface():
    """``ensure_valid_specular_reflection``: a normal whose mirror direction is valid is kept; one
    whose mirror direction dips below the threshold min(0.9 wi.ng, 0.01) is replaced by a unit
    normal in the plane of n and ng whose mirror direction lies on the threshold (Cycles' root)."""
    import mitsuba as mi
    from trainer.render.mitsuba import normalmap
    rng = np.random.default_rng(5)
    count = 2000
    wi = rng.normal(size=(count, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    n = rng.normal(size=(count, 3))
    n[:, 2] = np.abs(n[:, 2]) * 0.3   # many tilted far enough to reflect below the surface
    wi, n = (v / np.linalg.norm(v, axis=1, keepdims=True) for v in (wi, n))
    ng = mi.Vector3f(0.0, 0.0, 1.0)
    lifted = normalmap.ensure_valid_specular_reflection(ng, mi.Vector3f(wi.T), mi.Vector3f(n.T))
    lifted = np.array(lifted).T
    reflect = lambda m: 2 * np.einsum("ij,ij->i", m, wi)[:, None] * m - wi   # noqa: E731
    threshold = np.minimum(0.9 * wi[:, 2], 0.01)
    valid = reflect(n)[:, 2] >= threshold
    assert 0 < valid.sum() < count
    np.testing.assert_allclose(lifted[valid], n[valid], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(lifted, axis=1), 1.0, atol=1e-5)
    # float32: the root's b^2 - 4ac cancels at grazing angles (2.4e-4 seen in 2000)
    np.testing.assert_allclose(reflect(lifted)[~valid, 2], threshold[~valid], atol=1e-3)
    coplanar = np.einsum("ij,ij->i", np.cross(n[~valid], [0.0, 0.0, 1.0]), lifted[~valid])
    np.testing.assert_allclose(coplanar, 0.0, atol=1e-5)
    assert np.isfinite(lifted).all()
