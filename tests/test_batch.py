"""``addon/batch.py`` run as a program with the bpy module: argument and input errors give clear
messages and exit codes, and a tiny scene at a tiny budget goes through the whole pipeline (export,
Cycles, Mitsuba SPPM in the service, features, numpy inference, blend, compositor, saved .blend).
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import codes  # noqa: E402
from addon.core.blend import firefly_weights  # noqa: E402
from addon.core.budget import tolerance_s  # noqa: E402
from addon.core.model import Model, Tree, load_model, save_model  # noqa: E402
from trainer.data.exr import read_exr, rgb  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
BATCH = ROOT / "addon" / "batch.py"


def _batch(*args, timeout=240):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    return subprocess.run([sys.executable, str(BATCH), *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("args, code, message", [
    (["--time", "1"], 2, "mode blend needs --out"),
    (["--out", "x"], 2, "mode blend needs one of --time and --samples"),
    (["--time", "1", "--samples", "8", "--out", "x"], 2, "mode blend needs --time or --samples, not both"),
    (["--samples", "1", "--out", "x"], 2, "--samples must be a whole number from 2 to"),
    (["--mode", "add-to-training", "--dataset", "d", "--time", "1", "--samples", "8"], 2,
     "--samples is for mode blend"),
    (["--time", "-1", "--out", "x"], 2, "--time must be a positive number"),
    (["--mode", "train", "--dataset", "d"], 2, "mode train needs --out"),
    (["--mode", "add-to-training", "--time", "1"], 2, "mode add-to-training needs --dataset"),
    (["/nonexistent/scene.blend", "--time", "1", "--out", "x"], 2, "blend file not found: /nonexistent/scene.blend"),
    (["--time", "1", "--out", "x", "--algorithms", "BDPT"], 2, "unknown algorithm pair 'BDPT'"),
    (["--time", "1", "--out", "x", "--resolution", "1280"], 2, "expected WIDTHxHEIGHT such as 1280x720"),
    (["--time", "1", "--out", "x", "--resolution", "2x2"], 2, "each side must be 4 to 16384 pixels"),
])
def test_bad_arguments_exit_2_with_a_message(args, code, message):
    answer = _batch(*args)
    assert answer.returncode == code, answer.stderr
    assert message in answer.stderr


def test_missing_service_interpreter_exits_3(tmp_path):
    answer = _batch("--mode", "train", "--dataset", tmp_path, "--out", tmp_path / "m.npz",
                    "--interpreter", "/nonexistent/python")
    assert answer.returncode == 3
    assert "service interpreter not found: /nonexistent/python" in answer.stderr


def _one_split_model(path, column, threshold=0.5, low=0.2, high=0.9):
    """A real model file: w = high where feature ``column`` >= threshold, else low."""
    tree = Tree(feature=[0, -1, -1], threshold=[threshold, 0, 0], left=[1, -1, -1], right=[2, -1, -1],
                value=[0, low, high])
    save_model(path, Model([column], [tree], {"note": "test model"}))
    return path


# Render budget of the pipeline runs that check plumbing and budget-keeping, not images: the SPPM
# render always does its two passes (the first one absorbs the kernel compilation) whatever its
# budget, so B's variance has a degree of freedom even at 0.1 s.
TIME = 0.1
# Samples per pixel of the runs whose images are compared (--samples: fixed work, the same on every
# machine): 32 per Cycles half (1 dof per pixel), 64 Mitsuba path samples per pixel.
CHECK_SAMPLES = 64


@pytest.fixture
def tiny_blend(tmp_path):
    from testing import blender_scenes

    blender_scenes.build("cornell", resolution=16)
    path = tmp_path / "cornell.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


@pytest.mark.slow
def test_blend_mode_writes_every_result(tiny_blend, tmp_path):
    model = _one_split_model(tmp_path / "model.npz", "group.DiffDir")
    out = tmp_path / "out"
    # --resolution overrides the 16x16 of the .blend: 24x16 shows width and height are not swapped.
    answer = _batch(tiny_blend, "--time", TIME, "--model", model, "--out", out, "--resolution", "24x16")
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    assert "[100.0%] done" in answer.stdout
    summary = json.loads((out / "summary.json").read_text())
    a, b = rgb(read_exr(out / "A.exr")), rgb(read_exr(out / "B.exr"))
    w = read_exr(out / "weights.exr").channel("R")
    blended = rgb(read_exr(out / "blended.exr"))
    assert a.shape == b.shape == blended.shape == (16, 24, 3)
    with np.load(out / "features.npz", allow_pickle=False) as features:
        # The job stores the model's threshold codes (addon/core/codes.py): a pixel's code is the number
        # of the column's thresholds at or below its value, so code >= 1 is the split's x >= 0.5.
        valid = features["valid"]
        code = codes.code_matrix(load_model(model), features)[:, 0].reshape(16, 24)
        raw_a, raw_b = features["a"], features["b"]
    # The model's leaf values, then the firefly rule on the job's own renders.
    expected_w = firefly_weights(np.where(valid, np.where(code >= 1, 0.9, 0.2), 0.5).astype(np.float32),
                                 raw_a, raw_b, valid)
    np.testing.assert_array_equal(w, expected_w)
    np.testing.assert_allclose(blended, w[..., None] * a + (1 - w[..., None]) * b, rtol=1e-6, atol=1e-7)
    assert summary["pixels"]["with_features"] == int(valid.sum()) > 0
    assert summary["pixels"]["total"] == 16 * 24 and summary["algorithms"] == "PATH_SPPM"
    # The agreement check ran on the job's own renders (its outcome is a 1e-3 event plus SPPM's
    # bias: not asserted here; see test_disagreement_warns_on_stderr and tests/test_job_agreement.py).
    check = summary["agreement"]
    assert check["checked"] and check["a_dof"] == 1 and check["b_dof"] == summary["mitsuba"]["header"]["samples"] - 1
    assert check["tests"] == 3 * 2 * 3 and check["block"] == 8
    assert read_exr(out / "disagreement.exr").size == (24, 16) and (out / "disagreement.png").stat().st_size > 0
    budgets = summary["budgets"]
    assert budgets["Cycles"]["samples"] == summary["cycles"]["samples"] > 0
    assert budgets["Mitsuba"]["samples"] == summary["mitsuba"]["header"]["samples"] > 0
    for name, record in budgets.items():
        assert record["budget_s"] == TIME and record["spent_s"] > 0 and 0 <= record["other_cpu_share"] <= 1
        assert f"{name}: {record['spent_s']:.2f} s of {TIME:g} s, {record['samples']} {record['unit']}" in answer.stdout
        missed = abs(record["spent_s"] - TIME) > tolerance_s(TIME)
        assert missed == (f"warning: {name} took {record['spent_s']:.2f} s of its {TIME:g} s budget" in answer.stderr)
    assert all(f"warning: {w}" in answer.stderr for w in summary["warnings"])
    assert (out / "blended.png").stat().st_size > 0
    saved = out / "cornell_blended.blend"
    bpy.ops.wm.open_mainfile(filepath=str(saved))
    group = bpy.context.scene.compositing_node_group
    assert group is not None and group.name == "Auto-blend"
    assert {pathlib.Path(bpy.path.abspath(n.image.filepath)).name for n in group.nodes if n.bl_idname == "CompositorNodeImage"} \
        == {"A.exr", "B.exr", "weights.exr"}


@pytest.mark.slow
def test_add_to_training_then_train_gives_a_usable_model(tiny_blend, tmp_path):
    dataset, model = tmp_path / "dataset", tmp_path / "models" / "m.npz"
    answer = _batch(tiny_blend, "--mode", "add-to-training", "--dataset", dataset, "--time", TIME,
                    "--reference-time", TIME)
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    index = json.loads((dataset / "index.json").read_text())
    (key, entry), = index["scenes"].items()
    assert key == "cornell-Scene" and index["algorithms"]["b"] == "sppm"
    assert [(r["budget"], r["run"]) for r in entry["renders"]] == [(TIME, 0)]
    assert rgb(read_exr(dataset / entry["renders"][0]["a"])).shape == (16, 16, 3)
    answer = _batch("--mode", "train", "--dataset", dataset, "--out", model)
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    from addon.core.model import load_model
    trained = load_model(model)
    assert trained.feature_names and len(trained.trees) >= 1


# The service with every Mitsuba render scaled by SCALE before it is written (variance by SCALE^2):
# a deliberately mismatched pair made by the real service and the real pipeline.  It patches as a
# sitecustomize module on the service's PYTHONPATH, so that it applies in the job process the
# service starts too (multiprocessing's spawn starts a fresh interpreter with the same environment).
_SCALED_SITECUSTOMIZE = """
import os
import trainer.data.exr as exr
write, scale = exr.write_exr, float(os.environ["AUTOBLEND_TEST_SCALE"])
exr.write_exr = lambda path, channels, header: write(path, {
    name: value * (scale ** 2 if name.startswith("variance.") else scale) for name, value in channels.items()}, header)
