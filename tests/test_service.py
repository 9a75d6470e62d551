"""The training service over a real loopback socket (thread and subprocess) and in-process.

Real parts throughout: Mitsuba renders of tiny scene packages, EXRs written with trainer/data/exr.py,
a forest trained on real features, the job table on disk.
"""

import argparse
import http.client
import io
import json
import os
import pathlib
import select
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from testing import packages as scenes
from addon.core.features import path_features, used_columns
from trainer.service import app as http_app, job_types, params as job_params, runner as job_runner, server
from trainer.data.exr import read_exr, rgb, write_exr

ROOT = pathlib.Path(__file__).resolve().parent.parent
OWN = object()


class Client:
    """http.client against one service, so that tests control every header and byte."""

    def __init__(self, port, token):
        self.port, self.token = port, token

    def __call__(self, method, path, body=None, token=OWN, raw=None, headers=None):
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        sent = dict(headers or {})
        token = self.token if token is OWN else token
        if token is not None:
            sent["Authorization"] = f"Bearer {token}"
        try:
            conn.request(method, path, body=data, headers=sent)
            answer = conn.getresponse()
            payload = answer.read()
        finally:
            conn.close()
        if answer.getheader("Content-Type") == "application/json":
            payload = json.loads(payload)
        return answer.status, answer, payload

    def submit(self, job_type, params):
        status, _, payload = self("POST", "/jobs", {"type": job_type, "params": params})
        assert status == 202, payload
        return payload["id"]

    def wait(self, job_id, until=job_runner.FINISHED, timeout=60.0):
        deadline = time.monotonic() + timeout
        while True:
            status, _, job = self("GET", f"/jobs/{job_id}")
            assert status == 200, job
            if job["status"] in until:
                return job
            assert time.monotonic() < deadline, f"job still {job['status']}: {job}"
            time.sleep(0.05)


@pytest.fixture
def rng():
    """One fixed generator: these tests check plumbing, not statistics, so one seed is enough."""
    return np.random.default_rng(7)


@pytest.fixture
def workdir(tmp_path):
    path = (tmp_path / "work").resolve()
    path.mkdir()
    return path


@pytest.fixture
def running(workdir):
    """A service serving on a thread of this process; shut down (and checked stopped) afterwards."""
    svc = server.Service(workdir)
    thread = threading.Thread(target=svc.serve_forever, daemon=True)
    thread.start()
    yield svc, Client(svc.port, svc.token)
    svc.request_shutdown()
    assert svc.wait_stopped(30)


@pytest.fixture
def client(running):
    return running[1]


def write_render(path, rng, classes=("LDE", "LDSE", "LSDE"), shape=(6, 8), scale=1.0):
    """A render EXR: per-class contributions and their sum as R, G, B."""
    channels = {}
    for name in classes:
        for c in "RGB":
            channels[f"class.{name}.{c}"] = (scale * rng.random(shape)).astype(np.float32)
    for c in "RGB":
        channels[c] = sum(channels[f"class.{name}.{c}"] for name in classes)
    write_exr(path, channels, {"algorithm": "synthetic", "render_time": 1.0})
    return path


def tiny_scene(workdir, name="cornell"):
    return scenes.write(workdir / name, scenes.cornell, res=16)


def leftovers(folder):
    """Staged or temporary files that a finished job must not leave behind."""
    return sorted(p.name for p in pathlib.Path(folder).rglob("*") if ".part" in p.name or p.suffix == ".tmp")


# ---- start-up, token, ready line -----------------------------------------------------------------

def test_health_is_open_and_every_other_endpoint_needs_the_token(client):
    assert client("GET", "/health", token=None)[0] == 200
    for method, path in [("GET", "/version"), ("GET", "/jobs"), ("POST", "/jobs"), ("GET", "/jobs/x"),
                         ("POST", "/jobs/x/cancel"), ("GET", "/files?path=jobs.json"), ("POST", "/shutdown")]:
        for token in (None, "wrong", client.token + "x", ""):
            status, answer, payload = client(method, path, token=token)
            assert status == 401, (method, path, token, payload)
            assert answer.getheader("WWW-Authenticate", "").startswith("Bearer")
    status, _, version = client("GET", "/version")
    assert status == 200 and version["api_version"] == http_app.API_VERSION
    assert set(version["job_types"]) == {"render", "dataset", "train", "blend", "features"}


