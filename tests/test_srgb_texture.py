"""Image textures looked up as Cycles does (``trainer/render/mitsuba/image_texture.py``): an sRGB
image's stored texels are interpolated and then decoded, a linear one's interpolated as stored.

The plugin is checked exactly against a numpy lookup written here the way Cycles writes it (rows
counted from the bottom, Blender's ``v``); the agreement render of a magnified 8x8 checker, where
interpolating before or after the decode differs by several percent, checks the loader uses it,
and a negative control shows Mitsuba's own ``bitmap`` (decode, then interpolate) fails there.
"""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
from addon.cycles import render_cycles  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing.agreement import from_runs, judge, render_mitsuba, summary, tagged_path  # noqa: E402
from testing.blender_parts import cornell_box, mesh_object, new_scene, write_image  # noqa: E402
from trainer.data.exr import read_exr, rgb  # noqa: E402
from trainer.render.mitsuba import scene as mitsuba_scene  # noqa: E402  (registers autoblend_image)

CHECKER = 8
# A texture as a file stores it: (H, W, 3) in [0, 1], row 0 at the top.
RNG = np.random.default_rng(5)
TEXELS = RNG.integers(0, 256, (5, 7, 3))


def _cycles_lookup(encoded, u_blender, v_blender, srgb):
    """Cycles' ``interp_linear`` (Repeat) of bottom-up rows, then ``color_srgb_to_linear``."""
    rows = encoded[::-1]
    height, width = rows.shape[:2]
    x, y = u_blender * width - 0.5, v_blender * height - 0.5
    ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
    tx, ty = (x - ix)[:, None], (y - iy)[:, None]

    def at(i, j):
        return rows[j % height, i % width]

    value = (1 - ty) * ((1 - tx) * at(ix, iy) + tx * at(ix + 1, iy)) + ty * ((1 - tx) * at(ix, iy + 1)
                                                                              + tx * at(ix + 1, iy + 1))
    if not srgb:
        return value
    return np.where(value < 0.04045, value / 12.92, ((value + 0.055) / 1.055) ** 2.4)


def _write(path, encoded, kind):
    """Write ``encoded`` (floats in [0, 1]) as 8-bit or 16-bit PNG or float EXR; the stored values."""
    scale = {"png8": 255, "png16": 65535}.get(kind)
    if scale:
        stored = np.round(encoded * scale).astype(np.uint8 if scale == 255 else np.uint16)
        mi.Bitmap(stored, pixel_format=mi.Bitmap.PixelFormat.RGB).write(str(path))
        return stored / scale
    mi.Bitmap(encoded.astype(np.float32), pixel_format=mi.Bitmap.PixelFormat.RGB).write(str(path))
    return encoded.astype(np.float32).astype(np.float64)


def _interaction(u, v):
    si = dr.zeros(mi.SurfaceInteraction3f, len(u))
    si.uv = mi.Point2f(u, v)
    return si


@pytest.mark.parametrize("kind, colorspace", [("png8", "srgb"), ("png16", "srgb"), ("exr", "srgb"),
                                              ("png8", "linear"), ("exr", "linear")])
def test_lookup_is_cycles_interpolation_then_decoding(tmp_path, kind, colorspace):
    path = tmp_path / ("t.exr" if kind == "exr" else "t.png")
    stored = _write(path, TEXELS / 255.0, kind)
    texture = mi.load_dict({"type": "autoblend_image", "filename": str(path), "colorspace": colorspace})
    # Texel centres, cell corners, wrapped and negative coordinates, and random points.
    u = np.concatenate([(np.arange(7) + 0.5) / 7, [0.0, 1.0, -0.3, 1.7, 2.0 / 7], RNG.uniform(-2, 3, 200)])
    v = np.concatenate([(np.arange(7) % 5 + 0.5) / 5, [0.0, 1.0, 2.4, -1.1, 0.2], RNG.uniform(-2, 3, 200)])
    want = _cycles_lookup(stored, u, 1.0 - v, colorspace == "srgb")   # Mitsuba v = 1 - Blender's
    si = _interaction(u, v)
    got = np.array(texture.eval(si)).T
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(np.array(texture.eval_3(si)).T, want, rtol=2e-5, atol=2e-6)
    luminance = want @ np.array([0.212671, 0.715160, 0.072169])     # Mitsuba's (Rec.709) luminance
    np.testing.assert_allclose(np.array(texture.eval_1(si)), luminance, rtol=2e-5, atol=2e-6)
    # mean: the unit square's mean luminance (Gauss-Legendre inside the plugin, a fine grid here).
    grid = (np.arange(700) + 0.5) / 700
    gu, gv = (a.ravel() for a in np.meshgrid(grid, grid))
    dense = (_cycles_lookup(stored, gu, gv, colorspace == "srgb") @ np.array([0.212671, 0.715160, 0.072169])).mean()
    assert texture.mean() == pytest.approx(dense, rel=2e-4)


