"""Cancel takes effect within a second: in the service during a Mitsuba render's first pass (the
kernel compile) and during an SPPM iteration at 512x512, and on Ctrl-C of the batch job during the
Cycles render and during the service's render.  Real renders throughout.

Timing bounds: the target is 1 s; the tests allow ``BOUND_S`` = 3 s, three times the target for a
machine shared with other work.  What they measure is a poll of ``CHILD_POLL_S`` (50 ms), a SIGKILL
and one job-file write (service), or ``CtrlC.GRACE_S`` (0.5 s) and a process exit (batch): 20-600 ms
measured on a loaded 2-core machine; a false failure needs the service's or the batch's thread to get
no CPU for seconds.  Without the child process (the jobs in the service's thread, before this
change) a cancel waited for the pass in flight: 3.4-8 s at 512x512 measured here, and Ctrl-C during
Cycles was ignored (the job went on and exited 0), so each test fails there.
"""

import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from addon.service_client import ServiceClient
from testing import packages as scenes
from trainer.service import server

ROOT = pathlib.Path(__file__).resolve().parent.parent
BOUND_S = 3.0


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """A real service (loopback socket, the job types it runs in its child process) whose job
    process has loaded Mitsuba: a tiny render ran first, as any job after the first finds it."""
    workdir = tmp_path_factory.mktemp("cancel").resolve()
    scenes.write(workdir / "big", scenes.glass_caustic, res=512)
    scenes.write(workdir / "tiny", scenes.cornell, res=16)
    svc = server.Service(workdir)
    threading.Thread(target=svc.serve_forever, daemon=True).start()
    client = ServiceClient(svc.url, svc.token, workdir)
    _wait(client, client.submit("render", {"package": "tiny", "algorithm": "sppm", "samples": 1, "out": "warm.exr"}))
    yield client
    svc.request_shutdown()
    assert svc.wait_stopped(30)


def _wait(client, job_id, until=("done", "failed", "cancelled"), timeout=300):
    deadline = time.monotonic() + timeout
    while (job := client.job(job_id))["status"] not in until:
        assert time.monotonic() < deadline, job
        time.sleep(0.01)
    return job


def _leftovers(folder):
    return sorted(p.name for p in pathlib.Path(folder).rglob("*") if ".part" in p.name)


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["first pass", "iteration"])
def test_service_cancel_ends_an_sppm_render_within_the_bound(service, phase):
    """``first pass``: cancelled before the first iteration at 512x512 reported (it holds the kernel
    compile, several seconds here); ``iteration``: right after the second reported, inside the third,
    and it must also end in under half the time the second iteration took (an ordering that holds
    however loaded the machine: a cancel that waits for the iteration in flight fails it).  The job
    is cancelled, its staged EXR deleted, the finished warm-up render kept, and the next job runs
    (in a new job process)."""
    out = f"cancelled-{phase.replace(' ', '-')}.exr"
    job_id = service.submit("render", {"package": "big", "algorithm": "sppm", "samples": 4, "seed": 2, "out": out})
    _wait(service, job_id, until=("running",))
    iteration_s = None
    if phase == "first pass":
        time.sleep(0.3)  # inside the job process by now: loading the scene, compiling
    else:
        reported = [_wait_progress(service, job_id, 0.25), _wait_progress(service, job_id, 0.5)]
        iteration_s = reported[1] - reported[0]
    before = service.job(job_id)
    assert before["status"] == "running" and before["progress"] == (0 if phase == "first pass" else 0.5), before
    start = time.monotonic()
    service.cancel(job_id)
    job = _wait(service, job_id)
    took = time.monotonic() - start
    assert job["status"] == "cancelled" and took < BOUND_S, (took, job)
    assert iteration_s is None or took < 0.5 * iteration_s, (took, iteration_s)
    assert job["progress"] == before["progress"]  # the pass in flight never finished
    workdir = service.workdir
    assert not (workdir / out).exists() and _leftovers(workdir) == []
    assert (workdir / "warm.exr").is_file()
    after = _wait(service, service.submit("render", {"package": "tiny", "algorithm": "path", "samples": 1,
                                                     "out": f"after-{out}"}))
    assert after["status"] == "done" and (workdir / f"after-{out}").is_file()


def _wait_progress(client, job_id, fraction, timeout=300):
    """The time the job's progress reached ``fraction`` (polled every 5 ms)."""
    deadline = time.monotonic() + timeout
    while client.job(job_id)["progress"] < fraction:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    return time.monotonic()


