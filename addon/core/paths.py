"""Heckbert path classes, their stable integer ids, and the EXR channel names that carry them.

A light path is written in Heckbert's notation from the light to the eye: ``L``, then one letter per
scattering vertex, then ``E``.  A vertex is ``S`` when the scattering there is a delta lobe (smooth
mirror, smooth glass, or a rough lobe whose roughness is below the scene package's smooth
threshold and was therefore made smooth); every other vertex, glossy ones included, is ``D``.
Glossy counts as D because both renderers can evaluate it for any pair of directions: only delta
vertices make a path impossible to connect, which is what separates the algorithms' strengths.

The *path length* is the number of segments, the same count as Mitsuba's ``max_depth``: ``LE`` has
length 1, ``LDE`` length 2.  A class with ``k`` scattering vertices gets the id
``(2**k - 1) + int(vertices, base 2)`` with ``D = 0``, ``S = 1`` and the vertex nearest the light most
significant, so ids are dense, ordered by length and never change when the maximum length grows:
``LE = 0, LDE = 1, LSE = 2, LDDE = 3, LDSE = 4, LSDE = 5, LSSE = 6, ...``.

Channel names (single-part EXR, or any part of a multi-part one):
- ``R, G, B``: the image;  ``variance.R/G/B``: per-pixel variance of the image estimate;
- ``class.<CLASS>.R/G/B``: the contribution of one Heckbert class, e.g. ``class.LDSE.G``;
- ``group.<NAME>.R/G/B``: the contribution of a coarse group of classes (a Cycles light-path pass
  such as ``group.DiffDir``), see ``GROUPS``.
- in a *reduced* render (one made for a model, ``trainer/render/columns.py``): ``class.<CLASS>.Y``,
  the luminance of a class the model reads, ``class.rest.Y`` of all the others, and
  ``agg.<KEY>.Y`` of an aggregate over every class (``addon/core/features.py``).
"""

import re

DEFAULT_MAX_LENGTH = 10
CLASS_PREFIX = "class."
GROUP_PREFIX = "group."
VARIANCE_PREFIX = "variance."
_CLASS_RE = re.compile(r"L([DS]*)E")


def class_count(max_length=DEFAULT_MAX_LENGTH):
    """Number of classes of length 1..max_length."""
    _check_length(max_length)
    return 2 ** max_length - 1


def class_id(name):
    """Integer id of a class string such as ``"LDSE"``."""
    match = _CLASS_RE.fullmatch(name)
    if not match:
        raise ValueError(f"not a Heckbert class over {{D, S}} between L and E: {name!r}")
    vertices = match.group(1)
    code = int(vertices.replace("D", "0").replace("S", "1") or "0", 2)
    return 2 ** len(vertices) - 1 + code


def class_name(cid):
    """Class string of an integer id (inverse of ``class_id``)."""
    if cid < 0 or int(cid) != cid:
        raise ValueError(f"class id must be a non-negative integer, got {cid!r}")
    k = (int(cid) + 1).bit_length() - 1
    code = int(cid) - (2 ** k - 1)
    vertices = format(code, f"0{k}b").replace("0", "D").replace("1", "S") if k else ""
    return f"L{vertices}E"


def class_length(name):
    """Path length (segments) of a class string."""
    class_id(name)
    return len(name) - 1


def all_classes(max_length=DEFAULT_MAX_LENGTH):
    """Every class name of length 1..max_length, in id order."""
    return [class_name(i) for i in range(class_count(max_length))]


def _check_length(max_length):
    if not 1 <= int(max_length) <= 24:
        raise ValueError(f"maximum path length must be in 1..24, got {max_length}")


# Coarse groups: a renderer that only knows the material at the first hit from the camera and
# whether the path bounced once or more (Cycles' light-path passes, LuxCore's AOVs) reports sums
# over sets of classes.  The last vertex before E is the first hit.  "Direct" means one scattering
# vertex, "Indirect" two or more.  Glossy and transmission of rough lobes are D vertices, smooth ones
# S vertices, so a pass maps onto the classes whose last vertex has the pass's letter:
#   DiffDir  = LDE               DiffInd  = L{D,S}+DE
#   GlossDir = LDE | LSE (glossy lobe at the first hit; S when smooth)
#   GlossInd = L{D,S}+DE | L{D,S}+SE
#   TransDir = LSE | LDE (transmission at the first hit)
#   TransInd = L{D,S}+SE | L{D,S}+DE
#   Emit     = LE  (emitting surfaces seen directly)   Env = LE (the world seen directly)
# The groups overlap as sets of classes because the renderer splits by material, not by letter;
# they are kept as separate, extra feature columns, never folded into the class columns.
GROUPS = {
    "DiffDir": "Diffuse Direct",
    "DiffInd": "Diffuse Indirect",
    "GlossDir": "Glossy Direct",
    "GlossInd": "Glossy Indirect",
    "TransDir": "Transmission Direct",
    "TransInd": "Transmission Indirect",
    "Emit": "Emission",
    "Env": "Environment",
}


def class_channel(name, component):
    """EXR channel of one component (R, G or B) of a class, e.g. ``class.LDSE.R``."""
    class_id(name)
    return f"{CLASS_PREFIX}{name}.{component}"


def group_channel(group, component):
    """EXR channel of one component of a coarse group, e.g. ``group.DiffDir.R``."""
    if group not in GROUPS:
        raise ValueError(f"unknown class group {group!r}; known: {', '.join(GROUPS)}")
    return f"{GROUP_PREFIX}{group}.{component}"
