"""Write the add-on's result images (float EXR, PNG previews) through Blender's image API.

The add-on cannot use the OpenEXR package (Blender does not ship it), so arrays go through a
temporary ``bpy.data.images`` datablock.  Arrays are (H, W, 3) or (H, W) with row 0 at the top;
Blender's pixel buffer starts at the bottom row, so rows are flipped on the way in.  EXR values are
stored exactly as given: the datablock is marked Non-Color so Blender applies no colour transform
(a float image left as sRGB is converted on save).  PNGs are of three kinds: data stored as it is
(``write_png_data``, the weight map), plain sRGB encoding (``write_png_preview``, diagnostic maps),
and the scene's view transform (``write_png_view``, the renders as the artist sees them:
``Image.save_render`` applies it, headless too, where ``Image.save`` does not).  Files appear
complete or not at all (``core/atomic.py``).
"""

import pathlib

import bpy
import numpy as np

from .core.atomic import atomic_path


def write_exr(path, image):
    """Save an (H, W, 3) or (H, W) float array as a float32 RGBA OpenEXR file."""
    _save(path, _rgba(image), lambda img, tmp: _save_raw(img, tmp, "OPEN_EXR"))


def write_png_preview(path, image):
    """Save an (H, W, 3) linear image as an sRGB-encoded PNG (clipped to [0, 1]; NaN shows black)."""
    linear = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0), 0.0, 1.0)
    # float32 (7x faster than float64 at 1920x1080): within 2e-7 of it, far below a 16-bit step
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** np.float32(1 / 2.4) - 0.055)
    write_png_data(path, srgb)


def write_png_data(path, image):
    """Save an (H, W) or (H, W, 3) array of values in [0, 1] as a PNG of those values: no colour
    transform, no tone mapping (a weight of 0.5 is mid grey).  NaN is written as 0.  Blender writes a
    float image's PNG at 16 bits per channel."""
    data = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0), 0.0, 1.0)
    _save(path, _rgba(data), lambda img, tmp: _save_raw(img, tmp, "PNG"))


def write_png_view(path, image, scene):
    """Save an (H, W, 3) linear Rec.709 image as the 8-bit PNG Blender shows for it: through the
    scene's colour management (view transform, look, exposure, gamma, display device), as a render
    saved with the scene's settings is, whatever the scene's output format is set to.  NaN shows black."""
    finite = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0)
    _save(path, _rgba(finite), lambda img, tmp: _save_viewed(img, tmp, scene), _LINEAR)


# The working space the renders are in (Blender 5.0's default), as compositor.py loads them.
_LINEAR = "Linear Rec.709"
# The output settings ``write_png_view`` sets for its save and restores after it; the format first,
# since setting it adjusts the depth and channels to what the format supports.
_PNG_OUTPUT = {"file_format": "PNG", "color_mode": "RGB", "color_depth": "8", "color_management": "FOLLOW_SCENE"}


def _rgba(image):
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] != 3 or 0 in image.shape:
        raise ValueError(f"an image must be (H, W) or (H, W, 3) and non-empty, got shape {image.shape}")
    rgba = np.ones(image.shape[:2] + (4,), dtype=np.float32)
    rgba[..., :3] = image
    return rgba


def _save(path, rgba, save, colorspace="Non-Color"):
    """Write ``rgba`` through a temporary float image datablock in ``colorspace``: ``save(image, tmp)``
    writes it to the temporary file that replaces ``path`` once complete."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = rgba.shape[:2]
    img = bpy.data.images.new(f"autoblend-write-{path.name}", width, height, alpha=True, float_buffer=True)
    try:
        img.colorspace_settings.name = colorspace
        img.pixels.foreach_set(rgba[::-1].ravel())
        with atomic_path(path, suffix=path.suffix) as tmp:
            save(img, tmp)
    finally:
        bpy.data.images.remove(img)


def _save_raw(img, tmp, file_format):
    img.filepath_raw = str(tmp)
    img.file_format = file_format
    img.save()


def _save_viewed(img, tmp, scene):
    settings = scene.render.image_settings
    saved = {name: getattr(settings, name) for name in _PNG_OUTPUT}
    try:
        for name, value in _PNG_OUTPUT.items():
            setattr(settings, name, value)
        img.save_render(str(tmp), scene=scene)
    finally:
        for name, value in saved.items():
            setattr(settings, name, value)
