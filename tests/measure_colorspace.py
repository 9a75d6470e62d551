"""How Cycles reads images in the colour spaces it converts through OpenColorIO, against the
exporter's model of it (a measurement, not a test: about a minute; the figures go to
docs/conventions.md's image-texture rows, ``tests/test_colorspace.py`` checks a few of them).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_colorspace.py

A 6x6 image of random colours (saturated ones among them) on a unit quad, its Emission seen by an
orthographic camera at one pixel per texel with Closest interpolation (each pixel one texel, no
noise), written as 8-bit PNG, 16-bit PNG, float and half EXR in every colour space Blender 5.0.1
offers besides sRGB / Linear Rec.709 / Non-Color.  Each Cycles image against the exporter's texels:
for a linear space its matrix (``scene_linear_matrix``) times the stored texels (and that in
Cycles' half floats, to show what the difference is), for the others, and for a linear space in a
file that is not float32, the baked texels (``_baked_texels``), and also the bake without Cycles'
half floats (to show they matter).  Then the same image magnified (4x4 texels over 64x64 px, Linear
interpolation) in ACEScg: Cycles against the matrix applied after the bilinear lookup.  Last, the
test's scene (``tests/test_colorspace.py``: an ACEScg image with Closest and a Filmic sRGB one, 16x16
px) converged: Cycles 6 x 8192 spp against the tagged path tracer at 131072 spp, each quad's mean
ratio per channel and the largest |z| against its limit (``testing/agreement.py``).
"""

import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
from addon.export import textures  # noqa: E402
from testing.agreement import judge, render_both, worst  # noqa: E402
from tests.test_colorspace import LENGTH, RUNS, colour_space_scene  # noqa: E402
from tests.measure_srgb_texture import pixel_averages, probe_scene  # noqa: E402
from trainer.render.mitsuba.image_texture import bilinear, encoded_texels  # noqa: E402

TEXELS, SPP, MAGNIFIED_SPP = 6, 4, 1024
SCENE_CYCLES_SPP, SCENE_MITSUBA_SPP = 8192, 131072
FILES = {"8-bit PNG": ("PNG", "8", "png"), "16-bit PNG": ("PNG", "16", "png"),
         "float EXR": ("OPEN_EXR", "32", "exr"), "half EXR": ("OPEN_EXR", "16", "exr")}
BUILTIN = ("sRGB", "Linear Rec.709", "Non-Color", "scene_linear")


def colour_spaces():
    items = bpy.types.ColorManagedInputColorspaceSettings.bl_rna.properties["name"].enum_items
    return [item.identifier for item in items if item.identifier not in BUILTIN]


def write_probe(scene, path, file_format, depth, texels):
    """Save (H, W, 3) top-down ``texels`` in [0, 1] as ``path`` (values as stored: Non-Color)."""
    height, width = texels.shape[:2]
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., :3] = texels[::-1]
    image = bpy.data.images.new("Probe", width, height, alpha=False, float_buffer=file_format == "OPEN_EXR" or depth == "16")
    image.colorspace_settings.name = "Non-Color"
    image.pixels.foreach_set(rgba.ravel())
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.color_mode = file_format, depth, "RGB"
    settings.color_management = "OVERRIDE"
    settings.linear_colorspace_settings.name = "Non-Color"
    image.save_render(str(path), scene=scene)
    bpy.data.images.remove(image)


def render(scene, path, pixels, samples=SPP):
    scene.render.resolution_x = scene.render.resolution_y = pixels
    scene.cycles.samples = samples
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.color_mode = "OPEN_EXR", "32", "RGB"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(path))
    image.colorspace_settings.name = "Linear Rec.709"
    out = np.array(image.pixels[:]).reshape(pixels, pixels, -1)[::-1, :, :3]
    bpy.data.images.remove(image)
    return out


def relative(a, b):
    """Largest difference of (H, W, 3) colours relative to each texel's largest component (at least 0.01:
    the half floats Cycles stores have a fixed absolute step below 6e-5)."""
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b).max(axis=-1, keepdims=True), 0.01)))