def test_tokens_differ_per_start(workdir):
    first = server.Service(workdir)
    first.close()  # gives the work directory up: the next start on it is allowed
    second = server.Service(workdir)
    try:
        assert first.token != second.token and len(first.token) >= 32
        assert first.port > 0 and second.port > 0
    finally:
        second.close()


# The service of ``python -m trainer serve``, with every answer held for 0.5 s after its headers: the
# server loop stops while the answer to /shutdown is still being written.
_SLOW_ANSWERS = """
import sys, time
from trainer.service import server
from trainer.cli import main
end_headers = server._Handler.end_headers
def slow(self):
    end_headers(self)
    time.sleep(0.5)
server._Handler.end_headers = slow
sys.exit(main())
"""


def test_shutdown_answer_is_sent_before_the_process_ends(workdir):
    """The process waits for the answers it is writing (before, it could end mid-answer and the
    client saw the connection closed without one: 1 run of the suite in 5)."""
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_ANSWERS, "serve", "--workdir", str(workdir), "--port", "0"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert select.select([proc.stdout], [], [], 60)[0], "no ready line within 60 s"
        ready = json.loads(proc.stdout.readline())
        status, _, body = Client(ready["port"], ready["token"])("POST", "/shutdown")
        assert status == 200 and body == {"status": "shutting down"}
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
        proc.communicate()


def test_subprocess_prints_ready_line_writes_token_file_and_shuts_down(workdir, tmp_path):
    token_file = tmp_path / "secret" / "ready.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "trainer", "serve", "--workdir", str(workdir), "--port", "0",
         "--token-file", str(token_file)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert select.select([proc.stdout], [], [], 60)[0], "no ready line within 60 s"
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        ready = json.loads(line)
        assert set(ready) >= {"url", "port", "token", "pid"} and ready["pid"] == proc.pid
        assert ready["url"] == f"http://127.0.0.1:{ready['port']}"
        assert json.loads(token_file.read_text()) == ready
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        client = Client(ready["port"], ready["token"])
        assert client("GET", "/health", token=None)[0] == 200
        assert client("GET", "/jobs", token="nope")[0] == 401
        assert client("POST", "/shutdown")[0] == 200
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert (workdir / job_params.TABLE_NAME).is_dir() and (workdir / job_params.LOCK_NAME).read_text() == ""


def _serve_args(workdir, **changes):
    parser = argparse.ArgumentParser()
    server.add_serve_parser(parser.add_subparsers())
    args = parser.parse_args(["serve", "--workdir", str(workdir)])
    vars(args).update(changes)
    return args


def test_non_loopback_host_is_refused_unless_allowed(workdir, capsys):
    assert server.serve_main(_serve_args(workdir, host="0.0.0.0")) == 2
    assert "--allow-remote" in capsys.readouterr().err
    assert server.check_host("127.0.0.1", False) == server.check_host("localhost", False)
    server.check_host("0.0.0.0", True)
    assert "WARNING" in capsys.readouterr().err


def test_settings_parse_with_types_and_reject_unknown_ones():
    settings = http_app.parse_settings([("max_body_bytes", "2048"), ("log_requests", "true")])
    assert settings["max_body_bytes"] == 2048 and settings["log_requests"] is True
    assert settings["history_limit"] == http_app.DEFAULTS["history_limit"]
    for pair, word in [(("nonsense", "1"), "unknown"), (("max_body_bytes", "big"), "int"),
                       (("request_timeout_s", "-1"), "positive"), (("log_requests", "maybe"), "true")]:
        with pytest.raises(ValueError, match=word):
            http_app.parse_settings([pair])


def test_every_setting_option_job_type_and_parameter_is_documented():
    doc = (ROOT / "docs" / "service.md").read_text()
    for setting in http_app.SETTINGS:
        assert f"`{setting.name}`" in doc, setting.name
        assert setting.help in doc, setting.help
    for option in ("--workdir", "--host", "--port", "--token-file", "--allow-remote", "--setting"):
        assert f"`{option}" in doc, option
    for name, job_type in job_types.JOB_TYPES.items():
        assert f'"type": "{name}"' in doc, name
        for param in job_type.params:
            assert f"`{param.name}`" in doc, (name, param.name)
    for endpoint in ("GET /health", "GET /version", "POST /jobs", "GET /jobs", "GET /jobs/<id>",
                     "POST /jobs/<id>/cancel", "GET /files", "POST /shutdown"):
        assert f"## `{endpoint}`" in doc, endpoint


# ---- bad requests --------------------------------------------------------------------------------

