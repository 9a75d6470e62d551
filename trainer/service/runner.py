"""The service's job runner: a persisted job table, one worker thread, progress, cancel and resume.

Jobs run one at a time, first in first out: the machine has two cores and equal-time render budgets
mean nothing when two renders share them.  A job's function gets a ``JobContext``; it reports
progress through ``ctx.progress`` (or the renderer callback ``ctx.render_callback`` makes), and that call is where a
cancel request takes effect: it raises ``Cancelled`` inside the running function.  Each report may
carry a raw guess of the seconds left; the job's ``remaining_s`` is that guess (else the rate so far)
smoothed (``addon.core.eta``).

The job types named ``isolated`` run in a child process instead (``_JobProcess``), because their
work sits in compiled code that reports nothing for seconds (a Mitsuba kernel compile, one SPPM
iteration at 512x512: 3-8 s): a cancel ends that process group within ``CHILD_POLL_S``, and the
child's staged files are deleted as a failed job's are.  The child lives on between jobs so that
Mitsuba is imported and its kernels are loaded once.

Outputs a job must not leave half-written go through ``ctx.stage(path)``: the function writes to the
returned temporary name beside the target, and the runner renames every staged file onto its target
only when the function returns; a failed or cancelled job's staged files are deleted.

The job table is a folder of the work directory holding one JSON file per job (``jobs/<id>.json``),
replaced atomically when that job changes: a change costs the same however many jobs the table
holds, and finished jobs and their results survive a restart.  A job that was queued or running
when the service stopped is marked failed on the next start (its staged files removed, if they are
staged names inside the work directory); resubmitting it resumes, because the dataset job skips
renders that are already complete.

Every path a job builds goes through ``confined_path`` (symlinks resolved, the result must stay in
the work directory) right before it is written, not only the parameters.  The job types and their
parameters are ``trainer.service.job_types`` and ``trainer.service.params``.
"""

import collections
import dataclasses
import json
import os
import pathlib
import re
import secrets
import signal
import tempfile
import threading
import time
import traceback

import numpy as np

from addon.core.atomic import atomic_path
from addon.core.eta import RemainingTime
from trainer.service.params import TABLE_NAME, ParamError, confined_path

TABLE_FORMAT = "autoblend-job"
TABLE_VERSION = 2
_JOB_ID = re.compile(r"[0-9a-f]{12}")
STATUSES = ("queued", "running", "done", "failed", "cancelled")
FINISHED = frozenset({"done", "failed", "cancelled"})
# A progress-only change is written to disk at most this often; status changes always are.
_PERSIST_INTERVAL_S = 1.0
# How often the worker looks for a cancel while an isolated job's child process works.
CHILD_POLL_S = 0.05


class Cancelled(Exception):
    """Raised inside a job's progress callback once the job has been asked to stop."""


class JobTableError(ValueError):
    """The persisted job table cannot be read; the message names the file."""


class JobStateError(ValueError):
    """An operation that the job's current status does not allow (e.g. cancelling a finished job)."""


