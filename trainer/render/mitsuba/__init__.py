"""Mitsuba 3 side of the trainer: scene package -> mi.Scene, tagged integrators, equal-time renders.

Importing this package selects the ``llvm_ad_rgb`` variant once for the whole process (scalar
variants are too slow for Python integrators, see NOTES.md); every module here relies on it.
"""

import mitsuba as mi

VARIANT = "llvm_ad_rgb"
if mi.variant() != VARIANT:
    mi.set_variant(VARIANT)
