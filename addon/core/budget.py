"""Budget honesty: what each algorithm really got of its equal-time budget.

An equal-time comparison is only fair when both algorithms got their time and the machine's CPU.
A render can overrun its budget (Cycles' set-up comes on top of its time limit) and, on a busy
machine, other processes take CPU from it and it silently renders fewer samples.  A render may land
``tolerance_s`` from its budget: max(5%, 1 s).  Cycles renders whole samples (~5.5 s each at 1920x1080
on 2 cores, a fifth of a 30 s budget), so it can stop well short of a large frame's budget; the other
algorithm is then given the time Cycles took (``matched_budget``), which keeps the pair at equal time.  ``CpuReading``
is a snapshot of the machine's CPU time (Linux ``/proc/stat``) and of the job's own processes
(``/proc/<pid>/stat`` of a process and its descendants: Blender and the service it started);
``other_share`` turns two snapshots into the share of the machine's CPU capacity that other
processes used between them.  ``budget_warnings`` says which budgets were missed by more than 5%.
Standard library only: both sides of the project import it.
"""

import os
import pathlib
import time
from dataclasses import dataclass

TOLERANCE = 0.05
MIN_TOLERANCE_S = 1.0


@dataclass(frozen=True)
class CpuReading:
    """Clock ticks since boot: ``total`` of all CPUs, ``busy`` (not idle or waiting for I/O) of all
    CPUs, ``own`` the user + system time of the job's processes."""
    total: int
    busy: int
    own: int


def other_share(before, after):
    """Share (0..1) of the machine's CPU capacity used by other processes between two readings.

    Busy time that is not the job's own is someone else's.  None when no clock tick passed (the
    share is unknown, not zero).  A process of the job that exited in between takes its ticks with
    it, which can only overstate the others' share; the result is clipped to [0, 1].
    """
    total = after.total - before.total
    if total <= 0:
        return None
    others = (after.busy - before.busy) - (after.own - before.own)
    return min(max(others / total, 0.0), 1.0)


def quiet_seconds(work):
    """Run ``work()``; the wall seconds it would take on this machine idle: this process's CPU time
    (every thread's) over the cores.  Wall time would measure the load instead (a rate taken while
    other renders ran came out 3.5x too slow), and the renderers use every core."""
    start = time.process_time()
    work()
    return (time.process_time() - start) / (os.cpu_count() or 1)


def seconds_per_sample(render):
    """What one more sample (or iteration) of ``render(samples)`` costs this machine idle: the
    ``quiet_seconds`` of 5 samples less those of 1, over 4, so that what a render costs whatever
    its samples (loading, compiling, sync, writing) is left out."""
    one, five = (quiet_seconds(lambda n=n: render(n)) for n in (1, 5))
    return max((five - one) / 4, 1e-4)


def read_cpu(root_pid=None, proc="/proc"):
    """A ``CpuReading`` now: the machine from ``/proc/stat``, ``root_pid`` (default: this process)
    and all its descendants from ``/proc/<pid>/stat``.  None where there is no ``/proc`` (not Linux)."""
    proc = pathlib.Path(proc)
    try:
        fields = (proc / "stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    ticks = [int(v) for v in fields]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    # guest time is already counted in user time: the first eight fields are the whole.
    total = sum(ticks[:8])
    return CpuReading(total=total, busy=total - idle, own=_tree_ticks(proc, root_pid or os.getpid()))


def _process_stats(proc):
    """pid -> (parent pid, user + system ticks) of every readable process."""
    stats = {}
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            text = (entry / "stat").read_text()
        except OSError:  # the process exited meanwhile
            continue
        # The command name is in parentheses and may hold spaces: fields start after the last ')'.
        rest = text[text.rindex(")") + 2:].split()
        stats[int(entry.name)] = (int(rest[1]), int(rest[11]) + int(rest[12]))
    return stats


def _tree_ticks(proc, root_pid):
    stats = _process_stats(proc)
    children = {}
    for pid, (parent, _) in stats.items():
        children.setdefault(parent, []).append(pid)
    total, todo = 0, [root_pid]
    while todo:
        pid = todo.pop()
        total += stats.get(pid, (0, 0))[1]
        todo.extend(children.get(pid, ()))
    return total


def tolerance_s(budget_s):
    """How far from ``budget_s`` a render may end and still count as kept: max(5%, 1 s)."""
    return max(TOLERANCE * float(budget_s), MIN_TOLERANCE_S)


def matched_budget(budget_s, first_spent_s):
    """The second algorithm's budget once the first took ``first_spent_s`` of the pair's ``budget_s``:
    the first's own time when it stopped short by more than ``tolerance_s``, else ``budget_s``.  A
    first render that overran does not stretch the second (it is flagged as missing its budget)."""
    if budget_s - first_spent_s > tolerance_s(budget_s):
        return float(first_spent_s)
    return float(budget_s)


def budget_record(budget_s, spent_s, samples, unit, before, after, matched_to=None):
    """What ``summary.json`` records for one algorithm's render (README, "Budget honesty").

    ``budget_s`` None is a fixed-work render: it has no budget to keep (``over_budget`` None).
    ``matched_to`` names the algorithm whose shorter time this render's budget was matched to."""
    share = other_share(before, after) if before is not None and after is not None else None
    over = None if budget_s is None else float(spent_s) / float(budget_s) - 1.0
    return {"budget_s": None if budget_s is None else float(budget_s), "spent_s": float(spent_s),
            "samples": int(samples), "unit": unit, "over_budget": over, "other_cpu_share": share,
            "matched_to": matched_to}


def budget_warnings(records):
    """Warnings for ``{name: budget_record}``: a time off its budget by more than ``tolerance_s``
    (unless another render was matched to it), or other processes that took more than 5% of the CPU
    during the render.  A fixed-work render gets neither: its samples do not depend on the time or
    the machine's load."""
    warnings = []
    matched = {record.get("matched_to"): name for name, record in records.items() if record.get("matched_to")}
    for name, record in records.items():
        if record["over_budget"] is None:
            continue
        spent, budget = record["spent_s"], record["budget_s"]
        if name in matched:
            warnings.append(f"{name} took {spent:.2f} s of its {budget:g} s budget ({record['over_budget']:+.0%}, "
                            f"it renders whole {record['unit']}): {matched[name]} was given the same time, so "
                            f"the pair is at equal time, {spent:.2f} s each")
        elif abs(spent - budget) > tolerance_s(budget):
            warnings.append(f"{name} took {spent:.2f} s of its {budget:g} s budget "
                            f"({record['over_budget']:+.0%}): the comparison is not at equal time")
        share = record["other_cpu_share"]
        if share is not None and share > TOLERANCE:
            warnings.append(f"other processes took {share:.0%} of the CPU during the {name} render: "
                            f"it got fewer {record['unit']} than its budget buys on a quiet machine")
    return warnings