def measure_per_texel(folder, texels):
    for kind, (file_format, depth, ext) in FILES.items():
        for space in colour_spaces():
            scene, node = probe_scene()
            node.interpolation = "Closest"
            path = folder / f"probe_{depth}.{ext}"
            write_probe(scene, path, file_format, depth, texels)
            node.image = bpy.data.images.load(str(path))
            node.image.colorspace_settings.name = space
            cycles = render(scene, folder / "render.exr", TEXELS)
            matrix = textures.scene_linear_matrix(space)
            if matrix is not None:
                stored = encoded_texels(path).astype(np.float32)
                model = stored @ np.array(matrix).T
                halves = textures.cycles_half(stored.astype(np.float16).astype(np.float32) @ np.array(matrix).T)
                print(f"{kind}, {space}: matrix; max relative |Cycles - M x stored| {relative(cycles, model):.1e}, "
                      f"with Cycles' half floats {relative(cycles, halves):.1e}; mean (Cycles - M x stored) / "
                      f"M x stored {np.mean((cycles - model) / np.maximum(np.abs(model), 0.01)):.1e}", flush=True)
                if kind == "float EXR":
                    continue
            baked = textures._baked_texels(node.image)[::-1]
            plain = textures.to_scene_linear(encoded_texels(path)[::-1].astype(np.float32), space)[::-1]
            print(f"{kind}, {space}: baked; max relative |Cycles - baked| {relative(cycles, baked):.1e}, "
                  f"without the half floats {relative(cycles, plain):.1e}", flush=True)


def measure_magnified(folder, texels):
    for kind in ("8-bit PNG", "float EXR"):
        file_format, depth, ext = FILES[kind]
        scene, node = probe_scene()
        path = folder / f"magnified_{depth}.{ext}"
        write_probe(scene, path, file_format, depth, texels[:4, :4])
        node.image = bpy.data.images.load(str(path))
        node.image.colorspace_settings.name = "ACEScg"
        cycles = render(scene, folder / "render.exr", 64, MAGNIFIED_SPP)
        stored, matrix = encoded_texels(path), np.array(textures.scene_linear_matrix("ACEScg"))
        after = pixel_averages(lambda u, v: bilinear(stored, u, v)) @ matrix.T
        before = pixel_averages(lambda u, v: bilinear(stored @ matrix.T, u, v))
        print(f"{kind}, ACEScg, 4x4 texels over 64x64 px, Linear, {MAGNIFIED_SPP} spp: max relative |Cycles - "
              f"M x bilinear| {relative(cycles, after):.1e}, |Cycles - bilinear of M x texels| "
              f"{relative(cycles, before):.1e}", flush=True)


def measure_scene(folder):
    cycles, mitsuba = render_both(colour_space_scene(folder), folder, RUNS, SCENE_CYCLES_SPP, SCENE_MITSUBA_SPP,
                                  LENGTH)
    z, limit = worst(judge(cycles, mitsuba))
    half = cycles[0].shape[1] // 2
    for name, columns in (("ACEScg, Closest", slice(0, half)), ("Filmic sRGB, Linear", slice(half, None))):
        ratio = cycles[0][:, columns].mean(axis=(0, 1)) / mitsuba[0][:, columns].mean(axis=(0, 1))
        print(f"test scene, {name} quad: Cycles / Mitsuba {np.round(ratio, 4).tolist()}", flush=True)
    print(f"test scene: max |z| {z:.2f} (limit {limit:.2f})", flush=True)


def main():
    rng = np.random.default_rng(7)
    texels = rng.uniform(0.0, 1.0, (TEXELS, TEXELS, 3))
    texels[0, :3] = np.eye(3)                   # saturated primaries
    texels[1, 0], texels[1, 1] = (0.002, 0.004, 0.001), (1.0, 1.0, 1.0)
    with tempfile.TemporaryDirectory() as tmp:
        measure_per_texel(pathlib.Path(tmp), texels)
        measure_magnified(pathlib.Path(tmp), texels)
        measure_scene(pathlib.Path(tmp))


if __name__ == "__main__":
    main()
