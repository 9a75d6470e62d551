"""Start, stop and talk to the Auto-blend training service over HTTP on loopback (urllib only).

The service runs outside Blender (``python -m trainer serve --workdir DIR --port 0``, docs/service.md)
because Mitsuba, the feature extraction and the training need packages Blender does not ship.  It
prints one JSON line ``{"url", "port", "token", "pid"}`` when it is ready and authenticates every
request with ``Authorization: Bearer <token>``.

One service per work directory: the service holds a lock on ``<workdir>/service.lock`` and writes
its ready line there (mode 0600).  ``launch`` reads it first and reuses a live service of the same
work directory (``SharedService``: stopping it is left to the process that started it), so two
Blender sessions or batch runs on one folder never render at the same time.

Nothing here blocks for long on its own: ``ServiceProcess.ready_steps`` and ``ServiceClient.follow``
are generators that yield while they wait, so a modal operator can step them from a timer and a
batch run can drive them with a sleep (``pipeline.StepRunner``).
"""

import http.client
import json
import os
import pathlib
import queue
import signal
import shutil
import subprocess
import threading
import time
import urllib.error
import urllib.request

_LOG_TAIL_CHARS = 2000
LOCK_FILE = "service.lock"  # trainer/service/params.py LOCK_NAME: the running service's ready line
_ATTACH_TIMEOUT_S = 5.0


class ServiceError(RuntimeError):
    """The service is missing, failed to start, refused a request, or reported a failed job."""


class ServiceUnreachable(ServiceError):
    """A request got no answer: the connection was refused or cut (the process may have died)."""


class ServiceClient:
    """HTTP client of one running service; every method is one request."""

    def __init__(self, url, token, workdir=None, timeout_s=30.0):
        self.url = url.rstrip("/")
        self.token = token
        self.workdir = None if workdir is None else pathlib.Path(workdir)
        self.timeout_s = timeout_s

    def request(self, method, path, body=None):
        """Send one JSON request and return the decoded JSON answer."""
        data = None if body is None else json.dumps(body).encode("utf-8")
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as answer:
                text = answer.read().decode("utf-8")
        except urllib.error.HTTPError as err:
            raise ServiceError(f"service refused {method} {path}: HTTP {err.code}: "
                               f"{_error_text(err)}") from err
        except (urllib.error.URLError, OSError, http.client.HTTPException) as err:
            # HTTPException: the connection broke mid-answer (IncompleteRead), as when the service dies.
            reason = getattr(err, "reason", err)
            raise ServiceUnreachable(f"cannot reach the Auto-blend service at {self.url}: {reason}") from err
        return json.loads(text) if text.strip() else {}

    def health(self):
        return self.request("GET", "/health")

    def submit(self, job_type, params):
        """Queue a job and return its id."""
        answer = self.request("POST", "/jobs", {"type": job_type, "params": params})
        if "id" not in answer:
            raise ServiceError(f"service accepted a {job_type!r} job but returned no id: {answer}")
        return answer["id"]

    def job(self, job_id):
        return self.request("GET", f"/jobs/{job_id}")

    def cancel(self, job_id):
        return self.request("POST", f"/jobs/{job_id}/cancel", {})

    def shutdown(self, when_idle=False):
        """Stop the service; ``when_idle``: once no job is queued or running (a shared service)."""
        return self.request("POST", "/shutdown", {"when_idle": True} if when_idle else {})

    def follow(self, job_id, label):
        """Yield the job's status until it ends; return its result, raise its error text.

        Closing the generator early (a cancel) cancels the job on the service.
        """
        finished = False
        try:
            while True:
                status = self.job(job_id)
                state = status.get("status")
                if state == "done":
                    finished = True
                    return status.get("result") or {}
                if state in ("failed", "cancelled"):
                    finished = True
                    error = status.get("error") or "no error text"
                    raise ServiceError(f"service {label} job {job_id} {state}: {error}")
                yield status
        finally:
            if not finished:
                self._cancel_quietly(job_id)

    def _cancel_quietly(self, job_id):
        # Cancelling is best effort: the caller is already unwinding from a cancel or an error.
        try:
            self.cancel(job_id)
        except ServiceError:
            pass


def _error_text(err):
    try:
        body = err.read().decode("utf-8", "replace")
        return json.loads(body).get("error", body)
    except (ValueError, AttributeError, OSError):
        return str(err.reason)


class SharedService:
    """A service that another process started on the same work directory: used, never stopped."""

    shared = True

    def __init__(self, client):
        self.client = client

    def poll_ready(self):
        return self.client

    def ended(self):
        return None  # another process's service: its end is not this job's to explain

    def ready_steps(self, timeout_s=60.0):
        yield from ()
        return self.client

    def stop(self, timeout_s=10.0):
        """Nothing to do: the service belongs to the process that started it."""


def attach(workdir):
    """A ``SharedService`` for the live service of ``workdir`` named by its lock file, else None."""
    try:
        ready = json.loads((pathlib.Path(workdir) / LOCK_FILE).read_text("utf-8") or "null")
        probe = ServiceClient(ready["url"], ready["token"], ready.get("workdir"), _ATTACH_TIMEOUT_S)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None  # no service, one still starting, or a stopped one (it empties the file)
    try:
        probe.request("GET", "/version")  # the token must be accepted: the very service, alive
    except (ServiceError, ValueError):
        return None
    return SharedService(ServiceClient(probe.url, probe.token, probe.workdir))