"""


@pytest.mark.slow
@pytest.mark.parametrize("check", [True, False])
def test_disagreement_warns_on_stderr(tiny_blend, tmp_path, monkeypatch, check):
    """B twice as bright as A: the job still finishes, says so on stderr and in summary.json, and
    marks the regions; with the scene's check_agreement off it checks nothing and writes no map."""
    patch = tmp_path / "patch"
    patch.mkdir()
    (patch / "sitecustomize.py").write_text(_SCALED_SITECUSTOMIZE)
    interpreter = tmp_path / "python-scaled"
    interpreter.write_text(f'#!/bin/sh\nPYTHONPATH={patch}:$PYTHONPATH exec {sys.executable} "$@"\n')
    interpreter.chmod(0o755)
    monkeypatch.setenv("AUTOBLEND_TEST_SCALE", "2.0")
    if not check:
        bpy.ops.wm.open_mainfile(filepath=str(tiny_blend))
        bpy.context.scene["autoblend"] = {"check_agreement": False}  # as a .blend saved with it off keeps it
        bpy.ops.wm.save_as_mainfile(filepath=str(tiny_blend))
    out = tmp_path / "out"
    # A fixed amount of work: the same images, and the same z-scores, on every machine.
    answer = _batch(tiny_blend, "--samples", CHECK_SAMPLES,
                    "--model", _one_split_model(tmp_path / "m.npz", "group.DiffDir"),
                    "--out", out, "--interpreter", interpreter, "--algorithms", "PATH_PATH")
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    if not check:
        assert summary["agreement"] == {"checked": False, "reason": "turned off (scene.autoblend.check_agreement)"}
        assert "Cycles and Mitsuba disagree" not in answer.stderr and not (out / "disagreement.exr").exists()
        assert not any(name.startswith("variance.") for name in read_exr(out / "cycles.exr").channels)
        return
    check = summary["agreement"]
    # Mitsuba path tracing (hundreds of samples: a variance with many degrees of freedom; SPPM's few
    # iterations at 0.5 s give too few for a 4-region image): its 2x is many standard errors off.
    assert not check["agrees"] and check["fraction"] > 0.5 and 0.4 < check["ratio"] < 0.6, check
    assert summary["samples"] == CHECK_SAMPLES and summary["time_s"] is None
    for name, record in summary["budgets"].items():  # fixed work: no budget to miss
        assert (record["budget_s"], record["over_budget"], record["samples"]) == (None, None, CHECK_SAMPLES)
        assert f"{name}: {record['spent_s']:.2f} s (fixed work), {CHECK_SAMPLES} samples" in answer.stdout
    assert "budget" not in answer.stderr and "other processes took" not in answer.stderr
    assert check["message"] in summary["warnings"]
    assert f"warning: Cycles and Mitsuba disagree by {check['ratio']:.3g}x in {check['fraction']:.0%} of the " \
           f"image: an unsupported convention, please report it" in answer.stderr
    marked = read_exr(out / "disagreement.exr").channel("B")
    assert marked.sum() == round(check["fraction"] * 256)
    assert {(r["x"], r["y"], r["w"], r["h"]) for r in check["regions"]} <= {(x, y, 8, 8) for x in (0, 8) for y in (0, 8)}


