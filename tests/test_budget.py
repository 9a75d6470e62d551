"""addon/core/budget.py: the CPU share of other processes from two readings, the warnings of missed
budgets, and real /proc readings of this process tree."""

import subprocess
import sys

import pytest

from addon.core.budget import (CpuReading, budget_record, budget_warnings, matched_budget, other_share, read_cpu,
                               tolerance_s)


def test_other_share_is_busy_time_that_is_not_ours():
    before = CpuReading(total=1000, busy=400, own=100)
    assert other_share(before, CpuReading(total=1200, busy=550, own=200)) == pytest.approx(0.25)
    assert other_share(before, CpuReading(total=1200, busy=500, own=200)) == 0.0  # only ours
    assert other_share(before, CpuReading(total=1200, busy=400, own=150)) == 0.0  # exited children: clipped
    assert other_share(before, before) is None  # no tick passed: unknown, not zero


def test_warnings_name_missed_budgets_and_busy_machines():
    quiet = CpuReading(0, 0, 0)
    records = {"Cycles": budget_record(40.0, 46.5, 96, "samples", quiet, CpuReading(100, 40, 40)),
               "Mitsuba": budget_record(40.0, 41.0, 12, "iterations", quiet, CpuReading(100, 90, 40))}
    assert records["Cycles"]["over_budget"] == pytest.approx(0.1625)
    assert budget_warnings(records) == [
        "Cycles took 46.50 s of its 40 s budget (+16%): the comparison is not at equal time",
        "other processes took 50% of the CPU during the Mitsuba render: it got fewer iterations than "
        "its budget buys on a quiet machine"]
    assert budget_record(4.0, 3.9, 1, "samples", None, None)["other_cpu_share"] is None


def test_a_budget_is_kept_within_five_percent_or_one_second():
    assert (tolerance_s(4.0), tolerance_s(20.0), tolerance_s(60.0)) == (1.0, 1.0, pytest.approx(3.0))
    kept = {"Cycles": budget_record(4.0, 4.9, 96, "samples", None, None),
            "Mitsuba": budget_record(60.0, 57.1, 12, "iterations", None, None)}
    assert budget_warnings(kept) == []
    missed = {"Cycles": budget_record(4.0, 5.2, 96, "samples", None, None)}
    assert budget_warnings(missed) == ["Cycles took 5.20 s of its 4 s budget (+30%): the comparison is not at equal time"]


def test_a_short_first_render_gives_the_second_its_time():
    """Cycles renders whole samples: a 1080p frame can stop a sample (~5 s) short of 30 s; Mitsuba
    then gets the same time, and the warning says the pair is still at equal time."""
    assert matched_budget(30.0, 29.0) == 30.0      # within max(5%, 1 s): the budget stands
    assert matched_budget(30.0, 31.2) == 30.0      # an overrun does not stretch the other render
    assert matched_budget(30.0, 25.3) == 25.3
    records = {"Cycles": budget_record(30.0, 25.3, 4, "samples", None, None),
               "Mitsuba": budget_record(25.3, 25.6, 13, "iterations", None, None, matched_to="Cycles")}
    assert budget_warnings(records) == [
        "Cycles took 25.30 s of its 30 s budget (-16%, it renders whole samples): Mitsuba was given the same "
        "time, so the pair is at equal time, 25.30 s each"]


def test_fixed_work_renders_have_no_budget_to_miss():
    """A --samples render took what it took: neither its time nor a busy machine changes its samples."""
    record = budget_record(None, 9.5, 64, "samples", CpuReading(0, 0, 0), CpuReading(100, 90, 10))
    assert (record["budget_s"], record["over_budget"], record["other_cpu_share"]) == (None, None, 0.8)
    assert budget_warnings({"Cycles": record}) == []


def test_read_cpu_counts_this_process_and_its_children():
    before = read_cpu()
    # A child that spins for a while: its ticks are ours while it runs (it is still alive at the
    # second reading, which it waits for on stdin).
    child = subprocess.Popen([sys.executable, "-c", "import sys, time\nt = time.process_time()\n"
                              "while time.process_time() - t < 0.5: pass\nprint(flush=True); sys.stdin.read()"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    child.stdout.readline()
    after = read_cpu()
    child.communicate(b"")
    assert after.total > before.total and after.busy > before.busy
    assert after.own - before.own >= 40  # 0.5 s of CPU at 100 ticks per second, at least 0.4 s
    assert 0.0 <= other_share(before, after) <= 1.0


def test_quiet_seconds_count_cpu_not_waiting():
    """A rate measured while other processes take the cores must not change: waiting costs nothing,
    one thread spinning for c CPU seconds counts c / cores (what the cores would take idle)."""
    import os
    import time

    from addon.core.budget import quiet_seconds
    assert quiet_seconds(lambda: time.sleep(0.3)) < 0.05

    def spin(cpu_s=0.3):
        start = time.process_time()
        while time.process_time() - start < cpu_s:
            pass
    assert quiet_seconds(spin) == pytest.approx(0.3 / (os.cpu_count() or 1), rel=0.2)


def test_seconds_per_sample_leave_out_what_every_render_costs():
    """A render of n samples costing 0.2 s of set-up and 0.05 s a sample: 0.05 s (over the cores)."""
    import os
    import time

    from addon.core.budget import seconds_per_sample

    def render(samples):
        start = time.process_time()
        while time.process_time() - start < 0.2 + 0.05 * samples:
            pass
    assert seconds_per_sample(render) == pytest.approx(0.05 / (os.cpu_count() or 1), rel=0.2)
