"""Converged figures of image-texture decoding (a measurement, not a test: a few minutes; the figures
go to docs/conventions.md's image-texture rows, ``tests/test_srgb_texture.py`` checks the same at
fewer samples).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_srgb_texture.py [--scale K]

1. Which images Cycles decodes after its lookup: a 4x4 checker magnified to 64x64 px under an
   orthographic camera, seen through an Emission shader (1024 spp, Box filter 1 px), written as 8-bit
   PNG, 16-bit PNG, float and half EXR, with colour space sRGB, Linear Rec.709 and Non-Color; each
   Cycles image against the pixel-area average of the lookup of the file's stored texels:
   interpolated as stored, interpolated then decoded, decoded then interpolated.  The largest
   per-pixel difference to each: the model Cycles follows is at the noise (~1e-4), the others ~0.2.
   Then an RGBA PNG with half-transparent texels under each Alpha mode against its RGB texels
   with alpha dropped (what the loader does): the exporter refuses the modes that differ.
2. The test's checker scene (``tests/test_srgb_texture.py``, 24x24 px, path length 6): Cycles 6 runs
   x 2048 K spp against the tagged path tracer at 32768 K spp (image mean ratio per channel, the
   largest |z| against its limit, ``testing/agreement.py``), the same against Mitsuba's ``bitmap``
   (decode, then interpolate), and SPPM (64 iterations of 20k photons) against the tagged path
   tracer with ``autoblend_image`` and with ``bitmap`` (SPPM's own bias at this photon count).
"""

import argparse
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
from testing.agreement import judge, render_both, sppm_mean, tagged_path, worst  # noqa: E402
from tests.test_srgb_texture import decode_then_interpolate, checker_scene  # noqa: E402
from trainer.render.mitsuba import scene as mitsuba_scene  # noqa: E402
from trainer.render.mitsuba.image_texture import bilinear, encoded_texels, srgb_to_linear  # noqa: E402

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 2048, 32768, 6
SPPM_ITERATIONS, SPPM_PHOTONS = 64, 20000
PROBE_TEXELS, PROBE_PIXELS, PROBE_SPP, PROBE_SUBPIXELS = 4, 64, 1024, 8
FILES = {"8-bit PNG": ("PNG", "8", "png"), "16-bit PNG": ("PNG", "16", "png"),
         "float EXR": ("OPEN_EXR", "32", "exr"), "half EXR": ("OPEN_EXR", "16", "exr")}
SPACES = ("sRGB", "Linear Rec.709", "Non-Color")


def probe_scene():
    """A unit quad (UVs = its x, y) filling an orthographic view, its Emission = the image."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device, cycles.samples, cycles.use_denoising, cycles.use_adaptive_sampling = "CPU", PROBE_SPP, False, False
    cycles.pixel_filter_type, cycles.filter_width = "BOX", 1.0
    scene.render.resolution_x = scene.render.resolution_y = PROBE_PIXELS
    scene.render.resolution_percentage = 100
    mesh = bpy.data.meshes.new("Quad")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    mesh.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    quad = bpy.data.objects.new("Quad", mesh)
    scene.collection.objects.link(quad)
    camera = bpy.data.cameras.new("Camera")
    camera.type, camera.ortho_scale = "ORTHO", 1.0
    scene.camera = bpy.data.objects.new("Camera", camera)
    scene.camera.location = (0.5, 0.5, 1.0)
    scene.collection.objects.link(scene.camera)
    material = bpy.data.materials.new("Image")
    tree = material.node_tree
    tree.nodes.clear()
    texture, emission = tree.nodes.new("ShaderNodeTexImage"), tree.nodes.new("ShaderNodeEmission")
    tree.links.new(texture.outputs["Color"], emission.inputs["Color"])
    tree.links.new(emission.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    mesh.materials.append(material)
    return scene, texture


def probe_image(scene, path, file_format, depth):
    """Write the probe checker (channels of different contrast) as ``path``; Blender rows are bottom-up."""
    n = PROBE_TEXELS
    parity = np.add.outer(np.arange(n), np.arange(n)) % 2
    rgba = np.ones((n, n, 4), np.float32)
    rgba[..., 0] = np.where(parity == 0, 0.9, 0.1)
    rgba[..., 1] = np.where(parity[::-1] == 0, 0.65, 0.25)
    rgba[..., 2] = 0.3
    image = bpy.data.images.new("Probe", n, n, alpha=False, float_buffer=file_format == "OPEN_EXR")
    image.pixels.foreach_set(rgba[::-1].ravel())
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.color_mode = file_format, depth, "RGB"
    image.save_render(str(path), scene=scene)
    bpy.data.images.remove(image)


def render_probe(scene, path):
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.color_mode = "OPEN_EXR", "32", "RGB"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(path))
    image.colorspace_settings.name = "Linear Rec.709"
    pixels = np.array(image.pixels[:]).reshape(PROBE_PIXELS, PROBE_PIXELS, -1)[::-1, :, :3]
    bpy.data.images.remove(image)
    return pixels


def pixel_averages(lookup):
    """Each pixel's mean of ``lookup(u, v)`` (Box filter: the pixel's area), Mitsuba's uv (v from the top)."""
    step = (np.arange(PROBE_SUBPIXELS) + 0.5) / PROBE_SUBPIXELS
    coords = (np.arange(PROBE_PIXELS)[:, None] + step).ravel() / PROBE_PIXELS
    values = lookup(*np.meshgrid(coords, coords))
    return values.reshape(PROBE_PIXELS, PROBE_SUBPIXELS, PROBE_PIXELS, PROBE_SUBPIXELS, 3).mean(axis=(1, 3))


