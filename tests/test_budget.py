"""addon/core/budget.py: the CPU share of other processes from two readings, the warnings of missed
budgets, and real /proc readings of this process tree."""

import subprocess
import sys

import pytest

from addon.core.budget import CpuReading, budget_record, budget_warnings, other_share, read_cpu


def test_other_share_is_busy_time_that_is_not_ours():
    before = CpuReading(total=1000, busy=400, own=100)
    assert other_share(before, CpuReading(total=1200, busy=550, own=200)) == pytest.approx(0.25)
    assert other_share(before, CpuReading(total=1200, busy=500, own=200)) == 0.0  # only ours
    assert other_share(before, CpuReading(total=1200, busy=400, own=150)) == 0.0  # exited children: clipped
    assert other_share(before, before) is None  # no tick passed: unknown, not zero


def test_warnings_name_missed_budgets_and_busy_machines():
    quiet = CpuReading(0, 0, 0)
    records = {"Cycles": budget_record(4.0, 4.65, 96, "samples", quiet, CpuReading(100, 40, 40)),
               "Mitsuba": budget_record(4.0, 4.1, 12, "iterations", quiet, CpuReading(100, 90, 40))}
    assert records["Cycles"]["over_budget"] == pytest.approx(0.1625)
    assert budget_warnings(records) == [
        "Cycles took 4.65 s of its 4 s budget (+16%): the comparison is not at equal time",
        "other processes took 50% of the CPU during the Mitsuba render: it got fewer iterations than "
        "its budget buys on a quiet machine"]
    assert budget_record(4.0, 3.9, 1, "samples", None, None)["other_cpu_share"] is None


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
