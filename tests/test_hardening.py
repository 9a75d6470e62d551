"""Issue 15, tried as a hostile or careless user would: nothing written outside the work directory,
nothing half-read, inputs never overwritten, limits checked before work, one service per work
directory, and one line with exit code 2 for every user error of every command line.

Each numbered case of the issue has a test here (named ``test_caseN_...``); the smaller ones follow.
Real parts throughout: a loopback service, real EXR and model files, real scene packages.
"""

import io
import json
import multiprocessing
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import OpenEXR
import pytest

from testing import packages as scenes
from addon import service_client
from addon.core.model import ModelFileError, load_model
from addon.core.scene_package import ScenePackageError, load_package
from test_service import Client, client, running, tiny_scene, workdir, write_render  # noqa: F401 (fixtures)
from trainer import cli
from trainer.service import app as http_app, job_types, params as job_params, runner as job_runner, server
from trainer.data.dataset import DatasetError
from trainer.data.exr import ExrError, read_exr, write_exr

ROOT = pathlib.Path(__file__).resolve().parent.parent
BATCH = ROOT / "addon" / "batch.py"
BUILD_EXTENSION = ROOT / "addon" / "build_extension.py"


@pytest.fixture
def rng():
    """One fixed generator: these tests check error handling, not statistics."""
    return np.random.default_rng(15)


@pytest.fixture
def submit(workdir):
    """POST /jobs to the app in-process with a runner that never starts: what submit accepts (202)
    or refuses (400), without running anything (a job that would exhaust memory stays queued)."""
    runner = job_runner.JobRunner(workdir, {name: t.run for name, t in job_types.JOB_TYPES.items()})
    app = http_app.ServiceApp(runner, "t")

    def post(job_type, params):
        raw = json.dumps({"type": job_type, "params": params}).encode()
        answer = app.handle(http_app.Request("POST", "/jobs", {"authorization": "Bearer t",
                                                              "content-length": str(len(raw))}, io.BytesIO(raw).read))
        return answer.status, answer.json()
    return post


def snapshot(folder):
    """{path: (size, mtime_ns)} of every file under ``folder``: what a refused command must not change."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in pathlib.Path(folder).rglob("*") if p.is_file()}


def one_line_error(err, *words):
    """``err`` is a single line (no traceback) that contains every word."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])


def run_cli(capsys, *argv):
    """``python -m trainer ARGS`` in-process: (exit code, stderr)."""
    capsys.readouterr()
    try:
        code = cli.main([str(arg) for arg in argv])
    except SystemExit as exit:  # argparse's own errors
        code = exit.code
    return code, capsys.readouterr().err


def multipart_render(path, rng, size=(16, 16)):
    """A Blender-style multi-part EXR: one part per pass, the last one a path class."""
    h, w = size
    passes = {"ViewLayer": ("R", "G", "B"), "class.LDE": ("R", "G", "B"), "class.LSDE": ("R", "G", "B")}
    parts = []
    for name, components in passes.items():
        prefix = "" if name == "ViewLayer" else name + "."
        parts.append(OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION},
                                  {prefix + c: rng.random((h, w)).astype(np.float32) for c in components}, name=name))
    OpenEXR.File(parts).write(str(path))
    return path


def one_split_model(path):
    from addon.core.model import Model, Tree, save_model
    tree = Tree(feature=[0, -1, -1], threshold=[0.5, 0, 0], left=[1, -1, -1], right=[2, -1, -1], value=[0, 0.2, 0.9])
    save_model(path, Model(["class.LDE"], [tree], {}))
    return path


# ---- case 1: a job must not write outside the work directory through a symlinked folder ----------

def test_case1_dataset_job_refuses_a_symlinked_scene_folder(client, workdir, tmp_path):
    tiny_scene(workdir)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (workdir / "dsx").mkdir()
    (workdir / "dsx" / "cornell").symlink_to(elsewhere)
    job = client.wait(client.submit("dataset", {"package": "cornell", "dataset": "dsx", "scene": "cornell",
                                                "budgets": [0.05], "reference_time_s": 0.05}), timeout=300)
    assert job["status"] == "failed" and "outside the work directory" in job["error"], job
    assert list(elsewhere.iterdir()) == []


