"""Blender images -> scene package textures, read as Cycles reads them, or the reason they cannot be.

Cycles interpolates an image's stored texels and then decodes sRGB; other colour spaces it converts
per texel through OpenColorIO: a linear space of other primaries in a float32 file becomes a 3x3
matrix after the lookup, anything else is baked to a linear EXR here with Cycles' half floats
(``docs/conventions.md``, the image-texture rows).
"""

import functools
import hashlib
import os
import tempfile
import uuid

import bpy
import numpy as np

from ..core.scene_package import Texture


class Unsupported(Exception):
    """A node setup with no exact scene package equivalent; the message says what and why."""


# Colour spaces Cycles reads without OpenColorIO: sRGB decoded after its lookup, the others as stored.
_COLORSPACES = {"sRGB": "srgb", "Linear Rec.709": "linear", "Non-Color": "linear"}
_INTERPOLATIONS = {"Linear": "linear", "Closest": "closest"}
# Spaces whose Cycles texels are not Blender's conversion (tests/measure_colorspace.py).
_HDR_VIDEO = "Cycles renders it 2.03x brighter than Blender converts it (measured, not understood)"
_UNREPRODUCED = {"Rec.2100-HLG": _HDR_VIDEO, "Rec.2100-PQ": _HDR_VIDEO}
# Colours through which a colour space's matrix is found (the primaries) and checked (values across
# and beyond the range of textures: a transfer curve anywhere in it shows).
_PROBE_COLORS = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.25, 0.125], [0.01, 0.2, 0.9],
                          [0.9, 0.7, 0.002], [4.0, 0.001, 16.0], [1e-4, 3e-3, 0.05]])


def image_texture(node, textures):
    """The ``Texture`` of an Image Texture node, as Cycles reads its image (``read_colorspace``)."""
    _check_image_node(node)
    image = node.image
    _check_alpha(image)
    interpolation = _INTERPOLATIONS[node.interpolation]
    colorspace, matrix = read_colorspace(image)
    if colorspace == "bake":
        return Texture(_baked_file(image, textures), "linear", interpolation=interpolation)
    return Texture(texture_file(image, textures), "linear" if colorspace == "matrix" else colorspace,
                   matrix=matrix, interpolation=interpolation)


def image_alpha(node, textures):
    """The ``Texture`` (``channel`` alpha) of an Image Texture's Alpha output, or None where it is 1.

    Cycles' Alpha output is the stored alpha interpolated like the colour, whatever the Alpha mode
    (Straight, Premultiplied, Channel Packed: the loader multiplies only the colour by it, and
    ``svm_image_texture`` neither decodes nor unassociates ``w``); Alpha None sets it to 1 at load
    (``IMAGE_ALPHA_IGNORE``), as does an image without an alpha channel.  In a colour space converted
    through OpenColorIO Cycles keeps most files in half floats, which would round the alpha: refused."""
    _check_image_node(node)
    image = node.image
    if image.colorspace_settings.name not in _COLORSPACES:
        raise Unsupported(f"image {image.name!r} drives an Alpha in colour space {image.colorspace_settings.name!r}, "
                          "which Cycles converts through OpenColorIO (not supported for its alpha); use sRGB, "
                          "Linear Rec.709 or Non-Color")
    if image.alpha_mode == "NONE" or not _has_transparent_texels(image):
        return None
    return Texture(texture_file(image, textures), "linear", interpolation=_INTERPOLATIONS[node.interpolation],
                   channel="alpha")


# Cycles' colour -> float conversion (``svm_node_convert``, NODE_CONVERT_CF: ``linear_rgb_to_gray``)
# with the scene's luminance coefficients, Rec.709's in Blender's colour configuration.
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def float_texture(node, textures, lo, hi, what):
    """The ``Texture`` of an Image Texture node wired into a float socket, whose value per lookup
    is the colour's luminance (as Cycles converts it), refused unless every texel's luminance lies
    in ``[lo, hi]`` (bilinear and closest lookups stay inside the texels' range: luminance is linear).

    Only Non-Color and Linear Rec.709 images: their texels are what Cycles interpolates, and what
    ``image.pixels`` holds (8-bit ones as byte / 255, as Cycles reads them)."""
    texture = image_texture(node, textures)
    if node.image.colorspace_settings.name not in ("Non-Color", "Linear Rec.709"):
        raise Unsupported(f"Image Texture {node.name!r} drives {what} with colour space "
                          f"{node.image.colorspace_settings.name!r}; set it to Non-Color (or Linear Rec.709)")
    low, high = texel_luminance_range(node.image)
    if low < lo or high > hi:
        raise Unsupported(f"Image Texture {node.name!r} drives {what} with texels from {low:.4g} to {high:.4g}; "
                          f"every texel must lie in [{lo:.4g}, {hi:.4g}]")
    return texture