@pytest.mark.parametrize("raw, expected", [
    (b"{not json", "malformed JSON"),
    (b"\xff\xfe", "malformed JSON"),
    (b"[1, 2]", "must be an object"),
    (b'{"type": "paint", "params": {}}', "unknown job type 'paint'"),
    (b'{"params": {}}', "unknown job type None"),
    (b'{"type": "render", "params": []}', "'params' must be an object"),
    (b'{"type": "render", "params": {}, "priority": 1}', "unknown key(s) priority"),
])
def test_malformed_job_requests_get_400(client, raw, expected):
    status, _, payload = client("POST", "/jobs", raw=raw)
    assert status == 400 and expected in payload["error"], payload


@pytest.mark.parametrize("change, name, words", [
    ({"package": None}, "package", "is required"),
    ({"algorithm": "bdpt"}, "algorithm", "must be one of"),
    ({"time_s": "fast"}, "time_s", "finite number"),
    ({"time_s": 0}, "time_s", ">= 0.01"),
    ({"seed": True}, "seed", "integer"),
    ({"seed": 1.5}, "seed", "integer"),
    ({"out": "render.png"}, "out", "must end in .exr"),
    ({"out": 7}, "out", "path string"),
    ({"colour": "red"}, "colour", "unknown"),
    ({"package": "missing"}, "package", "no directory"),
    ({"samples": 4}, "time_s", "and samples are both given"),
    ({"time_s": None, "samples": 0}, "samples", ">= 1"),
    ({"time_s": None}, "time_s", "give either a time budget"),
    ({"time_s": None, "samples": 6, "spp_per_pass": 4}, "samples", "not a whole number of passes"),
])
def test_wrong_render_params_get_400_naming_the_parameter(client, workdir, change, name, words):
    tiny_scene(workdir)
    params = {"package": "cornell", "algorithm": "path", "time_s": 0.3, "seed": 0, "out": "r.exr", **change}
    params = {key: value for key, value in params.items() if value is not None}
    status, _, payload = client("POST", "/jobs", {"type": "render", "params": params})
    assert status == 400, payload
    assert f"parameter {name!r}" in payload["error"] and words in payload["error"], payload


def test_cross_parameter_rules_get_400(client, workdir, rng):
    tiny_scene(workdir)
    a = write_render(workdir / "a.exr", rng)
    cases = [
        ("dataset", {"package": "cornell", "dataset": "ds", "a": "path", "b": "path", "budgets": [1],
                     "reference_time_s": 1}, "'b'"),
        ("dataset", {"package": "cornell", "dataset": "ds", "a_files": [a.name], "budgets": [1, 2],
                     "reference_time_s": 1}, "'a_files'"),
        ("dataset", {"package": "cornell", "dataset": "ds", "budgets": [], "reference_time_s": 1}, "'budgets'"),
        ("dataset", {"package": "cornell", "dataset": "ds", "budgets": [1, 1.0], "reference_time_s": 1}, "'budgets'"),
        ("dataset", {"package": "cornell", "dataset": "ds", "scene": "../x", "budgets": [1],
                     "reference_time_s": 1}, "'scene'"),
        ("blend", {"a": a.name, "b": a.name, "model": a.name, "out": "x.exr", "weights": "x.exr"}, "'weights'"),
        ("features", {"a": a.name, "b": a.name, "out": "f.npz", "feature_names": ["ok", 3]}, "'feature_names'"),
    ]
    for job_type, params, name in cases:
        status, _, payload = client("POST", "/jobs", {"type": job_type, "params": params})
        assert status == 400 and f"parameter {name}" in payload["error"], (job_type, payload)


WEIRD_VALUES = [None, [], {}, [[]], [None], "", "x", -1, 0, 2 ** 70, 1.5, True, "\u0000", {"a": 1}, ["a.exr", 3]]


