"""Exporter: Blender scene -> scene package (``addon/core/SCENE_PACKAGE.md``).

Stages, as in glTF-Blender-IO: ``gather`` (bpy: depsgraph -> plain data classes and numpy mesh
arrays; ``materials`` for node trees, ``textures`` for their images), then the data/write stage of
``addon/core/scene_package.py`` (no bpy), which validates the package and writes it atomically.
"""

import pathlib

from ..core.overlap import package_warnings
from ..core.paths import DEFAULT_MAX_LENGTH
from ..core.scene_package import write_package
from .gather import ExportError, gather_scene

__all__ = ["ExportError", "export_scene"]


def export_scene(scene, depsgraph, out_dir, max_path_length=DEFAULT_MAX_LENGTH, warnings=None):
    """Export ``scene`` as evaluated in ``depsgraph`` into the package folder ``out_dir``; return it.

    Raises ``ExportError`` listing every object, material, light and setting that has no exact
    package equivalent; nothing is written then.  A list given as ``warnings`` receives a line for
    each defect that does not stop the export: objects whose faces overlap in one plane
    (``core/overlap.py``).
    """
    package, meshes, textures = gather_scene(scene, depsgraph, max_path_length)
    write_package(out_dir, package, meshes, textures)
    if warnings is not None:
        warnings += package_warnings(package, meshes)
    return pathlib.Path(out_dir)