def texel_luminance_range(image):
    """(min, max) over an image's stored texels of their luminance (``_LUMINANCE``)."""
    pixels = np.empty(len(image.pixels), np.float32)
    image.pixels.foreach_get(pixels)
    rgb = pixels.reshape(-1, image.channels)[:, :3].astype(np.float64)
    if image.channels < 3:   # a grey image: its one channel is every colour's
        rgb = np.repeat(rgb[:, :1], 3, axis=1)
    luminance = rgb @ _LUMINANCE
    return float(luminance.min()), float(luminance.max())


def _check_image_node(node):
    if node.image is None:
        raise Unsupported(f"Image Texture {node.name!r} has no image")
    vector = node.inputs["Vector"]
    if vector.is_linked:
        source = vector.links[0]
        uv_map = source.from_node.bl_idname == "ShaderNodeUVMap" and not source.from_node.uv_map
        tex_coord_uv = source.from_node.bl_idname == "ShaderNodeTexCoord" and source.from_socket.name == "UV"
        if not (uv_map or tex_coord_uv):
            raise Unsupported(f"Image Texture {node.name!r}: only the default UV map is supported as coordinates")
    checks = (("projection", ("FLAT",)), ("interpolation", tuple(_INTERPOLATIONS)), ("extension", ("REPEAT",)))
    for prop, allowed in checks:
        if getattr(node, prop) not in allowed:
            raise Unsupported(f"Image Texture {node.name!r} has {prop} {getattr(node, prop)}; "
                              f"{' or '.join(allowed)} is required")


def read_colorspace(image):
    """How Cycles reads an image's colour space.

    It keeps an sRGB image's stored values and decodes them after its lookup (any bit depth), and
    interpolates a Linear Rec.709 or Non-Color one as stored: the package's ``srgb`` and ``linear``.
    Every other space it converts texel by texel to scene linear through OpenColorIO before
    interpolating.  Of those, a linear space (other primaries: ACEScg, Linear Rec.2020, CIE-XYZ...)
    is a 3x3 matrix, the same applied after the lookup: ``("matrix", rows)``, for a float32 file.
    Any other file Cycles keeps converted in half floats (rounded toward zero), which a matrix after
    the lookup overestimates by 2e-4 on average (resolved by a converged render): it is baked, as a
    display or log space (Filmic, AgX, Display P3, ACEScc...) is: ``("bake", None)``, its texels
    converted at export.
    """
    name = image.colorspace_settings.name
    if name in _COLORSPACES:
        return _COLORSPACES[name], None
    if name in _UNREPRODUCED:
        raise Unsupported(f"image {image.name!r} has colour space {name!r}: {_UNREPRODUCED[name]} (not supported)")
    matrix = scene_linear_matrix(name)
    if matrix is not None and _float32_file(image, _image_source(image)):
        return "matrix", matrix
    return "bake", None


@functools.lru_cache(maxsize=None)
def scene_linear_matrix(colorspace):
    """The 3x3 (rows) taking RGB of a linear ``colorspace`` to scene linear, from Blender's own
    conversion of its primaries (``to_scene_linear``), or None for a space that is not linear (the
    conversion of ``_PROBE_COLORS`` is not the matrix's within float32 rounding)."""
    converted = to_scene_linear(_PROBE_COLORS[None], colorspace)[0].astype(np.float64)
    matrix = converted[:3].T
    if not np.allclose(_PROBE_COLORS @ matrix.T, converted, rtol=1e-5, atol=1e-7):
        return None
    return tuple(tuple(float(x) for x in row) for row in matrix)