def test_no_parameter_value_breaks_validation(workdir, rng):
    """Any value in any parameter of an otherwise valid job is refused with 400 or accepted; never 500."""
    write_render(workdir / "a.exr", rng)
    tiny_scene(workdir, "pkg")  # render and dataset jobs load the package when they are submitted
    valid = {
        "render": {"package": "pkg", "algorithm": "path", "time_s": 1, "out": "o.exr"},
        "dataset": {"package": "pkg", "dataset": "ds", "budgets": [1], "reference_time_s": 1},
        "train": {"dataset": "pkg", "out": "m.npz"},
        "blend": {"a": "a.exr", "b": "a.exr", "model": "a.exr", "out": "o.exr", "weights": "w.exr"},
        "features": {"a": "a.exr", "b": "a.exr", "out": "f.npz"},
    }
    assert set(valid) == set(job_types.JOB_TYPES)
    runner = job_runner.JobRunner(workdir, {name: t.run for name, t in job_types.JOB_TYPES.items()})  # never started
    app = http_app.ServiceApp(runner, "t")

    def status(payload):
        raw = json.dumps(payload).encode()
        return app.handle(http_app.Request("POST", "/jobs", {"authorization": "Bearer t",
                                                            "content-length": str(len(raw))},
                                          io.BytesIO(raw).read)).status

    for job_type, params in valid.items():
        assert status({"type": job_type, "params": params}) == 202, job_type
        for param in job_types.JOB_TYPES[job_type].params:
            for value in WEIRD_VALUES:
                assert status({"type": job_type, "params": {**params, param.name: value}}) in (202, 400), \
                    (job_type, param.name, value)
    for job_type in WEIRD_VALUES:
        assert status({"type": job_type, "params": {}}) == 400, job_type


def test_unknown_ids_endpoints_and_wrong_methods(client):
    assert client("GET", "/jobs/doesnotexist")[0] == 404
    assert client("POST", "/jobs/doesnotexist/cancel")[0] == 404
    assert client("GET", "/nowhere")[0] == 404
    for method, path, allowed in [("DELETE", "/jobs", "GET, POST"), ("GET", "/shutdown", "POST"),
                                  ("POST", "/health", "GET"), ("PUT", "/jobs/x", "GET")]:
        status, answer, payload = client(method, path)
        assert status == 405 and answer.getheader("Allow") == allowed, (method, path, payload)
    assert client("GET", "/files")[0] == 400
    assert client("GET", "/files?path=nothing.exr")[0] == 404


def test_body_over_the_limit_gets_413_and_the_service_keeps_working(client):
    big = json.dumps({"type": "render", "params": {"pad": "x" * (http_app.DEFAULTS["max_body_bytes"] + 10)}})
    status, _, payload = client("POST", "/jobs", raw=big.encode())
    assert status == 413 and "max_body_bytes" in payload["error"]
    status, _, payload = client("POST", "/jobs", raw=b"{}", headers={"Transfer-Encoding": "chunked"})
    assert status == 411
    assert client("GET", "/health")[0] == 200


def test_huge_declared_body_is_refused_without_reading_it(running):
    svc, _ = running
    request = http_app.Request("POST", "/jobs", {"authorization": f"Bearer {svc.token}",
                                                "content-length": str(1 << 40)},
                              io.BytesIO(b"{}").read)
    response = svc.app.handle(request)
    assert response.status == 413 and response.close


# ---- paths stay in the work directory ------------------------------------------------------------

def test_paths_leaving_the_workdir_are_refused(client, workdir, tmp_path, rng):
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = write_render(outside / "secret.exr", rng)
    write_render(workdir / "a.exr", rng)
    (workdir / "link.exr").symlink_to(secret)
    (workdir / "link.npz").symlink_to(outside / "dangling.npz")
    (workdir / "linkdir").symlink_to(outside, target_is_directory=True)
    escapes = ["../outside/secret.exr", str(secret), "link.exr", "linkdir/secret.exr", "sub/../../outside/secret.exr"]
    for escape in escapes:
        for name in ("a", "out"):
            params = {"a": "a.exr", "b": "a.exr", "out": "f.npz", name: escape}
            if name == "out":
                params[name] = escape.replace(".exr", ".npz")
            status, _, payload = client("POST", "/jobs", {"type": "features", "params": params})
            assert status == 400 and f"parameter {name!r}" in payload["error"], (escape, payload)
            assert "outside the work directory" in payload["error"]
        status, _, payload = client("GET", f"/files?path={escape}")
        assert status == 400 and "outside the work directory" in payload["error"], (escape, payload)
    assert client("GET", f"/files?path={workdir / 'a.exr'}")[2] == (workdir / "a.exr").read_bytes()
    assert not (outside / "f.npz").exists()


# ---- jobs ----------------------------------------------------------------------------------------

