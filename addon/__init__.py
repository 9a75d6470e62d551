"""Auto-blend renders: a Blender extension that blends a Cycles render with a second algorithm's.

Layers, in import order (no layer imports one above it):
    core (numpy only, no bpy) < preferences, properties < images, compositor, service_client,
    export, cycles < pipeline < operators < ui;  batch.py drives pipeline from the command line.
This root registers the Blender-side modules in that order and unregisters them in reverse.  It
imports nothing at import time, so that ``addon.core`` stays importable without Blender.
"""

import importlib

_MODULES = ("preferences", "properties", "operators", "ui")


def _modules():
    return [importlib.import_module(f".{name}", __package__) for name in _MODULES]


def register():
    for module in _modules():
        module.register()


def unregister():
    for module in reversed(_modules()):
        module.unregister()
