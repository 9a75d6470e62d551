"""The training-set builder end to end on two tiny real scenes (Cycles in a bpy subprocess, Mitsuba
reference and SPPM here, through Dask), resume, refused resumes, leave-one-scene-out to result files,
the paper's SPPM + LuxCore BDPT pair (no Cycles; a scene LuxCore refuses is skipped), and the
expected-optimal weight."""

import dataclasses
import json
import pathlib
import shutil
import sys

import numpy as np
import pytest

from bench import loo as bench_loo
from trainer.data import assemble, trainset
from trainer.evaluate.records import expected_optimal_weights
from trainer.data.dataset import Dataset, render_path
from trainer.data.exr import read_exr

SCENES = ("cornell_diffuse", "caustic_sphere")
# These tests check the set's layout, resume and plumbing, not image quality: the shortest budgets
# that still double (leave-one-out's "full time" needs 2T) keep the render time small.
TINY = trainset.Config(resolution=12, budgets=(0.05, 0.1), runs=2, reference_time_s=0.1)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainset")
    files = {name: trainset.blend_scenes()[name] for name in SCENES}
    return root, files, trainset.build(root, files, TINY)


def _files(root):
    return {p: p.stat().st_mtime_ns for p in sorted(pathlib.Path(root).glob("**/*.exr")) if ".work" not in p.parts}


def _run_pair(files, root, config, share=()):
    """``bench_loo.run_pair`` with its figures by name and what it printed."""
    import contextlib
    import io
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        figures = {f["name"]: f["value"] for f in bench_loo.run_pair(files, root, config, share=share)}
    return figures, printed.getvalue()


@pytest.fixture(scope="module")
def resumed(built):
    """The built set with one Cycles and one Mitsuba render lost, resumed by the bench's per-pair
    step (its ``trainset.build``, then the leave-one-out): one resume, checked by two tests.
    (files before, files after, the lost files, figures, printed).  The Mitsuba file is a path-traced
    reference: an SPPM run would cost two 100k-photon iterations whatever its budget."""
    root, files, _ = built
    before = _files(root)
    lost = {root / "caustic_sphere" / "reference.exr", root / render_path("cornell_diffuse", TINY.budgets[0], 0, "a")}
    for path in lost:
        path.unlink()
    figures, printed = _run_pair(files, root, TINY)
    return before, _files(root), lost, figures, printed


@pytest.mark.slow
def test_set_has_every_render_in_the_dataset_layout(built):
    root, _, dataset = built
    assert dataset.scenes == sorted(SCENES) and dataset.algorithms == {"a": "cycles", "b": "sppm"}
    assert json.loads((root / "index.json").read_text())["pair"] == "cycles_path+sppm" == TINY.pair
    for scene in SCENES:
        assert dataset.budgets(scene) == list(TINY.budgets)
        assert read_exr(root / scene / "reference.exr").header["algorithm"] == trainset.REFERENCE_ALGORITHM
        for budget in TINY.budgets:
            assert dataset.runs(scene, budget) == list(range(TINY.runs))
            for run in range(TINY.runs):
                capture = dataset.load(scene, budget, run)
                assert capture.a.header["algorithm"] == "cycles" and capture.b.header["algorithm"] == "sppm"
                assert capture.a.size == (TINY.resolution, TINY.resolution)
                # Cycles ran for its budget (plus its start-up), not for a sample count.
                assert capture.a.header["render_time"] >= 0.5 * budget
                assert any(name.startswith("group.") for name in capture.a.channels)
                assert any(name.startswith("class.") for name in capture.b.channels)
        seeds = [read_exr(p).header["seed"] for p in _files(root / scene)]
        assert len(set(seeds)) == len(seeds) == 1 + 2 * TINY.runs * len(TINY.budgets), "one seed per render"


@pytest.mark.slow
def test_resume_keeps_finished_renders_and_redoes_a_missing_one(resumed):
    before, after, lost, _, _ = resumed
    assert set(after) == set(before)
    changed = {p for p in after if after[p] != before[p]}
    assert changed == lost


@pytest.mark.slow
def test_resume_with_other_settings_is_refused(built):
    root, files, _ = built
    with pytest.raises(trainset.TrainsetError, match="trainset.json"):
        trainset.build(root, files, dataclasses.replace(TINY, resolution=16))


def test_failed_capture_names_the_blend_file(tmp_path):
    bad = tmp_path / "missing.blend"
    with pytest.raises(trainset.TrainsetError, match="missing.blend"):
        trainset.build(tmp_path / "set", {"missing": bad}, TINY)


