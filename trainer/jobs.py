"""The service's job runner: a persisted job table, one worker thread, progress, cancel and resume.

Jobs run one at a time, first in first out: the machine has two cores and equal-time render budgets
mean nothing when two renders share them.  A job's function gets a ``JobContext``; it reports
progress through ``ctx.progress`` (or the renderer callback ``ctx.render_callback`` makes), and that call is where a
cancel request takes effect: it raises ``Cancelled`` inside the running function.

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
the work directory) right before it is written, not only the parameters.

The second half of the module defines the job types: each one's parameters (validated when the job
is submitted, every path confined to the work directory) and the project functions it calls.
"""

import collections
import dataclasses
import json
import os
import pathlib
import re
import secrets
import tempfile
import threading
import time
import traceback

import numpy as np

from addon.core.atomic import AliasError, atomic_path, check_outputs
from addon.core.paths import class_count
from addon.core.scene_package import MAX_PIXELS

TABLE_NAME = "jobs"          # the folder of job files inside the work directory
LOCK_NAME = "service.lock"   # held by the one service of the work directory (trainer/service.py)
TABLE_FORMAT = "autoblend-job"
TABLE_VERSION = 2
_JOB_ID = re.compile(r"[0-9a-f]{12}")
STATUSES = ("queued", "running", "done", "failed", "cancelled")
FINISHED = frozenset({"done", "failed", "cancelled"})
# A progress-only change is written to disk at most this often; status changes always are.
_PERSIST_INTERVAL_S = 1.0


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


class JobContext:
    """What a running job's function sees: the work directory, progress, cancel, staged outputs."""

    def __init__(self, runner, job):
        self._runner = runner
        self._job = job
        self.workdir = runner.workdir

    def progress(self, fraction, message=None):
        """Report progress in 0..1 (clamped); raises ``Cancelled`` when a cancel was requested."""
        self.check_cancelled()
        self._runner._set_progress(self._job, fraction, message)

    def check_cancelled(self):
        if self._job.cancel_requested:
            raise Cancelled(f"job {self._job.id} cancelled")

    def render_callback(self, start=0.0, end=1.0, message=None):
        """The renderer's ``progress(spent_s, budget_s, samples)`` for a render spanning ``start..end``
        of the job (``trainer.mitsuba.render.run_for`` calls it after every pass)."""
        def report(spent_s, budget_s, samples):
            self.progress(start + (end - start) * _clamp(spent_s / budget_s),
                          message or f"{samples} samples, {spent_s:.1f} of {budget_s:g} s")
        return report

    def work_callback(self, samples):
        """The renderer's progress callback for a fixed-work render of ``samples`` (``run_passes``
        calls it after every pass with no budget): the fraction of the samples done."""
        def report(spent_s, _budget_s, done):
            self.progress(_clamp(done / samples), f"{done} of {samples} samples, {spent_s:.1f} s")
        return report

    def confined(self, path):
        """``path`` resolved, checked to lie inside the work directory: call it right before writing
        any path a job builds itself (a folder on the way may be a symlink leading out)."""
        return confined_path(self.workdir, str(path), pathlib.Path(path).name)

    def stage(self, path):
        """A temporary name beside ``path`` (same suffix) that becomes ``path`` if the job succeeds."""
        path = self.confined(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path = self.confined(path)  # the folder just made cannot have moved out, but check the result
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent)
        os.close(fd)
        # Free the name again so that a function which never writes its output is caught at commit.
        os.unlink(tmp)
        self._runner._add_staged(self._job, tmp, path)
        return pathlib.Path(tmp)


