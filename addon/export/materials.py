"""Blender shader node trees -> scene package materials and world, or the reason they cannot be.

Only node setups whose Cycles rendering has an exact Mitsuba counterpart are accepted (see
``docs/conventions.md``).  Every function raises ``Unsupported`` with a short reason; the caller
collects the reasons of every object / material and reports them together.
"""

import dataclasses
import math

import numpy as np

from ..core.scene_package import IDENTITY, SMOOTH_ALPHA, Material, NormalMap, Texture, World
from .textures import Unsupported, float_texture, image_alpha, image_texture, read_colorspace, texture_file

_OUTPUT_TARGETS = ("ALL", "CYCLES")
# Equirectangular lookup: Blender maps a world direction (x, y, z) to u = 0.5 - atan2(y, x) / 2pi,
# v = acos(z) / pi from the top; Mitsuba's envmap maps a local (x, y, z) to u = atan2(x, -z) / 2pi,
# v = acos(y) / pi.  Local (y, z, x) = world (x, y, z) makes both the same.
ENVMAP_TO_WORLD = ((0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))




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
    result = _shader(surface_node(material.node_tree, f"material {material.name!r}"), textures)
    if result.normal_mapped() and not material.cycles.use_bump_map_correction:
        # The Mitsuba side reproduces Cycles' corrections for a mapped normal (bump shadowing of
        # diffuse lobes, the lifted normal of specular ones), which this switch turns off.
        raise Unsupported(f"material {material.name!r} has a normal map and Bump Map Correction off; turn it on")
    return result


def _shader(node, textures):
    """The ``Material`` of a shader node (a BSDF, an emission, or a Mix or Add Shader of those)."""
    gather = _BSDFS.get(node.bl_idname)
    if gather is None:
        raise Unsupported(f"shader node {node.name!r} ({node.bl_idname}) is not supported; "
                          f"use one of {', '.join(_BSDFS)}")
    if "Normal" not in node.inputs or not node.inputs["Normal"].is_linked:
        return gather(node, textures)
    normal_map = _normal_map(node, textures)
    material = gather(node, textures)
    if material.type not in _NORMAL_MAPPED:
        raise Unsupported(f"node {node.name!r} has a normal map and becomes a {material.type!r} material; normal "
                          f"maps are supported on {', '.join(_NORMAL_MAPPED)} (a Diffuse BSDF of Roughness 0, a "
                          "Glossy or Glass BSDF, a Principled BSDF with its specular layer off: Metallic 0, "
                          "Specular IOR Level 0, Diffuse Roughness 0, no coat, no transmission)")
    return dataclasses.replace(material, normal_map=normal_map)


# Package materials a normal map may perturb (Cycles builds one closure with the mapped normal).
_NORMAL_MAPPED = ("diffuse", "conductor", "dielectric")


def _normal_map(node, textures):
    """The ``NormalMap`` on a BSDF's Normal input: a Normal Map node in tangent space, constant
    Strength, its Color an Image Texture's (any colour space ``image_texture`` reads as Cycles)."""
    socket = node.inputs["Normal"]
    source, link = _linked_node(socket), socket.links[0]
    where = f"node {node.name!r}: its Normal input"
    if source.bl_idname == "ShaderNodeBump":
        raise Unsupported(f"{where} comes from the Bump node {source.name!r} (bump maps are not supported; "
                          "bake them to a tangent-space normal map)")
    if source.bl_idname != "ShaderNodeNormalMap" or link.from_socket.name != "Normal":
        raise Unsupported(f"{where} comes from {source.name!r} ({source.bl_idname} {link.from_socket.name}); "
                          "only a Normal Map node is supported")
    problems = []
    if source.space != "TANGENT":
        problems.append(f"space {source.space} (only Tangent Space is supported)")
    strength = source.inputs["Strength"]
    if strength.is_linked:
        problems.append("its Strength linked (only a constant is supported)")
    color = source.inputs["Color"]
    image = _linked_node(color) if color.is_linked else None
    if image is None or image.bl_idname != "ShaderNodeTexImage" or color.links[0].from_socket.name != "Color":
        problems.append("its Color not driven by an Image Texture's Color (only that is supported)")
    if problems:
        raise Unsupported(f"Normal Map {source.name!r} has {'; '.join(problems)}")
    return NormalMap(image_texture(image, textures), float(strength.default_value))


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
    roughness = _roughness(node, textures)
    _require_value(node, "Anisotropy", 0.0, "anisotropic lobes are not supported")
    return Material("conductor", color=_color(node.inputs["Color"], textures), roughness=roughness,
                    multiscatter=_multiscatter(node, roughness))


def _glass(node, textures):
    roughness = _roughness(node, textures)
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
    opacity = _principled_alpha(node, emits, textures)
    coat = _principled_coat(node, emits)
    surface = _principled_surface(node, textures, radiance, coat)
    return surface if opacity is None else dataclasses.replace(surface, opacity=opacity)