def test_config_rejects_nonsense():
    for bad in ({"budgets": ()}, {"budgets": (0.0, 1.0)}, {"runs": 0}, {"reference_time_s": -1},
                {"pair": "sppm+sppm"}, {"pair": "sppm"}, {"pair": "lux_bdpt+lux_mlt"}):
        with pytest.raises(ValueError):
            trainset.Config(**bad)


OWN_FIGURES = {"loo_scenes_blend_lt_average", "loo_scenes_blend_le_worse", "loo_scenes_blend_lt_better_fulltime",
               "loo_median_blend_over_average", "loo_median_blend_over_expected_optimal", "train_s"}


def _methods(results):
    return {r["method"] for r in json.loads((results / "errors.json").read_text())["records"]}


@pytest.mark.slow
def test_leave_one_out_writes_results_and_figures(built, resumed):
    root = built[0]
    _, _, _, figures, printed = resumed
    # The default pair keeps the issue 6 names and gives them with its tag as well.
    tagged = {f"{name}_cycles_path_sppm" for name in OWN_FIGURES}
    assert set(figures) == OWN_FIGURES | tagged | {"loo_scenes_skipped_cycles_path_sppm"}
    np.testing.assert_array_equal([figures[f"{n}_cycles_path_sppm"] for n in sorted(OWN_FIGURES - {"train_s"})],
                                  [figures[n] for n in sorted(OWN_FIGURES - {"train_s"})])
    assert all(0 <= figures[k] <= 1 for k in figures if k.startswith("loo_scenes_blend"))
    assert figures["train_s"] > 0 and figures["loo_scenes_skipped_cycles_path_sppm"] == 0
    assert {"average", "forest", "oracle", "expected_optimal", "a_full", "b_full"} <= _methods(root / "results")
    for scene in SCENES:
        assert (root / "results" / f"weights_{scene}.png").stat().st_size > 0
    assert "forest relMSE" in printed


@pytest.mark.slow
def test_expected_optimal_beats_every_shared_weight_on_real_runs(built):
    """On luminance, summed over the runs, w* is no worse than a constant weight such as the average's."""
    from addon.core.features import luminance
    _, _, dataset = built
    for scene in SCENES:
        for budget in TINY.budgets:
            captures = [dataset.load(scene, budget, run) for run in dataset.runs(scene, budget)]
            I = luminance(captures[0].reference)
            a = luminance(np.array([c.rgb_a for c in captures]))
            b = luminance(np.array([c.rgb_b for c in captures]))
            w = expected_optimal_weights(captures[0].reference, np.array([c.rgb_a for c in captures]),
                                                   np.array([c.rgb_b for c in captures]))
            sse = lambda weights: (((weights * a + (1 - weights) * b) - I) ** 2).sum(axis=0)
            for constant in (0.0, 0.5, 1.0):
                assert np.all(sse(w) <= sse(np.full_like(w, constant)) * (1 + 1e-9) + 1e-12)


# ---- expected-optimal weights ------------------------------------------------------------------

def _grey(values):
    return np.repeat(np.asarray(values, dtype=np.float64)[..., None], 3, axis=-1)


def test_expected_optimal_minimises_the_error_over_runs(rng):
    I = _grey(rng.uniform(0, 2, (5, 7)))
    a = I[None] + _grey(rng.normal(0, 0.3, (5, 5, 7)))
    b = I[None] + 0.2 + _grey(rng.normal(0, 0.1, (5, 5, 7)))
    w = expected_optimal_weights(I, a, b)
    assert w.shape == (5, 7) and np.all((0 <= w) & (w <= 1))

    def error(weights):
        return ((weights[None, :, :, None] * a + (1 - weights[None, :, :, None]) * b - I[None]) ** 2).sum(axis=(0, 3))

    for other in (np.zeros_like(w), np.full_like(w, 0.5), np.ones_like(w), np.clip(w + 0.05, 0, 1)):
        assert np.all(error(w) <= error(other) + 1e-9)


def test_expected_optimal_of_one_run_is_w_opt():
    from addon.core.blend import optimal_weights
    I, a, b = _grey([[1.0, 2.0, 0.5]]), _grey([[[2.0, 1.0, 0.0]]]), _grey([[[0.0, 3.0, 4.0]]])
    np.testing.assert_allclose(expected_optimal_weights(I, a, b), optimal_weights(I, a[0], b[0]))


def test_expected_optimal_of_undefined_pixels_is_half():
    I = _grey([[1.0, 1.0, 1.0, np.nan]])
    a = _grey([[[1.0, np.nan, 1e30, 1.0]], [[2.0, np.inf, 1e30, 1.0]]])
    b = _grey([[[1.0, 1.0, 1e30, 0.0]], [[2.0, 1.0, 1e30, 0.0]]])
    w = expected_optimal_weights(I, a, b)
    np.testing.assert_array_equal(w, [[0.5, 0.5, 0.5, 0.5]])