def test_case1_symlinked_mesh_files_are_refused(submit, workdir, tmp_path):
    package = tiny_scene(workdir)
    mesh = next((package / "meshes").iterdir())
    outside = tmp_path / mesh.name
    mesh.rename(outside)
    mesh.symlink_to(outside)
    with pytest.raises(ScenePackageError, match="symlink"):
        load_package(package)
    status, answer = submit("render", {"package": "cornell", "algorithm": "path", "time_s": 0.1, "out": "r.exr"})
    assert status == 400 and "symlink" in answer["error"], answer


# ---- case 2: the job table is data, not a list of files to delete --------------------------------

def _edit_job_on_disk(folder, job_id, **changes):
    """Change job ``job_id`` wherever the runner persisted it (any JSON file of ``folder``)."""
    def edit(node):
        if isinstance(node, dict):
            if node.get("id") == job_id:
                node.update(changes)
                return True
            return any([edit(value) for value in node.values()])
        return isinstance(node, list) and any([edit(item) for item in node])
    edited = 0
    for path in pathlib.Path(folder).rglob("*.json"):
        data = json.loads(path.read_text())
        if edit(data):
            path.write_text(json.dumps(data))
            edited += 1
    assert edited, f"job {job_id} not found on disk"


def test_case2_restart_deletes_only_its_own_staged_files(workdir, tmp_path):
    outside = tmp_path / "precious.txt"
    outside.write_text("keep me")
    inside = workdir / "mine.exr"
    inside.write_text("keep me too")
    started, release = threading.Event(), threading.Event()

    def blocking(ctx, out):
        started.set()
        release.wait(60)
        raise RuntimeError("the test ends the job")

    job_type = job_params.JobType("block", "waits", (job_params.Param("out", "out", "output", suffix=".exr"),), blocking)
    first = job_runner.JobRunner(workdir, {"block": job_type.run}).start()
    job_id = first.submit("block", job_type.validate({"out": "o.exr"}, workdir))["id"]
    assert started.wait(30)
    staged = first.get(job_id)["staged"]
    pathlib.Path(staged[0]).write_bytes(b"half written")  # a real staged file: must go
    try:
        # The state a killed service leaves (kill -9: the job still running), with the staged list
        # edited on disk to name files that are not staged outputs.
        _edit_job_on_disk(workdir / job_params.TABLE_NAME if (workdir / job_params.TABLE_NAME).is_dir() else workdir,
                          job_id, staged=[*staged, str(outside), str(inside)])
        second = job_runner.JobRunner(workdir, {"block": job_type.run})
        assert second.get(job_id)["status"] == "failed"
    finally:
        release.set()
        first.stop()
    assert outside.read_text() == "keep me" and inside.read_text() == "keep me too"
    assert not pathlib.Path(staged[0]).exists()


# ---- case 3: reading is all or nothing -----------------------------------------------------------

def test_case3_truncated_multipart_exr_is_an_error_naming_the_part(tmp_path, rng, capsys, client, workdir):
    damaged = workdir / "a.exr"
    data = multipart_render(tmp_path / "full.exr", rng).read_bytes()
    assert set(read_exr(tmp_path / "full.exr").channels) >= {"class.LSDE.R", "R"}  # control: complete file
    damaged.write_bytes(data[:-50])
    with pytest.raises(ExrError, match=r"part 2 'class.LSDE'"):
        read_exr(damaged)
    write_render(workdir / "b.exr", rng, shape=(16, 16))
    one_split_model(workdir / "m.npz")
    code, err = run_cli(capsys, "blend", "--a", damaged, "--b", workdir / "b.exr", "--model", workdir / "m.npz",
                        "--out", tmp_path / "o.exr")
    assert code == 2 and "class.LSDE" in err.strip().splitlines()[-1] and "Traceback" not in err
    assert not (tmp_path / "o.exr").exists()
    job = client.wait(client.submit("blend", {"a": "a.exr", "b": "b.exr", "model": "m.npz", "out": "o.exr",
                                              "weights": "w.exr"}))
    assert job["status"] == "failed" and "class.LSDE" in job["error"]
    assert not (workdir / "o.exr").exists()


