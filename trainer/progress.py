"""Progress bars for long trainer steps: tqdm on stderr, silent when stderr is not a terminal
unless AUTOBLEND_PROGRESS=1."""
import os
import sys
import threading

from tqdm import tqdm

# tqdm's default lock is a multiprocessing one (a named semaphore): a job process that the service
# kills on a cancel would leak it, one resource_tracker warning per cancel.  Bars are per process.
tqdm.set_lock(threading.RLock())


def progress(iterable, desc, total=None):
    """Wrap an iterable in a tqdm bar on stderr."""
    enabled = sys.stderr.isatty() or os.environ.get("AUTOBLEND_PROGRESS") == "1"
    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, disable=not enabled, leave=False)
