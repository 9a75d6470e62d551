"""The add-on's Blender side driven headless: registration, scene.autoblend, the panel's contents,
the operators' error paths, the modal job session stepped by hand, Show weights and Cancel.
"""

import json
import os
import pathlib
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon  # noqa: E402
from addon import images, operators, pipeline, preferences, properties, ui  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
from testing import packages as scenes


@pytest.fixture
def registered():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    yield bpy.context.scene
    addon.unregister()


def _settings(tmp_path, interpreter=None):
    return preferences.Settings(interpreter or preferences.default_interpreter(), str(ROOT),
                                str(tmp_path / "work"), str(tmp_path / "model.json"))


def test_register_unregister_leave_nothing_behind():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for _ in range(2):
        addon.register()
        assert hasattr(bpy.types.Scene, "autoblend") and hasattr(bpy.types, "AUTOBLEND_PT_render")
        assert bpy.ops.autoblend.render_and_blend.poll()
        addon.unregister()
        assert not hasattr(bpy.types.Scene, "autoblend")
        assert not [n for n in dir(bpy.types) if n.startswith("AUTOBLEND_")]


def test_enum_items_have_stable_indices(registered):
    rna = properties.AutoblendSceneProperties.bl_rna.properties
    pairs = {item.identifier: item.value for item in rna["algorithms"].enum_items}
    assert pairs == {key: value[2] for key, value in properties.ALGORITHM_PAIRS.items()}
    assert sorted(pairs.values()) == list(range(len(pairs)))
    assert registered.autoblend.algorithms == "PATH_SPPM"
    assert properties.pair_settings("GUIDING_SPPM") == (True, "sppm")
    with pytest.raises(ValueError, match="BDPT"):
        properties.pair_settings("BDPT")


def test_default_preferences_point_at_this_checkout():
    assert preferences.default_project_root() == str(ROOT)
    assert preferences.default_interpreter() == str(ROOT / ".venv" / "bin" / "python")
    settings = preferences.settings(bpy.context)  # not enabled as an add-on: the defaults apply
    assert settings.project_root == str(ROOT)


class _Recorder:
    """Collects what a panel's draw asks a UILayout for (bpy gives panels no layout headless)."""

    def __init__(self, log):
        self.log, self.enabled, self.use_property_split = log, True, False

    def prop(self, data, name, **_):
        self.log.append(("prop", data, name))

    def operator(self, idname, **_):
        self.log.append(("operator", idname))

    def label(self, text="", **_):
        self.log.append(("label", text))

    def progress(self, factor=0.0, text="", **_):
        self.log.append(("progress", factor, text))

    def column(self, **_):
        return self

    def row(self, **_):
        return self


def _draw(scene):
    log = []
    panel = type("P", (), {"layout": _Recorder(log)})()
    context = type("C", (), {"scene": scene})()
    ui.AUTOBLEND_PT_render.draw(panel, context)
    return log


def test_panel_shows_buttons_status_and_progress(registered):
    props = registered.autoblend
    assert ui.AUTOBLEND_PT_render.bl_context == "render"
    log = _draw(registered)
    ops = [entry[1] for entry in log if entry[0] == "operator"]
    for idname in ops:
        category, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, category), name), idname
    assert {"autoblend.render_and_blend", "autoblend.add_to_training", "autoblend.train_model",
            "autoblend.show_weights"} <= set(ops)
    for _, data, name in (entry for entry in log if entry[0] == "prop"):
        assert name in data.bl_rna.properties, name
    assert ("label", "Idle") in log
    props.running_in, props.progress, props.status = os.getpid(), 0.4, "Render and blend: rendering"
    log = _draw(registered)
    assert ("progress", pytest.approx(0.4), "Render and blend: rendering") in log
    assert ("operator", "autoblend.cancel") in log