@pytest.mark.slow
def test_model_trained_on_the_set_records_what_it_was_trained_on(built, tmp_path):
    from addon.core.model import load_model
    root, _, dataset = built
    trainset.train_model(root, tmp_path / "model.npz", max_pixels_per_capture=256)
    model = load_model(tmp_path / "model.npz")
    assert model.metadata["scenes"] == sorted(SCENES)
    assert model.metadata["trainset"] == TINY.as_dict()
    assert (tmp_path / "model.npz").stat().st_size < 100_000


# ---- another pair: SPPM + LuxCore BDPT --------------------------------------------------------

LUX_SCENES = ("cornell_diffuse", "caustic_sphere", "glossy_metals")  # glossy_metals: a rough conductor
# One budget and one run: the pair's own plumbing (its members, the refused scene, the shared
# references) needs no more, and each SPPM render costs two iterations of 100k photons whatever its budget.
LUX = dataclasses.replace(TINY, budgets=TINY.budgets[:1], runs=1, pair="sppm+lux_bdpt")


@pytest.fixture(scope="module")
def lux_run(tmp_path_factory, built):
    """The set of the SPPM + BDPT pair built and evaluated by the bench's per-pair step, sharing
    the default pair's set (its references)."""
    root = tmp_path_factory.mktemp("trainset-lux")
    files = {name: trainset.blend_scenes()[name] for name in LUX_SCENES}
    return root, files, *_run_pair(files, root, LUX, share=[built[0]])


@pytest.mark.slow
def test_pair_set_has_the_pairs_renders_and_no_cycles(lux_run):
    root, _, _, _ = lux_run
    dataset = Dataset.open(root)
    assert dataset.scenes == sorted(SCENES) and dataset.algorithms == {"a": "sppm", "b": "lux_bdpt"}
    assert json.loads((root / "index.json").read_text())["pair"] == LUX.pair
    assert json.loads((root / "trainset.json").read_text()) == LUX.as_dict()
    for scene in SCENES:
        for run in range(LUX.runs):
            capture = dataset.load(scene, LUX.budgets[0], run)
            assert capture.a.header["algorithm"] == "sppm" and capture.b.header["algorithm"] == "lux_bdpt"
            assert capture.b.header["budget_s"] == pytest.approx(LUX.budgets[0])
            assert any(name.startswith("class.") for name in capture.a.channels)
        # The capture only exported the package: its plan of Cycles renders was empty.
        assert (root / ".work" / scene / "package" / "scene.json").is_file()
        assert json.loads((root / ".work" / scene / "cycles_plan.json").read_text()) == []
        assert all(read_exr(p).header.get("source") != "cycles" for p in _files(root / scene))


@pytest.mark.slow
def test_scene_the_pair_refuses_is_skipped_with_its_reason(lux_run):
    root, _, figures, printed = lux_run
    reasons = trainset.skipped(root)
    assert set(reasons) == {"glossy_metals"} and "rough conductor" in reasons["glossy_metals"]
    assert json.loads((root / "results" / "skipped.json").read_text()) == reasons
    assert "glossy_metals" in printed and "rough conductor" in printed
    assert not _files(root / "glossy_metals"), "no render of a refused scene"
    assert figures["loo_scenes_skipped_sppm_lux_bdpt"] == 1


@pytest.mark.slow
def test_pair_leave_one_out_gives_the_suffixed_figures(lux_run):
    root, _, figures, printed = lux_run
    assert 0 <= figures["loo_scenes_blend_lt_average_sppm_lux_bdpt"] <= 1
    assert figures["loo_median_blend_over_average_sppm_lux_bdpt"] > 0
    assert not OWN_FIGURES & set(figures), "only the default pair has the unsuffixed names"
    assert {"average", "forest", "expected_optimal"} <= _methods(root / "results")
    assert "== sppm+lux_bdpt ==" in printed and "forest relMSE" in printed


@pytest.mark.slow
def test_resuming_with_another_pair_is_refused(lux_run):
    root, files, _, _ = lux_run
    with pytest.raises(trainset.TrainsetError, match="trainset.json"):
        trainset.build(root, files, dataclasses.replace(LUX, pair="sppm+lux_mlt"))


