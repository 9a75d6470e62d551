"""Auto-blend renders: a Blender extension that blends a Cycles render with a second algorithm's.

Layers, in import order (no layer imports one above it):
    core (numpy only, no bpy) < properties < export, cycles < operators < ui
This root registers the Blender-side modules; it imports nothing at import time so that
`addon.core` stays importable without Blender.
"""


def register():
    pass


def unregister():
    pass