@dataclasses.dataclass
class Job:
    """One entry of the job table; ``to_dict`` is what the API returns and the table stores."""

    id: str
    type: str
    params: dict
    status: str = "queued"
    progress: float = 0.0
    remaining_s: float = None
    message: str = ""
    result: dict = None
    error: str = None
    created: float = dataclasses.field(default_factory=time.time)
    started: float = None
    finished: float = None
    cancel_requested: bool = False
    staged: list = dataclasses.field(default_factory=list)

    def to_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data):
        names = {field.name for field in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown or not _JOB_ID.fullmatch(str(data.get("id"))) or data.get("status") not in STATUSES:
            raise ValueError(f"bad job entry {data.get('id')!r} (unknown keys {sorted(unknown)}, "
                             f"id or status {data.get('status')!r})")
        if not isinstance(data.get("staged", []), list) or not isinstance(data.get("created", 0), (int, float)):
            raise ValueError(f"bad job entry {data.get('id')!r} (staged must be a list, created a time)")
        return cls(**data)


class _Reports:
    """The renderer callbacks of a job context, built on its ``progress``: both contexts share them."""

    def render_callback(self, start=0.0, end=1.0, message=None):
        """The renderer's ``progress(spent_s, budget_s, samples)`` for a render spanning ``start..end``
        of the job (``trainer.render.equal_time.run_for`` calls it after every pass).  The guess of
        the time left: the rest of the job at this budget's pace (spans are shares of the budgets)."""
        def report(spent_s, budget_s, samples):
            fraction = start + (end - start) * _clamp(spent_s / budget_s)
            self.progress(fraction, message or f"{samples} samples, {spent_s:.1f} of {budget_s:g} s",
                          remaining_s=(1.0 - fraction) * budget_s / (end - start))
        return report

    def work_callback(self, samples):
        """The renderer's progress callback for a fixed-work render of ``samples`` (``run_passes``
        calls it after every pass with no budget): the fraction of the samples done, and the samples
        left at the rate so far as the guess of the time left."""
        def report(spent_s, _budget_s, done):
            self.progress(_clamp(done / samples), f"{done} of {samples} samples, {spent_s:.1f} s",
                          remaining_s=spent_s * (samples - done) / done if done else None)
        return report


class JobContext(_Reports):
    """What a running job's function sees: the work directory, progress, cancel, staged outputs."""

    def __init__(self, runner, job):
        self._runner = runner
        self._job = job
        self.workdir = runner.workdir

    def progress(self, fraction, message=None, remaining_s=None):
        """Report progress in 0..1 (clamped) and optionally a raw guess of the seconds left; raises
        ``Cancelled`` when a cancel was requested."""
        self.check_cancelled()
        self._runner._set_progress(self._job, fraction, message, remaining_s)

    def check_cancelled(self):
        if self._job.cancel_requested:
            raise Cancelled(f"job {self._job.id} cancelled")

    def confined(self, path):
        """``path`` resolved, checked to lie inside the work directory: call it right before writing
        any path a job builds itself (a folder on the way may be a symlink leading out)."""
        return confined_path(self.workdir, str(path), pathlib.Path(path).name)

    def stage(self, path):
        """A temporary name beside ``path`` (same suffix) that becomes ``path`` if the job succeeds."""
        tmp, target = _staged_name(self.confined, path)
        self._runner._add_staged(self._job, tmp, target)
        return tmp


def _staged_name(confined, path):
    """(temporary name, confined target) for ``stage``: the name is free, beside the target."""
    path = confined(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path = confined(path)  # the folder just made cannot have moved out, but check the result
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent)
    os.close(fd)
    # Free the name again so that a function which never writes its output is caught at commit.
    os.unlink(tmp)
    return pathlib.Path(tmp), path


class _ChildContext(_Reports):
    """``JobContext`` inside an isolated job's child process: every report is a message to the
    runner, which records staged names before the child can write them.  A cancel needs no check
    here: the runner ends the process."""

    def __init__(self, conn, workdir):
        self._conn = conn
        self.workdir = workdir

    def progress(self, fraction, message=None, remaining_s=None):
        self._conn.send(("progress", float(fraction), message, remaining_s))

    def check_cancelled(self):
        """Nothing to check: a cancelled child is ended by the runner."""

    def confined(self, path):
        return confined_path(self.workdir, str(path), pathlib.Path(path).name)

    def stage(self, path):
        tmp, target = _staged_name(self.confined, path)
        self._conn.send(("staged", str(tmp), str(target)))
        return tmp


class _ChildFailed(Exception):
    """An isolated job failed in its child process; the message is the child's ``error_text``."""


def _child_main(conn, workdir):
    """An isolated jobs' process: run each ``(function, params)`` received, answer ("done", result)
    or ("error", text); end when the runner closes the pipe."""
    os.setpgrp()  # its own process group: a cancel ends it with every process it started (LuxCore's)
    workdir = pathlib.Path(workdir)
    while True:
        try:
            function, params = conn.recv()
        except EOFError:
            return
        try:
            result = _plain(function(_ChildContext(conn, workdir), **params) or {})
        except Exception as err:  # the runner reports it; the process stays for the next job
            conn.send(("error", error_text(err)))
        else:
            conn.send(("done", result))


class _JobProcess:
    """The child process of isolated jobs and the pipe to it (spawned: no fork of the service's threads)."""

    def __init__(self, workdir):
        import multiprocessing
        spawn = multiprocessing.get_context("spawn")
        self.conn, child_end = spawn.Pipe()
        self.process = spawn.Process(target=_child_main, args=(child_end, str(workdir)),
                                     name="autoblend-job", daemon=True)
        self.process.start()
        child_end.close()

    def messages(self, timeout):
        """The messages that arrived within ``timeout`` s (all that are waiting); raises
        ``_ChildFailed`` when the process has ended."""
        received = []
        try:
            if self.conn.poll(timeout):
                while self.conn.poll():
                    received.append(self.conn.recv())
        except (EOFError, OSError):
            self.process.join(1.0)
            raise _ChildFailed(f"the job's process ended ({_exit_text(self.process.exitcode)})") from None
        return received

    def end(self):
        """Kill the process group at once and return the messages it sent before it died."""
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):  # not yet its own group leader, or gone
            self.process.kill()
        self.process.join()
        left = []
        try:
            while self.conn.poll():
                left.append(self.conn.recv())
        except (EOFError, OSError):
            pass
        self.conn.close()
        return left


