"""Atomic file writes: a file appears complete or not at all, and a failed write leaves nothing;
and the check that no output of a command overwrites one of its inputs.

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


class AliasError(ValueError):
    """An output that would overwrite an input; ``output`` and ``input`` are the two names."""

    def __init__(self, output, input_name, message):
        super().__init__(message)
        self.output, self.input = output, input_name


def check_outputs(inputs, outputs):
    """Refuse outputs that are an input, or lie inside one (or hold one), before any work starts.

    ``inputs`` and ``outputs`` map a name (an option or parameter) to a path.  Paths are compared
    resolved (symlinks followed) and, where both exist, by inode, so a hard link or a second
    spelling of the same file is caught; a folder input (a scene package) protects everything in it.
    """
    resolved_inputs = {name: _identity(path) for name, path in inputs.items() if path is not None}
    for out_name, out_path in outputs.items():
        if out_path is None:
            continue
        out_real, out_inode = _identity(out_path)
        for in_name, (in_real, in_inode) in resolved_inputs.items():
            same = out_real == in_real or (out_inode is not None and out_inode == in_inode)
            nested = in_real in out_real.parents or out_real in in_real.parents
            if same or nested:
                relation = "is the same file as" if same else "overlaps"
                raise AliasError(out_name, in_name, f"{out_name} {out_path} {relation} {in_name} {inputs[in_name]}: "
                                                    f"writing it would destroy the input")


def _identity(path):
    real = pathlib.Path(os.path.realpath(path))
    try:
        info = os.stat(real)
    except OSError:
        return real, None
    return real, (info.st_dev, info.st_ino)