def test_features_job_writes_an_npz_without_pickles(client, workdir, rng):
    write_render(workdir / "a.exr", rng, classes=("LDE", "LDSE"))
    write_render(workdir / "b.exr", rng, classes=("LDE", "LSDE"), scale=2.0)
    a, b = read_exr(workdir / "a.exr"), read_exr(workdir / "b.exr")
    columns, valid = path_features(a.channels, b.channels)
    for names in (None, ["class.LSDE", "class.LSSE", "class.LDE"]):
        params = {"a": "a.exr", "b": "b.exr", "out": "out/features.npz", "feature_names": names}
        job = client.wait(client.submit("features", {k: v for k, v in params.items() if v is not None}))
        assert job["status"] == "done" and job["result"]["out"] == "out/features.npz", job
        with np.load(workdir / "out" / "features.npz", allow_pickle=False) as data:
            expected_names = names or used_columns(columns)
            assert list(data["feature_names"]) == expected_names == job["result"]["feature_names"]
            assert data["X"].shape == (valid.size, len(expected_names)) and data["X"].dtype == np.float32
            for j, name in enumerate(expected_names):
                want = columns[name].ravel() if name in columns else 0.0
                np.testing.assert_array_equal(data["X"][:, j], want)
            np.testing.assert_array_equal(data["valid"], valid)
            np.testing.assert_array_equal(data["a"], rgb(a))
            np.testing.assert_array_equal(data["b"], rgb(b))
    assert leftovers(workdir) == []


def train_model(workdir, rng):
    """A real model file, fitted on features of renders like the ones the blend test uses."""
    from addon.core.features import feature_matrix
    from addon.core.model import save_model
    from trainer.learn.forest import BlendForest
    a = read_exr(write_render(workdir / "train_a.exr", rng, shape=(32, 32)))
    b = read_exr(write_render(workdir / "train_b.exr", rng, shape=(32, 32)))
    columns, _ = path_features(a.channels, b.channels)
    names = used_columns(columns)
    X = feature_matrix(columns, names)
    y = np.clip(X[:, 0] * 1.5, 0, 1).astype(np.float32)
    model = BlendForest(n_trees=3, max_depth=6, random_state=0).fit(X, y).to_model(names, {"test": True})
    save_model(workdir / "model.npz", model)
    return model


def test_features_job_with_a_model_writes_its_codes(client, workdir, rng):
    """With ``model``, the file holds the model's threshold codes (a quarter of the bytes), and the
    model reading them (``codes.code_model``) gives the same weights as the model on the float32 matrix."""
    from addon.core import codes
    from addon.core.features import feature_matrix
    from addon.core.infer import predict
    model = train_model(workdir, rng)
    write_render(workdir / "a.exr", rng)
    write_render(workdir / "b.exr", rng, scale=3.0)
    a, b = read_exr(workdir / "a.exr"), read_exr(workdir / "b.exr")
    X = feature_matrix(path_features(a.channels, b.channels)[0], model.feature_names)
    job = client.wait(client.submit("features", {"a": "a.exr", "b": "b.exr", "model": "model.npz",
                                                 "out": "codes.npz"}))
    assert job["status"] == "done" and job["result"]["feature_names"] == model.feature_names, job
    with np.load(workdir / "codes.npz", allow_pickle=False) as data:
        assert "X" not in data.files
        np.testing.assert_array_equal(predict(codes.code_model(model), codes.code_matrix(model, data)),
                                      predict(model, X))
    job = client.wait(client.submit("features", {"a": "a.exr", "b": "b.exr", "model": "model.npz",
                                                 "feature_names": ["class.LDE"], "out": "codes2.npz"}))
    assert job["status"] == "failed" and "differ from the columns of model 'model.npz'" in job["error"], job


def test_blend_job_blends_with_the_model_weights(client, workdir, rng):
    from addon.core.blend import blend
    from addon.core.features import feature_matrix
    from addon.core.infer import predict
    model = train_model(workdir, rng)
    write_render(workdir / "a.exr", rng)
    b_path = write_render(workdir / "b.exr", rng, scale=3.0)
    # An all-black pixel in both renders has no features: it must get exactly 0.5.
    for path in (workdir / "a.exr", b_path):
        image = read_exr(path)
        write_exr(path, {name: np.where(np.indices(ch.shape).sum(0) == 0, 0, ch)
                         for name, ch in image.channels.items()}, image.header)
    job = client.wait(client.submit("blend", {"a": "a.exr", "b": "b.exr", "model": "model.npz",
                                              "out": "blend/out.exr", "weights": "blend/w.exr"}))
    assert job["status"] == "done", job
    assert job["result"]["out"] == "blend/out.exr" and job["result"]["weights"] == "blend/w.exr"
    a, b = read_exr(workdir / "a.exr"), read_exr(workdir / "b.exr")
    w = read_exr(workdir / "blend" / "w.exr").channel("weight")
    columns, valid = path_features(a.channels, b.channels)
    assert not valid[0, 0] and w[0, 0] == 0.5
    expected = predict(model, feature_matrix(columns, model.feature_names)).reshape(w.shape)
    np.testing.assert_allclose(w[valid], np.clip(expected[valid], 0, 1), rtol=0, atol=1e-6)
    np.testing.assert_allclose(rgb(read_exr(workdir / "blend" / "out.exr")), blend(w, rgb(a), rgb(b)),
                               rtol=1e-6, atol=0)
    assert leftovers(workdir) == []