def _exit_text(code):
    if code is not None and code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


class JobRunner:
    """The job table plus the single worker thread that runs queued jobs in FIFO order.

    ``job_types`` maps a type name to ``function(ctx, **params) -> result dict``.  Parameters are
    validated before ``submit`` (``JobType.validate`` below): the runner only stores and runs them.
    The types in ``isolated`` run in the child process (their functions must pickle: module-level).
    """

    def __init__(self, workdir, job_types, history_limit=500, isolated=()):
        self.workdir = pathlib.Path(workdir).resolve()
        self.table_dir = self.workdir / TABLE_NAME
        self._job_types = dict(job_types)
        self._isolated = frozenset(isolated)
        self._child = None  # the _JobProcess, started by the first isolated job
        self._estimates = {}  # job id -> RemainingTime of the running job
        self._history_limit = int(history_limit)
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._jobs = collections.OrderedDict()
        self._queue = collections.deque()
        self._staged_targets = {}
        self._stopping = False
        self._last_persist = 0.0
        self._load_table()
        self._worker = threading.Thread(target=self._work, name="autoblend-jobs", daemon=True)

    # ---- public API ---------------------------------------------------------------------------

    def start(self):
        self._worker.start()
        return self

    def submit(self, job_type, params):
        if job_type not in self._job_types:
            raise KeyError(f"unknown job type {job_type!r}; known: {', '.join(self._job_types)}")
        job = Job(id=secrets.token_hex(6), type=job_type, params=dict(params))
        with self._lock:
            if self._stopping:
                raise JobStateError("the service is shutting down; no new jobs")
            self._jobs[job.id] = job
            self._queue.append(job.id)
            self._drop_old_history()
            self._persist(job)
            self._wake.notify()
        return job.to_dict()

    def get(self, job_id):
        with self._lock:
            return self._job(job_id).to_dict()

    def list(self):
        with self._lock:
            return [job.to_dict() for job in self._jobs.values()]

    def busy(self):
        """How many jobs are queued or running and not asked to cancel (those are ending anyway)."""
        with self._lock:
            return sum(job.status in ("queued", "running") and not job.cancel_requested
                       for job in self._jobs.values())

    def cancel(self, job_id):
        """Cancel a queued job now, or ask a running one to stop at its next progress report."""
        with self._lock:
            job = self._job(job_id)
            if job.status in FINISHED:
                raise JobStateError(f"job {job_id} is already {job.status}")
            if job.status == "queued":
                self._queue.remove(job.id)
                self._finish(job, "cancelled", error="cancelled before it started")
            elif job.status == "running":
                job.cancel_requested = True
                job.message = "cancel requested"
                self._persist(job)
            return job.to_dict()

    def stop(self, timeout=30.0):
        """Stop taking jobs, cancel the running one and wait for the worker (the table is saved)."""
        with self._lock:
            self._stopping = True
            for job in self._jobs.values():
                if job.status == "running":
                    job.cancel_requested = True
            while self._queue:
                self._finish(self._jobs[self._queue.popleft()], "cancelled",
                             error="the service shut down before the job started")
            self._wake.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout)
        if self._child is not None and not self._worker.is_alive():
            self._child.end()
            self._child = None
        with self._lock:
            for job in self._jobs.values():
                if job.status == "running":
                    self._persist(job)

    def wait(self, job_id, timeout=60.0):
        """Block until the job has finished; returns its dict (used by tests and scripts)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self._job(job_id).status not in FINISHED:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"job {job_id} still {self._job(job_id).status} after {timeout} s")
                self._wake.wait(remaining)
            return self._job(job_id).to_dict()

    # ---- the worker ---------------------------------------------------------------------------

    def _work(self):
        while True:
            with self._lock:
                while not self._queue and not self._stopping:
                    self._wake.wait()
                if self._stopping:
                    return
                job = self._jobs[self._queue.popleft()]
                job.status, job.started, job.message = "running", time.time(), "started"
                self._estimates[job.id] = RemainingTime(start_s=time.monotonic())
                self._persist(job)
            self._run(job)

    def _run(self, job):
        ctx = JobContext(self, job)
        try:
            if job.type in self._isolated:
                result = self._run_in_child(job)
            else:
                result = _plain(self._job_types[job.type](ctx, **job.params) or {})
            ctx.check_cancelled()
            self._commit_staged(job)
        except Cancelled:
            self._discard_staged(job)
            self._finish(job, "cancelled", error="cancelled while running")
        except Exception as err:  # a failing job must never take the worker down
            self._discard_staged(job)
            self._finish(job, "failed", error=str(err) if isinstance(err, _ChildFailed) else error_text(err))
        else:
            self._finish(job, "done", result=result)

    def _run_in_child(self, job):
        """Run an isolated job in the child process, relaying its reports, until it answers; a
        cancel ends the child (its staged names recorded first, so that they are deleted)."""
        if self._child is None or not self._child.process.is_alive():
            self._child = _JobProcess(self.workdir)
        child = self._child
        try:
            child.conn.send((self._job_types[job.type], job.params))
            while not job.cancel_requested:
                for kind, *payload in child.messages(CHILD_POLL_S):
                    if kind == "done":
                        return payload[0]
                    if kind == "error":
                        raise _ChildFailed(payload[0])
                    self._relay(job, kind, payload)
        except _ChildFailed:
            if not child.process.is_alive():
                self._child = None  # it died (a crash): the next job starts a new one
            raise
        self._child = None
        for kind, *payload in child.end():
            self._relay(job, kind, payload)
        raise Cancelled(f"job {job.id} cancelled")

    def _relay(self, job, kind, payload):
        """A child's report: a staged name (recorded before the child writes it) or progress."""
        if kind == "staged":
            self._add_staged(job, *payload)
        elif kind == "progress":
            self._set_progress(job, *payload)

    # ---- state changes (all under the lock) ---------------------------------------------------

    def _set_progress(self, job, fraction, message, remaining_s=None):
        with self._lock:
            job.progress = _clamp(fraction)
            estimate = self._estimates.get(job.id)
            if estimate is not None:
                job.remaining_s = estimate.update(time.monotonic(), job.progress, remaining_s)
            if message is not None:
                job.message = str(message)
            if time.monotonic() - self._last_persist >= _PERSIST_INTERVAL_S:
                self._persist(job)

    def _finish(self, job, status, result=None, error=None):
        with self._lock:
            job.status, job.finished = status, time.time()
            job.result, job.error = result, error
            job.message = {"done": "finished", "failed": "failed", "cancelled": "cancelled"}[status]
            if status == "done":
                job.progress = 1.0
            job.remaining_s = None if status != "done" else 0.0
            self._estimates.pop(job.id, None)
            job.staged = []
            self._persist(job)
            self._wake.notify_all()

    def _add_staged(self, job, tmp, target):
        with self._lock:
            job.staged.append(str(tmp))
            self._staged_targets[str(tmp)] = pathlib.Path(target)
            self._persist(job)

    def _commit_staged(self, job):
        with self._lock:
            missing = [str(self._staged_targets[tmp]) for tmp in job.staged if not os.path.exists(tmp)]
            if missing:
                raise FileNotFoundError(f"job {job.id} did not write its output(s) {', '.join(missing)}")
            for tmp in job.staged:
                # Checked again right before the rename: a folder on the way may have become a symlink.
                target = self._staged_targets.pop(tmp)
                os.replace(tmp, confined_path(self.workdir, str(target), target.name))

    def _discard_staged(self, job):
        with self._lock:
            for tmp in job.staged:
                self._staged_targets.pop(tmp, None)
                _unlink_quietly(tmp)

    def _job(self, job_id):
        if job_id not in self._jobs:
            raise KeyError(f"no job {job_id!r}")
        return self._jobs[job_id]

    def _drop_old_history(self):
        finished = [job_id for job_id, job in self._jobs.items() if job.status in FINISHED]
        for job_id in finished[:max(0, len(finished) - self._history_limit)]:
            del self._jobs[job_id]
            _unlink_quietly(self._job_file(job_id))

    # ---- persistence: one file per job ---------------------------------------------------------

    def _job_file(self, job_id):
        return self.table_dir / f"{job_id}.json"

    def _persist(self, job):
        """Replace this job's file atomically (fsynced): the cost of a change is one small file."""
        data = {"format": TABLE_FORMAT, "version": TABLE_VERSION, "job": job.to_dict()}
        self._check_table_dir()
        with atomic_path(self._job_file(job.id)) as tmp, open(tmp, "w", encoding="utf-8") as stream:
            json.dump(data, stream, indent=1)
            stream.flush()
            os.fsync(stream.fileno())
        self._last_persist = time.monotonic()

    def _check_table_dir(self):
        """The job folder, created if missing; it must be a real folder of the work directory."""
        if self.table_dir.is_symlink() or (self.table_dir.exists() and not self.table_dir.is_dir()):
            raise JobTableError(f"{self.table_dir}: the job table must be a folder, not a symlink or file; "
                                f"move it away to start with an empty one")
        self.table_dir.mkdir(parents=True, exist_ok=True)

    def _load_table(self):
        self._check_table_dir()
        loaded = []
        for path in sorted(self.table_dir.glob("*.json")):
            loaded.append(self._read_job_file(path))
        for job in sorted(loaded, key=lambda job: job.created):
            self._jobs[job.id] = job
            if job.status not in FINISHED:
                self._mark_interrupted(job)
                self._persist(job)

    def _read_job_file(self, path):
        try:
            if path.is_symlink():
                raise ValueError("a symlink, not a job file")
            data = json.loads(path.read_text(encoding="utf-8"))
            if data.get("format") != TABLE_FORMAT or data.get("version") != TABLE_VERSION:
                raise ValueError(f"format {data.get('format')!r} version {data.get('version')!r}, "
                                 f"expected {TABLE_FORMAT!r} version {TABLE_VERSION}")
            job = Job.from_dict(data["job"])
            if f"{job.id}.json" != path.name:
                raise ValueError(f"holds job {job.id!r}")
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as err:
            raise JobTableError(f"{path}: unreadable job file ({err}); "
                                f"move it away to start without it") from err
        return job

    def _mark_interrupted(self, job):
        """A job the previous service process did not finish: its half-made outputs go.

        Only names the runner itself stages (``.<stem>.<random>.part<ext>``) inside the work
        directory are deleted: the job file is data on disk, not a list of files to trust."""
        for tmp in job.staged:
            if _is_staged_name(self.workdir, tmp):
                _unlink_quietly(tmp)
        job.error = f"the service stopped while the job was {job.status}; submit it again to resume"
        job.staged = []
        job.status, job.finished = "failed", time.time()
        job.message = "interrupted"


def _is_staged_name(workdir, path):
    """Whether ``path`` is a temporary name ``JobContext.stage`` makes, inside ``workdir``."""
    if not isinstance(path, str) or not re.fullmatch(r"\..+\.part(\.[A-Za-z0-9]+)?", os.path.basename(path)):
        return False
    try:
        confined_path(workdir, path, "staged")
    except ParamError:
        return False
    return True


def _plain(value):
    """A JSON-serialisable copy of a result (numpy scalars and paths become numbers and strings)."""
    if isinstance(value, dict):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _clamp(fraction):
    fraction = float(fraction)
    return min(max(fraction, 0.0), 1.0) if fraction == fraction else 0.0


def error_text(err):
    """The exception's own message, plus where it came from (the innermost frame) for bug reports."""
    frame = traceback.extract_tb(err.__traceback__)[-1] if err.__traceback__ else None
    where = f" (at {pathlib.Path(frame.filename).name}:{frame.lineno})" if frame else ""
    return f"{type(err).__name__}: {err}{where}"


def _unlink_quietly(path):
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass

