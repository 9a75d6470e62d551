"""A model records the algorithm pair it was trained for, and the add-on refuses a model of another pair
before any rendering: in ``pipeline.load_model_for``, the panel's Render and blend and ``addon/batch.py``.
The add-on's pair table is checked against the trainer's (``trainer/algorithms.py``,
``trainer/data/trainset.py``), which names the pairs the models record.
"""

import os
import pathlib
import subprocess
import sys

import pytest

bpy = pytest.importorskip("bpy")

import addon  # noqa: E402
from addon import pipeline, preferences, properties  # noqa: E402
from addon.core.model import Model, Tree, load_model, save_model  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _model(path, algorithms=None):
    """A one-leaf model file recording ``algorithms`` (nothing when None)."""
    metadata = {} if algorithms is None else {"algorithms": algorithms}
    save_model(path, Model(["group.DiffDir"], [Tree([-1], [0], [-1], [-1], [0.5])], metadata))
    return path


@pytest.mark.parametrize("key", list(properties.ALGORITHM_PAIRS))
def test_panel_pairs_are_the_trainers_pairs(key):
    from trainer.algorithms import parse_pair
    from trainer.data.trainset import algorithms

    pair = parse_pair(properties.trainer_pair(key))
    guiding, integrator = properties.pair_settings(key)
    assert (pair.a, pair.b) == ("cycles_guiding" if guiding else "cycles_path", integrator)
    # What a training set of the pair records, and so the models trained on it.
    assert properties.recorded_algorithms(key) == algorithms(pair.name)


@pytest.mark.parametrize("key", list(properties.ALGORITHM_PAIRS))
def test_every_pair_has_a_bundled_model_trained_for_it_alone(key):
    bundled = preferences.default_model("", key)
    assert pathlib.Path(bundled).is_file() and pathlib.Path(bundled).stat().st_size <= 100_000
    model, warnings = pipeline.load_model_for(bundled, key)
    assert warnings == [] and model.algorithms() == properties.recorded_algorithms(key)
    for other in set(properties.ALGORITHM_PAIRS) - {key}:
        with pytest.raises(pipeline.PipelineError) as refused:
            pipeline.load_model_for(bundled, other)
        message = str(refused.value)
        assert f"model {bundled} was trained for {properties.pair_label(key)}" in message
        assert f"this job renders {properties.pair_label(other)} ({other})" in message
        assert f"--pair {properties.trainer_pair(other)}" in message


def test_the_default_model_is_the_preference_else_the_pairs_bundled_one(tmp_path):
    assert set(preferences.BUNDLED_MODELS) == set(properties.ALGORITHM_PAIRS)
    chosen = tmp_path / "mine.npz"
    assert preferences.default_model(str(chosen), "PATH_PATH") == str(chosen)
    # Unset, or left at the bundled Cycles + SPPM model (the old default): the pair's own.
    for preferred in ("", str(preferences.BUNDLED_MODEL)):
        assert preferences.default_model(preferred, "PATH_PATH") == str(
            preferences.ADDON_DIR / "models" / preferences.BUNDLED_MODELS["PATH_PATH"])


def test_a_pair_no_panel_pair_has_is_named_by_its_algorithms(tmp_path):
    path = _model(tmp_path / "m.npz", {"a": "sppm", "b": "lux_bdpt"})
    with pytest.raises(pipeline.PipelineError, match=r"trained for sppm \+ lux_bdpt; this job renders"):
        pipeline.load_model_for(path, "PATH_SPPM")


def test_unrecorded_pair_or_imported_a_is_used_with_a_warning(tmp_path):
    bare = _model(tmp_path / "bare.npz")
    _, warnings = pipeline.load_model_for(bare, "PATH_PATH")
    assert warnings == [f"model {bare} does not record the algorithm pair it was trained for (metadata "
                        f"'algorithms'): used for Cycles path + Mitsuba path (PATH_PATH) unchecked"]
    # A training set the panel fills names its A "external"; its B is still checked.
    panel = _model(tmp_path / "panel.npz", {"a": "external", "b": "sppm"})
    for key in ("PATH_SPPM", "GUIDING_SPPM"):
        _, warnings = pipeline.load_model_for(panel, key)
        assert len(warnings) == 1 and "names its algorithm A 'external'" in warnings[0] and f"({key})" in warnings[0]
    with pytest.raises(pipeline.PipelineError, match="trained for external \\+ sppm; this job renders Cycles path"):
        pipeline.load_model_for(panel, "PATH_PATH")


def test_malformed_pair_record_names_the_file(tmp_path):
    path = _model(tmp_path / "odd.npz", {"a": "cycles"})
    with pytest.raises(pipeline.PipelineError, match=f"cannot load model {path}: metadata 'algorithms' is"):
        pipeline.load_model_for(path, "PATH_SPPM")
    assert load_model(path).metadata["algorithms"] == {"a": "cycles"}  # the file itself loads


@pytest.fixture
def registered_with_camera():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    scene = bpy.context.scene
    scene.camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(scene.camera)
    yield scene
    addon.unregister()


def test_panel_refuses_a_model_of_another_pair_before_any_work(registered_with_camera, tmp_path):
    props = registered_with_camera.autoblend
    props.model_source, props.model_path = "FILE", str(_model(tmp_path / "m.npz", {"a": "cycles", "b": "path"}))
    props.algorithms = "PATH_SPPM"
    with pytest.raises(RuntimeError, match="was trained for Cycles path \\+ Mitsuba path .* this job renders "
                                           "Cycles path \\+ Mitsuba SPPM"):
        bpy.ops.autoblend.render_and_blend()
    assert props.running_in == 0  # no job (and no service) was started
    # Negative control: the pair it was trained for passes the check the operator makes.
    assert pipeline.load_model_for(props.model_path, "PATH_PATH")[1] == []


def test_batch_refuses_a_model_of_another_pair_before_rendering(tmp_path):
    from testing import blender_scenes

    blender_scenes.build("cornell", resolution=8)
    blend = tmp_path / "cornell.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    answer = subprocess.run([sys.executable, str(ROOT / "addon" / "batch.py"), str(blend), "--time", "1",
                             "--algorithms", "PATH_PATH", "--model", str(preferences.BUNDLED_MODEL), "--out", str(out)],
                            capture_output=True, text=True, env=env, timeout=240, cwd=ROOT)
    assert answer.returncode == 2, answer.stdout[-2000:] + answer.stderr[-2000:]
    assert f"error: model {preferences.BUNDLED_MODEL} was trained for Cycles path + Mitsuba SPPM" in answer.stderr
    assert "starting the service" not in answer.stdout and not out.exists()
    assert answer.stderr.count("\n") == 1  # one line
