"""The external training service: a small JSON-over-HTTP app on the standard library's HTTP server.

``python -m trainer serve --workdir DIR`` starts it; the Blender add-on runs that as a subprocess
with the configured interpreter, reads the one JSON line printed when the server is ready
(``{"url", "port", "token", "pid", "workdir"}``) and then submits render / dataset / train / blend /
features jobs.  The API is documented in ``docs/service.md``.

Layers: ``ServiceApp`` turns a ``Request`` into a ``Response`` with no sockets involved (tests drive
it in-process); ``_Handler`` adapts it to ``http.server``; ``Service`` owns the socket, the job runner
and shutdown.  Security model: loopback only unless ``--allow-remote``, a random bearer token per
start, bodies capped, every path parameter confined to the work directory (``trainer/jobs.py``).

One service per work directory: ``WorkdirLock`` holds an ``fcntl`` lock on ``<workdir>/service.lock``
while the service runs (two services would render at the same time, breaking equal-time budgets,
and write the same job table), and writes the ready line into it (mode 0600) so that the add-on
reuses a running service instead of starting a second one.
"""

import contextlib
import dataclasses
import fcntl
import hmac
import math
import http.server
import ipaddress
import json
import os
import pathlib
import platform
import re
import secrets
import shutil
import signal
import socket
import sys
import threading
import time
import urllib.parse
from importlib import metadata

from addon.core.atomic import atomic_path
from trainer import jobs

API_VERSION = 1
IDLE_POLL_S = 0.1   # how often a shutdown "when idle" looks at the job table
ANSWER_WAIT_S = 10.0  # how long a stopping service waits for the answers it is writing


@dataclasses.dataclass(frozen=True)
class Setting:
    name: str
    default: object
    help: str


# Every tunable of the service, with its help text: `--setting NAME VALUE` on the command line,
# listed in docs/service.md (a test checks that each one is documented there).
SETTINGS = (
    Setting("max_body_bytes", 1 << 20, "Largest request body accepted, in bytes; a larger one gets 413."),
    Setting("request_timeout_s", 30.0, "Seconds a connection may stall while its request is read."),
    Setting("history_limit", 500, "Finished jobs kept in the job table; the oldest are dropped first."),
    Setting("stop_timeout_s", 30.0, "Seconds shutdown waits for the running job to notice its cancel."),
    Setting("log_requests", False, "Log one line per request to stderr."),
)
DEFAULTS = {setting.name: setting.default for setting in SETTINGS}
# Bodies up to this many times the limit are read and thrown away before the 413, so that the client
# is not cut off mid-upload and sees the answer; anything larger just gets the connection closed.
_DRAIN_FACTOR = 16
_FILE_CHUNK = 1 << 16


def parse_settings(pairs):
    """``[(name, text), ...]`` from ``--setting`` into a full settings dict, typed like the defaults."""
    settings = dict(DEFAULTS)
    for name, text in pairs or ():
        if name not in DEFAULTS:
            raise ValueError(f"unknown setting {name!r}; known: {', '.join(DEFAULTS)}")
        settings[name] = _parse_value(name, text, type(DEFAULTS[name]))
    return settings