def to_scene_linear(rgb, colorspace):
    """Blender's conversion of (H, W, 3) colours from ``colorspace`` to scene linear, float32.

    There is no Python call for it: the colours are written as they are to a float EXR (Non-Color)
    and read back with ``colorspace`` set, which Blender converts on load through OpenColorIO, the
    library and configuration Cycles converts its textures with.
    """
    rgb = np.asarray(rgb, np.float32)
    height, width = rgb.shape[:2]
    path = _write_exr(rgb, os.path.join(_temporary_folder(), f"colours-{uuid.uuid4().hex}.exr"))
    image = bpy.data.images.load(path, check_existing=False)
    try:
        image.colorspace_settings.name = colorspace
        pixels = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(pixels)
    finally:
        bpy.data.images.remove(image)
        os.remove(path)
    return pixels.reshape(height, width, 4)[..., :3]


def _temporary_folder():
    """Blender's session temporary folder (removed when Blender exits)."""
    return bpy.app.tempdir or tempfile.gettempdir()


def _write_exr(rgb, path):
    """Write (H, W, 3) float32 colours (Blender's row order, bottom first) as stored to a float EXR."""
    height, width = rgb.shape[:2]
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., :3] = rgb
    image = bpy.data.images.new("autoblend-colours", width, height, alpha=True, float_buffer=True)
    try:
        image.colorspace_settings.name = "Non-Color"
        image.pixels.foreach_set(rgba.ravel())
        image.filepath_raw, image.file_format = path, "OPEN_EXR"
        image.save()
    finally:
        bpy.data.images.remove(image)
    return path


def cycles_half(values):
    """float32 -> half float -> float32 as Cycles stores a texel it converted: rounded toward zero
    (``float_to_half_image`` truncates the mantissa; half subnormals kept, as measured), magnitudes
    clamped to 65504."""
    x = np.clip(np.asarray(values, np.float32), -65504.0, 65504.0)
    h = x.astype(np.float16)
    h = np.where(np.abs(h.astype(np.float32)) > np.abs(x), np.nextafter(h, np.float16(0.0)), h)
    return h.astype(np.float32)


def _baked_texels(image):
    """(H, W, 3) texels of an image in a colour space ``colorspace`` bakes, as Cycles keeps them:
    converted to scene linear by OpenColorIO, Blender's row order.

    A float32 file (EXR, HDR) Cycles converts in float32: what Blender's own conversion on load gives.
    Any other (8- and 16-bit files, half EXR) it reads as half floats (rounded), converts and stores
    as half floats again (``cycles_half``).  Measured (``tests/measure_colorspace.py``): float32 files
    bit-exact; the others within 1e-7 to 4e-4 per texel for Filmic, AgX Log, ACEScc / ACEScct and
    Khronos PBR Neutral (1e-3 to 6e-3 without the half floats), but up to 3e-3 to 2.5e-2 for AgX Base
    sRGB, ACES 2.0 sRGB, Display P3 and others, where Cycles' own conversion differs from Blender's."""
    source = _image_source(image)
    stored = bpy.data.images.load(source, check_existing=False)
    try:
        stored.colorspace_settings.name = "Non-Color"
        width, height = stored.size
        pixels = np.empty(width * height * 4, np.float32)
        stored.pixels.foreach_get(pixels)
    finally:
        bpy.data.images.remove(stored)
    rgb = pixels.reshape(height, width, 4)[..., :3]
    name = image.colorspace_settings.name
    if _float32_file(image, source):
        return to_scene_linear(rgb, name)
    return cycles_half(to_scene_linear(rgb.astype(np.float16).astype(np.float32), name))


# OpenEXR: magic number, and the channel list's pixel type of 32-bit floats.
_EXR_MAGIC, _EXR_FLOAT = 20000630, 2


def _float32_file(image, source):
    """Whether the image file stores float32 texels (Radiance HDR; an EXR with a float channel)."""
    if image.file_format == "HDR":
        return True
    if image.file_format not in ("OPEN_EXR", "OPEN_EXR_MULTILAYER"):
        return False
    with open(source, "rb") as file:
        header = file.read(1 << 16)
    try:
        return _exr_has_float_channel(header)
    except (IndexError, ValueError):   # a header beyond 64 kB, or a broken file: Blender's job to report
        return False


