"""A Principled BSDF's Alpha from an Image Texture's Alpha output (cut-outs): the exporter's fields
and refusals, the ``autoblend_image`` alpha channel against numpy, and Cycles against Mitsuba on a
cut-out card in the Cornell box.

Cycles' Alpha output is the stored alpha interpolated like the colour in every Alpha mode but None
(1); its Color output is exact only where nothing is premultiplied (Channel Packed, None, Non-Color
or opaque texels), so the card uses Channel Packed for both (``docs/conventions.md``).

Agreement: 24x24 px, path length 6, Cycles 6 runs x 32 spp against one tagged path tracer render
of 384 spp (``testing/agreement.py``: every 8x8 region and the image, per channel, against
Student-t limits; false failure at most 1e-4).  Negative control: the same Cycles runs against
Mitsuba with the alpha ignored (the card opaque) must fail.  Converged figures:
``tests/measure_texture_alpha.py``.
"""

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
from addon.core import scene_package as sp  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from testing.blender_parts import cornell_box, mesh_object, new_scene  # noqa: E402
from testing import packages as scenes  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba import scene as mitsuba_scene  # noqa: E402,F401  (registers autoblend_image)

RNG = np.random.default_rng(14)
# An 8x8 card: random colours; alpha 0 / 1 in a checker (cut-out), one row of 0.5 (soft edge).
CARD = 8
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 32, 384, 6


def _card_texels():
    rgba = np.empty((CARD, CARD, 4), np.uint8)
    rgba[..., :3] = RNG.integers(30, 250, (CARD, CARD, 3))
    rgba[..., 3] = np.where(np.add.outer(np.arange(CARD), np.arange(CARD)) % 2 == 0, 255, 0)
    rgba[2, :, 3] = 128
    return rgba


def _write_rgba(path, rgba):
    pixel_format = {2: mi.Bitmap.PixelFormat.YA, 3: mi.Bitmap.PixelFormat.RGB, 4: mi.Bitmap.PixelFormat.RGBA}
    mi.Bitmap(rgba, pixel_format=pixel_format[rgba.shape[-1]]).write(str(path))
    return path


def _interaction(u, v):
    si = dr.zeros(mi.SurfaceInteraction3f, len(u))
    si.uv = mi.Point2f(u, v)
    return si


def _bilinear_bottom_up(stored, u, v):
    """Cycles' Repeat ``interp_linear`` of (H, W) top-down stored values at Blender's (u, v)."""
    rows = stored[::-1]
    height, width = rows.shape
    x, y = u * width - 0.5, v * height - 0.5
    ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
    tx, ty = x - ix, y - iy

    def at(i, j):
        return rows[j % height, i % width]

    return (1 - ty) * ((1 - tx) * at(ix, iy) + tx * at(ix + 1, iy)) + ty * ((1 - tx) * at(ix, iy + 1)
                                                                           + tx * at(ix + 1, iy + 1))