def _parse_value(name, text, kind):
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
            raise ValueError(f"setting {name} needs true or false, got {text!r}")
        return text.lower() in ("true", "1", "yes", "on")
    try:
        value = kind(text)
    except ValueError:
        raise ValueError(f"setting {name} needs a {kind.__name__}, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"setting {name} must be a positive finite number, got {text!r}")
    return value


# ---- requests and responses, independent of sockets -----------------------------------------------

@dataclasses.dataclass
class Request:
    method: str
    target: str                      # path and query, as in the request line
    headers: dict                    # lower-case names
    read_body: object = None         # read(n) -> bytes


@dataclasses.dataclass
class Response:
    status: int
    body: bytes = b""
    headers: dict = dataclasses.field(default_factory=dict)
    file: pathlib.Path = None        # streamed instead of ``body`` (GET /files)
    close: bool = False              # the connection must be dropped (unread request body)

    def json(self):
        return json.loads(self.body)


class HttpError(Exception):
    def __init__(self, status, message, headers=None, close=False):
        super().__init__(message)
        self.status, self.headers, self.close = status, headers or {}, close


def _error_response(status, message, headers=None, close=False):
    response = json_response(status, {"error": message, "status": status}, headers)
    response.close = close
    return response


def json_response(status, payload, headers=None):
    body = (json.dumps(payload, indent=1) + "\n").encode("utf-8")
    return Response(status, body, {"Content-Type": "application/json", **(headers or {})})


class ServiceApp:
    """Routes, authentication and body handling: ``handle(Request) -> Response``."""

    def __init__(self, runner, token, settings=None, on_shutdown=None):
        self.runner = runner
        self.workdir = runner.workdir
        self.token = token
        self.settings = {**DEFAULTS, **(settings or {})}
        self._on_shutdown = on_shutdown or (lambda when_idle=False: None)
        # (method, path pattern) -> handler; a path matched with another method is a 405.
        self._routes = [
            ("GET", r"/health", self._health, False),
            ("GET", r"/version", self._version, True),
            ("POST", r"/jobs", self._submit, True),
            ("GET", r"/jobs", self._list, True),
            ("GET", r"/jobs/(?P<job_id>[^/]+)", self._status, True),
            ("POST", r"/jobs/(?P<job_id>[^/]+)/cancel", self._cancel, True),
            ("GET", r"/files", self._file, True),
            ("POST", r"/shutdown", self._shutdown, True),
        ]

    def handle(self, request):
        try:
            return self._dispatch(request)
        except HttpError as err:
            return _error_response(err.status, str(err), err.headers, err.close)
        except Exception as err:  # a bug must still answer, and say what broke
            return _error_response(500, f"internal error: {jobs.error_text(err)}", close=True)

    def _dispatch(self, request):
        url = urllib.parse.urlsplit(request.target)
        matches = [(method, handler, needs_auth, match.groupdict())
                   for method, pattern, handler, needs_auth in self._routes
                   if (match := re.fullmatch(pattern, url.path))]
        if not matches:
            raise HttpError(404, f"no such endpoint {url.path!r}")
        for method, handler, needs_auth, args in matches:
            if method == request.method:
                if needs_auth:
                    self._authenticate(request)
                return handler(request, urllib.parse.parse_qs(url.query), **args)
        allowed = ", ".join(sorted({method for method, *_ in matches}))
        raise HttpError(405, f"{request.method} is not allowed on {url.path}; use {allowed}",
                        {"Allow": allowed})

    def _authenticate(self, request):
        scheme, _, given = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), self.token.encode()):
            raise HttpError(401, "missing or wrong token: send 'Authorization: Bearer <token>' "
                                 "with the token the service printed at start",
                            {"WWW-Authenticate": 'Bearer realm="autoblend"'})

    def _json_body(self, request):
        length_text = request.headers.get("content-length")
        if request.headers.get("transfer-encoding"):
            raise HttpError(411, "chunked bodies are not accepted: send Content-Length", close=True)
        try:
            length = int(length_text or 0)
        except ValueError:
            raise HttpError(400, f"bad Content-Length {length_text!r}", close=True) from None
        limit = self.settings["max_body_bytes"]
        if length > limit:
            self._drain(request, length, limit)
        if length < 0:
            raise HttpError(400, f"bad Content-Length {length_text!r}", close=True)
        raw = request.read_body(length) if length else b""
        if len(raw) != length:
            raise HttpError(400, f"body ended after {len(raw)} of {length} bytes", close=True)
        try:
            payload = json.loads(raw.decode("utf-8")) if raw.strip() else {}
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise HttpError(400, f"malformed JSON body: {err}") from None
        if not isinstance(payload, dict):
            raise HttpError(400, f"the JSON body must be an object, got {type(payload).__name__}")
        return payload

    @staticmethod
    def _drain(request, length, limit):
        close = length > _DRAIN_FACTOR * limit
        remaining = 0 if close else length
        while remaining > 0:
            chunk = request.read_body(min(remaining, _FILE_CHUNK))
            if not chunk:
                break
            remaining -= len(chunk)
        raise HttpError(413, f"request body of {length} bytes is larger than the limit of {limit} "
                             f"(setting max_body_bytes)", close=close)

    # ---- endpoints -------------------------------------------------------------------------------

    def _health(self, request, query):
        return json_response(200, {"status": "ok"})

    def _version(self, request, query):
        return json_response(200, {
            "service": "autoblend", "api_version": API_VERSION,
            "python": platform.python_version(), "libraries": _library_versions(),
            "job_types": {name: job_type.describe() for name, job_type in jobs.JOB_TYPES.items()},
            "settings": self.settings})

    def _submit(self, request, query):
        payload = self._json_body(request)
        unknown = set(payload) - {"type", "params"}
        if unknown:
            raise HttpError(400, f"unknown key(s) {', '.join(sorted(unknown))} in job request; "
                                 f"send {{'type': ..., 'params': {{...}}}}")
        job_type, params = payload.get("type"), payload.get("params", {})
        if not isinstance(job_type, str) or job_type not in jobs.JOB_TYPES:
            raise HttpError(400, f"unknown job type {job_type!r}; known: {', '.join(jobs.JOB_TYPES)}")
        if not isinstance(params, dict):
            raise HttpError(400, f"'params' must be an object, got {type(params).__name__}")
        try:
            checked = jobs.JOB_TYPES[job_type].validate(params, self.workdir)
            job = self.runner.submit(job_type, checked)
        except jobs.ParamError as err:
            raise HttpError(400, f"{job_type} job: {err}") from None
        except jobs.JobStateError as err:
            raise HttpError(503, str(err)) from None
        return json_response(202, {"id": job["id"], "status": job["status"]},
                             {"Location": f"/jobs/{job['id']}"})

    def _list(self, request, query):
        return json_response(200, {"jobs": self.runner.list()})

    def _status(self, request, query, job_id):
        return json_response(200, self._call(self.runner.get, job_id))

    def _cancel(self, request, query, job_id):
        self._json_body(request)
        return json_response(200, self._call(self.runner.cancel, job_id))

    def _call(self, method, job_id):
        try:
            return method(job_id)
        except KeyError:
            raise HttpError(404, f"no job with id {job_id!r}") from None
        except jobs.JobStateError as err:
            raise HttpError(409, str(err)) from None

    def _file(self, request, query):
        values = query.get("path", [])
        if len(values) != 1:
            raise HttpError(400, "GET /files needs exactly one ?path=<path inside the work directory>")
        try:
            path = jobs.confined_path(self.workdir, values[0], "path")
            found = path.is_file()
        except jobs.ParamError as err:
            raise HttpError(400, str(err)) from None
        except OSError as err:  # a name the file system refuses to look up (too long...)
            raise HttpError(400, f"path {values[0][:80]!r}...: {err.strerror or err}") from None
        if not found:
            raise HttpError(404, f"no file {values[0]!r} in the work directory")
        return Response(200, headers={"Content-Type": "application/octet-stream",
                                      "Content-Length": str(path.stat().st_size)}, file=path)

    def _shutdown(self, request, query):
        """Stop now (a running job is cancelled), or with ``{"when_idle": true}`` once no job is
        queued or running: what a client that started a service others may share asks for."""
        body = self._json_body(request)
        when_idle = isinstance(body, dict) and body.get("when_idle") is True
        busy = self.runner.busy() if when_idle else 0
        self._on_shutdown(when_idle=bool(busy))
        if busy:
            return json_response(200, {"status": "shutting down when idle", "jobs": busy})
        return json_response(200, {"status": "shutting down"})