def _exr_has_float_channel(header):
    if int.from_bytes(header[:4], "little") != _EXR_MAGIC:
        return False
    at = 8
    while header[at] != 0:   # attributes: name, type, size, value (the first part's header)
        name_end = header.index(b"\0", at)
        type_end = header.index(b"\0", name_end + 1)
        size = int.from_bytes(header[type_end + 1:type_end + 5], "little")
        value = header[type_end + 5:type_end + 5 + size]
        if header[name_end + 1:type_end] == b"chlist":
            channel = 0
            while value[channel] != 0:   # name, pixel type (int32), pLinear, reserved, x / y sampling
                name_end = value.index(b"\0", channel)
                if int.from_bytes(value[name_end + 1:name_end + 5], "little") == _EXR_FLOAT:
                    return True
                channel = name_end + 17
            return False
        at = type_end + 5 + size
    return False


def _baked_file(image, textures):
    """Package path of a linear float EXR of the image's texels converted as Cycles does
    (``_baked_texels``), baked once per export however many materials use the image."""
    key = "\0".join((image.name, _image_source(image), image.colorspace_settings.name))
    path = os.path.join(_temporary_folder(), f"baked-{hashlib.sha1(key.encode()).hexdigest()}.exr")
    if path not in textures.values():
        _write_exr(_baked_texels(image), path)
    return _register_texture(image, ".linear.exr", path, textures)


# Bits per pixel of Blender images without an alpha channel (grey, RGB at 8, 16, 32 bits).
_OPAQUE_DEPTHS = (8, 24, 48, 96)


def _check_alpha(image):
    """Refuse transparent texels whose colour Cycles premultiplies by their alpha.

    Cycles' Color output is the texels' colour times alpha (its image loader associates alpha) unless
    the image's Alpha is None or Channel Packed or its colour space is data (Non-Color); the loader
    drops alpha.  An alpha channel that is 1 everywhere changes nothing.  In a colour space converted
    through OpenColorIO, Cycles divides the alpha out before converting and multiplies it back after,
    by alpha modes in ways not reproduced here: any transparent texel is refused there."""
    converted = image.colorspace_settings.name not in _COLORSPACES
    if not converted and (image.alpha_mode in ("NONE", "CHANNEL_PACKED") or image.colorspace_settings.name == "Non-Color"):
        return
    if _has_transparent_texels(image):
        if converted:
            raise Unsupported(f"image {image.name!r} has transparent texels in colour space "
                              f"{image.colorspace_settings.name!r}, which Cycles converts through OpenColorIO with "
                              "their alpha divided out (not supported); use an opaque image")
        raise Unsupported(f"image {image.name!r} has transparent texels, whose colour Cycles multiplies by "
                          "their alpha; set its Alpha to None or Channel Packed (colour as stored), or use an "
                          "opaque image")


def _has_transparent_texels(image):
    """Whether a texel's stored alpha is below 1 (Blender's pixels keep the file's alpha)."""
    if image.depth in _OPAQUE_DEPTHS or image.channels != 4:
        return False
    pixels = np.empty(len(image.pixels), np.float32)
    image.pixels.foreach_get(pixels)
    return bool((pixels[3::4] < 1.0).any())


def texture_file(image, textures):
    """Package-relative path of an image, registering its source file in ``textures``."""
    source = _image_source(image)
    return _register_texture(image, os.path.splitext(source)[1].lower(), source, textures)


def _image_source(image):
    """The image's file on disk."""
    if image.packed_file is not None:
        raise Unsupported(f"image {image.name!r} is packed into the .blend; unpack it to a file")
    source = bpy.path.abspath(image.filepath, library=image.library)
    if image.source != "FILE" or not os.path.isfile(source):
        raise Unsupported(f"image {image.name!r} has no file on disk ({source or 'generated'})")
    return source


def _register_texture(image, extension, source, textures):
    """``textures/<image name><extension>``, registered in ``textures`` as a copy of ``source``."""
    stem = "".join(c if c.isalnum() or c in "._-" else "_" for c in os.path.splitext(image.name)[0])
    rel = f"textures/{stem}{extension}"
    if textures.get(rel, source) != source:
        raise Unsupported(f"two images map to the package file {rel}; rename image {image.name!r}")
    textures[rel] = source
    return rel