# ---- the plugin ------------------------------------------------------------------------------
def test_alpha_channel_is_the_stored_alpha_interpolated(tmp_path):
    rgba = _card_texels()
    rgba[..., 3] = RNG.integers(0, 256, (CARD, CARD))
    files = {"rgba.png": (rgba, rgba[..., 3] / 255.0), "ya.png": (rgba[..., [0, 3]], rgba[..., 3] / 255.0),
             "rgb.png": (rgba[..., :3], np.ones((CARD, CARD)))}
    u, v = RNG.uniform(-1, 2, 300), RNG.uniform(-1, 2, 300)
    for name, (stored, alpha) in files.items():
        path = _write_rgba(tmp_path / name, np.ascontiguousarray(stored))
        texture = mi.load_dict({"type": "autoblend_image", "filename": str(path), "colorspace": "linear",
                                "channel": "alpha"})
        si = _interaction(u, v)
        want = _bilinear_bottom_up(alpha, u, 1.0 - v)   # Mitsuba v = 1 - Blender's
        np.testing.assert_allclose(np.array(texture.eval_1(si)), want, rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(np.array(texture.eval(si)).T, np.repeat(want[:, None], 3, 1), rtol=2e-5, atol=2e-6)
        assert float(texture.mean()) == pytest.approx(alpha.mean(), rel=1e-5)   # bilinear Repeat keeps the mean
        closest = mi.load_dict({"type": "autoblend_image", "filename": str(path), "colorspace": "linear",
                                "channel": "alpha", "interpolation": "closest"})
        i, j = np.floor(u * CARD).astype(int) % CARD, np.floor(v * CARD).astype(int) % CARD
        np.testing.assert_allclose(np.array(closest.eval_1(si)), alpha[j, i], rtol=1e-6)
    with pytest.raises(Exception, match="used as stored"):
        mi.load_dict({"type": "autoblend_image", "filename": str(path), "channel": "alpha"})


def test_mask_reads_the_alpha_texel_by_texel(tmp_path):
    """A mask's null transmission (what transparent_choice and the shadow rays read) is 1 - alpha."""
    rgba = _card_texels()
    _write_rgba(tmp_path / "card.png", rgba)
    material = sp.Material("diffuse", opacity=sp.Texture("card.png", "linear", channel="alpha"))
    bsdf = mi.load_dict(mitsuba_scene._bsdf(material, tmp_path))
    u, v = (np.arange(CARD) + 0.5) / CARD, np.full(CARD, 2.5 / CARD)
    null = np.array(bsdf.eval_null_transmission(_interaction(u, v)))
    np.testing.assert_allclose(null[0], 1.0 - rgba[2, :, 3] / 255.0, atol=1e-6)
    assert int(bsdf.flags()) & int(mi.BSDFFlags.Null)


# ---- the exporter ----------------------------------------------------------------------------
def _card_material(path, alpha_mode="CHANNEL_PACKED", colorspace="sRGB", base_color=True, emission=0.0,
                   alpha_socket="Alpha"):
    """A Principled BSDF (Specular IOR Level 0: a diffuse lobe) whose Alpha, and Base Color if asked,
    come from one Image Texture."""
    material = bpy.data.materials.new("Card")
    tree = material.node_tree
    bsdf = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    bsdf.inputs["Emission Strength"].default_value = emission
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path), check_existing=True)
    texture.image.colorspace_settings.name, texture.image.alpha_mode = colorspace, alpha_mode
    tree.links.new(texture.outputs[alpha_socket], bsdf.inputs["Alpha"])
    if base_color:
        tree.links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def test_exported_opacity_and_refusals(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    rgba = _card_texels()
    path = _write_rgba(tmp_path / "card.png", rgba)
    opaque = _write_rgba(tmp_path / "opaque.png", np.concatenate([rgba[..., :3], np.full((CARD, CARD, 1), 255,
                                                                                         np.uint8)], -1))
    textures = {}
    card = gather_material(_card_material(path), textures)
    assert card.type == "diffuse" and card.opacity == sp.Texture("textures/card.png", "linear", channel="alpha")
    assert card.color == sp.Texture("textures/card.png", "srgb") and card.textured()
    assert textures == {"textures/card.png": str(path)}
    # The Alpha output alone: the stored alpha in every mode but None, which makes it 1.
    for mode in ("STRAIGHT", "PREMUL", "CHANNEL_PACKED"):
        assert gather_material(_card_material(path, mode, base_color=False), {}).opacity.channel == "alpha"
    assert gather_material(_card_material(path, "NONE"), {}).opacity is None
    assert gather_material(_card_material(opaque, "STRAIGHT"), {}).opacity is None
    assert gather_material(_card_material(path, "STRAIGHT", "Non-Color"), {}).opacity.channel == "alpha"
    refusals = [
        (dict(alpha_mode="STRAIGHT"), "transparent texels, whose colour Cycles multiplies"),
        (dict(alpha_mode="PREMUL"), "transparent texels, whose colour Cycles multiplies"),
        (dict(colorspace="ACEScg", base_color=False), "converts through OpenColorIO"),
        (dict(emission=1.0), "a partly transparent emitter is not supported"),
        (dict(alpha_socket="Color", base_color=False), "only an Image Texture's Alpha output"),
    ]
    for options, message in refusals:
        with pytest.raises(Unsupported, match=message):
            gather_material(_card_material(path, **options), {})


def test_package_round_trip_and_refusals(tmp_path):
    image = _write_rgba(tmp_path / "card.png", _card_texels())
    package, meshes = scenes.cornell(res=16)
    opacity = sp.Texture("textures/card.png", "linear", channel="alpha")
    package.materials["White"] = sp.Material("diffuse", opacity=opacity)
    sp.write_package(tmp_path / "p", package, meshes, {"textures/card.png": str(image)})
    written = json.loads((tmp_path / "p" / sp.SCENE_FILE).read_text())
    assert written["version"] == sp.VERSION
    assert written["materials"]["White"]["opacity"] == {"texture": "textures/card.png", "colorspace": "linear",
                                                        "channel": "alpha"}
    assert sp.load_package(tmp_path / "p").materials["White"].opacity == opacity
    with pytest.raises(sp.ScenePackageError, match="Principled BSDF Alpha linked to image 'textures/card.png'"):
        luxcore_convert(tmp_path / "p")
    for material, message in [
            (sp.Material("diffuse", opacity=sp.Texture("textures/card.png", "srgb", channel="alpha")), "used as stored"),
            (sp.Material("diffuse", color=opacity), r"\.channel: 'alpha' is not supported here"),
            (sp.Material("principled", roughness=0.5, radiance=(1.0, 1.0, 1.0), opacity=opacity),
             "partly transparent emitting")]:
        package.materials["White"] = material
        with pytest.raises(sp.ScenePackageError, match=message):
            sp.write_package(tmp_path / "q", package, meshes, {"textures/card.png": str(image)})


def card_scene(resolution, tmp_dir):
    """The Cornell box with an 8x8 cut-out card (Channel Packed: colour and alpha as stored) in front
    of its back wall, lit from above: the walls show through the card's holes and its shadow."""
    scene = new_scene(resolution)
    cornell_box(scene, 40.0, light_size=0.6)
    material = _card_material(_write_rgba(tmp_dir / "card.png", _card_texels()))
    card = mesh_object(scene, "Card", [(-0.6, 0.2, 0.3), (0.6, 0.2, 0.3), (0.6, 0.2, 1.5), (-0.6, 0.2, 1.5)],
                       [(0, 1, 2, 3)], material)
    card.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    return scene


@pytest.mark.slow
def test_cut_out_card_agrees_and_ignoring_its_alpha_does_not(tmp_path):
    scene = card_scene(RESOLUTION, tmp_path)
    cycles, mitsuba = render_both(scene, tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    package = tmp_path / "pkg"
    data = json.loads((package / sp.SCENE_FILE).read_text())
    data["materials"]["Card"].pop("opacity")          # the alpha ignored: an opaque card
    (package / sp.SCENE_FILE).write_text(json.dumps(data))
    judged = judge(cycles, tagged_path(package, MITSUBA_SPP // 8))
    assert not judged["agree"], summary(judged)