def _library_versions():
    versions = {}
    for name in ("mitsuba", "drjit", "numpy", "scikit-learn", "OpenEXR"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


# ---- the http.server adapter ----------------------------------------------------------------------

class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "autoblend-service"
    app = None  # set on the subclass made per server

    def setup(self):
        self.timeout = self.app.settings["request_timeout_s"]
        super().setup()

    def _respond(self):
        with self.server.answering():
            self._answer()

    def _answer(self):
        headers = {name.lower(): value for name, value in self.headers.items()}
        response = self.app.handle(Request(self.command, self.path, headers, self.rfile.read))
        self.send_response(response.status)
        for name, value in response.headers.items():
            self.send_header(name, value)
        if response.file is None:
            self.send_header("Content-Length", str(len(response.body)))
        if response.close:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        if self.command == "HEAD":
            return  # a HEAD answer has headers only (every HEAD gets the 405 of an unknown method)
        if response.file is not None:
            with open(response.file, "rb") as stream:
                shutil.copyfileobj(stream, self.wfile, _FILE_CHUNK)
        else:
            self.wfile.write(response.body)

    # Every standard method reaches the app, which answers 405 with Allow; others get http.server's 501.
    do_GET = do_POST = do_PUT = do_DELETE = do_PATCH = do_HEAD = do_OPTIONS = _respond

    def log_message(self, format, *args):
        if self.app.settings["log_requests"]:
            sys.stderr.write(f"autoblend-service: {self.address_string()} {format % args}\n")


class _Server(http.server.ThreadingHTTPServer):
    """Daemon handler threads (an idle keep-alive connection must not hold a stopping service up)
    that count the answers being written: the service waits for those before its process ends,
    or the answer to ``/shutdown`` itself could be cut off (a client saw the connection close
    without an answer, 1 run in 5 of the suite)."""

    daemon_threads = True

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._answering = 0
        self._answered = threading.Condition()

    @contextlib.contextmanager
    def answering(self):
        with self._answered:
            self._answering += 1
        try:
            yield
        finally:
            with self._answered:
                self._answering -= 1
                self._answered.notify_all()

    def wait_answered(self, timeout):
        """Wait until no answer is being written (at most ``timeout`` s); False if one still is."""
        with self._answered:
            return self._answered.wait_for(lambda: self._answering == 0, timeout)


class WorkdirBusy(OSError):
    """Another service holds the work directory's lock; the message names its pid and port."""


class WorkdirLock:
    """An exclusive ``fcntl.flock`` on ``<workdir>/service.lock``, held for the service's lifetime.

    The kernel drops the lock when the process dies (kill -9 included), so a stale file never
    blocks a new start.  The file's content is the ready line, written in place (not replaced:
    a new inode would be a second, unlocked lock file)."""

    def __init__(self, workdir):
        self.path = pathlib.Path(workdir) / jobs.LOCK_NAME
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            holder = read_lock_info(workdir)
            raise WorkdirBusy(f"another service already serves {workdir} (pid {holder.get('pid', '?')}, "
                              f"port {holder.get('port', '?')}); use it, or stop it first") from None

    def publish(self, info):
        os.fchmod(self._fd, 0o600)
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, (json.dumps(info) + "\n").encode("utf-8"), 0)
        os.fsync(self._fd)

    def release(self):
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # a reader must not take a stopped service for a live one
            os.close(self._fd)
            self._fd = None


