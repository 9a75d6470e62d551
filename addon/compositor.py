"""The "Auto-blend" compositor node group: result = w * A + (1 - w) * B from three EXR files.

Blender 5 composites with a node group assigned to ``scene.compositing_node_group``; its Group
Output ``Image`` is the final image.  The group loads A (Cycles), B (the second algorithm) and the
weight map w as Image nodes and mixes them with a ``ShaderNodeMix`` (RGBA).  That node computes
``(1 - Factor) * A_Color + Factor * B_Color``, so w weighs A when A goes into ``B_Color`` and B into
``A_Color``.  The renders are loaded as linear Rec.709 (the working space they were rendered in)
and the weights as Non-Color, so no colour transform touches the numbers.  The user can re-wire or
tweak the group afterwards: it is ordinary Blender data, saved with the .blend.  The Image nodes
refer to the files relative to the .blend when it is saved (``blend_relative``).

The numpy blend (``addon/core/blend.py``) replaces a non-finite estimate by the other one; a Mix
node would spread the NaN.  ``finite_inputs`` gives the A and B images to load so that the group
reproduces the numpy blend at those pixels too.
"""

import pathlib

import bpy
import numpy as np

GROUP_NAME = "Auto-blend"
_LINEAR = "Linear Rec.709"
_DATA = "Non-Color"


def finite_inputs(a, b):
    """(A, B) with each non-finite value replaced by the other image's, per channel.

    ``w*A' + (1-w)*B'`` then equals ``core.blend.blend(w, A, B)`` everywhere; where both are
    non-finite both stay so, as in the numpy blend.
    """
    a, b = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    return np.where(np.isfinite(a), a, b), np.where(np.isfinite(b), b, a)


def build_blend_group(scene, a_path, b_path, weights_path, name=GROUP_NAME):
    """Create (or rebuild) the node group, assign it to the scene, and turn compositing on."""
    tree = bpy.data.node_groups.get(name)
    if tree is not None and tree.bl_idname != "CompositorNodeTree":
        raise ValueError(f"node group {name!r} exists and is not a compositor node tree")
    if tree is None:
        tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
    tree.nodes.clear()
    tree.links.clear()
    if not any(item.in_out == "OUTPUT" and item.name == "Image" for item in tree.interface.items_tree):
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    a = _image_node(tree, "Cycles (A)", a_path, _LINEAR, (-400, 300))
    b = _image_node(tree, "Mitsuba (B)", b_path, _LINEAR, (-400, 0))
    w = _image_node(tree, "Weights (w of A)", weights_path, _DATA, (-400, -300))
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type, mix.blend_type, mix.clamp_factor = "RGBA", "MIX", True
    mix.location = (0, 0)
    out = tree.nodes.new("NodeGroupOutput")
    out.location = (300, 0)
    tree.links.new(b.outputs["Image"], _socket(mix.inputs, "A_Color"))
    tree.links.new(a.outputs["Image"], _socket(mix.inputs, "B_Color"))
    tree.links.new(w.outputs["Image"], _socket(mix.inputs, "Factor_Float"))
    tree.links.new(_socket(mix.outputs, "Result_Color"), out.inputs["Image"])
    scene.compositing_node_group = tree
    scene.render.use_compositing = True
    return tree


def _image_node(tree, label, path, colorspace, location):
    node = tree.nodes.new("CompositorNodeImage")
    node.label, node.location = label, location
    node.image = _load(path, colorspace)
    return node


def _load(path, colorspace):
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"compositor input image not found: {path}")
    image = bpy.data.images.load(str(path), check_existing=True)
    image.filepath = blend_relative(path)
    image.reload()  # the file may have been rewritten by a new run since it was first loaded
    image.colorspace_settings.name = colorspace
    return image


def blend_relative(path):
    """``path`` relative to the open .blend (``//...``), so that the .blend and its outputs can move
    together (saving it elsewhere keeps the reference: Blender remaps relative paths); absolute when
    there is no saved .blend to be relative to, or it is on another drive."""
    if not bpy.data.filepath:
        return str(path)
    try:
        return bpy.path.relpath(str(pathlib.Path(path).absolute()))
    except ValueError:  # another drive (Windows)
        return str(path)


def _socket(sockets, identifier):
    for socket in sockets:
        if socket.identifier == identifier:
            return socket
    raise KeyError(f"no socket {identifier!r}; present: {', '.join(s.identifier for s in sockets)}")