def test_train_job_writes_a_model_of_the_datasets_features(client, workdir):
    from addon.core.model import load_model
    from trainer.data.dataset import training_set
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    dataset = make_dataset(workdir / "synth", SyntheticConfig(n_scenes=2, size=16, budgets=(1.0,), runs=1))
    job = client.wait(client.submit("train", {"dataset": "synth", "out": "models/m.npz",
                                              "max_pixels_per_capture": 256}))
    assert job["status"] == "done" and job["result"]["out"] == "models/m.npz", job
    model = load_model(workdir / "models" / "m.npz")
    # Saved compacted: only the training columns some split reads, in the training order.
    names = training_set(dataset, max_pixels_per_capture=256).feature_names
    assert model.feature_names == [name for name in names if name in model.feature_names]
    assert model.used_features() == list(range(len(model.feature_names)))
    assert model.metadata["scenes"] == dataset.scenes == job["result"]["scenes"]
    (workdir / "synth" / "index.json").write_text("{}")
    broken = client.wait(client.submit("train", {"dataset": "synth", "out": "models/broken.npz"}))
    assert broken["status"] == "failed" and "index.json" in broken["error"], broken
    assert not (workdir / "models" / "broken.npz").exists() and leftovers(workdir) == []


def test_failing_job_reports_its_error_and_leaves_no_output(client, workdir, rng):
    write_render(workdir / "a.exr", rng)
    (workdir / "model.npz").write_bytes(b"not a model at all")
    job = client.wait(client.submit("blend", {"a": "a.exr", "b": "a.exr", "model": "model.npz",
                                              "out": "out.exr", "weights": "w.exr"}))
    assert job["status"] == "failed" and "model.npz" in job["error"], job
    assert not (workdir / "out.exr").exists() and not (workdir / "w.exr").exists()
    assert leftovers(workdir) == []


def test_crash_after_writing_discards_every_staged_output(workdir):
    """A job whose function writes its outputs and then fails: none of them may appear."""
    def write_then_crash(ctx, out, weights):
        ctx.progress(0.5, "half way")
        pathlib.Path(out).write_bytes(b"partial")
        pathlib.Path(weights).write_bytes(b"partial")
        raise RuntimeError("disk on fire")

    crashing = job_params.JobType("crash", "test job", (job_params.Param("out", "out", "file"),
                                                  job_params.Param("weights", "out", "file")), write_then_crash)
    runner = job_runner.JobRunner(workdir, {"crash": crashing.run}).start()
    try:
        params = crashing.validate({"out": "sub/model.npz", "weights": "w.exr"}, workdir)
        job = runner.wait(runner.submit("crash", params)["id"])
    finally:
        runner.stop()
    assert job["status"] == "failed" and "disk on fire" in job["error"]
    assert not (workdir / "sub" / "model.npz").exists() and not (workdir / "w.exr").exists()
    assert leftovers(workdir) == [] and job["staged"] == []


def test_restart_keeps_finished_jobs_and_fails_interrupted_ones(workdir, rng):
    write_render(workdir / "a.exr", rng)
    release = threading.Event()

    def blocking(ctx, out):
        pathlib.Path(out).write_bytes(b"half")
        while not release.wait(0.02):
            ctx.progress(0.5)
        return {}

    types = {"features": job_types.JOB_TYPES["features"].run,
             "block": job_params.JobType("block", "test job", (job_params.Param("out", "out", "file"),), blocking).run}
    first = job_runner.JobRunner(workdir, types).start()
    params = job_types.JOB_TYPES["features"].validate({"a": "a.exr", "b": "a.exr", "out": "f.npz"}, workdir)
    done = first.wait(first.submit("features", params)["id"])
    blocked = first.submit("block", {"out": "b.bin"})["id"]
    queued = first.submit("features", params)["id"]
    while first.get(blocked)["progress"] == 0:
        time.sleep(0.01)  # running, its staged file recorded in the table and written
    # A second runner reading the table now sees what a killed service would have left behind.
    second = job_runner.JobRunner(workdir, types)
    assert second.get(done["id"]) == done
    for job_id in (blocked, queued):
        job = second.get(job_id)
        assert job["status"] == "failed" and "submit it again" in job["error"], job
    assert leftovers(workdir) == []
    release.set()
    first.stop()
    third = job_runner.JobRunner(workdir, types)
    assert third.get(done["id"])["result"] == done["result"]