def read_lock_info(workdir):
    """The ready line of the service holding ``workdir`` ({} while it starts or when none wrote one)."""
    try:
        with open(pathlib.Path(workdir) / jobs.LOCK_NAME, encoding="utf-8", opener=_no_follow) as stream:
            info = json.loads(stream.read(1 << 16) or "{}")
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def _no_follow(path, flags):
    return os.open(path, flags | os.O_NOFOLLOW)


class Service:
    """The listening socket, the job runner and the app, started and stopped together."""

    def __init__(self, workdir, host="127.0.0.1", port=0, settings=None, allow_remote=False):
        self.settings = {**DEFAULTS, **(settings or {})}
        family = check_host(host, allow_remote)
        self.workdir = pathlib.Path(workdir).resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.lock = WorkdirLock(self.workdir)  # before the job table is read: it is this service's
        try:
            self.token = secrets.token_urlsafe(32)
            self.runner = jobs.JobRunner(self.workdir, {name: t.run for name, t in jobs.JOB_TYPES.items()},
                                         history_limit=self.settings["history_limit"])
            self.app = ServiceApp(self.runner, self.token, self.settings, on_shutdown=self.request_shutdown)
            handler = type("Handler", (_Handler,), {"app": self.app})
            server_class = type("Server", (_Server,), {"address_family": family})
            self.httpd = server_class((host, port), handler)
        except BaseException:
            self.lock.release()
            raise
        self.host, self.port = host, self.httpd.server_address[1]
        self.lock.publish(self.ready_info())
        self._stopped = threading.Event()

    @property
    def url(self):
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def ready_info(self):
        return {"url": self.url, "port": self.port, "token": self.token, "pid": os.getpid(),
                "workdir": str(self.workdir)}

    def serve_forever(self):
        """Serve until ``request_shutdown``; then stop the jobs (the running one is cancelled)."""
        self.runner.start()
        try:
            self.httpd.serve_forever(poll_interval=0.05)
        finally:
            self.runner.stop(self.settings["stop_timeout_s"])
            self.httpd.wait_answered(ANSWER_WAIT_S)
            self.close()
            self._stopped.set()

    def close(self):
        """Close the socket and give the work directory up (``serve_forever`` does it at the end)."""
        self.httpd.server_close()
        self.lock.release()

    def request_shutdown(self, when_idle=False):
        # shutdown() blocks until serve_forever returns, so it must not run on a request thread
        # or in a signal handler on the serving thread.
        def shut():
            while when_idle and self.runner.busy():
                time.sleep(IDLE_POLL_S)
            self.httpd.shutdown()
        threading.Thread(target=shut, name="autoblend-shutdown", daemon=True).start()

    def wait_stopped(self, timeout=None):
        return self._stopped.wait(timeout)


