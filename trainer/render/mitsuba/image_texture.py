"""Blender's Image Texture as Cycles looks it up, as a Mitsuba 3 texture plugin (``autoblend_image``).

Cycles keeps an image whose colour space is sRGB as the file's encoded values (8-bit, 16-bit or
float alike: ``ImageMetaData::detect_colorspace`` sets ``compress_as_srgb`` for every sRGB image) and
decodes after the bilinear lookup (``svm_image_texture``: ``kernel_tex_image_interp``, then
``color_srgb_to_linear_v4``).  Mitsuba's ``bitmap`` decodes every texel first and interpolates the
linear values, which differs at texel-scale edges (an 8x8 checker magnified: red -4.5%).  This
plugin interpolates the encoded texels and then applies Cycles' sRGB curve
(``color_srgb_to_linear``: c / 12.92 below 0.04045, clamped at 0; else ((c + 0.055) / 1.055)^2.4);
a linear image (Linear Rec.709, Non-Color) is interpolated as stored.  A linear colour space of
other primaries (ACEScg, Linear Rec.2020, CIE-XYZ...), which Cycles converts texel by texel to
scene linear with OpenColorIO before interpolating, is a ``matrix`` applied after the lookup: the
same result, the conversion being linear (the exporter derives the matrix from Blender's own
colour management; the display and log spaces it bakes into a linear file).  ``interpolation``
``closest`` looks up the one texel under the point (Cycles' ``interp_closest``: texel floor(u W)).

Lookup as Cycles' ``interp_linear`` with Repeat: texel centres at (i + 0.5) / W, the four
neighbours wrapped around.  Mitsuba's ``uv`` has ``v`` from the top (the loader flips Blender's),
the bitmap's row 0 is the top row, so row ``v H - 0.5`` is Cycles' row ``(1 - v) H - 0.5`` counted
from the bottom.  The texels are kept as a plain ``mi.Float`` and gathered by hand: Dr.Jit textures
and Mitsuba's own ``bitmap`` state need not be visible to the tagged path tracer's frozen
(``dr.freeze``) kernels, a Python attribute is (as the Principled plugin's tables).

The colour drops the alpha channel (Cycles' Color output premultiplies by it unless the image's
Alpha is None or Channel Packed, or the colour space is Non-Color: the exporter refuses the other
cases when a texel is transparent).  ``channel`` ``alpha`` is the node's Alpha output instead: the
stored alpha interpolated as the colour is (``svm_image_texture`` leaves ``w`` undecoded; 1 for an
image without alpha), a Principled BSDF's Alpha as the ``mask``'s opacity.
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)

COLORSPACES = ("srgb", "linear")
CHANNELS = ("color", "alpha")
INTERPOLATIONS = ("linear", "closest")
# Gauss-Legendre points per texel cell along each axis for ``mean``.
_MEAN_POINTS = 4


def srgb_to_linear(c):
    """Cycles' ``color_srgb_to_linear`` of encoded values (numpy or Dr.Jit arrays)."""
    if isinstance(c, np.ndarray):
        return np.where(c < 0.04045, np.maximum(c, 0.0) / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return dr.select(c < 0.04045, dr.maximum(c, 0.0) / 12.92, dr.power((c + 0.055) / 1.055, 2.4))


def encoded_texels(path, channel="color"):
    """The image file's texels as stored, (H, W, 3) float64 with row 0 at the top: 8- and 16-bit
    integers over 255 / 65535 (no decoding), floats as they are; grey replicated, alpha dropped.
    ``channel`` ``alpha``: the alpha channel replicated instead (1 where the file has none)."""
    pixels = np.asarray(mi.Bitmap(str(path)))
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(pixels.dtype, 1.0)
    pixels = pixels.astype(np.float64) / scale
    channels = pixels.shape[-1]
    if channel == "alpha":
        alpha = pixels[..., -1:] if channels in (2, 4) else np.ones_like(pixels[..., :1])
        return np.repeat(alpha, 3, axis=-1)
    return np.repeat(pixels[..., :1], 3, axis=-1) if channels <= 2 else pixels[..., :3]


def nearest(texels, u, v):
    """Cycles' Repeat closest lookup of (H, W, C) top-down ``texels`` at Mitsuba (u, v) arrays."""
    height, width = texels.shape[:2]
    i = np.floor(np.asarray(u) * width).astype(np.int64) % width
    j = np.floor(np.asarray(v) * height).astype(np.int64) % height
    return texels[j, i]


def bilinear(texels, u, v):
    """Cycles' Repeat bilinear lookup of (H, W, C) top-down ``texels`` at Mitsuba (u, v) arrays."""
    height, width = texels.shape[:2]
    x, y = np.asarray(u) * width - 0.5, np.asarray(v) * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    tx, ty = (x - x0)[..., None], (y - y0)[..., None]
    i0, j0 = x0.astype(np.int64) % width, y0.astype(np.int64) % height
    i1, j1 = (i0 + 1) % width, (j0 + 1) % height
    return ((1 - ty) * ((1 - tx) * texels[j0, i0] + tx * texels[j0, i1])
            + ty * ((1 - tx) * texels[j1, i0] + tx * texels[j1, i1]))


class ImageTexture(mi.Texture):
    """Plugin ``autoblend_image``.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``filename`` | string | image file (PNG, JPEG, EXR, ...; what ``mi.Bitmap`` reads) | required |
    | ``colorspace`` | string | ``srgb``: decoded after the lookup; ``linear``: used as stored | ``srgb`` |
    | ``matrix`` | transform | its upper-left 3x3 multiplies the (decoded) RGB after the lookup | identity |
    | ``interpolation`` | string | ``linear`` (bilinear) or ``closest`` (one texel) | ``linear`` |
    | ``channel`` | string | ``color`` (the Color output) or ``alpha`` (the Alpha output, grey) | ``color`` |

    ``eval`` / ``eval_3`` give the RGB colour (``alpha``: the alpha in each channel), ``eval_1`` its
    luminance (``alpha``: the alpha itself) (Mitsuba's Rec.709
    ``luminance``, Cycles' ``rgb_to_gray`` for a Mix Shader's Fac), ``mean`` the mean of ``eval``
    over the unit square.  Limitations: Linear and Closest interpolation, Repeat only (the exporter
    refuses the others); no mip-mapping (Cycles has none either).
    """

    def __init__(self, props):
        mi.Texture.__init__(self, props)
        self.filename = str(props.get("filename"))
        self.colorspace = str(props.get("colorspace", "srgb"))
        if self.colorspace not in COLORSPACES:
            raise ValueError(f"autoblend_image {self.id()!r}: colorspace {self.colorspace!r} is not one of "
                             f"{', '.join(COLORSPACES)}")
        self.interpolation = str(props.get("interpolation", "linear"))
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"autoblend_image {self.id()!r}: interpolation {self.interpolation!r} is not one of "
                             f"{', '.join(INTERPOLATIONS)}")
        self.channel = str(props.get("channel", "color"))
        if self.channel not in CHANNELS:
            raise ValueError(f"autoblend_image {self.id()!r}: channel {self.channel!r} is not one of "
                             f"{', '.join(CHANNELS)}")
        if self.channel == "alpha" and (self.colorspace != "linear" or "matrix" in props):
            raise ValueError(f"autoblend_image {self.id()!r}: the alpha channel is used as stored "
                             "(colorspace linear, no matrix)")
        matrix = np.array(props.get("matrix").matrix, np.float64)[:3, :3] if "matrix" in props else None
        self.matrix = None if matrix is None or (matrix == np.eye(3)).all() else matrix
        texels = encoded_texels(self.filename, self.channel)
        self.height, self.width = texels.shape[:2]
        self.texels = mi.Float(texels.astype(np.float32).ravel())
        self.mean_value = None   # computed on the first call: seconds for a 4k image, rarely asked for

    def _mean_color(self, texels):
        """Mean RGB over the unit square of the decoded lookup: Gauss-Legendre points in each
        cell between four texel centres (the decoded bilinear is smooth there), a few rows at a time."""
        nodes, weights = np.polynomial.legendre.leggauss(_MEAN_POINTS)
        nodes, weights = 0.5 * (nodes + 1.0), 0.5 * weights
        u = ((np.arange(self.width)[:, None] + 0.5 + nodes) / self.width).ravel()
        wu = np.tile(weights, self.width)
        total, rows = np.zeros(3), max(1, (1 << 20) // (self.width * _MEAN_POINTS ** 2))
        for top in range(0, self.height, rows):
            j = np.arange(top, min(top + rows, self.height))
            v = ((j[:, None] + 0.5 + nodes) / self.height).ravel()
            wv = np.tile(weights, len(j))
            values = bilinear(texels, u[None, :], v[:, None])
            values = srgb_to_linear(values) if self.colorspace == "srgb" else values
            total += np.einsum("i,j,ijc->c", wv, wu, values)
        return total / (self.width * self.height)

    def _mean_closest(self, texels):
        values = srgb_to_linear(texels) if self.colorspace == "srgb" else texels
        return values.mean(axis=(0, 1))

    def eval_3(self, si, active=True):
        value = self._closest(si, active) if self.interpolation == "closest" else self._bilinear(si, active)
        value = mi.Color3f(srgb_to_linear(value)) if self.colorspace == "srgb" else value
        if self.matrix is None:
            return value
        m = self.matrix.tolist()
        return mi.Color3f(*(m[r][0] * value.x + m[r][1] * value.y + m[r][2] * value.z for r in range(3)))

    def _texel(self, i, j, active):
        return dr.gather(mi.Color3f, self.texels, j * self.width + i, active)

    def _wrapped(self, x, size):
        """floor(x) wrapped into [0, size): rounding can put it on the size itself (huge coordinates),
        a non-finite coordinate gives any index: keep every gather inside the texels."""
        x0 = dr.floor(x)
        i = mi.UInt32(x0 - size * dr.floor(x0 / size))
        return dr.minimum(dr.select(i == size, 0, i), size - 1)

    def _closest(self, si, active):
        return self._texel(self._wrapped(si.uv.x * self.width, self.width),
                           self._wrapped(si.uv.y * self.height, self.height), active)

    def _bilinear(self, si, active):
        x = si.uv.x * self.width - 0.5
        y = si.uv.y * self.height - 0.5
        tx, ty = x - dr.floor(x), y - dr.floor(y)
        i0, j0 = self._wrapped(x, self.width), self._wrapped(y, self.height)
        # The neighbours wrap by one step.
        i1 = dr.select(i0 + 1 == self.width, 0, i0 + 1)
        j1 = dr.select(j0 + 1 == self.height, 0, j0 + 1)
        texel = self._texel
        return dr.lerp(dr.lerp(texel(i0, j0, active), texel(i1, j0, active), tx),
                       dr.lerp(texel(i0, j1, active), texel(i1, j1, active), tx), ty)

    def eval(self, si, active=True):
        return self.eval_3(si, active)

    def eval_1(self, si, active=True):
        value = self.eval_3(si, active)
        return value.x if self.channel == "alpha" else mi.luminance(value)

    def mean(self):
        # Mitsuba's ``mean`` of an RGB texture is the luminance of its mean colour (as ``bitmap``'s).
        if self.mean_value is None:
            texels = np.asarray(self.texels, np.float64).reshape(self.height, self.width, 3)
            mean = self._mean_closest(texels) if self.interpolation == "closest" else self._mean_color(texels)
            mean = mean if self.matrix is None else self.matrix @ mean
            mean = mi.Color3f(*map(float, mean))
            self.mean_value = dr.slice(mean.x if self.channel == "alpha" else mi.luminance(mean))
        return self.mean_value

    def is_spatially_varying(self):
        return True

    def resolution(self):
        return mi.ScalarVector2i(self.width, self.height)

    def to_string(self):
        matrix = "" if self.matrix is None else f", matrix={np.round(self.matrix, 6).tolist()}"
        return (f"ImageTexture[filename={self.filename!r}, colorspace={self.colorspace}{matrix}, "
                f"interpolation={self.interpolation}, channel={self.channel}, size={self.width}x{self.height}]")


mi.register_texture("autoblend_image", lambda props: ImageTexture(props))
