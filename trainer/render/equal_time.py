"""Equal time: an ``Algorithm`` stepped pass by pass for a wall-clock budget or a fixed pass count.

The first pass includes the one-off kernel compilation: its excess over the second pass is
reported as ``compile_s`` and not charged to the budget.  A further pass starts only while the
time spent plus half the last pass stays within the budget, so the overrun is at most about half
a pass.
"""

import itertools
import time
from typing import Protocol

from trainer.progress import progress as progress_bar


class Algorithm(Protocol):
    """What equal-time rendering needs of an algorithm (``TaggedPath``, ``SPPM``)."""
    name: str

    @property
    def samples(self) -> int:
        """Samples per pixel (or SPPM iterations) so far."""

    def step(self) -> None:
        """One progressive pass with a fresh seed."""

    def result(self) -> dict:
        """The EXR channels of everything rendered so far."""


def run_for(algo, time_s, progress=None):
    """Step ``algo`` for ``time_s`` seconds of rendering; return (time_s spent, compile_s).

    ``progress(spent_s, budget_s, samples)`` is called after every pass.
    """
    if not time_s > 0:
        raise ValueError(f"time budget must be > 0 s, got {time_s}")
    durations = []
    for _ in progress_bar(itertools.count(), desc=f"{algo.name} {time_s:g}s"):
        start = time.perf_counter()
        algo.step()
        durations.append(time.perf_counter() - start)
        compile_s = max(durations[0] - durations[1], 0.0) if len(durations) > 1 else 0.0
        spent = sum(durations) - compile_s
        if progress is not None:
            progress(spent, time_s, algo.samples)
        # The first pass alone cannot tell compilation from rendering: always run a second.
        if len(durations) > 1 and spent + 0.5 * durations[-1] > time_s:
            return spent, compile_s


def run_passes(algo, passes, progress=None):
    """Step ``algo`` exactly ``passes`` times (a fixed amount of work); return the time spent.

    ``progress(spent_s, None, samples)`` is called after every pass (there is no time budget).
    """
    start = time.perf_counter()
    for _ in progress_bar(range(int(passes)), desc=f"{algo.name} {int(passes)} passes"):
        algo.step()
        if progress is not None:
            progress(time.perf_counter() - start, None, algo.samples)
    return time.perf_counter() - start