def check_host(host, allow_remote):
    """The address family to bind ``host`` with; a non-loopback host needs ``allow_remote``."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise ValueError(f"cannot resolve host {host!r}: {err}") from None
    loopback = all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)
    if not loopback:
        if not allow_remote:
            raise ValueError(f"host {host!r} is not a loopback address; the service runs jobs for anyone "
                             f"holding the token, so pass --allow-remote to expose it anyway")
        print(f"autoblend-service: WARNING: listening on non-loopback host {host!r}; anyone who can "
              f"reach it and has the token can run jobs and read files in the work directory",
              file=sys.stderr)
    return infos[0][0]


def write_token_file(path, info):
    """Write the ready line to ``path`` atomically, readable by the owner only (mode 0600)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        os.chmod(tmp, 0o600)  # mkstemp's mode already; said here because the token depends on it
        tmp.write_text(json.dumps(info) + "\n", "utf-8")


# ---- command line ---------------------------------------------------------------------------------

def add_serve_parser(subparsers):
    """Register ``serve`` on the ``python -m trainer`` subcommand parsers."""
    parser = subparsers.add_parser(
        "serve", help="run the HTTP training service the Blender add-on talks to",
        description="Run the Auto-blend training service (JSON over HTTP, see docs/service.md).")
    parser.add_argument("--workdir", required=True, type=pathlib.Path,
                        help="directory holding every input and output of the jobs, and the job table")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1; non-loopback needs --allow-remote)")
    parser.add_argument("--port", type=int, default=0, help="TCP port; 0 (default) picks a free one")
    parser.add_argument("--token-file", type=pathlib.Path,
                        help="also write the ready line (url, port, token, pid) here, mode 0600")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host (prints a warning)")
    parser.add_argument("--setting", nargs=2, action="append", metavar=("NAME", "VALUE"), default=[],
                        help="change a setting: " + "; ".join(f"{s.name} (default {s.default}): {s.help}"
                                                              for s in SETTINGS))
    parser.set_defaults(handler=serve_main)
    return parser


def serve_main(args):
    """Start the service, print the ready line, serve until POST /shutdown or SIGTERM / SIGINT."""
    try:
        settings = parse_settings(args.setting)
        service = Service(args.workdir, args.host, args.port, settings, args.allow_remote)
    except (ValueError, OSError, OverflowError) as err:
        print(f"autoblend-service: error: {err}", file=sys.stderr)
        return 2
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: service.request_shutdown())
    info = service.ready_info()
    if args.token_file:
        write_token_file(args.token_file, info)
    print(json.dumps(info), flush=True)
    service.serve_forever()
    return 0