def _start_batch(blend, out, *args):
    """``addon/batch.py`` in its own session (a Ctrl-C reaches only what the test signals) with its
    stdout lines collected as they come."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    process = subprocess.Popen([sys.executable, str(ROOT / "addon" / "batch.py"), str(blend), "--out", str(out), *args],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
                               start_new_session=True)
    lines, process.errors = [], []
    threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True).start()
    # stderr too: a pipe nobody reads blocks the job once it holds 64 KB (Cycles' log, warnings).
    threading.Thread(target=lambda: process.errors.extend(process.stderr), daemon=True).start()
    return process, lines


def _service_pid(out):
    """The pid in the ready line of the service the batch job started (its lock file)."""
    import json
    text = (out / "service.lock").read_text() if (out / "service.lock").exists() else ""
    return json.loads(text)["pid"] if text.strip() else None


@pytest.mark.slow
@pytest.mark.parametrize("stage, waits_for", [("Cycles", "Cycles render, 30 s: "), ("Mitsuba", "] render: ")])
def test_ctrl_c_ends_the_batch_job_within_the_bound(tmp_path, stage, waits_for):
    """SIGINT (what Ctrl-C sends) to the batch job while Cycles renders its 30 s, or while the
    service renders Mitsuba's: exit 130 within the bound, no unfinished Cycles render or staged
    file left, the service it started gone, its render job cancelled."""
    bpy = pytest.importorskip("bpy")
    from testing import blender_scenes

    blender_scenes.build("cornell", resolution=32)
    blend = tmp_path / "cornell.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    # 10 s each when the Mitsuba render is the one to interrupt: its budget counts scene loading and
    # tracing, so at 3 s a busy machine finished it before the signal came.
    process, lines = _start_batch(blend, out, "--time", "30" if stage == "Cycles" else "10")
    deadline = time.monotonic() + 240
    while not any(waits_for in line for line in lines) and process.poll() is None:
        assert time.monotonic() < deadline, lines
        time.sleep(0.01)
    if stage == "Mitsuba":  # past its first pass: rendering its budget
        while not any(re.search(r"\] render: \d+ samples", line) for line in lines):
            assert process.poll() is None and time.monotonic() < deadline, lines
            time.sleep(0.01)
    service_pid = _service_pid(out)
    start = time.monotonic()
    process.send_signal(signal.SIGINT)
    code = process.wait(timeout=60)
    took = time.monotonic() - start
    assert code == 130 and took < BOUND_S, (code, took, "".join(process.errors), lines)
    assert not list(out.glob(".cycles-*")) and not [p for p in out.rglob("*") if ".part" in p.name]
    assert not (out / "mitsuba.exr").exists()
    if stage == "Mitsuba":
        assert (out / "cycles.exr").is_file()  # what was done stays
    deadline = time.monotonic() + 30
    while service_pid is not None and _alive(service_pid):
        assert time.monotonic() < deadline, "the service the batch job started did not stop"
        time.sleep(0.05)
    jobs = [p.read_text() for p in (out / "jobs").glob("*.json")]
    assert all('"status": "cancelled"' in job for job in jobs), jobs


def _alive(pid):
    """Whether ``pid`` runs (a zombie nobody reaped, the batch job being gone, has ended)."""
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


@pytest.mark.slow
def test_a_job_process_that_dies_fails_its_job_and_the_next_job_runs(tmp_path):
    """The job process killed from outside while it renders (the OOM killer would): the job fails
    naming the signal, nothing staged is left, and the next job gets a new process."""
    workdir = tmp_path.resolve()
    scenes.write(workdir / "tiny", scenes.cornell, res=16)
    svc = server.Service(workdir)
    threading.Thread(target=svc.serve_forever, daemon=True).start()
    client = ServiceClient(svc.url, svc.token, workdir)
    try:
        job_id = client.submit("render", {"package": "tiny", "algorithm": "path", "time_s": 60.0, "out": "b.exr"})
        while client.job(job_id)["progress"] == 0:
            time.sleep(0.01)
        os.kill(svc.runner._child.process.pid, signal.SIGKILL)  # the runner's own handle on it
        job = _wait(client, job_id)
        assert job["status"] == "failed" and "job's process ended (signal SIGKILL)" in job["error"], job
        assert not (workdir / "b.exr").exists() and _leftovers(workdir) == []
        after = _wait(client, client.submit("render", {"package": "tiny", "algorithm": "path", "samples": 1,
                                                       "out": "after.exr"}))
        assert after["status"] == "done" and (workdir / "after.exr").is_file()
    finally:
        svc.request_shutdown()
        assert svc.wait_stopped(30)
