"""The time left a job shows (addon/core/eta.py): on recorded timestamps, where it is exact and
repeatable, and on real short jobs (a fixed-work Mitsuba render in the service, a batch job).

The real-job tests compare the estimate at half way with the time the same job then really took:
both halves run on the same machine under the same load, so the ratio does not depend on how fast
the machine is; their bounds (a factor of 3) say where a false failure would need the second half
to run three times faster or slower than the first against its share of the bar.
"""

import math
import os
import pathlib
import re
import subprocess
import sys
import threading
import time

import pytest

from addon.core.eta import RemainingTime, format_remaining

ROOT = pathlib.Path(__file__).resolve().parent.parent


def replay(events, smoothing_s=2.0):
    """The shown estimates of (time, fraction, guess) events fed to a fresh ``RemainingTime``."""
    estimate = RemainingTime(start_s=0.0, smoothing_s=smoothing_s)
    return [estimate.update(t, f, guess) for t, f, guess in events]


# ---- recorded timestamps ---------------------------------------------------------------------------

def test_a_steady_job_is_estimated_exactly():
    """Fraction t / 20 s: the rate so far is the truth, and the smoothing keeps it."""
    events = [(t, t / 20.0, None) for t in [0.25 * i for i in range(1, 80)]]
    for (t, _, _), shown in zip(events, replay(events)):
        assert shown is None or shown == pytest.approx(20.0 - t, abs=1e-9)
    assert replay(events)[-1] is not None


def test_nothing_is_guessed_before_the_job_has_a_pace():
    assert replay([(0.1, 0.2, None), (0.4, 0.005, None)]) == [None, None]
    assert replay([(0.1, 1.0, None)]) == [0.0]  # done is done


def test_jumpy_guesses_move_the_estimate_far_less_than_they_jump():
    """Passes of 0.5 s whose guesses are alternately half and one and a half times the truth (a pass
    that found the scene harder, then easier): the raw guesses jump by the truth itself at every
    pass; shown, the estimate moves by a fraction of that and stays near the truth.  Negative
    control: without smoothing the shown estimate is the raw guess and jumps by the full amount."""
    passes, length = 40, 0.5
    events = [(done * length, done / passes, (passes - done) * length * (0.5 if done % 2 else 1.5))
              for done in range(1, passes + 1)]
    raw_jumps = [abs(b[2] - a[2]) for a, b in zip(events, events[1:])]

    def biggest_jump(shown):
        # What the estimate moved beyond counting down with the clock, over the first 90%.
        return max(abs((s1 - s0) + (b[0] - a[0])) for (a, b, s0, s1) in
                   zip(events, events[1:], shown, shown[1:]) if b[1] < 0.9)

    assert max(raw_jumps) > 10
    assert biggest_jump(replay(events)) < 0.4 * max(raw_jumps)
    assert biggest_jump(replay(events, smoothing_s=1e-9)) > 0.9 * max(raw_jumps)
    for (t, f, _), shown in zip(events, replay(events)):
        if 0.25 < f < 0.9:
            assert shown == pytest.approx((passes - passes * f) * length, rel=0.3)


def test_a_change_of_pace_takes_over_within_a_few_time_constants():
    """A job that slows to half its pace at half way: the estimate reaches the new truth (within
    10%) within 5 time constants of the guesses changing, and never goes below zero in a stall."""
    events, t = [], 0.0
    for i in range(1, 101):
        t += 0.1 if i <= 50 else 0.2
        events.append((t, i / 100, (100 - i) * (0.1 if i <= 50 else 0.2)))
    shown = replay(events, smoothing_s=1.0)
    switch = events[50][0]
    for (t, _, guess), value in zip(events, shown):
        if t > switch + 5.0 and guess > 1.0:
            assert value == pytest.approx(guess, rel=0.1)
    stalled = RemainingTime()
    stalled.update(1.0, 0.5, 2.0)
    assert stalled.update(30.0, 0.0) == 0.0  # no guess possible: it counts down, and stops at 0


@pytest.mark.parametrize("seconds, text", [(None, "estimating time left"), (0.4, "about 0 s left"),
                                           (12.4, "about 12 s left"), (65, "about 1 min 05 s left"),
                                           (3725, "about 1 h 02 min left")])
def test_time_left_reads_as_words(seconds, text):
    assert format_remaining(seconds) == text