def test_case3_model_claiming_huge_arrays_is_refused_before_reading(tmp_path):
    import zipfile
    path = one_split_model(tmp_path / "m.npz")
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = np.lib.format.header_data_from_array_1_0(np.zeros(3, np.float32))
    header["shape"] = (10 ** 13,)
    fake = tmp_path / "value.npy"
    with open(fake, "wb") as stream:
        np.lib.format.write_array_header_1_0(stream, header)
    members["value.npy"] = fake.read_bytes()  # the header only: a reader that trusts it allocates 40 TB
    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as archive:
        for name, raw in members.items():
            archive.writestr(name, raw)
    with pytest.raises(ModelFileError, match="more than the limit"):
        load_model(tmp_path / "huge.npz")


# ---- case 4: a dataset job's size is bounded at submit -------------------------------------------

@pytest.mark.parametrize("change, name", [
    ({"runs": 100_000_000}, "'runs'"),
    ({"runs": 600, "budgets": [1, 2]}, "'runs'"),          # each within its own bound, the product not
    ({"budgets": [1.0 + i for i in range(1001)]}, "'budgets'"),  # docs/service.md: at most 1000
    ({"seed": 2 ** 31 - 2}, "'seed'"),                     # the last derived seed would be 2^31
])
def test_case4_dataset_job_size_is_refused_at_submit(submit, workdir, change, name):
    tiny_scene(workdir)
    params = {"package": "cornell", "dataset": "ds", "budgets": [1], "reference_time_s": 1, **change}
    status, answer = submit("dataset", params)
    assert status == 400 and name in answer["error"], answer
    largest = {**params, "runs": job_params.MAX_DATASET_RENDERS, "budgets": [1], "seed": 2 ** 31 - 1 - 2000}
    assert job_types.JOB_TYPES["dataset"].validate(largest, workdir)["runs"] == 1000  # control: the limits are inclusive


def test_case4_train_job_takes_a_cancel_while_it_reads_the_dataset(tmp_path):
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    dataset = make_dataset(tmp_path / "ds", SyntheticConfig(n_scenes=2, size=8, runs=1, seed=1))
    reports = []

    class Context:
        """What the train job reports to; asks it to stop at the third report, mid-reading."""
        workdir = tmp_path

        def progress(self, fraction, message=None):
            reports.append(message)
            if len(reports) == 3:
                raise job_runner.Cancelled("cancelled by the test")

        def check_cancelled(self):
            pass

    with pytest.raises(job_runner.Cancelled):
        job_types.JOB_TYPES["train"].function(Context(), dataset.root, tmp_path / "m.npz", 64, 0)
    assert reports[-1].startswith("reading ds/") and not (tmp_path / "m.npz").exists()
    assert not multiprocessing.active_children(), "the training process outlived its job"


def test_case4_train_job_takes_a_cancel_during_the_fit_within_a_second(tmp_path):
    """The fit itself (seconds here, minutes on a real set) cannot be interrupted in-process: the job
    trains in a child process and ends it at the next poll after the cancel."""
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    dataset = make_dataset(tmp_path / "ds", SyntheticConfig(n_scenes=4, size=48, runs=2, seed=1))
    asked = []

    class Context:
        """Asks for a cancel 0.5 s after the training started (the fit takes several seconds)."""
        workdir = tmp_path

        def progress(self, fraction, message=None):
            if message.startswith("training on"):
                asked.append(time.monotonic() + 0.5)

        def check_cancelled(self):
            if asked and time.monotonic() >= asked[0]:
                raise job_runner.Cancelled("cancelled by the test")

    with pytest.raises(job_runner.Cancelled):
        job_types.JOB_TYPES["train"].function(Context(), dataset.root, tmp_path / "m.npz", 4096, 0)
    assert asked and time.monotonic() - asked[0] < 1.0, "the cancel took more than a second"
    assert not multiprocessing.active_children() and not (tmp_path / "m.npz").exists()