def test_corrupt_job_table_is_an_error_naming_the_file(workdir):
    (workdir / job_params.TABLE_NAME).write_text('{"format": "autoblend-jobs", "version": 1, "jobs": [{"id": 1}]}')
    with pytest.raises(job_runner.JobTableError, match=job_params.TABLE_NAME):
        job_runner.JobRunner(workdir, {})


def test_cancelling_a_finished_job_conflicts(client, workdir, rng):
    write_render(workdir / "a.exr", rng)
    params = {"a": "a.exr", "b": "a.exr", "out": "f.npz"}
    done = client.wait(client.submit("features", params))
    status, _, payload = client("POST", f"/jobs/{done['id']}/cancel")
    assert status == 409 and "already done" in payload["error"]
    status, _, listing = client("GET", "/jobs")
    assert [job["id"] for job in listing["jobs"]] == [done["id"]]


# ---- real renders --------------------------------------------------------------------------------

@pytest.mark.slow
def test_render_job_writes_an_exr_that_files_serves(client, workdir):
    tiny_scene(workdir)
    job = client.wait(client.submit("render", {"package": "cornell", "algorithm": "path", "time_s": 0.05,
                                               "seed": 3, "out": "renders/path.exr"}), timeout=120)
    assert job["status"] == "done", job
    image = read_exr(workdir / "renders" / "path.exr")
    assert image.size == (16, 16) and rgb(image).mean() > 0
    assert np.isfinite(rgb(image)).all()
    status, answer, data = client("GET", "/files?path=renders/path.exr")
    assert status == 200 and data == (workdir / "renders" / "path.exr").read_bytes()
    assert answer.getheader("Content-Type") == "application/octet-stream"
    assert job["progress"] == 1.0 and leftovers(workdir) == []


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, samples, passes", [("path", 6, 2), ("path", 5, 5), ("sppm", 3, 3)])
def test_render_job_with_samples_does_that_work_and_repeats_exactly(client, workdir, algorithm, samples, passes):
    """A fixed-work render: ``samples`` samples per pixel (path, in passes of the largest divisor up
    to 4) or SPPM iterations, whatever the time; the same seed gives the same image."""
    tiny_scene(workdir)
    images = []
    for name in ("one", "two"):
        job = client.wait(client.submit("render", {"package": "cornell", "algorithm": algorithm, "samples": samples,
                                                   "seed": 5, "out": f"{name}.exr"}), timeout=120)
        assert job["status"] == "done", job
        header = job["result"]["header"]
        assert (header["samples"], header["budget_passes"], "budget_s" in header) == (samples, passes, False)
        images.append(rgb(read_exr(workdir / f"{name}.exr")))
    assert np.isfinite(images[0]).all() and images[0].mean() > 0
    np.testing.assert_array_equal(images[0], images[1])


@pytest.mark.slow
def test_cancel_running_render_runs_the_next_job_and_leaves_no_file(client, workdir, rng):
    tiny_scene(workdir)
    write_render(workdir / "a.exr", rng)
    long_render = client.submit("render", {"package": "cornell", "algorithm": "path", "time_s": 60,
                                           "out": "long.exr"})
    after = client.submit("features", {"a": "a.exr", "b": "a.exr", "out": "f.npz"})
    dropped = client.submit("features", {"a": "a.exr", "b": "a.exr", "out": "never.npz"})
    running_job = client.wait(long_render, until={"running"}, timeout=60)
    assert client("GET", f"/jobs/{after}")[2]["status"] == "queued"  # one job at a time
    status, _, payload = client("POST", f"/jobs/{dropped}/cancel")
    assert status == 200 and payload["status"] == "cancelled" and "before it started" in payload["error"]
    while client("GET", f"/jobs/{long_render}")[2]["progress"] == 0:
        time.sleep(0.05)  # the render loop is reporting: cancel will be seen at the next pass
    started = time.monotonic()
    status, _, payload = client("POST", f"/jobs/{long_render}/cancel")
    assert status == 200 and payload["cancel_requested"]
    cancelled = client.wait(long_render, timeout=30)
    assert cancelled["status"] == "cancelled" and time.monotonic() - started < 20
    assert not (workdir / "long.exr").exists()
    next_job = client.wait(after)
    assert next_job["status"] == "done" and next_job["started"] >= cancelled["finished"] > running_job["started"]
    # Only now: while the next job runs, its own staged output and the job table's write are in
    # flight; a file left behind by the cancelled render would stay, so a short wait cannot hide it.
    deadline = time.monotonic() + 5
    while leftovers(workdir) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert leftovers(workdir) == []
    assert client("GET", f"/jobs/{dropped}")[2]["status"] == "cancelled" and not (workdir / "never.npz").exists()


