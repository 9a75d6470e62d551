"""Property-based fuzzing (Hypothesis) of everything a user hands the service and the command line:
scene packages, job parameters, raw HTTP requests, EXR files and model files.

Properties: nothing crashes the service (every request gets a 2xx/4xx answer, never a 500, and it
keeps answering), the command line never prints a traceback (exit 0, or 2 with its error on the
last line), no file is written outside the work directory, and no partial file is left behind.

``make test`` runs a small, derandomised number of examples per input kind (the "ci" profile, a
fixed seed); ``make fuzz-service`` runs 10,000 per kind (``AUTOBLEND_FUZZ_EXAMPLES=10000``, random
seeds, the failing example printed for reproduction).
"""

import http.client
import io
import json
import os
import pathlib
import shutil
import socket
import threading
import zipfile

import numpy as np
import OpenEXR
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from testing import packages as scenes
from addon.core.model import Model, ModelFileError, Tree, load_model, save_model
from addon.core.scene_package import ScenePackageError, load_package
from trainer import cli
from trainer.service import app as http_app, job_types, runner as job_runner, server
from trainer.data.exr import ExrError, read_exr, write_exr

EXAMPLES = int(os.environ.get("AUTOBLEND_FUZZ_EXAMPLES", "0"))
settings.register_profile("ci", max_examples=30, derandomize=True, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow], database=None)
settings.register_profile("fuzz", max_examples=EXAMPLES or 10_000, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow], database=None)
PROFILE = settings.get_profile("fuzz" if EXAMPLES else "ci")

# ---- the arena: a work directory beside a folder that must never change ---------------------------


class Arena:
    """A work directory with real inputs, symlinks leading out, and an ``outside`` folder beside it."""

    def __init__(self, root):
        root = pathlib.Path(root).resolve()
        self.workdir, self.outside = root / "work", root / "outside"
        self.workdir.mkdir()
        self.outside.mkdir()
        (self.outside / "precious.exr").write_bytes(b"must survive")
        rng = np.random.default_rng(0)
        self.exr = self.workdir / "a.exr"
        write_exr(self.exr, _render_channels(rng))
        write_exr(self.workdir / "b.exr", _render_channels(rng))
        save_model(self.workdir / "m.npz", _model())
        self.package = scenes.write(self.workdir / "cornell", scenes.cornell, res=8)
        (self.workdir / "link_out").symlink_to(self.outside)
        (self.workdir / "cornell" / "meshes" / "out.ply").symlink_to(self.outside / "precious.exr")
        (self.workdir / "ds").mkdir()
        self.outside_before = _tree(self.outside)

    def check_outside_untouched(self):
        assert _tree(self.outside) == self.outside_before, "a file outside the work directory changed"
        assert sorted(p.name for p in self.workdir.parent.iterdir()) == ["outside", "work"]

    def check_no_partial_files(self):
        partial = [p for p in self.workdir.rglob("*") if ".part" in p.name or p.name.endswith(".tmp")]
        assert not partial, partial


def _tree(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in pathlib.Path(folder).rglob("*") if p.is_file()}


def _render_channels(rng, shape=(8, 8)):
    channels = {f"class.{name}.{c}": rng.random(shape).astype(np.float32) for name in ("LDE", "LSDE") for c in "RGB"}
    channels.update({c: channels[f"class.LDE.{c}"] + channels[f"class.LSDE.{c}"] for c in "RGB"})
    return channels


def _model():
    tree = Tree(feature=[0, -1, -1], threshold=[0.5, 0, 0], left=[1, -1, -1], right=[2, -1, -1], value=[0, 0.2, 0.9])
    return Model(["class.LDE"], [tree], {"note": "fuzz"})


@pytest.fixture(scope="module")
def arena(tmp_path_factory):
    return Arena(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module")
def app(arena):
    """The service app in-process with a runner that never starts: submit validates and stores only."""
    runner = job_runner.JobRunner(arena.workdir, {name: t.run for name, t in job_types.JOB_TYPES.items()}, history_limit=50)
    return http_app.ServiceApp(runner, "t")


def _post(app, payload):
    raw = payload if isinstance(payload, bytes) else json.dumps(payload, allow_nan=True).encode()
    return app.handle(http_app.Request("POST", "/jobs", {"authorization": "Bearer t", "content-length": str(len(raw))},
                                      io.BytesIO(raw).read))


# ---- strategies ---------------------------------------------------------------------------------

SCALARS = (st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=True, allow_infinity=True)
           | st.text(max_size=12))
JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                         max_size=4), max_leaves=12)
PATHS = st.sampled_from([
    "a.exr", "b.exr", "m.npz", "cornell", "ds", "new.exr", "new.npz", "sub/new.exr", "../outside/x.exr",
    "../outside/precious.exr", "/etc/passwd", "link_out/x.exr", "link_out", "link_out/precious.exr", "jobs",
    "jobs/x.json", "service.lock", "cornell/meshes/x.exr", "cornell/scene.json", "", ".", "..", "a.exr/../../x",
    "a.exr\x00", "ds/../../outside", "a" * 300, "d/" * 3000]) | st.text(max_size=20)


def _values_for(param):
    valid = {"number": st.floats(0.01, 2.0), "numbers": st.lists(st.floats(0.01, 2.0), min_size=1, max_size=3),
             "int": st.integers(0, 3), "choice": st.sampled_from(param.choices or ("x",)),
             "strs": st.lists(st.sampled_from(["class.LDE", "class.LSDE", "group.DiffDir"]), max_size=3),
             "files": st.lists(PATHS, min_size=1, max_size=3), "name": st.sampled_from(["cornell", "x", "../y"])}
    return valid.get(param.kind, PATHS) | JSON | st.integers(2 ** 31 - 3, 2 ** 63) | st.just(float("inf"))


@st.composite
def job_requests(draw):
    job_type = draw(st.sampled_from(sorted(job_types.JOB_TYPES)))
    params = {}
    for param in job_types.JOB_TYPES[job_type].params:
        if draw(st.booleans()):
            params[param.name] = draw(_values_for(param))
    if draw(st.integers(0, 9)) == 0:
        params[draw(st.text(max_size=8))] = draw(JSON)
    return {"type": job_type, "params": params}


def _paths_into(node, prefix=()):
    """Every (key path) inside a JSON tree, for choosing where to mutate a scene description."""
    yield prefix
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        yield from _paths_into(value, prefix + (key,))


@st.composite
def scene_mutations(draw, base):
    data = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        where = draw(st.sampled_from(list(_paths_into(data))[1:]))
        parent = data
        for key in where[:-1]:
            parent = parent[key]
        if isinstance(parent, dict) and draw(st.integers(0, 4)) == 0:
            del parent[where[-1]]
        else:
            parent[where[-1]] = draw(JSON | PATHS | st.floats(1e12, 1e300) | st.integers(1 << 14, 1 << 20))
    return data


