"""Image colour spaces Cycles converts through OpenColorIO, and Closest interpolation
(``addon/export/textures.py``: ``scene_linear_matrix``, ``_baked_texels``; the ``matrix`` and
``interpolation`` of ``autoblend_image``).

A linear space of other primaries in a float32 file is a 3x3 matrix after the lookup: the matrix is
checked against Blender's own conversion of known colours (``mathutils.Color`` where it has one).
A display or log space, and a matrix space in any other file (Cycles' half floats), is baked to a
linear EXR.  One small render of both, with Closest interpolation on one of
them, agrees between Cycles and Mitsuba, and with the matrix, the bake or Closest left out it does not.  How closely
each space matches Cycles' own texels (half floats included) is ``tests/measure_colorspace.py``'s.
"""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import mathutils  # noqa: E402  (importable only once bpy is)

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
from addon.core import scene_package as sp  # noqa: E402
from addon.cycles import render_cycles  # noqa: E402
from addon.export import textures as texture_export  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from addon.export.textures import scene_linear_matrix  # noqa: E402
from testing.agreement import from_runs, judge, render_mitsuba, summary, tagged_path  # noqa: E402
from testing.blender_parts import mesh_object, new_scene, world_color  # noqa: E402
from trainer.data.exr import read_exr, rgb  # noqa: E402
from trainer.render.mitsuba import scene as mitsuba_scene  # noqa: E402  (registers autoblend_image)
from trainer.render.mitsuba.image_texture import bilinear, encoded_texels, nearest, srgb_to_linear  # noqa: E402

RNG = np.random.default_rng(11)
MATRIX_SPACES = ("ACES2065-1", "ACEScg", "Linear CIE-XYZ D65", "Linear CIE-XYZ E", "Linear DCI-P3 D65",
                 "Linear FilmLight E-Gamut", "Linear Rec.2020")
BAKED_SPACES = ("AgX Base sRGB", "Filmic sRGB", "Display P3", "ACEScc", "Rec.1886")
# Blender's own conversions to scene linear, where mathutils has one.
MATHUTILS = {"ACEScg": "from_acescg_to_scene_linear", "ACES2065-1": "from_aces_to_scene_linear",
             "Linear Rec.2020": "from_rec2020_linear_to_scene_linear",
             "Linear CIE-XYZ D65": "from_xyz_d65_to_scene_linear"}


@pytest.mark.parametrize("space", MATRIX_SPACES)
def test_matrix_is_blenders_conversion(space):
    matrix = np.array(scene_linear_matrix(space))
    colours = np.concatenate([RNG.uniform(0.0, 1.0, (20, 3)), [[3.0, 0.02, 0.5], [0.001, 0.0, 0.0002]]])
    # Within float32 rounding of the inputs' size (up to 3): mathutils composes its matrices in its own
    # order (2e-6 relative to the input seen).
    tolerance = {"rtol": 1e-6, "atol": 1e-5}
    np.testing.assert_allclose(colours @ matrix.T, texture_export.to_scene_linear(colours[None], space)[0], **tolerance)
    if space in MATHUTILS:
        blender = [tuple(getattr(mathutils.Color(c), MATHUTILS[space])()) for c in colours]
        np.testing.assert_allclose(colours @ matrix.T, blender, **tolerance)


def test_display_and_log_spaces_are_not_matrices():
    assert scene_linear_matrix("Linear Rec.709") == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    for space in BAKED_SPACES:
        assert scene_linear_matrix(space) is None, space


def test_cycles_half_rounds_toward_zero():
    values = np.array([1.0, 1.0 + 2 ** -11, -(1.0 + 3 * 2 ** -11), 3e-6, 1e6, -1e6, 0.0], np.float32)
    np.testing.assert_array_equal(texture_export.cycles_half(values),
                                  [1.0, 1.0, -(1.0 + 2 ** -10), 50 * 2 ** -24, 65504.0, -65504.0, 0.0])