# How long a request that could not reach the service waits for its process to end (a crash).
ENDED_WAIT_S = 2.0


class ServiceProcess:
    """A service process started by this add-on: its ready line, its log, and how to stop it."""

    shared = False

    def __init__(self, popen, log_path, workdir=None):
        self.popen = popen
        self.log_path = pathlib.Path(log_path)
        self.workdir = workdir
        self.client = None
        self._lines = queue.Queue()
        threading.Thread(target=self._read_stdout, daemon=True).start()

    def _read_stdout(self):
        for line in self.popen.stdout:
            self._lines.put(line)

    def poll_ready(self):
        """The client once the ready line arrived, else None; a dead process is an error."""
        while self.client is None:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                break
            self.client = _client_from_line(line)
        if self.client is None and self.popen.poll() is not None:
            # Another session started a service on the same folder first: this one exited; use that.
            shared = attach(self.workdir) if self.workdir is not None else None
            if shared is not None:
                self.client = shared.client
                return self.client
            raise ServiceError(f"the service exited with code {self.popen.returncode} before it was "
                               f"ready; its log {self.log_path} ends with:\n{self.log_tail()}")
        return self.client

    def ready_steps(self, timeout_s=60.0):
        """Yield until the service is ready (then return its client) or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        while self.poll_ready() is None:
            if time.monotonic() > deadline:
                self.stop()
                raise ServiceError(f"the service did not report ready within {timeout_s:.0f} s; "
                                   f"its log {self.log_path} ends with:\n{self.log_tail()}")
            yield
        return self.client

    def ended(self):
        """Why the process is gone ("ended with signal SIGSEGV (exit -11); its log ... ends with:
        ..."), or None while it runs: what a request that could not reach it should say.  A process
        that is dying (a crash cuts its connections first) gets ``ENDED_WAIT_S`` to finish."""
        try:
            code = self.popen.wait(timeout=ENDED_WAIT_S)
        except subprocess.TimeoutExpired:
            return None
        try:
            how = f"signal {signal.Signals(-code).name} (exit {code})" if code < 0 else f"exit code {code}"
        except ValueError:  # a signal number Python has no name for
            how = f"exit {code}"
        return f"the service process ended with {how}; its log {self.log_path} ends with:\n{self.log_tail()}"

    def log_tail(self):
        try:
            return self.log_path.read_text("utf-8", "replace")[-_LOG_TAIL_CHARS:] or "(empty)"
        except OSError as err:
            return f"(log unreadable: {err})"

    def stop(self, timeout_s=10.0):
        """Ask the service to shut down once it is idle, then end the process this object started;
        a service still running jobs (another session's, sharing the work directory) is left to
        stop by itself when they are done."""
        if self.popen.poll() is None:
            if self.client is None:
                self.popen.terminate()  # never became ready: nothing to shut down cleanly
            elif self._shutdown_quietly().get("status") == "shutting down when idle":
                return
        try:
            self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.terminate()
            self.popen.wait(timeout=timeout_s)
        self.popen.stdout.close()


    def _shutdown_quietly(self):
        try:
            return self.client.shutdown(when_idle=True)
        except ServiceError:
            return {}


def _client_from_line(line):
    try:
        ready = json.loads(line)
        return ServiceClient(ready["url"], ready["token"], ready.get("workdir"))
    except (ValueError, KeyError, TypeError):
        return None  # not the ready line: the service may print other things first


def launch(interpreter, project_root, workdir):
    """The service of ``workdir``: a running one (``SharedService``), else ``<interpreter> -m trainer
    serve`` started in ``project_root`` (a ``ServiceProcess``).

    ``project_root`` is the folder that holds the ``trainer`` package (the repository).
    """
    shared = attach(workdir)
    if shared is not None:
        return shared
    exe = _checked_interpreter(interpreter)
    root = pathlib.Path(project_root)
    if not (root / "trainer" / "__init__.py").is_file():
        raise ServiceError(f"no trainer package in {root}: set the service project folder in the "
                           f"Auto-blend preferences to the folder that contains trainer/")
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / "service.log"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")])),
               PYTHONUNBUFFERED="1")
    command = [exe, "-m", "trainer", "serve", "--workdir", str(workdir), "--port", "0"]
    with open(log_path, "wb") as log:
        try:
            popen = subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.PIPE, stderr=log,
                                     stdin=subprocess.DEVNULL, text=True)
        except OSError as err:
            raise ServiceError(f"cannot start the service with {exe}: {err}") from err
    return ServiceProcess(popen, log_path, workdir)


def _checked_interpreter(interpreter):
    if not interpreter:
        raise ServiceError("no service interpreter set in the Auto-blend preferences")
    path = pathlib.Path(interpreter)
    exe = str(path) if path.is_file() else shutil.which(interpreter)
    if exe is None:
        raise ServiceError(f"service interpreter not found: {interpreter} (set it in the Auto-blend "
                           f"preferences to a Python with the trainer's requirements)")
    if not os.access(exe, os.X_OK):
        raise ServiceError(f"service interpreter is not executable: {exe}")
    return exe
