"""The external training service process: the socket, the one service per work directory, shutdown.

``python -m trainer serve --workdir DIR`` starts it; the Blender add-on runs that as a subprocess
with the configured interpreter, reads the one JSON line printed when the server is ready
(``{"url", "port", "token", "pid", "workdir"}``) and then submits render / dataset / train / blend /
features jobs (``trainer.service.app``, docs/service.md).  ``_Handler`` adapts the app to
``http.server``; ``Service`` owns the socket, the job runner and shutdown.

One service per work directory: ``WorkdirLock`` holds an ``fcntl`` lock on ``<workdir>/service.lock``
while the service runs (two services would render at the same time, breaking equal-time budgets,
and write the same job table), and writes the ready line into it (mode 0600) so that the add-on
reuses a running service instead of starting a second one.
"""

import contextlib
import fcntl
import http.server
import ipaddress
import json
import os
import pathlib
import secrets
import shutil
import signal
import socket
import sys
import threading
import time

from addon.core.atomic import atomic_path
from trainer.service.job_types import JOB_TYPES
from trainer.service.params import LOCK_NAME
from trainer.service.runner import JobRunner
from trainer.service.app import DEFAULTS, FILE_CHUNK, SETTINGS, Request, ServiceApp, parse_settings

IDLE_POLL_S = 0.1   # how often a shutdown "when idle" looks at the job table
# Jobs run in the runner's child process, so that a cancel ends them within a fraction of a second
# even inside a kernel compile or an SPPM iteration; train ends its own training process instead.
ISOLATED_JOBS = ("render", "dataset", "features", "blend")
ANSWER_WAIT_S = 10.0  # how long a stopping service waits for the answers it is writing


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
                shutil.copyfileobj(stream, self.wfile, FILE_CHUNK)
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
        self.path = pathlib.Path(workdir) / LOCK_NAME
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
        with open(pathlib.Path(workdir) / LOCK_NAME, encoding="utf-8", opener=_no_follow) as stream:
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
            self.runner = JobRunner(self.workdir, {name: t.run for name, t in JOB_TYPES.items()},
                                    history_limit=self.settings["history_limit"], isolated=ISOLATED_JOBS)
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