# The service, crashing (SIGSEGV) as soon as a job is submitted: what a native crash in the service
# does (a renderer's crash ends only the service's job process: tests/test_progress_cancel.py).
_CRASHING_SERVICE = """
import os, runpy, signal, sys, time
sys.path.insert(0, os.getcwd())
import trainer.service.runner as runner
def crash(*args, **kwargs):
    # A real crash never returns: the signal may reach another thread of the server a moment
    # later, and a submit that returned None would answer HTTP 500 first (seen on a loaded run).
    os.kill(os.getpid(), signal.SIGSEGV)
    time.sleep(60)
runner.JobRunner.submit = crash
sys.argv = ["trainer", *sys.argv[3:]]
runpy.run_module("trainer", run_name="__main__", alter_sys=True)
"""


def test_a_crashed_service_is_named_with_its_signal_and_log(tiny_blend, tmp_path):
    """The job fails with exit 3 and says the service process died, how, and where its log is,
    rather than only that the service cannot be reached."""
    (tmp_path / "crashing_service.py").write_text(_CRASHING_SERVICE)
    interpreter = tmp_path / "python-crashing"
    interpreter.write_text(f'#!/bin/sh\nexec {sys.executable} {tmp_path / "crashing_service.py"} "$@"\n')
    interpreter.chmod(0o755)
    out = tmp_path / "out"
    answer = _batch(tiny_blend, "--samples", 4, "--model", _one_split_model(tmp_path / "m.npz", "group.DiffDir"),
                    "--out", out, "--interpreter", interpreter)
    assert answer.returncode == 3, answer.stderr[-3000:]
    assert "the service process ended with signal SIGSEGV (exit -11); its log " in answer.stderr, answer.stderr[-3000:]
    assert str(out / "service.log") in answer.stderr