def test_train_job_in_its_child_process_writes_the_model(tmp_path):
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    dataset = make_dataset(tmp_path / "ds", SyntheticConfig(n_scenes=2, size=8, runs=1, seed=1))

    class Context:
        workdir = tmp_path

        def progress(self, fraction, message=None):
            pass

        def check_cancelled(self):
            pass

    result = job_types.JOB_TYPES["train"].function(Context(), dataset.root, tmp_path / "m.npz", 64, 0)
    model = load_model(tmp_path / "m.npz")
    assert result["scenes"] == model.metadata["scenes"] == dataset.scenes
    assert model.metadata["forest"]["n_trees"] == 5 and model.metadata["dataset"] == "ds"
    with pytest.raises(DatasetError, match="no dataset index"):   # a child's error is the job's, with its message
        job_types.JOB_TYPES["train"].function(Context(), tmp_path / "missing", tmp_path / "n.npz", 64, 0)


# ---- case 5: one service per work directory ------------------------------------------------------

def test_case5_second_service_on_a_workdir_is_refused_naming_the_first(running, workdir):
    first, _ = running
    with pytest.raises(server.WorkdirBusy, match=f"pid {os.getpid()}, port {first.port}"):
        server.Service(workdir)
    done = subprocess.run([sys.executable, "-m", "trainer", "serve", "--workdir", str(workdir)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert done.returncode == 2 and done.stdout == ""
    one_line_error(done.stderr, f"pid {os.getpid()}", f"port {first.port}")


def test_case5_the_add_on_reuses_the_running_service(running, workdir):
    first, client = running
    reused = service_client.launch("/nonexistent/python", "/nowhere", workdir)  # would fail if it launched
    assert reused.shared and reused.client.url == first.url
    assert reused.client.health() == {"status": "ok"}
    reused.stop()
    assert client("GET", "/health")[0] == 200  # stopping a shared service leaves it running


def test_case5_a_stopped_service_is_not_reused(workdir):
    first = server.Service(workdir)
    first.close()
    with pytest.raises(service_client.ServiceError, match="interpreter not found"):
        service_client.launch("/nonexistent/python", ROOT, workdir)  # nothing to reuse: it must launch


def test_case5_shutdown_when_idle_stops_an_idle_service_at_once(running):
    svc, client = running
    status, _, answer = client("POST", "/shutdown", {"when_idle": True})
    assert status == 200 and answer == {"status": "shutting down"} and svc.wait_stopped(10)


@pytest.mark.slow
def test_case5_shutdown_when_idle_lets_another_sessions_job_finish(running, workdir):
    """The session that started a shared service stops it "when idle" (addon/service_client.py): a
    job another session still runs is not cancelled, and the service ends once it is done."""
    svc, client = running
    tiny_scene(workdir)
    job = client.submit("render", {"package": "cornell", "algorithm": "path", "time_s": 60, "out": "long.exr"})
    client.wait(job, until={"running"}, timeout=60)
    status, _, answer = client("POST", "/shutdown", {"when_idle": True})
    assert status == 200 and answer == {"status": "shutting down when idle", "jobs": 1}
    time.sleep(0.5)
    assert client("GET", "/health")[0] == 200 and not svc.wait_stopped(0)
    assert client("GET", f"/jobs/{job}")[2]["status"] == "running"
    client("POST", f"/jobs/{job}/cancel")   # the other session's job ends: so does the service
    assert svc.wait_stopped(30)


# ---- case 6: outputs never overwrite inputs ------------------------------------------------------

@pytest.mark.parametrize("out, weights", [("a", None), ("o", "a"), ("o", "o"), ("m", None), ("b2", None)])
def test_case6_blend_refuses_outputs_that_are_inputs(tmp_path, rng, capsys, out, weights):
    paths = {"a": write_render(tmp_path / "a.exr", rng), "b": write_render(tmp_path / "b.exr", rng),
             "m": one_split_model(tmp_path / "m.npz"), "o": tmp_path / "o.exr"}
    os.link(paths["b"], tmp_path / "b2.exr")  # a hard link: another name, the same file
    paths["b2"] = tmp_path / "b2.exr"
    before = snapshot(tmp_path)
    argv = ["blend", "--a", paths["a"], "--b", paths["b"], "--model", paths["m"], "--out", paths[out]]
    code, err = run_cli(capsys, *argv, *(["--weights", paths[weights]] if weights else []))
    assert code == 2
    one_line_error(err, "would destroy the input")
    assert snapshot(tmp_path) == before


def test_case6_render_out_inside_the_package_is_refused(tmp_path, capsys):
    package = scenes.write(tmp_path / "pkg", scenes.cornell, res=16)
    mesh = next((package / "meshes").iterdir())
    before = snapshot(package)
    code, err = run_cli(capsys, "render", "--scene", package, "--algorithm", "path", "--time", "0.1",
                        "--out", mesh.with_suffix(".exr"))
    assert code == 2
    one_line_error(err, "--out", "--scene")
    assert snapshot(package) == before


@pytest.mark.parametrize("job_type, params, name", [
    ("blend", {"a": "a.exr", "b": "b.exr", "model": "m.npz", "out": "a.exr", "weights": "w.exr"}, "'out'"),
    ("blend", {"a": "a.exr", "b": "b.exr", "model": "m.npz", "out": "o.exr", "weights": "b.exr"}, "'weights'"),
    ("features", {"a": "ab.npz", "b": "b.exr", "out": "ab.npz"}, "'out'"),
    ("render", {"package": "cornell", "algorithm": "path", "time_s": 1, "out": "cornell/meshes/x.exr"}, "'out'"),
    ("dataset", {"package": "cornell", "dataset": "cornell", "budgets": [1], "reference_time_s": 1}, "'dataset'"),
])
def test_case6_service_jobs_refuse_outputs_that_are_inputs(submit, workdir, rng, job_type, params, name):
    write_render(workdir / "a.exr", rng)
    write_render(workdir / "b.exr", rng)
    one_split_model(workdir / "m.npz")
    write_render(workdir / "ab.npz", rng)  # an EXR by content: the input a features job could overwrite
    tiny_scene(workdir)
    status, answer = submit(job_type, params)
    assert status == 400 and name in answer["error"] and "destroy the input" in answer["error"], answer


# ---- case 7: bounds on work ----------------------------------------------------------------------

@pytest.mark.parametrize("option, value", [("--time", "inf"), ("--time", "1e9"), ("--seed", str(2 ** 31)),
                                           ("--time", "0"), ("--time", "-1"), ("--time", "nan")])
def test_case7_render_time_and_seed_are_bounded(tmp_path, capsys, option, value):
    package = scenes.write(tmp_path / "pkg", scenes.cornell, res=16)
    argv = {"--scene": package, "--algorithm": "path", "--time": "0.1", "--out": tmp_path / "o.exr", option: value}
    code, err = run_cli(capsys, "render", *[str(x) for pair in argv.items() for x in pair])
    assert code == 2
    one_line_error(err, option)
    assert not (tmp_path / "o.exr").exists()


def test_case7_films_over_2_to_the_27_pixels_are_refused(submit, workdir):
    package = tiny_scene(workdir)
    data = json.loads((package / "scene.json").read_text())
    data["camera"]["resolution"] = [65536, 65536]
    (package / "scene.json").write_text(json.dumps(data))
    with pytest.raises(ScenePackageError, match="more than the limit"):
        load_package(package)
    status, answer = submit("render", {"package": "cornell", "algorithm": "path", "time_s": 1, "out": "r.exr"})
    assert status == 400 and "2^27" in answer["error"]
    data["camera"]["resolution"] = [16384, 8192]  # exactly the limit: accepted
    (package / "scene.json").write_text(json.dumps(data))
    assert load_package(package).camera.resolution == (16384, 8192)


def test_case7_too_many_feature_names_are_refused(submit, workdir, rng):
    write_render(workdir / "a.exr", rng)
    names = [f"class.L{'D' * (i % 9)}{i}E" for i in range(30_000)]
    status, answer = submit("features", {"a": "a.exr", "b": "a.exr", "out": "f.npz", "feature_names": names})
    assert status == 400 and "'feature_names'" in answer["error"] and len(answer["error"]) < 300


def test_case7_a_change_costs_the_same_however_large_the_table(workdir):
    runner = job_runner.JobRunner(workdir, {"noop": lambda ctx: {}})  # not started: jobs stay queued

    def bytes_written_by_a_submit():
        before = snapshot(workdir)
        runner.submit("noop", {"payload": "x" * 2000})
        after = snapshot(workdir)
        return sum(size for path, (size, mtime) in after.items() if before.get(path) != (size, mtime))

    first = bytes_written_by_a_submit()
    for _ in range(30):
        bytes_written_by_a_submit()
    assert 0 < bytes_written_by_a_submit() <= 1.2 * first


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_case7_non_finite_settings_are_refused(value):
    with pytest.raises(ValueError, match="finite"):
        http_app.parse_settings([("request_timeout_s", value)])


# ---- case 8: one line and exit code 2 for every user error ---------------------------------------

def _package_with(tmp_path, name, edit):
    package = scenes.write(tmp_path / name, scenes.cornell, res=16)
    edit(package)
    return package


def _scene_json(package, change):
    data = json.loads((package / "scene.json").read_text())
    change(data)
    (package / "scene.json").write_text(json.dumps(data))


BAD_PACKAGES = {
    "missing mesh": lambda p: next((p / "meshes").iterdir()).unlink(),
    "parent path": lambda p: _scene_json(p, lambda d: d["shapes"][0].update(mesh="../x.ply")),
    "bad json": lambda p: (p / "scene.json").write_text("{not json"),
    "bad resolution": lambda p: _scene_json(p, lambda d: d["camera"].update(resolution=[0, 16])),
    "deep json": lambda p: (p / "scene.json").write_text("[" * 100_000 + "]" * 100_000),
    "huge scale": lambda p: _scene_json(p, lambda d: d["shapes"][0].update(
        to_world=[[1e200, 0, 0, 0], [0, 1e200, 0, 0], [0, 0, 1e200, 0], [0, 0, 0, 1]])),
}


@pytest.mark.parametrize("case", sorted(BAD_PACKAGES))
def test_case8_bad_packages_are_one_line(tmp_path, capsys, case):
    package = _package_with(tmp_path, "pkg", BAD_PACKAGES[case])
    code, err = run_cli(capsys, "render", "--scene", package, "--algorithm", "path", "--time", "0.1",
                        "--out", tmp_path / "o.exr")
    assert code == 2
    one_line_error(err, "scene.json")


def _channels(rng, names, shape=(8, 8)):
    return {name: rng.random(shape).astype(np.float32) for name in names}


@pytest.mark.parametrize("a_names, word", [
    (["R", "G", "class.LDE.R", "class.LDE.G", "class.LDE.B"], "B"),           # no B
    (["R", "G", "B", "class.LDE.R", "class.LDE.G"], "class.LDE"),             # a class lacking B
])
def test_case8_renders_lacking_channels_are_one_line(tmp_path, rng, capsys, a_names, word):
    write_exr(tmp_path / "a.exr", _channels(rng, a_names))
    write_render(tmp_path / "b.exr", rng, shape=(8, 8))
    code, err = run_cli(capsys, "blend", "--a", tmp_path / "a.exr", "--b", tmp_path / "b.exr",
                        "--model", one_split_model(tmp_path / "m.npz"), "--out", tmp_path / "o.exr")
    assert code == 2
    one_line_error(err, word)


def test_case8_out_a_directory_and_bad_model_are_one_line(tmp_path, rng, capsys):
    write_render(tmp_path / "a.exr", rng)
    model = one_split_model(tmp_path / "m.npz")
    code, err = run_cli(capsys, "blend", "--a", tmp_path / "a.exr", "--b", tmp_path / "a.exr", "--model", model,
                        "--out", tmp_path)
    assert code == 2
    one_line_error(err, "is a directory")
    (tmp_path / "junk.npz").write_bytes(os.urandom(64))
    code, err = run_cli(capsys, "blend", "--a", tmp_path / "a.exr", "--b", tmp_path / "a.exr",
                        "--model", tmp_path / "junk.npz", "--out", tmp_path / "o.exr")
    assert code == 2
    one_line_error(err, "junk.npz", "not a zip file")
    assert "pickle" not in err


def test_case8_a_bug_prints_a_traceback_and_asks_for_a_report(capsys):
    def broken(args):
        raise ZeroDivisionError("a bug")
    code = cli.run_guarded(broken, None)
    err = capsys.readouterr().err
    assert code == cli.EXIT_BUG and "Traceback" in err and err.strip().splitlines()[-1] == cli.BUG_LINE


def _program(*argv, timeout=120):
    return subprocess.run([sys.executable, *map(str, argv)], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))


@pytest.mark.parametrize("argv, words", [
    ([BATCH, "--time", "inf", "--out", "x"], ["--time"]),
    ([BATCH, "--time", "1", "--out", "x", "--seed", str(2 ** 31)], ["--seed"]),
    ([BATCH, "--bogus"], ["--bogus"]),
    ([BATCH, "--mode", "nonsense"], ["--mode"]),
    ([BUILD_EXTENSION, "--out", "/tmp"], ["--out"]),
    ([BUILD_EXTENSION, "--blender-ext", "/nonexistent/blender_ext.py"], ["--blender-ext"]),
    (["-m", "trainer", "render", "--scene", "x", "--algorithm", "bdpt", "--time", "1", "--out", "x.exr"], ["bdpt"]),
    (["-m", "trainer", "trainset", "--out", "/tmp/x", "--budgets", "nan"], ["--budgets"]),
    (["-m", "trainer", "trainset", "--out", "/tmp/x", "--blend-files", "/nonexistent"], ["no .blend files"]),
])
def test_case8_every_program_gives_one_line_and_exit_2(argv, words):
    done = _program(*argv)
    assert done.returncode == 2
    one_line_error(done.stderr, *words)


# ---- the smaller ones ----------------------------------------------------------------------------

def test_cancelling_a_cancelled_job_conflicts(workdir):
    runner = job_runner.JobRunner(workdir, {"noop": lambda ctx: {}})  # not started: the job stays queued
    job_id = runner.submit("noop", {})["id"]
    assert runner.cancel(job_id)["status"] == "cancelled"
    with pytest.raises(job_runner.JobStateError, match="already cancelled"):
        runner.cancel(job_id)


def test_weights_in_a_missing_folder_fail_before_out_is_written(tmp_path, rng, capsys):
    write_render(tmp_path / "a.exr", rng)
    code, err = run_cli(capsys, "blend", "--a", tmp_path / "a.exr", "--b", tmp_path / "a.exr",
                        "--model", one_split_model(tmp_path / "m.npz"), "--out", tmp_path / "o.exr",
                        "--weights", tmp_path / "missing" / "w.exr")
    assert code == 2
    one_line_error(err, "--weights", "does not exist")
    assert not (tmp_path / "o.exr").exists()


def test_exr_without_readable_parts_says_so(tmp_path, rng):
    path = write_render(tmp_path / "a.exr", rng)
    path.write_bytes(path.read_bytes()[:-50])
    with pytest.raises(ExrError, match=r"part 0 '' is damaged or truncated") as caught:
        read_exr(path)
    assert "no parts" not in str(caught.value)