class JobRunner:
    """The job table plus the single worker thread that runs queued jobs in FIFO order.

    ``job_types`` maps a type name to ``function(ctx, **params) -> result dict``.  Parameters are
    validated before ``submit`` (``JobType.validate`` below): the runner only stores and runs them.
    """

    def __init__(self, workdir, job_types, history_limit=500):
        self.workdir = pathlib.Path(workdir).resolve()
        self.table_dir = self.workdir / TABLE_NAME
        self._job_types = dict(job_types)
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
                self._persist(job)
            self._run(job)

    def _run(self, job):
        ctx = JobContext(self, job)
        try:
            result = _plain(self._job_types[job.type](ctx, **job.params) or {})
            ctx.check_cancelled()
            self._commit_staged(job)
        except Cancelled:
            self._discard_staged(job)
            self._finish(job, "cancelled", error="cancelled while running")
        except Exception as err:  # a failing job must never take the worker down
            self._discard_staged(job)
            self._finish(job, "failed", error=error_text(err))
        else:
            self._finish(job, "done", result=result)

    # ---- state changes (all under the lock) ---------------------------------------------------

    def _set_progress(self, job, fraction, message):
        with self._lock:
            job.progress = _clamp(fraction)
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


# ==== job types: parameters, validation, and the project functions they call ==========================

REQUIRED = object()

# Limits checked when a job is submitted, before anything is allocated (docs/service.md, "Limits").
MAX_TIME_S = 24 * 3600.0          # one render budget; a longer one is a typo, not a plan
MAX_SAMPLES = 1 << 20             # one fixed-work render (samples per pixel or SPPM iterations)
SEED_LIMIT = 2 ** 31              # seeds are written as 32-bit EXR ints; every derived seed stays below
MAX_DATASET_RENDERS = 1000        # budgets x runs of one dataset job (x 1 scene): 2000 renders + reference
MAX_FEATURE_NAMES = class_count() # one column per Heckbert class up to path length 10 is already 2047


class ParamError(ValueError):
    """A job parameter that is missing, of the wrong type, or a path leaving the work directory."""

    def __init__(self, name, message):
        super().__init__(f"parameter {name!r}: {message}")
        self.name = name


def confined_path(workdir, value, name):
    """``value`` (relative to ``workdir``, or absolute) resolved with symlinks; it must stay inside."""
    if not isinstance(value, str) or not value.strip():
        raise ParamError(name, f"must be a non-empty path string, got {value!r}")
    if "\0" in value:
        raise ParamError(name, "contains a NUL byte")
    workdir = pathlib.Path(workdir)
    resolved = pathlib.Path(os.path.realpath(workdir / value))
    if resolved != workdir and workdir not in resolved.parents:
        raise ParamError(name, f"{value!r} resolves to {resolved}, outside the work directory {workdir}")
    return resolved