def test_panel_shows_the_last_blends_budgets_and_warnings(registered):
    props = registered.autoblend
    assert props.check_agreement  # the agreement check is on by default
    props.last_budgets = "Cycles: 1.02 s of 1 s, 96 samples, other processes 3% of the CPU\nMitsuba: ..."
    props.last_warnings = "Cycles and Mitsuba disagree by 2.25x in 40% of the image: an unsupported " \
                          "convention, please report it"
    log = _draw(registered)
    assert ("prop", props, "check_agreement") in log
    assert ("label", "Cycles: 1.02 s of 1 s, 96 samples, other processes 3% of the CPU") in log
    assert ("label", "Mitsuba: ...") in log and ("label", props.last_warnings) in log


def test_stale_running_flag_from_another_process_is_not_running(registered):
    registered.autoblend.running_in = os.getpid() + 100000
    assert bpy.ops.autoblend.render_and_blend.poll() and not bpy.ops.autoblend.cancel.poll()
    registered.autoblend.running_in = os.getpid()
    assert not bpy.ops.autoblend.render_and_blend.poll() and bpy.ops.autoblend.cancel.poll()
    bpy.ops.autoblend.cancel()
    assert registered.autoblend.cancel_requested


def test_render_and_blend_without_model_names_the_file(registered):
    registered.autoblend.model_source = "FILE"
    registered.autoblend.model_path = "/nonexistent/model.json"
    with pytest.raises(RuntimeError, match="model file not found: /nonexistent/model.json"):
        bpy.ops.autoblend.render_and_blend()
    assert registered.autoblend.running_in == 0


def _session(scene, tmp_path, interpreter, steps=None):
    def make_steps(client):
        return steps(client) if steps else pipeline.train_model_steps(tmp_path, tmp_path / "m.json", client)
    return operators.JobSession(scene, _settings(tmp_path, interpreter), make_steps, "Train model")


@pytest.mark.parametrize("interpreter, expected", [
    ("/nonexistent/python3", "service interpreter not found: /nonexistent/python3"),
    ("/bin/false", "exited with code 1 before it was ready"),
])
def test_missing_or_failing_service_is_a_clear_failure(registered, tmp_path, interpreter, expected):
    session = _session(registered, tmp_path, interpreter)
    assert registered.autoblend.running_in == os.getpid()
    assert session.run(poll_s=0.05) == "FAILED"
    assert expected in session.message and expected in registered.autoblend.status
    assert registered.autoblend.running_in == 0


def test_show_weights_loads_the_map_as_data(registered, tmp_path):
    assert not bpy.ops.autoblend.show_weights.poll()
    w = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    images.write_exr(tmp_path / "weights.exr", w)
    registered.autoblend.last_weights = str(tmp_path / "weights.exr")
    assert bpy.ops.autoblend.show_weights() == {"FINISHED"}
    image = next(i for i in bpy.data.images if i.filepath == str(tmp_path / "weights.exr"))
    assert image.colorspace_settings.name == "Non-Color" and tuple(image.size) == (4, 3)
    registered.autoblend.last_weights = str(tmp_path / "gone.exr")
    with pytest.raises(RuntimeError, match="gone.exr"):
        bpy.ops.autoblend.show_weights()


def test_step_runner_reports_progress_and_cancels_by_closing():
    closed = []

    def steps():
        try:
            for i in range(5):
                yield pipeline.Step(i / 5, f"step {i}", False)
            return "result"
        finally:
            closed.append(True)

    seen = []
    assert pipeline.StepRunner(steps(), lambda f, m: seen.append(m)).run() == "result"
    assert seen == [f"step {i}" for i in range(5)]
    runner = pipeline.StepRunner(steps(), cancelled=lambda: len(closed) == 1)
    with pytest.raises(pipeline.Cancelled, match="step 0"):
        runner.run()
    assert closed == [True, True]


def _job_table(workdir):
    """The service's job table: one file per job in ``<workdir>/jobs`` (docs/service.md)."""
    files = sorted((pathlib.Path(workdir) / "jobs").glob("*.json"))
    return {"jobs": [json.loads(path.read_text())["job"] for path in files]}


