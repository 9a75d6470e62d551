"""Write the add-on's result images (float EXR, PNG preview) through Blender's image API.

The add-on cannot use the OpenEXR package (Blender does not ship it), so arrays go through a
temporary ``bpy.data.images`` datablock.  Arrays are (H, W, 3) or (H, W) with row 0 at the top;
Blender's pixel buffer starts at the bottom row, so rows are flipped on the way in.  EXR values are
stored exactly as given: the datablock is marked Non-Color so Blender applies no colour transform
(a float image left as sRGB is converted on save).  Files appear complete or not at all.
"""

import os
import pathlib

import bpy
import numpy as np


def write_exr(path, image):
    """Save an (H, W, 3) or (H, W) float array as a float32 RGBA OpenEXR file."""
    _save(path, _rgba(image), "OPEN_EXR")


def write_png_preview(path, image):
    """Save an (H, W, 3) linear image as an 8-bit sRGB PNG (clipped to [0, 1]; NaN shows black)."""
    linear = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float64), nan=0.0), 0.0, 1.0)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    _save(path, _rgba(srgb), "PNG")


def _rgba(image):
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] != 3 or 0 in image.shape:
        raise ValueError(f"an image must be (H, W) or (H, W, 3) and non-empty, got shape {image.shape}")
    rgba = np.ones(image.shape[:2] + (4,), dtype=np.float32)
    rgba[..., :3] = image
    return rgba


def _save(path, rgba, file_format):
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = rgba.shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    img = bpy.data.images.new(f"autoblend-write-{path.name}", width, height, alpha=True, float_buffer=True)
    try:
        img.colorspace_settings.name = "Non-Color"
        img.pixels.foreach_set(rgba[::-1].ravel())
        img.filepath_raw = str(tmp)
        img.file_format = file_format
        img.save()
        os.replace(tmp, path)
    finally:
        bpy.data.images.remove(img)
        if tmp.exists():
            tmp.unlink()
