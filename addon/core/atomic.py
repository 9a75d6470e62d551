"""Atomic file writes: a file appears complete or not at all, and a failed write leaves nothing.

Every writer of the project (EXRs, models, JSON indexes, plots, PLY meshes, the service's files)
writes to a temporary name in the target's own folder (so the rename stays on one file system)
and renames it into place only when the write has succeeded.
"""

import contextlib
import os
import pathlib
import tempfile


@contextlib.contextmanager
def atomic_path(path, suffix=".tmp"):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    ``suffix`` lets writers that choose a format by extension (``np.savez`` adds ``.npz``) keep it.
    The temporary file exists (empty, mode 0600) when the body starts.
    """
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path, data):
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text):
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, "utf-8")
