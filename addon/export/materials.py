"""Blender shader node trees -> scene package materials and world, or the reason they cannot be.

Only node setups whose Cycles rendering has an exact Mitsuba counterpart are accepted (see
``docs/conventions.md``).  Every function raises ``Unsupported`` with a short reason; the caller
collects the reasons of every object / material and reports them together.
"""

import dataclasses
import functools
import hashlib
import math
import os
import tempfile
import uuid

import bpy
import numpy as np

from ..core.scene_package import IDENTITY, SMOOTH_ALPHA, Material, Texture, World

_OUTPUT_TARGETS = ("ALL", "CYCLES")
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
# Equirectangular lookup: Blender maps a world direction (x, y, z) to u = 0.5 - atan2(y, x) / 2pi,
# v = acos(z) / pi from the top; Mitsuba's envmap maps a local (x, y, z) to u = atan2(x, -z) / 2pi,
# v = acos(y) / pi.  Local (y, z, x) = world (x, y, z) makes both the same.
ENVMAP_TO_WORLD = ((0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class Unsupported(Exception):
    """A node setup with no exact scene package equivalent; the message says what and why."""


def surface_node(tree, what):
    """The shader node linked to the active output's Surface (Material or World Output)."""
    outputs = [n for n in tree.nodes if n.bl_idname in ("ShaderNodeOutputMaterial", "ShaderNodeOutputWorld")
               and n.target in _OUTPUT_TARGETS]
    active = [n for n in outputs if n.is_active_output] or outputs
    if not active:
        raise Unsupported(f"{what} has no output node")
    output = active[0]
    for name in ("Volume", "Displacement"):
        socket = output.inputs.get(name)
        if socket is not None and socket.is_linked:
            raise Unsupported(f"{what} uses a {name} shader (not supported)")
    surface = output.inputs["Surface"]
    if not surface.is_linked:
        raise Unsupported(f"{what} has nothing linked to Surface")
    return _linked_node(surface)


def _linked_node(socket):
    node = socket.links[0].from_node
    while node.bl_idname == "NodeReroute":
        node = node.inputs[0].links[0].from_node
    return node


def gather_material(material, textures):
    """A ``Material`` for a Blender material; image files it needs are added to ``textures``."""
    if material is None:
        raise Unsupported("no material (Cycles renders it with its default grey surface)")
    if material.node_tree is None:
        return Material("diffuse", color=tuple(material.diffuse_color[:3]))
    return _shader(surface_node(material.node_tree, f"material {material.name!r}"), textures)


def _shader(node, textures):
    """The ``Material`` of a shader node (a BSDF, an emission, or a Mix or Add Shader of those)."""
    gather = _BSDFS.get(node.bl_idname)
    if gather is None:
        raise Unsupported(f"shader node {node.name!r} ({node.bl_idname}) is not supported; "
                          f"use one of {', '.join(_BSDFS)}")
    if "Normal" in node.inputs and node.inputs["Normal"].is_linked:
        raise Unsupported(f"node {node.name!r} has a Normal input linked (normal maps are not supported)")
    return gather(node, textures)


def _mix(node, textures):
    """Cycles' Mix Shader: (1 - Fac) x the first shader + Fac x the second (Fac clamped to [0, 1],
    constant or an Image Texture's Color, whose luminance Cycles takes)."""
    fac = node.inputs[0]
    layers = _layers(node, node.inputs[1:3], "Mix Shader", "mixes", textures)
    if fac.is_linked:
        factor = _color(fac, textures)
    else:
        factor = min(max(float(fac.default_value), 0.0), 1.0)
    return Material("mix", factor=factor, layers=layers)


def _add(node, textures):
    """Cycles' Add Shader: the sum of the two shaders' closures, each at full weight (no
    normalisation: two BSDFs of albedo 0.6 reflect 1.2).  With one input empty it is the other
    shader alone (an unlinked closure input compiles to nothing)."""
    linked = [socket for socket in node.inputs[0:2] if socket.is_linked]
    if len(linked) == 1:
        return _shader(_linked_node(linked[0]), textures)
    return Material("add", layers=_layers(node, node.inputs[0:2], "Add Shader", "adds", textures))


def _layers(node, sockets, kind, verb, textures):
    """The two materials of a Mix or Add Shader: both shaders must be linked and neither may emit;
    both must be smooth (delta) or both not (the package's rule: SPPM gathers at the first vertex
    with a non-delta lobe)."""
    layers = []
    for socket in sockets:
        if not socket.is_linked:
            raise Unsupported(f"{kind} {node.name!r} has an empty Shader input (it adds nothing: "
                              "connect a BSDF, or use the other shader alone)")
        layers.append(_shader(_linked_node(socket), textures))
    if any(layer.emits() for layer in layers):
        raise Unsupported(f"{kind} {node.name!r} {verb} an emission (not supported: emit from a separate material)")
    if any(layer.opacity is not None for layer in layers):
        raise Unsupported(f"{kind} {node.name!r} {verb} a Principled BSDF with Alpha < 1 (not supported: only a "
                          "material's own Principled BSDF may be partly transparent)")
    if layers[0].delta() != layers[1].delta():
        raise Unsupported(f"{kind} {node.name!r} {verb} a smooth (Roughness 0) mirror or glass with a rough or "
                          "diffuse BSDF; SPPM cannot gather such a surface (give the smooth one a Roughness)")
    return tuple(layers)


def _diffuse(node, textures):
    """Lambert, or with a Roughness Cycles' Oren-Nayar: the ``principled`` material's diffuse base
    with its specular layer off (the same closure in Cycles)."""
    color, roughness = _color(node.inputs["Color"], textures), _value(node, "Roughness")
    if roughness == 0.0:
        return Material("diffuse", color=color)
    return Material("principled", color=color, specular_ior_level=0.0, diffuse_roughness=min(roughness, 1.0))


def _glossy(node, textures):
    roughness = _value(node, "Roughness")
    _require_value(node, "Anisotropy", 0.0, "anisotropic lobes are not supported")
    return Material("conductor", color=_color(node.inputs["Color"], textures), roughness=roughness,
                    multiscatter=_multiscatter(node, roughness))


def _glass(node, textures):
    roughness = _value(node, "Roughness")
    _require_value(node, "Thin Film Thickness", 0.0, "thin film is not supported")
    ior = _value(node, "IOR")
    if ior <= 1.0:
        raise Unsupported(f"node {node.name!r} has IOR {ior}; the package needs IOR > 1")
    return Material("dielectric", color=_color(node.inputs["Color"], textures), roughness=roughness, ior=ior,
                    multiscatter=_multiscatter(node, roughness))


def _emission(node, textures):
    return Material("emission", radiance=_emitted(node, "Color", "Strength"), two_sided=True)


# Inputs of a Principled BSDF that must keep their default: the layers and effects the package
# has no material for (their Cycles closures are not reproduced; trainer/render/mitsuba/principled.py).
_PRINCIPLED_OFF = {"Sheen Weight": 0.0, "Subsurface Weight": 0.0, "Thin Film Thickness": 0.0,
                   "Anisotropic": 0.0}
# Distribution -> Multiscatter GGX energy compensation (the same for the Glossy and Glass nodes).
_PRINCIPLED_DISTRIBUTIONS = {"GGX": False, "MULTI_GGX": True}


def _principled(node, textures):
    """A Lambertian ``diffuse`` when the specular layer is off (Metallic 0, Specular IOR Level 0),
    Diffuse Roughness is 0, nothing is emitted and there is no coat, else a ``principled`` material
    (coat, metal, dielectric specular and diffuse, as Cycles layers them, and its emission: a
    constant Emission Color x Strength); with a Transmission Weight, the glass (``dielectric``) or
    mixes of it with those layers."""
    wrong = [f"{name} = {_value(node, name):g}" for name, want in _PRINCIPLED_OFF.items()
             if _value(node, name) != want]
    if wrong:
        raise Unsupported(f"Principled BSDF {node.name!r} has {', '.join(wrong)}; supported are "
                          f"{', '.join(f'{k} {v:g}' for k, v in _PRINCIPLED_OFF.items())} (sheen, "
                          "subsurface, thin film and anisotropy are not)")
    # Cycles adds the emission closure beside the BSDF's, attenuated only by sheen, coat and alpha.
    radiance = (0.0, 0.0, 0.0) if _value(node, "Emission Strength") == 0.0 else \
        _emitted(node, "Emission Color", "Emission Strength")
    emits = max(radiance) > 0.0
    opacity = _principled_alpha(node, emits)
    coat = _principled_coat(node, emits)
    surface = _principled_surface(node, textures, radiance, coat)
    return surface if opacity is None else dataclasses.replace(surface, opacity=opacity)


def _principled_alpha(node, emits):
    """The package's ``opacity`` (None: opaque): Cycles makes the surface (1 - Alpha) x a
    transparent closure + Alpha x the rest, Alpha clamped to [0, 1]."""
    alpha = min(max(_value(node, "Alpha"), 0.0), 1.0)
    if alpha >= 1.0:
        return None
    if emits:
        raise Unsupported(f"Principled BSDF {node.name!r} emits and has Alpha {alpha:g}; a partly transparent "
                          "emitter is not supported (a two-sided emitter is two surfaces, and light would pass both)")
    return alpha


def _principled_surface(node, textures, radiance, coat):
    """Everything but the Alpha: the layers, or the glass and its mixes with them."""
    emits = max(radiance) > 0.0
    transmission = min(max(_value(node, "Transmission Weight"), 0.0), 1.0)   # Cycles saturates it
    if transmission > 0.0:
        if emits or coat:
            what = "emits" if emits else "has a coat"
            raise Unsupported(f"Principled BSDF {node.name!r} {what} and has Transmission Weight {transmission:g}; "
                              f"{'an emitting' if emits else 'a coated'} glass is not supported")
        return _principled_transmissive(node, transmission, textures)
    return _principled_layers(node, textures, _value(node, "Metallic"), radiance, coat)


def _principled_layers(node, textures, metallic, radiance=(0.0, 0.0, 0.0), coat=None):
    """The closures of Transmission Weight 0 at ``metallic``: a Lambertian ``diffuse`` when the
    specular layer is off, nothing is emitted and there is no coat, else a ``principled``."""
    coat = coat or {}
    emits = max(radiance) > 0.0
    base = _color(node.inputs["Base Color"], textures)
    level = _value(node, "Specular IOR Level")
    sigma = min(max(_value(node, "Diffuse Roughness"), 0.0), 1.0)
    if metallic == 0.0 and level == 0.0:
        if sigma == 0.0 and not emits and not coat:
            return Material("diffuse", color=base)
        return Material("principled", color=base, specular_ior_level=0.0, diffuse_roughness=sigma,
                        radiance=radiance, **coat)
    if node.distribution not in _PRINCIPLED_DISTRIBUTIONS:
        raise Unsupported(f"Principled BSDF {node.name!r} uses the {node.distribution} distribution; "
                          f"use {' or '.join(_PRINCIPLED_DISTRIBUTIONS)}")
    roughness, ior = _value(node, "Roughness"), _value(node, "IOR")
    if roughness ** 2 < SMOOTH_ALPHA:
        raise Unsupported(f"Principled BSDF {node.name!r} has Roughness {roughness:g}; at least "
                          f"{SMOOTH_ALPHA ** 0.5:.4f} is needed (a smooth specular layer over the diffuse base is "
                          "a BSDF with delta and non-delta lobes, which SPPM cannot gather)")
    if ior <= 1.0:
        raise Unsupported(f"Principled BSDF {node.name!r} has IOR {ior:g}; it must be > 1")
    tint = node.inputs["Specular Tint"]
    if tint.is_linked:
        raise Unsupported(f"node {node.name!r} has its Specular Tint input linked (only constants are supported)")
    return Material("principled", color=base, roughness=roughness, ior=ior, metallic=metallic,
                    specular_ior_level=level, specular_tint=tuple(float(c) for c in tint.default_value[:3]),
                    multiscatter=_PRINCIPLED_DISTRIBUTIONS[node.distribution], diffuse_roughness=sigma,
                    radiance=radiance, **coat)


def _principled_transmissive(node, transmission, textures):
    """Transmission Weight t > 0 (Metallic m): Cycles' closures are m x metal + (1 - m) t x glass +
    (1 - m)(1 - t) x (specular + diffuse), each closure set up as at t = 0 or t = 1 alone (the
    weights only scale them), so the package's mixes reproduce the sum exactly: a mix of factor t
    of the t = 0 layers and the glass, inside a mix of factor m with the metal (Metallic 1)."""
    glass = _principled_glass(node)
    metallic = min(max(_value(node, "Metallic"), 0.0), 1.0)
    if (transmission < 1.0 or metallic > 0.0) and glass.delta():
        beside = "the diffuse and specular layers" if transmission < 1.0 else "the metal"
        raise Unsupported(f"Principled BSDF {node.name!r} has Transmission Weight {transmission:g} and Roughness "
                          f"{glass.roughness:g}: its smooth glass lobe beside {beside} is a BSDF with delta and "
                          f"non-delta lobes, which SPPM cannot gather (give it a Roughness of at least "
                          f"{SMOOTH_ALPHA ** 0.5:.4f})")
    surface = glass
    if transmission < 1.0:
        surface = Material("mix", factor=transmission, layers=(_principled_layers(node, textures, 0.0), glass))
    if metallic > 0.0:
        surface = Material("mix", factor=metallic, layers=(surface, _principled_layers(node, textures, 1.0)))
    return surface


def _principled_coat(node, emits):
    """The coat's package fields ({} for Coat Weight 0): Cycles' dielectric GGX lobe on top (always
    energy-compensated) that attenuates every layer below by its albedo and its Coat Tint."""
    weight = _value(node, "Coat Weight")
    if weight <= 0.0:
        return {}
    name = f"Principled BSDF {node.name!r}"
    if weight > 1.0:
        raise Unsupported(f"{name} has Coat Weight {weight:g}; at most 1 is supported")
    if emits:
        raise Unsupported(f"{name} emits under a coat: Cycles attenuates the emission by the coat for each "
                          "view direction, which a Mitsuba area emitter cannot do (emission under a coat is "
                          "not supported)")
    if node.inputs["Coat Normal"].is_linked:
        raise Unsupported(f"{name} has its Coat Normal linked (normal maps are not supported)")
    roughness, ior = _value(node, "Coat Roughness"), _value(node, "Coat IOR")
    if roughness ** 2 < SMOOTH_ALPHA:
        raise Unsupported(f"{name} has Coat Roughness {roughness:g} (Blender's default is 0.03); at least "
                          f"{SMOOTH_ALPHA ** 0.5:.4f} is needed (a smooth coat over the layers below is a BSDF "
                          "with delta and non-delta lobes, which SPPM cannot gather)")
    if ior <= 1.0:
        raise Unsupported(f"{name} has Coat IOR {ior:g}; it must be > 1")
    tint = node.inputs["Coat Tint"]
    if tint.is_linked:
        raise Unsupported(f"node {node.name!r} has its Coat Tint input linked (only constants are supported)")
    return {"coat_weight": weight, "coat_roughness": roughness, "coat_ior": ior,
            "coat_tint": tuple(max(float(c), 0.0) for c in tint.default_value[:3])}


def _principled_glass(node):
    """Cycles' Principled glass closure (Transmission Weight 1 alone: the layers below it get weight
    1 - 1 = 0): reflection with the dielectric Fresnel of IOR (not Specular IOR Level's) in white,
    refraction tinted by sqrt(Base Color) at each crossing, GGX of Roughness^2 with the node's
    distribution."""
    tint = node.inputs["Specular Tint"]
    if tint.is_linked or tuple(tint.default_value[:3]) != (1.0, 1.0, 1.0):
        raise Unsupported(f"Principled BSDF {node.name!r} is a glass with a Specular Tint; only white is supported")
    if node.inputs["Base Color"].is_linked:
        raise Unsupported(f"Principled BSDF {node.name!r} is a glass with a linked Base Color; only a constant "
                          "colour is supported (its transmission tint is the square root of it)")
    ior, roughness = _value(node, "IOR"), _value(node, "Roughness")
    if ior <= 1.0:
        raise Unsupported(f"Principled BSDF {node.name!r} has IOR {ior:g}; it must be > 1")
    base = np.clip(np.asarray(node.inputs["Base Color"].default_value[:3], np.float64), 0.0, 1.0)
    return Material("dielectric", color=tuple(float(c) for c in np.sqrt(base)), roughness=roughness, ior=ior,
                    multiscatter=_multiscatter(node, roughness), reflection_color=(1.0, 1.0, 1.0))


_BSDFS = {
    "ShaderNodeBsdfDiffuse": _diffuse,
    "ShaderNodeBsdfGlossy": _glossy,
    "ShaderNodeBsdfAnisotropic": _glossy,
    "ShaderNodeBsdfGlass": _glass,
    "ShaderNodeEmission": _emission,
    "ShaderNodeBsdfPrincipled": _principled,
    "ShaderNodeMixShader": _mix,
    "ShaderNodeAddShader": _add,
}


def _multiscatter(node, roughness):
    """Whether a Glossy / Glass node's lobe is Multiscatter GGX; a zero roughness is a delta lobe
    whatever the distribution, otherwise only GGX and Multiscatter GGX are reproduced."""
    if roughness > 0.0 and node.distribution not in _PRINCIPLED_DISTRIBUTIONS:
        raise Unsupported(f"node {node.name!r} uses the {node.distribution} distribution; "
                          f"use {' or '.join(_PRINCIPLED_DISTRIBUTIONS)}")
    return _PRINCIPLED_DISTRIBUTIONS.get(node.distribution, False)


def _value(node, name):
    socket = node.inputs[name]
    if socket.is_linked:
        raise Unsupported(f"node {node.name!r} has its {name} input linked (only constants are supported)")
    return float(socket.default_value)


def _require_value(node, name, want, why):
    if name in node.inputs and _value(node, name) != want:
        raise Unsupported(f"node {node.name!r} has {name} = {_value(node, name):g}: {why}")


def _emitted(node, color_name, strength_name):
    color = node.inputs[color_name]
    if color.is_linked:
        raise Unsupported(f"node {node.name!r} has its {color_name} linked (textured emission is not supported)")
    strength = _value(node, strength_name)
    return tuple(float(c) * strength for c in color.default_value[:3])


def _color(socket, textures):
    """An RGB triple, or a ``Texture`` when an Image Texture node drives the socket."""
    if not socket.is_linked:
        return tuple(float(c) for c in socket.default_value[:3])
    node = _linked_node(socket)
    link = socket.links[0]
    if node.bl_idname != "ShaderNodeTexImage" or link.from_socket.name != "Color":
        raise Unsupported(f"socket {socket.name!r} is driven by {node.name!r} ({node.bl_idname}); "
                          "only an Image Texture's Color output is supported")
    return _image_texture(node, textures)


def _image_texture(node, textures):
    """The ``Texture`` of an Image Texture node, as Cycles reads its image (``_colorspace``)."""
    _check_image_node(node)
    image = node.image
    _check_alpha(image)
    interpolation = _INTERPOLATIONS[node.interpolation]
    colorspace, matrix = _colorspace(image)
    if colorspace == "bake":
        return Texture(_baked_file(image, textures), "linear", interpolation=interpolation)
    return Texture(_texture_file(image, textures), "linear" if colorspace == "matrix" else colorspace,
                   matrix=matrix, interpolation=interpolation)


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


def _colorspace(image):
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
    """(H, W, 3) texels of an image in a colour space ``_colorspace`` bakes, as Cycles keeps them:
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
    if image.depth in _OPAQUE_DEPTHS or not converted and (
            image.alpha_mode in ("NONE", "CHANNEL_PACKED") or image.colorspace_settings.name == "Non-Color"):
        return
    pixels = np.empty(len(image.pixels), np.float32)
    image.pixels.foreach_get(pixels)
    if image.channels == 4 and (pixels[3::4] < 1.0).any():
        if converted:
            raise Unsupported(f"image {image.name!r} has transparent texels in colour space "
                              f"{image.colorspace_settings.name!r}, which Cycles converts through OpenColorIO with "
                              "their alpha divided out (not supported); use an opaque image")
        raise Unsupported(f"image {image.name!r} has transparent texels, whose colour Cycles multiplies by "
                          "their alpha; set its Alpha to None or Channel Packed (colour as stored), or use an "
                          "opaque image")


def _texture_file(image, textures):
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


def gather_world(world, textures):
    """A ``World`` (or None for black) for Blender's world: a Background colour or an equirect map."""
    if world is None:
        return None
    visibility = world.cycles_visibility
    hidden = [v for v in ("camera", "diffuse", "glossy", "transmission", "scatter") if not getattr(visibility, v)]
    if hidden:
        raise Unsupported(f"world {world.name!r}: ray visibility {', '.join(hidden)} off is not supported")
    if world.node_tree is None:
        return _constant(tuple(world.color[:3]))
    background = surface_node(world.node_tree, f"world {world.name!r}")
    if background.bl_idname != "ShaderNodeBackground":
        raise Unsupported(f"world {world.name!r}: node {background.name!r} ({background.bl_idname}) "
                          "is not supported; use a Background node")
    color = background.inputs["Color"]
    if not color.is_linked:
        return _constant(_emitted(background, "Color", "Strength"))
    node = _linked_node(color)
    if node.bl_idname == "ShaderNodeTexSky":
        raise Unsupported(f"world {world.name!r} uses the Sky Texture {node.name!r} (not supported: bake it "
                          "to an equirectangular image and use an Environment Texture)")
    if node.bl_idname != "ShaderNodeTexEnvironment" or node.image is None:
        raise Unsupported(f"world {world.name!r}: the Background colour must be a constant or an "
                          f"Environment Texture with an image, not {node.name!r} ({node.bl_idname})")
    if node.projection != "EQUIRECTANGULAR":
        raise Unsupported(f"world {world.name!r}: Environment Texture {node.name!r} must be equirectangular")
    rotation = _environment_rotation(world, node.inputs["Vector"])
    if _colorspace(node.image) != ("linear", None):
        raise Unsupported(f"world {world.name!r}: environment image {node.image.name!r} must be Linear Rec.709 "
                          "or Non-Color (EXR/HDR)")
    strength = _value(background, "Strength")
    if strength == 0.0:
        return None
    to_world = _rotation_z(-rotation) @ np.array(ENVMAP_TO_WORLD)
    return World("envmap", texture=_texture_file(node.image, textures), strength=strength,
                 to_world=tuple(map(tuple, to_world)))


def _environment_rotation(world, vector):
    """The angle about Z by which a Mapping node turns the lookup direction (0 when unlinked).

    Blender looks the map up at ``R d`` for a world direction ``d`` (Mapping types Point and
    Vector; Texture applies ``R^-1``); only ``Texture Coordinate > Generated -> Mapping`` with a
    rotation about Z, no location and unit scale is reproduced.
    """
    if not vector.is_linked:
        return 0.0
    mapping = _linked_node(vector)
    where = f"world {world.name!r}: the Environment Texture's Vector"
    if mapping.bl_idname != "ShaderNodeMapping" or mapping.vector_type not in ("POINT", "VECTOR", "TEXTURE"):
        raise Unsupported(f"{where} must come from a Mapping node (Point, Vector or Texture), not "
                          f"{mapping.name!r} ({mapping.bl_idname})")
    source = mapping.inputs["Vector"]
    if not (source.is_linked and _linked_node(source).bl_idname == "ShaderNodeTexCoord"
            and source.links[0].from_socket.name == "Generated"):
        raise Unsupported(f"{where}: Mapping {mapping.name!r} must map Texture Coordinate > Generated")
    location, angles, scale = (_vector(mapping, name) for name in ("Location", "Rotation", "Scale"))
    if angles[0] != 0.0 or angles[1] != 0.0 or scale != (1.0, 1.0, 1.0) or (
            mapping.vector_type == "POINT" and location != (0.0, 0.0, 0.0)):
        raise Unsupported(f"{where}: Mapping {mapping.name!r} may only rotate about Z (rotation {angles}, "
                          f"location {location}, scale {scale})")
    return -angles[2] if mapping.vector_type == "TEXTURE" else angles[2]


def _vector(node, name):
    socket = node.inputs[name]
    if socket.is_linked:
        raise Unsupported(f"node {node.name!r} has its {name} input linked (only constants are supported)")
    return tuple(float(v) for v in socket.default_value)


def _rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _constant(radiance):
    return None if max(radiance) <= 0.0 else World("constant", radiance=radiance, to_world=IDENTITY)