# ---- real jobs -------------------------------------------------------------------------------------

def _check_half_way(points, end_s, label):
    """``points``: (time, fraction, shown seconds left); the fraction never goes back, and at the
    first point at or past half way the estimate is within a factor of 3 of the time really left
    (plus 1 s for estimates printed in whole seconds)."""
    fractions = [f for _, f, _ in points]
    assert fractions == sorted(fractions), f"{label}: progress went back: {fractions}"
    t, fraction, shown = next(p for p in points if p[1] >= 0.5 and p[2] is not None)
    real = end_s - t
    assert real / 3 - 1.0 <= shown <= 3 * real + 1.0, (
        f"{label}: at {fraction:.0%} it showed {shown:.1f} s left, {real:.1f} s really were: {points}")


@pytest.mark.slow
def test_service_render_of_fixed_samples_reports_its_time_left(tmp_path):
    """A fixed-work SPPM render (24 iterations at 64x64) through the real service: ``remaining_s``
    in the job status, polled every 20 ms, from the samples' rate."""
    from addon.service_client import ServiceClient
    from testing import packages as scenes
    from trainer.service import server

    workdir = (tmp_path / "work").resolve()
    scenes.write(workdir / "pkg", scenes.glass_caustic, res=64)
    service = server.Service(workdir)
    threading.Thread(target=service.serve_forever, daemon=True).start()
    client = ServiceClient(service.url, service.token, workdir)
    try:
        # A first, untimed render compiles the kernels into Dr.Jit's disk cache: on a fresh machine the
        # compilation of the first iterations made the half-way estimate 3.7x the time really left (a
        # clean clone with an empty ~/.drjit, session 9); the estimate is of the steady rate.
        warm_up = client.submit("render", {"package": "pkg", "algorithm": "sppm", "samples": 3, "seed": 0,
                                           "out": "warm.exr"})
        while client.job(warm_up)["status"] not in ("done", "failed", "cancelled"):
            time.sleep(0.05)
        job_id = client.submit("render", {"package": "pkg", "algorithm": "sppm", "samples": 24, "seed": 1,
                                          "out": "b.exr"})
        points = []
        while (status := client.job(job_id))["status"] not in ("done", "failed", "cancelled"):
            if status["status"] == "running":
                points.append((time.monotonic(), status["progress"], status["remaining_s"]))
            time.sleep(0.02)
        end = time.monotonic()
    finally:
        service.request_shutdown()
        assert service.wait_stopped(30)
    assert status["status"] == "done" and status["remaining_s"] == 0.0, status
    _check_half_way(points, end, "service render")


def _parse_left(text):
    """Seconds from ``format_remaining``'s words (None while estimating)."""
    match = re.fullmatch(r"about (?:(\d+) h )?(?:(\d+) min )?(?:(\d+) s )?left", text)
    if match is None:
        return None
    hours, minutes, seconds = (int(group or 0) for group in match.groups())
    return 3600 * hours + 60 * minutes + seconds


@pytest.mark.slow
def test_batch_progress_lines_say_the_time_left(tmp_path):
    """A real equal-time batch job (4 s per algorithm, 32x32: the Mitsuba budget is charged from
    its scene loading, and at 2 s its first pass took 85% of it): its bar follows its time by design
    (each render is 40% of it), so the pace so far estimates the rest."""
    bpy = pytest.importorskip("bpy")
    from testing import blender_scenes

    blender_scenes.build("cornell", resolution=32)
    blend = tmp_path / "cornell.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    batch = subprocess.Popen([sys.executable, str(ROOT / "addon" / "batch.py"), str(blend), "--time", "4",
                              "--out", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env, cwd=ROOT)
    lines = [(time.monotonic(), line.rstrip("\n")) for line in batch.stdout]
    assert batch.wait(timeout=240) == 0, batch.stderr.read()
    end = time.monotonic()
    points = []
    for t, line in lines:
        match = re.fullmatch(r"\[\s*([\d.]+)%\] .* \((about .* left|estimating time left)\)", line)
        if match:
            points.append((t, float(match.group(1)) / 100, _parse_left(match.group(2))))
    assert len(points) >= 5 and points[-1][1] == 1.0, lines
    assert math.isclose(points[-1][2], 0.0)
    _check_half_way(points, end, "batch job")