def _principled_alpha(node, emits, textures):
    """The package's ``opacity`` (None: opaque): Cycles makes the surface (1 - Alpha) x a
    transparent closure + Alpha x the rest, Alpha clamped to [0, 1]; a linked Alpha is an Image
    Texture's Alpha output (its stored alpha, in [0, 1])."""
    socket = node.inputs["Alpha"]
    if socket.is_linked:
        source, link = _linked_node(socket), socket.links[0]
        if source.bl_idname != "ShaderNodeTexImage" or link.from_socket.name != "Alpha":
            raise Unsupported(f"Principled BSDF {node.name!r} has its Alpha driven by {source.name!r} "
                              f"({source.bl_idname} {link.from_socket.name}); only an Image Texture's Alpha "
                              "output is supported")
        alpha = image_alpha(source, textures)
        what = f"its Alpha from image {source.image.name!r}"
    else:
        alpha = min(max(_value(node, "Alpha"), 0.0), 1.0)
        alpha, what = (None if alpha >= 1.0 else alpha), f"Alpha {alpha:g}"
    if alpha is None:
        return None
    if emits:
        raise Unsupported(f"Principled BSDF {node.name!r} emits and has {what}; a partly transparent "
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
    if node.inputs["Metallic"].is_linked:
        return _textured_metallic(node, textures, radiance, coat)
    return _principled_layers(node, textures, _value(node, "Metallic"), radiance, coat)


def _textured_metallic(node, textures, radiance, coat):
    """An Image Texture's Color on Metallic (its luminance m per lookup, saturated): Cycles' closures
    are m x metal + (1 - m) x (specular + diffuse) under the same coat, whose own weight and
    attenuation do not depend on m, so a ``mix`` of factor m of the Metallic 0 and Metallic 1
    materials is the same sum (each side carrying the coat once, weighted 1 - m and m)."""
    socket = node.inputs["Metallic"]
    texture = _linked_node(socket)
    if texture.bl_idname != "ShaderNodeTexImage" or socket.links[0].from_socket.name != "Color":
        raise Unsupported(f"node {node.name!r} has its Metallic driven by {texture.name!r} "
                          f"({texture.bl_idname}); only a constant or an Image Texture's Color is supported")
    if max(radiance) > 0.0:
        raise Unsupported(f"Principled BSDF {node.name!r} emits and has a textured Metallic (not supported: "
                          "an emission inside a mix)")
    factor = float_texture(texture, textures, -math.inf, math.inf, f"the Metallic of {node.name!r}")
    return Material("mix", factor=factor, layers=(_principled_layers(node, textures, 0.0, coat=coat),
                                                  _principled_layers(node, textures, 1.0, coat=coat)))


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
    roughness, ior = _roughness(node, textures), _value(node, "IOR")
    if not isinstance(roughness, Texture) and roughness ** 2 < SMOOTH_ALPHA:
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
    if (isinstance(roughness, Texture) or roughness > 0.0) and node.distribution not in _PRINCIPLED_DISTRIBUTIONS:
        raise Unsupported(f"node {node.name!r} uses the {node.distribution} distribution; "
                          f"use {' or '.join(_PRINCIPLED_DISTRIBUTIONS)}")
    return _PRINCIPLED_DISTRIBUTIONS.get(node.distribution, False)


def _roughness(node, textures):
    """A Glossy / Glass / Principled BSDF node's Roughness: a constant, or an Image Texture's Color (its luminance per
    lookup) whose every texel is rough (alpha >= SMOOTH_ALPHA: the lobe is decided per material)
    and at most 1."""
    socket = node.inputs["Roughness"]
    if not socket.is_linked:
        return float(socket.default_value)
    texture = _linked_node(socket)
    if texture.bl_idname != "ShaderNodeTexImage" or socket.links[0].from_socket.name != "Color":
        raise Unsupported(f"node {node.name!r} has its Roughness driven by {texture.name!r} "
                          f"({texture.bl_idname}); only a constant or an Image Texture's Color is supported")
    return float_texture(texture, textures, SMOOTH_ALPHA ** 0.5, 1.0, f"the Roughness of {node.name!r}")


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
    return image_texture(node, textures)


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
    if read_colorspace(node.image) != ("linear", None):
        raise Unsupported(f"world {world.name!r}: environment image {node.image.name!r} must be Linear Rec.709 "
                          "or Non-Color (EXR/HDR)")
    strength = _value(background, "Strength")
    if strength == 0.0:
        return None
    to_world = _rotation_z(-rotation) @ np.array(ENVMAP_TO_WORLD)
    return World("envmap", texture=texture_file(node.image, textures), strength=strength,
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