def measure_cycles_decoding(folder):
    for name, (file_format, depth, ext) in FILES.items():
        for space in SPACES:
            scene, texture = probe_scene()
            path = folder / f"probe_{depth}.{ext}"
            probe_image(scene, path, file_format, depth)
            texture.image = bpy.data.images.load(str(path))
            texture.image.colorspace_settings.name = space
            cycles = render_probe(scene, folder / "probe_render.exr")
            texels = encoded_texels(path)
            models = {"interpolated": lambda u, v: bilinear(texels, u, v),
                      "interpolated, then decoded": lambda u, v: srgb_to_linear(bilinear(texels, u, v)),
                      "decoded, then interpolated": lambda u, v: bilinear(srgb_to_linear(texels), u, v)}
            errors = ", ".join(f"{model} {np.abs(cycles - pixel_averages(lookup)).max():.1e}"
                               for model, lookup in models.items())
            print(f"{name}, {space}: max |Cycles - lookup| of the stored texels {errors}", flush=True)


def measure_alpha(folder):
    """An 8-bit sRGB RGBA PNG, alpha 0.5 on every other texel, under each Alpha mode."""
    import mitsuba as mi
    n = PROBE_TEXELS
    parity = np.add.outer(np.arange(n), np.arange(n)) % 2
    rgba = np.full((n, n, 4), 255, np.uint8)
    rgba[..., 0], rgba[..., 1], rgba[..., 2] = np.where(parity == 0, 230, 26), 160, 77
    rgba[..., 3] = np.where(np.arange(n)[None, :] % 2 == 0, 128, 255)
    path = folder / "alpha.png"
    mi.Bitmap(rgba, pixel_format=mi.Bitmap.PixelFormat.RGBA).write(str(path))
    texels = encoded_texels(path)
    for mode in ("STRAIGHT", "PREMUL", "CHANNEL_PACKED", "NONE"):
        scene, texture = probe_scene()
        texture.image = bpy.data.images.load(str(path))
        texture.image.colorspace_settings.name, texture.image.alpha_mode = "sRGB", mode
        cycles = render_probe(scene, folder / "probe_render.exr")
        error = np.abs(cycles - pixel_averages(lambda u, v: srgb_to_linear(bilinear(texels, u, v)))).max()
        print(f"RGBA 8-bit PNG, sRGB, Alpha {mode}: max |Cycles - lookup of the RGB texels, alpha dropped| "
              f"{error:.1e}", flush=True)


def measure_checker(folder, scale):
    cycles, mitsuba = render_both(checker_scene(RESOLUTION, folder), folder, RUNS, CYCLES_SPP * scale,
                                  MITSUBA_SPP * scale, LENGTH)
    package = folder / "pkg"
    figures = {}
    for label in ("autoblend_image", "bitmap"):
        if label == "bitmap":
            mitsuba_scene._color = decode_then_interpolate
            mitsuba = tagged_path(package, MITSUBA_SPP * scale)
        path_mean = mitsuba[0].mean(axis=(0, 1))
        z, limit = worst(judge(cycles, mitsuba))
        sppm = sppm_mean(package, SPPM_PHOTONS, SPPM_ITERATIONS) / path_mean
        figures[label] = (cycles[0].mean(axis=(0, 1)) / path_mean, z, limit, sppm)
    for label, (ratio, z, limit, sppm) in figures.items():
        print(f"checker, Mitsuba {label}: Cycles / Mitsuba image {np.round(ratio, 4).tolist()}, max |z| {z:.2f} "
              f"(limit {limit:.2f}); SPPM / path {np.round(sppm, 4).tolist()}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=1, help="multiply the checker scene's sample counts")
    parser.add_argument("--skip-probe", action="store_true", help="only the checker scene")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_probe:
            measure_cycles_decoding(pathlib.Path(tmp))
            measure_alpha(pathlib.Path(tmp))
        folder = pathlib.Path(tmp) / "checker"
        folder.mkdir()
        measure_checker(folder, args.scale)


if __name__ == "__main__":
    main()