@pytest.mark.slow
def test_dataset_job_builds_a_loadable_dataset_and_resumes(client, workdir):
    from trainer.data.dataset import Dataset
    tiny_scene(workdir)
    # The job's bookkeeping is under test, not the images: the shortest budgets do.
    params = {"package": "cornell", "dataset": "ds", "budgets": [0.05], "runs": 1, "reference_time_s": 0.05,
              "a": "path", "b": "sppm"}
    first = client.wait(client.submit("dataset", params), timeout=180)
    assert first["status"] == "done", first
    assert first["result"]["rendered"] == ["cornell/reference.exr", "cornell/budget_0.05/run_0/a.exr",
                                           "cornell/budget_0.05/run_0/b.exr"] and first["result"]["skipped"] == []
    capture = Dataset.open(workdir / "ds").load("cornell", 0.05, 0)
    assert capture.reference.shape == (16, 16, 3) and capture.a.header["algorithm"] == "path"
    assert capture.b.header["algorithm"] == "sppm"
    # Lose one render (an interrupted job): resubmitting renders only that one (A: path tracing
    # costs its budget; an SPPM render costs two 100k-photon iterations whatever its budget).
    lost = first["result"]["rendered"][1]
    (workdir / "ds" / lost).unlink()
    again = client.wait(client.submit("dataset", params), timeout=180)
    assert again["status"] == "done", again
    assert again["result"]["rendered"] == [lost] and len(again["result"]["skipped"]) == 2
    assert Dataset.open(workdir / "ds").scenes == ["cornell"]
    # A different reference budget is a different reference: it is rendered again, the rest kept.
    longer = client.wait(client.submit("dataset", {**params, "reference_time_s": 0.1}), timeout=180)
    assert longer["result"]["rendered"] == ["cornell/reference.exr"], longer


@pytest.mark.slow
def test_dataset_job_imports_pre_rendered_a_files(client, workdir, rng):
    from trainer.data.dataset import Dataset
    tiny_scene(workdir)
    # Like the add-on's Cycles file: group contributions and no header (Blender writes none).
    groups = {f"group.{g}.{c}": rng.random((16, 16)).astype(np.float32) for g in ("DiffDir", "Emit") for c in "RGB"}
    write_exr(workdir / "cycles.exr", {**groups, **{c: rng.random((16, 16)).astype(np.float32) for c in "RGB"}})
    job = client.wait(client.submit("dataset", {
        "package": "cornell", "dataset": "ds", "a_files": ["cycles.exr"], "b": "path", "budgets": [0.05],
        "reference_time_s": 0.05}), timeout=120)
    assert job["status"] == "done", job
    assert job["result"]["copied"] == ["cornell/budget_0.05/run_0/a.exr"]
    assert job["result"]["rendered"] == ["cornell/reference.exr", "cornell/budget_0.05/run_0/b.exr"]
    capture = Dataset.open(workdir / "ds").load("cornell", 0.05, 0)
    assert capture.a.header["render_time"] == pytest.approx(0.05) and capture.a.header["algorithm"] == job_types.EXTERNAL
    np.testing.assert_array_equal(capture.a.channels["group.DiffDir.G"], groups["group.DiffDir.G"])
    assert json.loads((workdir / "ds" / "index.json").read_text())["algorithms"] == {"a": job_types.EXTERNAL, "b": "path"}
    mixed = client.wait(client.submit("dataset", {"package": "cornell", "dataset": "ds", "budgets": [0.05],
                                                  "reference_time_s": 0.05}))
    assert mixed["status"] == "failed" and "use another dataset directory" in mixed["error"], mixed
