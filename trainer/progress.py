"""Progress bars for long trainer steps: tqdm on stderr, silent when stderr is not a terminal
unless AUTOBLEND_PROGRESS=1."""
import os
import sys

from tqdm import tqdm


def progress(iterable, desc, total=None):
    """Wrap an iterable in a tqdm bar on stderr."""
    enabled = sys.stderr.isatty() or os.environ.get("AUTOBLEND_PROGRESS") == "1"
    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, disable=not enabled, leave=False)