@dataclasses.dataclass(frozen=True)
class Param:
    """One job parameter.  ``kind``: file / dir / files (must exist in the work directory), out (a
    file the job writes, staged), outdir (a directory the job fills), name (a plain file name), strs,
    choice, choices, int, number, numbers (non-empty lists where plural)."""

    name: str
    kind: str
    help: str
    default: object = REQUIRED
    choices: tuple = ()
    minimum: float = None
    suffix: str = ""
    maximum: float = None        # the largest value of a number
    max_items: int = None        # the most items of a list

    def check(self, value, workdir):
        """The JSON value to store for this parameter, or ``ParamError``."""
        if value is None:
            if self.default is REQUIRED:
                raise ParamError(self.name, "is required")
            return self.default
        checker = getattr(self, f"_check_{self.kind}")
        try:
            return checker(value, workdir)
        except OSError as err:  # a path the file system refuses to look at (too long, no permission)
            raise ParamError(self.name, f"cannot be used: {err.strerror or err}") from None

    def _check_file(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if not path.is_file():
            raise ParamError(self.name, f"no file {value!r} in the work directory")
        return _relative(path, workdir)

    def _check_dir(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if not path.is_dir():
            raise ParamError(self.name, f"no directory {value!r} in the work directory")
        return _relative(path, workdir)

    def _check_package(self, value, workdir):
        """A scene package that loads (resolution, meshes, numbers): refused now, not mid-render."""
        from addon.core.scene_package import ScenePackageError, load_package
        relative = self._check_dir(value, workdir)
        try:
            load_package(confined_path(workdir, relative, self.name))
        except ScenePackageError as err:
            raise ParamError(self.name, str(err)) from None
        return relative

    def _check_out(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if self.suffix and path.suffix.lower() != self.suffix:
            raise ParamError(self.name, f"{value!r} must end in {self.suffix}")
        if path.is_dir() or _reserved(path, workdir):
            raise ParamError(self.name, f"{value!r} is a directory or the service's own file, not an output file")
        return _relative(path, workdir)

    def _check_outdir(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if (path.exists() and not path.is_dir()) or _reserved(path, workdir):
            raise ParamError(self.name, f"{value!r} exists and is not a directory, or is the service's own")
        return _relative(path, workdir)

    def _check_files(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list of paths, got {_short(value)}")
        return [self._check_file(item, workdir) for item in self._counted(value)]

    def _check_name(self, value, workdir):
        if not isinstance(value, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", value):
            raise ParamError(self.name, f"must be a plain name (letters, digits, '_', '-', '.'), got {value!r}")
        return value

    def _check_strs(self, value, workdir):
        if not isinstance(value, list) or not all(isinstance(item, str) and item for item in value):
            raise ParamError(self.name, f"must be a list of non-empty strings, got {_short(value)}")
        if len(set(value)) != len(value):
            raise ParamError(self.name, "names a column twice")
        return self._counted(value)

    def _check_choice(self, value, workdir):
        if value not in self.choices:
            raise ParamError(self.name, f"must be one of {', '.join(map(repr, self.choices))}, got {value!r}")
        return value

    def _check_int(self, value, workdir):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(self.name, f"must be an integer, got {value!r}")
        return self._bounded(value)

    def _check_number(self, value, workdir):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value \
                or value in (float("inf"), float("-inf")):
            raise ParamError(self.name, f"must be a finite number, got {value!r}")
        return self._bounded(float(value))

    def _check_numbers(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list of numbers, got {_short(value)}")
        return [self._check_number(item, workdir) for item in self._counted(value)]

    def _check_choices(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list, got {value!r}")
        return [self._check_choice(item, workdir) for item in value]

    def _bounded(self, value):
        if self.minimum is not None and value < self.minimum:
            raise ParamError(self.name, f"must be >= {self.minimum}, got {value!r}")
        if self.maximum is not None and value > self.maximum:
            raise ParamError(self.name, f"must be <= {self.maximum:g}, got {value!r}")
        return value

    def _counted(self, items):
        """A list parameter within its item limit, checked before its items are."""
        if self.max_items is not None and len(items) > self.max_items:
            raise ParamError(self.name, f"has {len(items)} items, more than the limit of {self.max_items}")
        return items

    def resolve(self, value, ctx):
        """The value the job's function receives: paths made absolute again (and outputs staged)."""
        if self.kind in ("file", "dir", "package", "outdir") and value is not None:
            return confined_path(ctx.workdir, value, self.name)
        if self.kind == "files" and value is not None:
            return [confined_path(ctx.workdir, item, self.name) for item in value]
        if self.kind == "out" and value is not None:
            return ctx.stage(confined_path(ctx.workdir, value, self.name))
        return value


@dataclasses.dataclass(frozen=True)
class JobType:
    """A job type: its parameters and ``function(ctx, **params) -> dict`` of extra result fields."""

    name: str
    help: str
    params: tuple
    function: object
    check: object = None    # check(params, workdir) -> None, raises ParamError: rules across parameters

    def validate(self, params, workdir):
        known = {param.name for param in self.params}
        unknown = sorted(set(params) - known)
        if unknown:
            raise ParamError(unknown[0], f"unknown; {self.name} jobs take {', '.join(sorted(known))}")
        checked = {param.name: param.check(params.get(param.name), workdir) for param in self.params}
        if self.check is not None:
            self.check(checked, pathlib.Path(workdir))
        return checked

    def run(self, ctx, **params):
        resolved = {param.name: param.resolve(params[param.name], ctx) for param in self.params}
        result = {param.name: params[param.name] for param in self.params
                  if param.kind in ("out", "outdir") and params[param.name] is not None}
        result.update(self.function(ctx, **resolved) or {})
        return result

    def describe(self):
        return {"help": self.help,
                "params": {param.name: {"kind": param.kind, "help": param.help,
                                        "required": param.default is REQUIRED,
                                        **({"default": param.default}
                                           if param.default not in (REQUIRED, None) else {}),
                                        **({"choices": list(param.choices)} if param.choices else {})}
                           for param in self.params}}


def _relative(path, workdir):
    return str(pathlib.Path(path).relative_to(workdir)) if pathlib.Path(path) != pathlib.Path(workdir) else "."


# ---- render ---------------------------------------------------------------------------------------

ALGORITHM_NAMES = ("path", "sppm")


# The path tracer's samples per pass when a job gives none (``TaggedPath``'s default).
PATH_SPP_PER_PASS = 4


def render_package(package, algorithm, time_s, seed, out, progress, spp_per_pass=None, samples=None):
    """Render a scene package to ``out`` (``trainer.mitsuba.render.render``): its header.

    ``time_s`` is an equal-time budget; ``samples`` instead is a fixed amount of work, the same image
    on every machine: that many samples per pixel for the path tracer (passes of ``spp_per_pass``,
    by default the largest divisor of ``samples`` up to ``PATH_SPP_PER_PASS``), that many iterations
    for SPPM (one camera sample per pixel each).
    """
    from trainer.mitsuba.render import render
    passes = None
    if samples is not None and algorithm == "path":
        spp_per_pass = spp_per_pass or max(d for d in range(1, PATH_SPP_PER_PASS + 1) if samples % d == 0)
        passes = samples // spp_per_pass
    elif samples is not None:
        passes = samples
    options = {} if spp_per_pass is None else {"spp_per_pass": spp_per_pass}
    return render(package, algorithm, time_s, seed, out, progress=progress, passes=passes, **options)


def _run_render(ctx, package, algorithm, time_s, out, seed, spp_per_pass, samples):
    progress = ctx.render_callback() if samples is None else ctx.work_callback(samples)
    return {"header": render_package(package, algorithm, time_s, seed, out, progress, spp_per_pass, samples)}


# ---- dataset --------------------------------------------------------------------------------------

def _run_dataset(ctx, package, dataset, scene, a, b, a_files, budgets, runs, reference_time_s,
                 reference_algorithm, seed):
    """Render the reference and A, B x budgets x runs of one scene into the dataset layout.

    A's images are either rendered with algorithm ``a`` or, when ``a_files`` is given (the add-on's
    Cycles renders), copied from those files.  A render whose file is already there with the
    algorithm, budget and seed this job would use is kept (renders are written atomically, so it is
    complete): resubmitting an interrupted job resumes it.  The scene's index entry is written last and replaces any earlier
    entry of that scene, so the dataset lists the scene only once all its files exist.
    """
    from trainer import dataset as ds
    scene = scene or re.sub(r"[^A-Za-z0-9_.-]", "_", package.name)
    a_name = _external_algorithm(a_files) if a_files else a
    index = _dataset_index(ds, dataset, {"a": a_name, "b": b})
    plan = dataset_plan(ds, scene, {"a": a, "b": b}, budgets, runs, reference_time_s, reference_algorithm, seed)
    copies = dict(zip([step[0] for step in plan if step[4] == "a"], a_files or []))
    total, done, result = sum(step[2] for step in plan), 0.0, {"rendered": [], "copied": [], "skipped": []}
    for relative, algorithm, time_s, step_seed, _key in plan:
        ctx.progress(done / total, f"checking {relative}")
        ctx.confined(dataset / relative).parent.mkdir(parents=True, exist_ok=True)
        out = ctx.confined(dataset / relative)  # a scene folder may be a symlink leading out
        if relative in copies:
            _import_render(copies[relative], out, time_s, a_name)
            result["copied"].append(relative)
        elif complete_render(out, algorithm, time_s, step_seed):
            result["skipped"].append(relative)
        else:
            render_package(package, algorithm, time_s, step_seed, out,
                    ctx.render_callback(done / total, (done + time_s) / total, f"rendering {relative}"))
            result["rendered"].append(relative)
        done += time_s
    ctx.check_cancelled()
    index["scenes"][scene] = {"reference": plan[0][0], "renders": [
        {"budget": float(budget), "run": run, **{key: ds.render_path(scene, budget, run, key) for key in "ab"}}
        for budget in budgets for run in range(runs)]}
    ds.write_json(ctx.confined(dataset / ds.INDEX), index)
    ds.Dataset.open(dataset)  # the index just written must load: fail the job now if it does not
    return {"scene": scene, "index": _relative(dataset / ds.INDEX, ctx.workdir), **result}


EXTERNAL = "external"  # the name of pre-rendered A images whose header names no algorithm


def _external_algorithm(a_files):
    """The algorithm name the pre-rendered A files carry in their header (all the same)."""
    from trainer.exr import read_exr
    names = {str(read_exr(path).header.get("algorithm", EXTERNAL)) for path in a_files}
    if len(names) != 1:
        raise ValueError(f"a_files come from different algorithms {sorted(names)}: one A per dataset")
    return names.pop()


def _import_render(source, target, budget, algorithm):
    """Copy a pre-rendered A image into the dataset with the header the dataset needs.

    Blender's EXRs carry no ``render_time``: the budget the add-on rendered for is written instead.
    """
    from trainer.exr import read_exr, write_exr
    image = read_exr(source)
    header = {**image.header, "algorithm": algorithm, "source": str(source)}
    header.setdefault("render_time", float(budget))
    write_exr(target, image.channels, header)


def _dataset_index(ds, root, algorithms):
    """The dataset's current index (a new one if there is none); its algorithm pair must match."""
    if not (root / ds.INDEX).exists():
        return {"format": ds.FORMAT, "version": ds.VERSION, "algorithms": algorithms, "scenes": {}}
    ds.Dataset.open(root)
    index = json.loads((root / ds.INDEX).read_text(encoding="utf-8"))
    if index["algorithms"] != algorithms:
        raise ValueError(f"{root / ds.INDEX}: the dataset holds algorithms {index['algorithms']}, "
                         f"this job adds {algorithms}; use another dataset directory")
    return index


def dataset_plan(ds, scene, algorithms, budgets, runs, reference_time_s, reference_algorithm, seed):
    """(relative path, algorithm, seconds, seed, "a"/"b"/"reference") of every file, reference first.

    Every render gets its own seed so that runs are independent and A and B never share noise.
    """
    plan = [(f"{scene}/reference.exr", reference_algorithm, reference_time_s, seed, "reference")]
    for budget in budgets:
        for run in range(runs):
            for key in ("a", "b"):
                plan.append((ds.render_path(scene, budget, run, key), algorithms[key], budget,
                             seed + len(plan), key))
    return plan


def complete_render(path, algorithm, time_s, seed):
    """Whether ``path`` is already the render this job would make: same algorithm, budget and seed,
    and for the trainer's own algorithms the same ``algorithm_version`` (``trainer/versions.py``)."""
    from trainer.exr import ExrError, read_exr
    from trainer.versions import algorithm_version
    if not path.is_file():
        return False
    try:
        header = read_exr(path).header
    except ExrError:
        return False
    # EXR float attributes are 32-bit: compare the budget at that precision.
    version = algorithm_version(algorithm)
    return (header.get("algorithm") == algorithm and header.get("seed") == seed
            and np.float32(header.get("budget_s", np.nan)) == np.float32(time_s)
            and (version is None or header.get("algorithm_version") == version))


# ---- train ----------------------------------------------------------------------------------------

TRAIN_POLL_S = 0.1   # how often a train job looks for a cancel while its child process trains


def _run_train(ctx, dataset, out, max_pixels_per_capture, seed):
    """The same training as ``python -m trainer train``: every scene of the dataset.

    The training runs in a child process (``_train_child``) that reports each image it reads; the
    job polls for a cancel every ``TRAIN_POLL_S`` and ends the child at once, so a cancel takes
    effect in every phase, the forest fit included (scikit-learn's fit cannot be interrupted)."""
    import multiprocessing
    spawn = multiprocessing.get_context("spawn")   # no fork of the service's threads
    receive, send = spawn.Pipe(duplex=False)
    child = spawn.Process(target=_train_child, args=(send, str(dataset), str(out), max_pixels_per_capture, seed,
                                                     _relative(dataset, ctx.workdir)),
                          name="autoblend-train", daemon=True)
    child.start()
    send.close()
    try:
        while True:
            while not receive.poll(TRAIN_POLL_S):
                ctx.check_cancelled()
                if not child.is_alive() and not receive.poll():
                    raise RuntimeError(f"the training process for {dataset} ended (exit {child.exitcode}) "
                                       "without a model")
            kind, payload = receive.recv()
            if kind == "error":
                raise payload
            if kind == "reading":   # every image read is a point where a cancel takes effect
                ctx.progress(0.05, f"reading {_relative(pathlib.Path(payload), ctx.workdir)}")
            elif kind == "training":
                ctx.progress(0.1, f"training on {payload} scene(s)")
            else:
                record = payload
                break
    finally:
        if child.is_alive():
            child.terminate()
        child.join()
        receive.close()
    return {"features": record["feature_columns"], "scenes": record["scenes"]}


def _train_child(send, dataset, out, max_pixels_per_capture, seed, label):
    """The train job's child process: trains and saves the model (``train_and_save``; the file is
    written atomically, so a child ended by a cancel leaves none), sending ("reading", path) per
    image, ("training", scene count), then ("done", metadata) or ("error", exception)."""
    from trainer.evaluate import train_and_save
    try:
        record = train_and_save(dataset, out, max_pixels_per_capture, seed, metadata={"dataset": label},
                                on_read=lambda path: send.send(("reading", str(path))),
                                on_train=lambda count: send.send(("training", count)))
        send.send(("done", record))
    except Exception as err:  # the job reports it; a child must not die with a traceback
        try:
            send.send(("error", err))
        except Exception:   # an exception that does not pickle: its message still does
            send.send(("error", RuntimeError(error_text(err))))


# ---- features and blend ---------------------------------------------------------------------------

def _features_of(image_a, image_b, names=None):
    """(feature matrix, valid mask, column names) from both renders' contributions; only the
    columns in ``names`` are computed, block by block (all columns with energy when None)."""
    from addon.core.features import model_features, path_features, used_columns
    renders = (image_a.channels, image_b.channels)
    names = used_columns(path_features(*renders)[0]) if names is None else list(names)
    X, valid = model_features(renders, names)
    return X, valid, names


def _run_features(ctx, a, b, out, feature_names):
    """The add-on's inference input: it runs the forest itself with numpy (addon/core/infer.py)."""
    from addon.core.paths import VARIANCE_PREFIX
    from trainer.apply import read_pair
    from trainer.exr import rgb
    image_a, image_b = read_pair(a, b)
    X, valid, names = _features_of(image_a, image_b, feature_names)
    ctx.progress(0.8, "writing features")
    # Each render's variance.R/G/B when it has them: the add-on's agreement check needs both.
    variances = {f"var_{key}": rgb(image, VARIANCE_PREFIX) for key, image in (("a", image_a), ("b", image_b))
                 if f"{VARIANCE_PREFIX}R" in image.channels}
    with open(out, "wb") as stream:
        np.savez(stream, X=X, valid=valid, feature_names=np.array(names, dtype=np.str_),
                 a=rgb(image_a), b=rgb(image_b), **variances)
    return {"pixels": int(valid.size), "valid_pixels": int(valid.sum()), "feature_names": names}


def _run_blend(ctx, a, b, model, out, weights):
    from trainer.apply import blend_files
    labels = {key: _relative(path, ctx.workdir) for key, path in (("a", a), ("b", b), ("model", model))}
    w, valid = blend_files(a, b, model, out, weights, labels, ctx.progress)
    return {"valid_pixels": int(valid.sum()), "mean_weight": float(w.mean())}


def _check_dataset_params(params, workdir):
    renders = len(params["budgets"]) * params["runs"]
    if renders > MAX_DATASET_RENDERS:
        raise ParamError("runs", f"{len(params['budgets'])} budget(s) x {params['runs']} run(s) = {renders} "
                                 f"render pairs, more than the limit of {MAX_DATASET_RENDERS} per job")
    if params["seed"] + 2 * renders >= SEED_LIMIT:
        raise ParamError("seed", f"{params['seed']} + the {2 * renders} derived seeds would reach 2^31")
    _check_apart(params, workdir, ("package",), ("dataset",))
    folders = [f"{budget:g}" for budget in params["budgets"]]
    if len(set(folders)) != len(folders):
        raise ParamError("budgets", f"must be distinct, got {params['budgets']}")
    if params["a"] == params["b"] and not params["a_files"]:
        raise ParamError("b", f"A and B are both {params['a']!r}: blending needs two different algorithms")
    expected = len(params["budgets"]) * params["runs"]
    if params["a_files"] and len(params["a_files"]) != expected:
        raise ParamError("a_files", f"needs one file per budget and run ({expected}), "
                                    f"got {len(params['a_files'])}")


def _check_render_params(params, workdir):
    if (params["time_s"] is None) == (params["samples"] is None):
        raise ParamError("time_s", "give either a time budget (time_s) or a fixed amount of work (samples)"
                         if params["time_s"] is None else "and samples are both given: give one of them")
    if params["spp_per_pass"] is not None and params["algorithm"] != "path":
        raise ParamError("spp_per_pass", f"only the path tracer takes it, not {params['algorithm']!r}")
    if params["spp_per_pass"] is not None and params["samples"] is not None \
            and params["samples"] % params["spp_per_pass"]:
        raise ParamError("samples", f"{params['samples']} is not a whole number of passes of "
                                    f"spp_per_pass = {params['spp_per_pass']}")
    _check_apart(params, workdir, ("package",), ("out",))


def _check_blend_params(params, workdir):
    if params["out"] == params["weights"]:
        raise ParamError("weights", f"must differ from 'out' ({params['out']!r})")
    _check_apart(params, workdir, ("a", "b", "model"), ("out", "weights"))


def _check_features_params(params, workdir):
    _check_apart(params, workdir, ("a", "b"), ("out",))


def _check_apart(params, workdir, inputs, outputs):
    """No output may be, or lie inside, an input (checked by resolved path and inode at submit)."""
    try:
        check_outputs({name: workdir / params[name] for name in inputs},
                      {name: workdir / params[name] for name in outputs})
    except AliasError as err:
        raise ParamError(err.output, str(err)) from None


def _seed(meaning):
    return Param("seed", "int", meaning, 0, minimum=0, maximum=SEED_LIMIT - 1)


def _seconds(name, meaning, kind="number", max_items=None, default=REQUIRED):
    return Param(name, kind, meaning, default, minimum=0.01, maximum=MAX_TIME_S, max_items=max_items)


def _reserved(path, workdir):
    """Whether ``path`` is the service's own: the job table folder or something in it, the lock file."""
    workdir = pathlib.Path(workdir)
    return path in (workdir / TABLE_NAME, workdir / LOCK_NAME) or workdir / TABLE_NAME in path.parents


def _short(value, limit=80):
    """``repr(value)`` cut to ``limit`` characters: an error message must not echo a megabyte."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."



JOB_TYPES = {job_type.name: job_type for job_type in (
    JobType("render", "render a scene package with one algorithm for a wall-clock budget or a fixed "
                      "number of samples -> EXR", (
        Param("package", "package", "scene package directory (addon/core/SCENE_PACKAGE.md)"),
        Param("algorithm", "choice", "Mitsuba algorithm", choices=ALGORITHM_NAMES),
        _seconds("time_s", "render time budget in seconds (kernel compilation excluded); or give samples",
                 default=None),
        Param("samples", "int", "fixed work instead of time_s: samples per pixel (path), iterations (sppm)",
              None, minimum=1, maximum=MAX_SAMPLES),
        Param("out", "out", "EXR file to write", suffix=".exr"),
        _seed("seed of the render"),
        Param("spp_per_pass", "int", "samples per pixel of one progressive pass (default: renderer's)",
              None, minimum=1),
    ), _run_render, _check_render_params),
    JobType("dataset", "add a scene to a training set: reference + A, B x budgets x runs", (
        Param("package", "package", "scene package directory"),
        Param("dataset", "outdir", "dataset directory (docs/dataset.md); created if missing"),
        Param("scene", "name", "the scene's name in the dataset (default: the package folder's)", None),
        Param("a", "choice", "algorithm A (ignored when a_files is given)", "path", choices=ALGORITHM_NAMES),
        Param("b", "choice", "algorithm B", "sppm", choices=ALGORITHM_NAMES),
        Param("a_files", "files", "pre-rendered A EXRs (e.g. Cycles), one per budget and run, "
                                  "budget-major order", None, max_items=MAX_DATASET_RENDERS),
        _seconds("budgets", "render time budgets in seconds", "numbers", MAX_DATASET_RENDERS),
        Param("runs", "int", "independent runs per budget", 1, minimum=1, maximum=MAX_DATASET_RENDERS),
        _seconds("reference_time_s", "render time of the reference"),
        Param("reference_algorithm", "choice", "algorithm of the reference", "path", choices=ALGORITHM_NAMES),
        _seed("base seed; every render of the dataset gets its own seed derived from it"),
    ), _run_dataset, _check_dataset_params),
    JobType("train", "train a blend forest on a dataset -> model file", (
        Param("dataset", "dir", "dataset directory"),
        Param("out", "out", "model file to write", suffix=".npz"),
        Param("max_pixels_per_capture", "int", "pixels sampled from each (scene, budget, run)", 4096,
              minimum=1, maximum=MAX_PIXELS),
        _seed("seed of the pixel sampling and of the forest"),
    ), _run_train),
    JobType("blend", "blend two renders with a model -> blended EXR + weight EXR", (
        Param("a", "file", "EXR of algorithm A (weight 1 = all A)"),
        Param("b", "file", "EXR of algorithm B"),
        Param("model", "file", "model file (addon/core/model.py)"),
        Param("out", "out", "blended EXR to write", suffix=".exr"),
        Param("weights", "out", "weight EXR to write (channel 'weight')", suffix=".exr"),
    ), _run_blend, _check_blend_params),
    JobType("features", "path features of two renders -> .npz for the add-on's own inference", (
        Param("a", "file", "EXR of algorithm A"),
        Param("b", "file", "EXR of algorithm B"),
        Param("out", "out", ".npz file to write (loads with allow_pickle=False)", suffix=".npz"),
        Param("feature_names", "strs", "column order, e.g. the model's feature_names "
                                       "(default: every column carrying energy)", None,
              max_items=MAX_FEATURE_NAMES),
    ), _run_features, _check_features_params),
)}
