"""The training service's HTTP app: settings, requests and responses, and the routes of the API.

``ServiceApp`` turns a ``Request`` into a ``Response`` with no sockets involved (tests drive it
in-process); ``trainer.service.server`` puts it on a socket.  The API is documented in
``docs/service.md``.  Security model: loopback only unless ``--allow-remote``, a random bearer
token per start, bodies capped, every path parameter confined to the work directory
(``trainer.service.params``).
"""

import dataclasses
import hmac
import math
import json
import pathlib
import platform
import re
import urllib.parse
from importlib import metadata

from trainer.service.job_types import JOB_TYPES
from trainer.service.params import ParamError, confined_path
from trainer.service.runner import JobStateError, error_text


API_VERSION = 1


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
FILE_CHUNK = 1 << 16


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
            return _error_response(500, f"internal error: {error_text(err)}", close=True)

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
            chunk = request.read_body(min(remaining, FILE_CHUNK))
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
            "job_types": {name: job_type.describe() for name, job_type in JOB_TYPES.items()},
            "settings": self.settings})

    def _submit(self, request, query):
        payload = self._json_body(request)
        unknown = set(payload) - {"type", "params"}
        if unknown:
            raise HttpError(400, f"unknown key(s) {', '.join(sorted(unknown))} in job request; "
                                 f"send {{'type': ..., 'params': {{...}}}}")
        job_type, params = payload.get("type"), payload.get("params", {})
        if not isinstance(job_type, str) or job_type not in JOB_TYPES:
            raise HttpError(400, f"unknown job type {job_type!r}; known: {', '.join(JOB_TYPES)}")
        if not isinstance(params, dict):
            raise HttpError(400, f"'params' must be an object, got {type(params).__name__}")
        try:
            checked = JOB_TYPES[job_type].validate(params, self.workdir)
            job = self.runner.submit(job_type, checked)
        except ParamError as err:
            raise HttpError(400, f"{job_type} job: {err}") from None
        except JobStateError as err:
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
        except JobStateError as err:
            raise HttpError(409, str(err)) from None

    def _file(self, request, query):
        values = query.get("path", [])
        if len(values) != 1:
            raise HttpError(400, "GET /files needs exactly one ?path=<path inside the work directory>")
        try:
            path = confined_path(self.workdir, values[0], "path")
            found = path.is_file()
        except ParamError as err:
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