def test_a_set_started_before_pairs_resumes_as_the_default_pair(tmp_path):
    legacy = {k: v for k, v in TINY.as_dict().items() if k != "pair"}
    (tmp_path / "trainset.json").write_text(json.dumps(legacy))
    bad = {"missing": tmp_path / "missing.blend"}
    with pytest.raises(trainset.TrainsetError, match="trainset.json"):
        trainset.build(tmp_path, bad, dataclasses.replace(TINY, pair="sppm+lux_bdpt"))
    # The default pair gets past the settings check, to the capture of the (missing) file.
    with pytest.raises(trainset.TrainsetError, match="missing.blend"):
        trainset.build(tmp_path, bad, TINY)


@pytest.mark.slow
def test_pair_set_copies_the_references_of_the_shared_set(lux_run, built):
    root, _, _, printed = lux_run
    for scene in SCENES:
        ours, theirs = root / scene / "reference.exr", built[0] / scene / "reference.exr"
        assert ours.read_bytes() == theirs.read_bytes()
    # The runs of its own members are its own renders: no other set has them.
    own = root / render_path(SCENES[0], LUX.budgets[0], 0, "b")
    assert read_exr(own).header["algorithm"] == "lux_bdpt"


def test_capture_seed_moves_the_captures_and_keeps_the_reference():
    algorithms = {"a": "cycles", "b": "sppm"}
    default = assemble.plan("s", algorithms, (1.0, 2.0), 2, 5.0, "path", 7)
    assert [step.seed for step in default] == list(range(7, 7 + 9)), "reference 7, captures 8, 9, ..."
    moved = assemble.plan("s", algorithms, (1.0, 2.0), 2, 5.0, "path", 7, capture_seed=1001)
    assert moved[0] == default[0] and [step.seed for step in moved[1:]] == list(range(1001, 1009))
    assert [step.relative for step in moved] == [step.relative for step in default]
    assert "capture_seed" not in TINY.as_dict(), "sets built before the field resume"


@pytest.mark.slow
def test_a_rebuild_with_other_captures_copies_the_references_and_renders_new_captures(built, tmp_path):
    """An independent rebuild of the set (other capture seeds, ``--share`` the first build): the
    reference is the first build's file, every capture a new render of its own seed."""
    root, files, _ = built
    scene = SCENES[0]
    config = dataclasses.replace(TINY, capture_seed=5001)
    trainset.build(tmp_path, {scene: files[scene]}, config, share=[root])
    assert (tmp_path / scene / "reference.exr").read_bytes() == (root / scene / "reference.exr").read_bytes()
    for key in ("a", "b"):
        ours = read_exr(tmp_path / render_path(scene, TINY.budgets[0], 0, key)).header
        theirs = read_exr(root / render_path(scene, TINY.budgets[0], 0, key)).header
        assert ours["seed"] >= 5001 and ours["seed"] != theirs["seed"]
    assert json.loads((tmp_path / trainset.CONFIG_FILE).read_text())["capture_seed"] == 5001


@pytest.mark.parametrize("change", ["nothing", "resolution", "seed", "package"])
def test_a_set_is_shared_only_with_the_same_settings_and_package(tmp_path, change):
    package = tmp_path / "ours" / "package"
    package.mkdir(parents=True)
    (package / "scene.json").write_text('{"camera": 1}')
    other = tmp_path / "other"
    (other / trainset.WORK / "room").mkdir(parents=True)
    shutil.copytree(package, other / trainset.WORK / "room" / "package")
    settings = TINY.as_dict()
    if change in ("resolution", "seed"):
        settings[change] += 1
    if change == "package":
        (other / trainset.WORK / "room" / "package" / "scene.json").write_text('{"camera": 2}')
    (other / trainset.CONFIG_FILE).write_text(json.dumps(settings))
    sources = trainset._share_sources([other, tmp_path / "absent"], "room", TINY, package)
    assert sources == ([other] if change == "nothing" else [])


@pytest.mark.slow
def test_capture_killed_before_filing_keeps_its_finished_cycles_renders(tmp_path):
    """A raw Cycles file with its sidecar (what a killed capture leaves) is not rendered again by the
    next capture; the same file for another seed is (the negative control)."""
    blend, work = trainset.blend_scenes()["cornell_diffuse"], tmp_path / "work"
    step = {"out": str(work / "cycles" / "r.exr"), "time_s": 0.05, "seed": 3, "guiding": False}
    trainset._capture(sys.executable, blend, work, TINY, [step])
    first = pathlib.Path(step["out"]).stat().st_mtime_ns
    trainset._capture(sys.executable, blend, work, TINY, [step])
    assert pathlib.Path(step["out"]).stat().st_mtime_ns == first
    trainset._capture(sys.executable, blend, work, TINY, [{**step, "seed": 4}])
    assert pathlib.Path(step["out"]).stat().st_mtime_ns != first
    assert json.loads(pathlib.Path(f"{step['out']}.json").read_text())["seed"] == 4