def test_grey_and_alpha_channels(tmp_path):
    grey = TEXELS[..., 0].astype(np.uint8)
    mi.Bitmap(grey, pixel_format=mi.Bitmap.PixelFormat.Y).write(str(tmp_path / "y.png"))
    rgba = np.concatenate([TEXELS, np.full(TEXELS.shape[:2] + (1,), 128)], -1).astype(np.uint8)
    mi.Bitmap(rgba, pixel_format=mi.Bitmap.PixelFormat.RGBA).write(str(tmp_path / "rgba.png"))
    u, v = RNG.uniform(0, 1, 50), RNG.uniform(0, 1, 50)
    for name, stored in (("y.png", np.repeat(grey[..., None], 3, -1)), ("rgba.png", TEXELS)):
        texture = mi.load_dict({"type": "autoblend_image", "filename": str(tmp_path / name)})
        np.testing.assert_allclose(np.array(texture.eval(_interaction(u, v))).T,
                                   _cycles_lookup(stored / 255.0, u, 1.0 - v, True), rtol=2e-5, atol=2e-6)


# ---- The exporter -----------------------------------------------------------------------------
def _image_material(path, colorspace="sRGB", alpha_mode="STRAIGHT"):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    material = bpy.data.materials.new("Textured")
    tree = material.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path))
    texture.image.colorspace_settings.name, texture.image.alpha_mode = colorspace, alpha_mode
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    tree.links.new(texture.outputs["Color"], bsdf.inputs["Color"])
    tree.links.new(bsdf.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def test_exported_colour_spaces_and_refusals(tmp_path):
    opaque, clear = (tmp_path / "opaque.png", tmp_path / "clear.png")
    rgba = np.concatenate([TEXELS, np.full(TEXELS.shape[:2] + (1,), 255)], -1).astype(np.uint8)
    mi.Bitmap(rgba, pixel_format=mi.Bitmap.PixelFormat.RGBA).write(str(opaque))
    rgba[0, 0, 3] = 254
    mi.Bitmap(rgba, pixel_format=mi.Bitmap.PixelFormat.RGBA).write(str(clear))
    for space, want in (("sRGB", "srgb"), ("Linear Rec.709", "linear"), ("Non-Color", "linear")):
        assert gather_material(_image_material(opaque, space), {}).color.colorspace == want
    # Transparent texels: Cycles premultiplies their colour unless Alpha is None / Channel Packed or data.
    for mode, space in (("NONE", "sRGB"), ("CHANNEL_PACKED", "sRGB"), ("STRAIGHT", "Non-Color")):
        assert gather_material(_image_material(clear, space, mode), {}).color.colorspace
    for mode in ("STRAIGHT", "PREMUL"):
        with pytest.raises(Unsupported, match="transparent texels"):
            gather_material(_image_material(clear, "sRGB", mode), {})
    # The other colour spaces: tests/test_colorspace.py.
    with pytest.raises(Unsupported, match="'Rec.2100-PQ': Cycles renders it 2.03x brighter"):
        gather_material(_image_material(opaque, "Rec.2100-PQ"), {})


# ---- Cycles against Mitsuba ------------------------------------------------------------------
# tests/test_agreement.py's work and limits (testing/agreement.py: false failure 1e-4 per judge).
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 32, 384, 6


def checker_scene(resolution, tmp_dir):
    """The Cornell box whose back wall is covered by a quad of an 8x8 sRGB checker of saturated
    colours (magnified ~2 px per texel at 24 px): interpolating encoded or decoded texels differs."""
    scene = new_scene(resolution)
    cornell_box(scene, 40.0, light_size=0.6)
    parity = np.add.outer(np.arange(CHECKER), np.arange(CHECKER)) % 2
    rgba = np.ones((CHECKER, CHECKER, 4), np.float32)
    rgba[..., :3] = np.where(parity[..., None] == 0, (0.95, 0.35, 0.05), (0.05, 0.4, 0.9))
    path = write_image(tmp_dir / "checker8.png", rgba, "PNG")
    material = bpy.data.materials.new("Checker")
    tree = material.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path))
    texture.image.colorspace_settings.name = "sRGB"
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    tree.links.new(texture.outputs["Color"], bsdf.inputs["Color"])
    tree.links.new(bsdf.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    quad = mesh_object(scene, "Panel", [(-0.95, 0.99, 0.05), (0.95, 0.99, 0.05), (0.95, 0.99, 1.95),
                                        (-0.95, 0.99, 1.95)], [(0, 1, 2, 3)], material)
    quad.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    return scene


def decode_then_interpolate(value, root):
    """The loader's texture before ``autoblend_image``: Mitsuba's ``bitmap``, which decodes each
    8-bit sRGB texel and interpolates the linear values."""
    if isinstance(value, mitsuba_scene.sp.Texture):
        return {"type": "bitmap", "filename": str(root / value.path), "raw": value.colorspace == "linear"}
    return mitsuba_scene._rgb(value)


@pytest.mark.slow
def test_checker_agrees_and_decoding_first_does_not(tmp_path, monkeypatch):
    scene = checker_scene(RESOLUTION, tmp_path)
    mitsuba = render_mitsuba(scene, tmp_path, MITSUBA_SPP, LENGTH)
    runs = []
    for seed in range(RUNS):
        render_cycles(scene, tmp_path / f"c{seed}.exr", samples=CYCLES_SPP, seed=seed, max_path_length=LENGTH)
        runs.append(rgb(read_exr(tmp_path / f"c{seed}.exr")))
    cycles = from_runs(runs)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    monkeypatch.setattr(mitsuba_scene, "_color", decode_then_interpolate)
    judged = judge(cycles, tagged_path(tmp_path / "pkg", MITSUBA_SPP))
    assert not judged["agree"], summary(judged)
