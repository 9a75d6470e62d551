"""Read and write the EXR files the project exchanges: renders, references, weight images.

Reading accepts single-part and multi-part files (Blender 5 writes one part per pass, with channels
such as ``ViewLayer.Diffuse Direct.R``); channel names are returned as stored, every part merged into
one dict.  Writing produces one single-part, ZIPS-compressed (zlib, one scanline a block), float32 file,
atomically.  The channel
naming of the project is in ``addon/core/paths.py``; the file rules are in ``docs/exr.md``.
"""

import dataclasses
import os
import pathlib

import numpy as np
import OpenEXR

from addon.core.atomic import atomic_path
from addon.core.scene_package import MAX_PIXELS

# zlib (de)compression on every core: reading a 1920x1080 Cycles + Mitsuba pair took 3.2 s on one
# thread of 2 cores, 1.7 s on two.
OpenEXR.set_global_thread_count(os.cpu_count() or 1)
# OpenEXR stores a Python int as a 32-bit attribute and silently wraps larger ones.
_INT32 = (-(2 ** 31), 2 ** 31 - 1)


class ExrError(ValueError):
    """An EXR file that cannot be read or written as asked; the message names the file."""


@dataclasses.dataclass
class ExrImage:
    """Channels (float32, H x W) by name, the string/number header attributes, and (W, H)."""

    channels: dict
    header: dict
    size: tuple

    def channel(self, name):
        """One channel; a missing one is an error naming the channels present."""
        if name not in self.channels:
            raise KeyError(f"channel {name!r} not in image; present: {', '.join(sorted(self.channels))}")
        return self.channels[name]


def read_exr(path):
    """Read every part of an EXR file into one ``ExrImage``; all of it or an ``ExrError``.

    The OpenEXR binding only warns about a part whose pixels it cannot read and leaves it out, so
    the parts and channels the file's headers declare are compared with what was read.  A header
    declaring more than ``MAX_PIXELS`` per part is refused before any pixel is allocated.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: no such EXR file")
    if not OpenEXR.isOpenExrFile(str(path)):
        raise ExrError(f"{path}: not an OpenEXR file")
    try:
        return _read_parts(path)
    except ExrError:
        raise
    except (RuntimeError, ValueError, KeyError, TypeError, OverflowError) as err:  # the binding's, on damage
        raise ExrError(f"{path}: unreadable EXR ({type(err).__name__}: {err})") from err


def _read_parts(path):
    declared = []
    for index, part in enumerate(OpenEXR.File(str(path), header_only=True).parts):
        if part.width() * part.height() > MAX_PIXELS:
            raise ExrError(f"{path}: part {index} {part.name()!r} declares {part.width()}x{part.height()} "
                           f"pixels, more than the limit of {MAX_PIXELS}")
        declared.append((part.name(), {channel.name for channel in part.header["channels"]}))
    exr = OpenEXR.File(str(path), separate_channels=True)
    read = {part.name(): part for part in exr.parts}
    for index, (name, channel_names) in enumerate(declared):
        part = read.get(name)
        missing = sorted(channel_names - set(part.channels)) if part is not None else sorted(channel_names)
        if part is None or missing:
            raise ExrError(f"{path}: part {index} {name!r} is damaged or truncated: channel(s) "
                           f"{', '.join(missing) or '(none)'} cannot be read")
    channels, header, size = {}, {}, None
    for part in exr.parts:
        part_size = (part.width(), part.height())
        if size is not None and part_size != size:
            raise ExrError(f"{path}: part {part.name()!r} is {part_size[0]}x{part_size[1]}, "
                           f"the first part is {size[0]}x{size[1]}")
        size = part_size
        header.update(_plain_attributes(part.header))
        for name, channel in part.channels.items():
            if name in channels:
                raise ExrError(f"{path}: channel {name!r} appears in more than one part")
            channels[name] = np.ascontiguousarray(channel.pixels, dtype=np.float32)
    if not channels:
        raise ExrError(f"{path}: the EXR file holds no channels")
    return ExrImage(channels=channels, header=header, size=size)


def _plain_attributes(header):
    """The str / int / float attributes of a part header (the structural ones are OpenEXR types)."""
    return {key: value for key, value in header.items()
            if isinstance(value, (str, int, float)) and not isinstance(value, bool)}


def write_exr(path, channels, header=None):
    """Write float32 channels (all H x W) and str/int/float header values to one single-part file.

    Floats are stored as 32-bit attributes (what the OpenEXR binding writes); keep a value that must
    survive exactly as a string.  The file appears complete or not at all (temp file + os.replace).
    """
    path = pathlib.Path(path)
    pixels = _checked_channels(path, channels)
    # ZIPS: the size of ZIP's 16-line blocks; a 1920x1080 Mitsuba render of 53 channels (440 MB raw,
    # 66 MB) wrote in 1.1 s instead of 1.3 and read in 0.4 s instead of 0.9 on two threads.
    attributes = {"compression": OpenEXR.ZIPS_COMPRESSION}
    attributes.update(_checked_header(path, header or {}))
    with atomic_path(path) as tmp:
        OpenEXR.File(attributes, pixels).write(str(tmp))


def _checked_channels(path, channels):
    if not channels:
        raise ExrError(f"{path}: no channels to write")
    pixels, shape = {}, None
    for name, array in channels.items():
        array = np.ascontiguousarray(array, dtype=np.float32)
        if array.ndim != 2:
            raise ExrError(f"{path}: channel {name!r} must be 2-D (H, W), got shape {array.shape}")
        if shape is not None and array.shape != shape:
            raise ExrError(f"{path}: channel {name!r} is {array.shape[1]}x{array.shape[0]}, "
                           f"other channels are {shape[1]}x{shape[0]}")
        shape = array.shape
        pixels[name] = array
    return pixels


def _checked_header(path, header):
    checked = {}
    for key, value in header.items():
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise ExrError(f"{path}: header {key!r} must be str, int or float, got {type(value).__name__}")
        if isinstance(value, int) and not _INT32[0] <= value <= _INT32[1]:
            raise ExrError(f"{path}: header {key!r} = {value} does not fit a 32-bit EXR int; store a string")
        checked[key] = value
    return checked


def rgb(image, prefix=""):
    """Stack ``<prefix>R, G, B`` of an ``ExrImage`` (or a channel dict) into an (H, W, 3) float32 array."""
    channels = image.channels if isinstance(image, ExrImage) else image
    missing = [prefix + c for c in "RGB" if prefix + c not in channels]
    if missing:
        raise KeyError(f"missing channels {', '.join(missing)}")
    return np.stack([channels[prefix + c] for c in "RGB"], axis=-1).astype(np.float32, copy=False)
