"""Equal time: an ``Algorithm`` stepped pass by pass for a wall-clock budget or a fixed pass count.

The budget is charged from ``start`` (the caller passes the time before it loaded the scene, so
loading and setting up count) to the end of the last pass, less only the kernels Dr.Jit compiled
afresh (``CompileClock``: LLVM's time for kernels found neither in memory nor in its disk cache,
what a new machine pays once), which is reported as ``compile_s``.  Tracing kernels and loading them
from the cache are charged.  A further pass starts only while the time spent plus half the last
pass stays within the budget, so the overrun is at most about half a pass; but there are always
``MIN_PASSES``, because a variance (the in-job agreement check's) needs two.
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


class CompileClock:
    """Seconds Dr.Jit spent compiling kernels it had not compiled before, from its kernel history
    (switched on here; reading the history empties it)."""

    def __init__(self):
        import drjit as dr
        self._dr = dr
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        self.seconds = 0.0

    def update(self):
        dr = self._dr
        self.seconds += sum(k.get("backend_time", 0.0) for k in dr.kernel_history()
                            if k.get("type") == dr.KernelType.JIT
                            and not k.get("cache_hit") and not k.get("cache_disk")) / 1e3
        return self.seconds


MIN_PASSES = 2


def run_for(algo, time_s, progress=None, start=None, clock=None):
    """Step ``algo`` for a budget of ``time_s`` seconds counted from ``start`` (default: now);
    return (time_s spent, compile_s).  ``clock``: the ``CompileClock`` started before the
    algorithm was set up (default: one started now).

    ``progress(spent_s, budget_s, samples)`` is called after every pass.
    """
    if not time_s > 0:
        raise ValueError(f"time budget must be > 0 s, got {time_s}")
    clock = clock or CompileClock()
    start = time.perf_counter() if start is None else start
    for passes in progress_bar(itertools.count(1), desc=f"{algo.name} {time_s:g}s"):
        before = time.perf_counter() - clock.seconds
        algo.step()
        compile_s = clock.update()
        now = time.perf_counter() - compile_s
        spent, last = now - start, now - before
        if progress is not None:
            progress(spent, time_s, algo.samples)
        if passes >= MIN_PASSES and spent + 0.5 * last > time_s:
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