@st.composite
def damaged_bytes(draw, original):
    """A file damaged as files are: cut short, bytes overwritten, bytes inserted, or several of these."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "overwrite", "insert"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if kind == "truncate":
            del data[at:]
        elif kind == "overwrite":
            chunk = draw(st.binary(min_size=1, max_size=16))
            data[at:at + len(chunk)] = chunk
        else:
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
    return bytes(data)


def _multipart_exr_bytes(tmp):
    rng = np.random.default_rng(1)
    parts = [OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION},
                          {f"{name}.{c}": rng.random((8, 8)).astype(np.float32) for c in "RGB"}, name=name)
             for name in ("ViewLayer.Combined", "class.LDE", "class.LSDE")]
    path = pathlib.Path(tmp) / "multi.exr"
    OpenEXR.File(parts).write(str(path))
    return path.read_bytes()


# ---- properties ---------------------------------------------------------------------------------

def test_fuzz_scene_packages_load_or_fail_clearly(arena, app):
    base = json.loads((arena.package / "scene.json").read_text())
    target = arena.workdir / "fuzzpkg"
    shutil.copytree(arena.package, target, symlinks=True)

    @PROFILE
    @given(scene_mutations(base))
    def check(data):
        (target / "scene.json").write_text(json.dumps(data, allow_nan=True))
        try:
            load_package(target)
        except ScenePackageError:
            pass
        answer = _post(app, {"type": "render", "params": {"package": "fuzzpkg", "algorithm": "path",
                                                          "time_s": 1, "out": "fuzz.exr"}})
        assert answer.status in (202, 400), answer.body
        arena.check_outside_untouched()

    check()


def test_fuzz_job_parameters_get_202_or_400(arena, app):
    @PROFILE
    @given(job_requests())
    def check(payload):
        answer = _post(app, payload)
        assert answer.status in (202, 400), (payload, answer.body)
        arena.check_outside_untouched()

    check()


def test_fuzz_raw_requests_never_stop_the_service(arena, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("raw") / "work"
    svc = server.Service(workdir, settings={"request_timeout_s": 0.5})
    thread = threading.Thread(target=svc.serve_forever, daemon=True)
    thread.start()
    methods = st.sampled_from(["GET", "POST", "PUT", "DELETE", "PATCH", "HEAD", "OPTIONS", "G\x00T", ""])
    targets = st.sampled_from(["/health", "/version", "/jobs", "/jobs/x", "/jobs/x/cancel", "/files?path=a",
                               "/files?path=../x", "/files?path=jobs", "/files?path=" + "a" * 300, "//", "/%00", "*"]) \
        | st.text(max_size=30)
    tokens = st.sampled_from([svc.token, "wrong", ""])
    bodies = st.binary(max_size=200) | JSON.map(lambda v: json.dumps(v, allow_nan=True).encode())

    @st.composite
    def requests(draw):
        if draw(st.integers(0, 3)) == 0:
            return draw(st.binary(max_size=300))  # not HTTP at all
        body = draw(bodies)
        length = draw(st.sampled_from([str(len(body)), "-1", "x", "99999999999", "0"]))
        head = (f"{draw(methods)} {draw(targets)} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {draw(tokens)}\r\n"
                f"Content-Length: {length}\r\n\r\n")
        return head.encode("utf-8", "replace") + body

    try:
        @PROFILE
        @given(requests())
        def check(raw):
            with socket.create_connection(("127.0.0.1", svc.port), timeout=10) as conn:
                conn.sendall(raw)
                conn.shutdown(socket.SHUT_WR)
                answer = b""
                while chunk := conn.recv(1 << 16):
                    answer += chunk
            status = answer.split(b" ", 2)[1] if answer.startswith(b"HTTP/") else b""
            assert status != b"500", answer[:300]  # 501 is http.server's answer to a non-HTTP method name
            health = http.client.HTTPConnection("127.0.0.1", svc.port, timeout=10)
            health.request("GET", "/health")
            assert health.getresponse().status == 200
            health.close()

        check()
    finally:
        svc.request_shutdown()
        assert svc.wait_stopped(30)
    arena.check_outside_untouched()


def test_fuzz_damaged_exr_and_model_files(arena, tmp_path_factory):
    scratch = tmp_path_factory.mktemp("files")
    originals = {"exr": _multipart_exr_bytes(scratch), "single": arena.exr.read_bytes(),
                 "model": (arena.workdir / "m.npz").read_bytes()}
    out = scratch / "out"
    out.mkdir()

    @PROFILE
    @given(st.sampled_from(sorted(originals)).flatmap(lambda kind: st.tuples(st.just(kind),
                                                                              damaged_bytes(originals[kind]))))
    def check(case):
        kind, data = case
        damaged = scratch / ("damaged.npz" if kind == "model" else "damaged.exr")
        damaged.write_bytes(data)
        try:
            if kind == "model":
                load_model(damaged)
            else:
                read_exr(damaged)
        except (ExrError, ModelFileError):
            pass
        inputs = {"--a": arena.workdir / "a.exr", "--b": arena.workdir / "b.exr", "--model": arena.workdir / "m.npz"}
        inputs["--model" if kind == "model" else "--a"] = damaged
        for stale in out.iterdir():
            stale.unlink()
        argv = ["blend", *[str(x) for pair in inputs.items() for x in pair], "--out", str(out / "o.exr"),
                "--weights", str(out / "w.exr")]
        code = cli.main(argv)
        assert code in (0, cli.EXIT_USAGE)
        written = sorted(p.name for p in out.iterdir())
        assert written == (["o.exr", "w.exr"] if code == 0 else []), written  # all or nothing
        for name in written:
            read_exr(out / name)

    check()
    arena.check_outside_untouched()
    arena.check_no_partial_files()


def test_fuzz_jobs_run_on_damaged_files_fail_cleanly(arena, tmp_path_factory):
    """The worker on damaged inputs: every job ends done or failed, the worker lives, nothing partial."""
    workdir = tmp_path_factory.mktemp("jobs") / "work"
    workdir.mkdir()
    shutil.copy(arena.workdir / "b.exr", workdir / "b.exr")
    originals = {"a.exr": arena.exr.read_bytes(), "m2.npz": (arena.workdir / "m.npz").read_bytes()}
    runner = job_runner.JobRunner(workdir, {name: t.run for name, t in job_types.JOB_TYPES.items()}, history_limit=5).start()

    try:
        @PROFILE
        @given(st.sampled_from(sorted(originals)).flatmap(lambda name: st.tuples(st.just(name),
                                                                                  damaged_bytes(originals[name]))),
               st.sampled_from(["blend", "features"]))
        def check(case, job_type):
            name, data = case
            for original, raw in originals.items():
                (workdir / original).write_bytes(data if original == name else raw)
            params = {"a": "a.exr", "b": "b.exr", "out": "o.npz" if job_type == "features" else "o.exr"}
            if job_type == "blend":
                params.update(model="m2.npz", weights="w.exr")
            job = runner.wait(runner.submit(job_type, job_types.JOB_TYPES[job_type].validate(params, workdir))["id"], 120)
            assert job["status"] in ("done", "failed"), job
            assert not [p for p in workdir.rglob("*") if ".part" in p.name or p.name.endswith(".tmp")]

        check()
    finally:
        runner.stop()
    arena.check_outside_untouched()