def test_failed_service_job_reports_its_error_text(registered, tmp_path):
    """The modal path: a real service, stepped tick by tick as the timer would."""
    dataset = tmp_path / "work" / "empty-dataset"
    dataset.mkdir(parents=True)
    session = operators.JobSession(
        registered, _settings(tmp_path),
        lambda client: pipeline.train_model_steps(dataset, dataset.parent / "m.npz", client), "Train model")
    statuses = []
    while session.tick() == "RUNNING":
        statuses.append(registered.autoblend.status)
        time.sleep(0.05)
    assert session.state == "FAILED"
    assert "train job" in session.message and "no dataset index" in session.message
    assert any(status.startswith("Train model: starting the service (") for status in statuses)
    assert registered.autoblend.status == session.message and registered.autoblend.running_in == 0


def test_cancel_cancels_the_service_job(registered, tmp_path):
    workdir = tmp_path / "work"
    package = scenes.write(workdir / "package", scenes.cornell, res=16)
    settings = _settings(tmp_path)

    def steps(client):
        return pipeline.follow_job(client, "render", {"package": str(package), "algorithm": "path",
                                                      "time_s": 30.0, "out": str(workdir / "b.exr")}, 0, 1)

    session = operators.JobSession(registered, settings, steps, "Render")
    while session.tick() == "RUNNING" and not session.runner.step.message.startswith("render:"):
        time.sleep(0.05)
    start = time.monotonic()
    bpy.ops.autoblend.cancel()
    assert session.run(poll_s=0.05) == "CANCELLED"
    assert time.monotonic() - start < 20  # far less than the 30 s budget
    assert "cancelled during: render" in registered.autoblend.status
    assert [job["status"] for job in _job_table(workdir)["jobs"]] == ["cancelled"]
    assert not (workdir / "b.exr").exists()


@pytest.fixture
def cornell_with_addon(tmp_path):
    """A tiny scene, then the add-on enabled the way Blender does it, so its preferences exist
    (a factory reset, as building the scene does, would disable it again)."""
    import addon_utils
    from testing import blender_scenes

    scene = blender_scenes.build("cornell", resolution=16)
    addon_utils.enable("addon", default_set=True)
    prefs = bpy.context.preferences.addons["addon"].preferences
    prefs.workdir = str(tmp_path / "work")
    yield scene, prefs
    addon_utils.disable("addon", default_set=True)


@pytest.mark.slow
def test_render_and_blend_operator_end_to_end(cornell_with_addon, tmp_path):
    from test_batch import _one_split_model

    scene, prefs = cornell_with_addon
    prefs.default_model = str(_one_split_model(tmp_path / "model.npz", "group.DiffDir"))
    scene.autoblend.time_budget = 0.3
    assert bpy.ops.autoblend.render_and_blend() == {"FINISHED"}
    props = scene.autoblend
    assert props.status == "Render and blend: done" and props.progress == 1.0 and props.running_in == 0
    results = tmp_path / "work" / "results" / pipeline.scene_key(scene)
    assert pathlib.Path(props.last_weights) == results / "weights.exr"
    assert scene.compositing_node_group.name == "Auto-blend"
    summary = json.loads((results / "summary.json").read_text())
    assert summary["time_s"] == pytest.approx(0.3) and summary["agreement"]["checked"]
    assert props.last_budgets.split("\n") == pipeline.budget_lines(summary)
    assert props.last_warnings == "\n".join(summary["warnings"])
    assert bpy.ops.autoblend.show_weights() == {"FINISHED"}


def test_render_and_blend_with_fixed_samples(cornell_with_addon, tmp_path):
    from test_batch import _one_split_model

    scene, prefs = cornell_with_addon
    prefs.default_model = str(_one_split_model(tmp_path / "model.npz", "group.DiffDir"))
    props = scene.autoblend
    props.work_mode, props.samples = "SAMPLES", 6
    try:
        assert bpy.ops.autoblend.render_and_blend() == {"FINISHED"}
    finally:
        props.work_mode = "TIME"
    summary = json.loads((tmp_path / "work" / "results" / pipeline.scene_key(scene) / "summary.json").read_text())
    assert summary["time_s"] is None and summary["samples"] == 6
    assert summary["cycles"]["samples"] == 6 and summary["mitsuba"]["header"]["samples"] == 6