# ---- The exporter -----------------------------------------------------------------------------
def _textured(path, space, interpolation="Linear", emission=False):
    """A material whose Diffuse BSDF (or Emission) colour is the image at ``path`` in ``space``."""
    material = bpy.data.materials.new(f"{space} {interpolation}")
    tree = material.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path), check_existing=False)
    texture.image.colorspace_settings.name = space
    texture.interpolation = interpolation
    shader = tree.nodes.new("ShaderNodeEmission" if emission else "ShaderNodeBsdfDiffuse")
    tree.links.new(texture.outputs["Color"], shader.inputs["Color"])
    tree.links.new(shader.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def _png(path, texels):
    mi.Bitmap(np.asarray(texels, np.uint8), pixel_format=mi.Bitmap.PixelFormat.RGB).write(str(path))
    return path


def _exr(path, texels):
    """A float32 EXR of (H, W, 3) ``texels``, top row first."""
    mi.Bitmap(np.asarray(texels, np.float32), pixel_format=mi.Bitmap.PixelFormat.RGB).write(str(path))
    return path


def test_export_of_each_kind_of_colour_space(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    stored = RNG.integers(0, 256, (3, 4, 3))
    path, exr = _png(tmp_path / "t.png", stored), _exr(tmp_path / "t.exr", stored / 255.0)
    # A linear space of other primaries in a float32 file: the file and its matrix.
    textures = {}
    texture = gather_material(_textured(exr, "ACEScg", "Closest"), textures).color
    assert (texture.colorspace, texture.interpolation) == ("linear", "closest")
    assert texture.matrix == scene_linear_matrix("ACEScg") and textures == {texture.path: str(exr)}
    # A display space, and a matrix space in an 8-bit file (Cycles' half floats): baked.
    for space in ("AgX Base sRGB", "ACEScg"):
        textures = {}
        material = _textured(path, space)
        baked = gather_material(material, textures).color
        assert (baked.colorspace, baked.matrix) == ("linear", None) and baked.path.endswith(".linear.exr")
        # The baked file holds Cycles' texels, top row first; a second material using it bakes nothing new.
        want = texture_export._baked_texels(material.node_tree.nodes["Image Texture"].image)[::-1]
        np.testing.assert_array_equal(encoded_texels(textures[baked.path]), want)
        assert gather_material(material, textures).color == baked and len(textures) == 1
    # The 8-bit ACEScg bake: the matrix times the texels, within Cycles' half floats (a rounded input
    # through a matrix of row sums ~2.4, a truncated output).
    np.testing.assert_allclose(want, stored / 255.0 @ np.array(scene_linear_matrix("ACEScg")).T, atol=1.5e-3)
    for space, interpolation, match in (("Rec.2100-PQ", "Linear", "2.03x brighter"),
                                        ("ACEScg", "Cubic", "interpolation Cubic; Linear or Closest")):
        with pytest.raises(Unsupported, match=match):
            gather_material(_textured(path, space, interpolation), {})


def test_package_keeps_the_matrix_and_interpolation(tmp_path):
    (tmp_path / "textures").mkdir()
    (tmp_path / "textures" / "t.png").write_bytes(b"")
    matrix = scene_linear_matrix("ACEScg")
    texture = sp.Texture("textures/t.png", "srgb", matrix, "closest")
    package = sp.ScenePackage(sp.Camera(sp.IDENTITY, 40.0, (4, 4)), materials={"M": sp.Material("diffuse", texture)})
    data = sp.to_dict(package)["materials"]["M"]["color"]
    assert data["matrix"] == [list(row) for row in matrix] and data["interpolation"] == "closest"
    assert sp.to_dict(sp.ScenePackage(sp.Camera(sp.IDENTITY, 40.0, (4, 4)), materials={
        "M": sp.Material("diffuse", sp.Texture("textures/t.png"))}))["materials"]["M"]["color"] == {
        "texture": "textures/t.png", "colorspace": "srgb"}   # the defaults as version 9 wrote them
    reader = sp._Reader(tmp_path, "scene.json")
    assert reader.color(data, "M.color") == texture
    for bad, message in (({**data, "matrix": [[1, 0, 0], [0, 1, 0]]}, "list of 3"),
                         ({**data, "interpolation": "cubic"}, "interpolation")):
        with pytest.raises(sp.ScenePackageError, match=message):
            reader.color(bad, "M.color")


# ---- autoblend_image ----------------------------------------------------------------------------
@pytest.mark.parametrize("colorspace", ["srgb", "linear"])
def test_closest_lookup_and_matrix(tmp_path, colorspace):
    stored = RNG.integers(0, 256, (5, 7, 3))
    path = _png(tmp_path / "t.png", stored)
    matrix = np.array(scene_linear_matrix("Linear Rec.2020"))
    rows = np.eye(4)
    rows[:3, :3] = matrix
    # Cell interiors, wrapped and negative coordinates (texel borders are Cycles' own rounding).
    u, v = RNG.uniform(-2, 3, 300), RNG.uniform(-2, 3, 300)
    si = dr.zeros(mi.SurfaceInteraction3f, len(u))
    si.uv = mi.Point2f(u, v)
    texels = stored / 255.0
    decode = srgb_to_linear if colorspace == "srgb" else (lambda c: c)
    for interpolation, lookup in (("closest", nearest), ("linear", bilinear)):
        texture = mi.load_dict({"type": "autoblend_image", "filename": str(path), "colorspace": colorspace,
                                "interpolation": interpolation, "matrix": mi.ScalarTransform4f(rows)})
        want = decode(lookup(texels, u, v)) @ matrix.T
        np.testing.assert_allclose(np.array(texture.eval(si)).T, want, rtol=2e-5, atol=2e-6)
        if interpolation == "closest":
            # Cycles' closest texel, rows from the bottom at Blender's v = 1 - v: the same texel.
            i, j = np.floor(u * 7).astype(int) % 7, np.floor((1 - v) * 5).astype(int) % 5
            np.testing.assert_array_equal(lookup(texels, u, v), texels[::-1][j, i])
            mean = (decode(texels) @ matrix.T).mean(axis=(0, 1)) @ [0.212671, 0.715160, 0.072169]
            assert texture.mean() == pytest.approx(mean, rel=1e-5)


# ---- Cycles against Mitsuba ------------------------------------------------------------------
# testing/agreement.py's judge: false failure 1e-4 (Student-t limits, Bonferroni over the 8x8
# regions, the image and the channels).  Little work: every pixel is a texel's albedo under a white
# world, whose noise is that of Cycles' world sampling alone.
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 16, 6, 8, 64, 3
# ACEScg and Filmic sRGB texels (in 255ths) whose Rec.709 albedo is positive and below 1.
ACESCG = np.array([[[128, 77, 26], [64, 89, 140]], [[90, 140, 40], [150, 150, 150]]])
FILMIC = np.array([[[170, 90, 40], [60, 120, 170]], [[120, 160, 60], [140, 140, 140]]])


def colour_space_scene(tmp_dir):
    """Two quads filling an orthographic view under a white world: a 2x2 ACEScg float EXR (its
    matrix) with Closest interpolation and a 2x2 Filmic sRGB 8-bit PNG (baked) with Linear
    interpolation, each magnified to 8x16 px."""
    scene = new_scene(RESOLUTION)
    world_color(scene, (1.0, 1.0, 1.0))
    files = {"acescg": _exr(tmp_dir / "acescg.exr", ACESCG / 255.0), "filmic": _png(tmp_dir / "filmic.png", FILMIC)}
    for x, name, space, interpolation in ((0.0, "acescg", "ACEScg", "Closest"),
                                          (1.0, "filmic", "Filmic sRGB", "Linear")):
        material = _textured(files[name], space, interpolation)
        quad = mesh_object(scene, name, [(x, 0, 0), (x + 1, 0, 0), (x + 1, 2, 0), (x, 2, 0)], [(0, 1, 2, 3)],
                           material)
        quad.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    camera = bpy.data.cameras.new("Camera")
    camera.type, camera.ortho_scale = "ORTHO", 2.0
    scene.camera = bpy.data.objects.new("Camera", camera)
    scene.camera.location = (1.0, 1.0, 1.0)
    scene.collection.objects.link(scene.camera)
    return scene


def _loader_changed(change):
    """The loader's ``_color`` with ``change(texture)`` applied to every package texture first."""
    def color(value, root):
        return COLOR(change(value) if isinstance(value, sp.Texture) else value, root)
    return color


COLOR = mitsuba_scene._color
# Negative controls: the matrix left out (ACEScg read as Rec.709), Closest read as Linear, the
# Filmic sRGB file read as an sRGB image instead of its baked texels.
CONTROLS = {
    "matrix left out": lambda t, tmp: sp.Texture(t.path, t.colorspace, None, t.interpolation),
    "closest as linear": lambda t, tmp: sp.Texture(t.path, t.colorspace, t.matrix, "linear"),
    "not baked": lambda t, tmp: sp.Texture(str(tmp / "filmic.png"), "srgb") if t.path.endswith(".linear.exr") else t,
}


def test_colour_spaces_agree_and_each_step_is_needed(tmp_path, monkeypatch):
    scene = colour_space_scene(tmp_path)
    mitsuba = render_mitsuba(scene, tmp_path, MITSUBA_SPP, LENGTH)
    runs = []
    for seed in range(RUNS):
        render_cycles(scene, tmp_path / f"c{seed}.exr", samples=CYCLES_SPP, seed=seed, max_path_length=LENGTH)
        runs.append(rgb(read_exr(tmp_path / f"c{seed}.exr")))
    cycles = from_runs(runs)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    for name, change in CONTROLS.items():
        monkeypatch.setattr(mitsuba_scene, "_color", _loader_changed(lambda t: change(t, tmp_path)))
        judged = judge(cycles, tagged_path(tmp_path / "pkg", MITSUBA_SPP))
        assert not judged["agree"], f"{name}: {summary(judged)}"
