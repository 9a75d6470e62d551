"""Give freed memory back to the system: glibc keeps it in its arenas otherwise, and both Blender
(1.9 GB after a 1080p render) and the service (1.8 GB after a features job) held it for the rest
of the job."""

import contextlib
import ctypes


def trim():
    """``malloc_trim(0)`` where the C library has it (a no-op elsewhere)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
