"""Equal-time driver: budget held, compilation excluded and recorded, EXR written atomically."""

import argparse
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from addon.core import paths
from testing import packages as scenes
from trainer.data.exr import read_exr
from trainer.render import dispatch as render_mod
from trainer.render.equal_time import MIN_PASSES, run_for
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEADER_FIELDS = {"algorithm", "algorithm_version", "budget_s", "time_s", "compile_s", "samples", "seed", "resolution",
                 "scene", "mitsuba_version"}


@pytest.fixture(scope="module")
def cornell(tmp_path_factory):
    return scenes.write(tmp_path_factory.mktemp("eq") / "cornell", scenes.cornell, res=16)


@pytest.mark.slow
def test_one_second_budget_is_held_and_recorded(cornell, tmp_path):
    calls = []
    out = tmp_path / "path.exr"
    header = render_mod.render(cornell, "path", 1.0, 3, out, spp_per_pass=4,
                               progress=lambda *a: calls.append(a))
    assert abs(header["time_s"] - 1.0) <= 0.1
    assert header["compile_s"] >= 0.0 and header["samples"] % 4 == 0 and header["samples"] > 0
    # From the second pass on the compilation estimate is fixed and the time spent only grows.
    spent = [c[0] for c in calls[1:]]
    assert spent == sorted(spent) and calls[-1][2] == header["samples"]
    image = read_exr(out)
    assert HEADER_FIELDS <= set(image.header)
    assert image.header["algorithm"] == "path" and image.header["resolution"] == "16x16"
    assert image.header["samples"] == header["samples"]
    assert image.size == (16, 16)
    rgb = np.stack([image.channels[c] for c in "RGB"], -1)
    classes = sum(np.stack([image.channels[f"{paths.CLASS_PREFIX}{n}.{c}"] for c in "RGB"], -1)
                  for n in {k.split(".")[1] for k in image.channels if k.startswith("class.")})
    np.testing.assert_allclose(classes, rgb, rtol=1e-5, atol=1e-6)
    assert {f"variance.{c}" for c in "RGB"} <= set(image.channels)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["path.exr"]


def test_short_budget_renders_min_passes_and_cached_kernels_cost_no_compile(cornell):
    run_for(TaggedPath(load_scene(cornell), 0, spp_per_pass=4), 0.05)
    algo = TaggedPath(load_scene(cornell), 0, spp_per_pass=4)   # the same seed: the same classes, kernels
    spent, compile_s = run_for(algo, 0.05)
    # Every kernel of the second render is in Dr.Jit's memory: nothing is compiled afresh.
    assert algo.accumulator.passes >= MIN_PASSES and spent > 0.0 and compile_s == 0.0


_FRESH_COMPILE = """
import sys
from trainer.render.equal_time import CompileClock, run_for
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath
clock = CompileClock()
print(run_for(TaggedPath(load_scene(sys.argv[1]), 0, spp_per_pass=4), 0.05, clock=clock)[1])
"""


def test_compile_s_is_the_kernels_compiled_afresh(cornell, tmp_path):
    """An empty Dr.Jit cache (a new $HOME) compiles every kernel, and the clock sees it.  (Whether a
    second process finds them on disk varies from run to run, so that is not asserted; the
    in-memory cache is, above.)"""
    env = dict(os.environ, HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-c", _FRESH_COMPILE, str(cornell)], env=env, check=True,
                          capture_output=True, text=True)
    assert float(done.stdout.split()[-1]) > 0.05


@pytest.mark.parametrize("algorithm,options,per_pass", [("path", {"spp_per_pass": 4}, 4),
                                                        ("sppm", {"photons_per_iter": 2000}, 1)])
def test_fixed_work_renders_the_same_image_every_time(algorithm, options, per_pass, cornell, tmp_path):
    """``passes`` instead of a budget: the same samples, so the same image, on any machine."""
    images, calls = [], []
    for k in range(2):
        header = render_mod.render(cornell, algorithm, None, 5, tmp_path / f"{k}.exr", passes=3,
                                   progress=lambda *a: calls.append(a), **options)
        assert header["budget_passes"] == 3 and "budget_s" not in header
        assert header["samples"] == 3 * per_pass and header["compile_s"] == 0.0
        images.append(read_exr(tmp_path / f"{k}.exr").channels)
    assert [c[2] for c in calls] == 2 * [per_pass, 2 * per_pass, 3 * per_pass]   # after every pass
    assert all(c[1] is None for c in calls)
    assert images[0].keys() == images[1].keys()
    for name in images[0]:
        np.testing.assert_array_equal(images[0][name], images[1][name], err_msg=name)
    with pytest.raises(ValueError, match="not both or neither"):
        render_mod.render(cornell, algorithm, 1.0, 5, tmp_path / "x.exr", passes=3, **options)
    with pytest.raises(ValueError, match="passes must be >= 1"):
        render_mod.render(cornell, algorithm, None, 5, tmp_path / "x.exr", passes=0, **options)
    assert not (tmp_path / "x.exr").exists()


def test_render_cli_writes_the_file(cornell, tmp_path):
    args = argparse.Namespace(scene=cornell, algorithm="path", time=0.2, seed=1,
                              out=tmp_path / "cli.exr", spp_per_pass=2)
    assert render_mod.render_cli(args) == 0
    assert read_exr(tmp_path / "cli.exr").header["seed"] == 1


def test_bad_requests_fail_before_rendering(cornell, tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm 'bdpt'"):
        render_mod.render(cornell, "bdpt", 1.0, 0, tmp_path / "x.exr")
    with pytest.raises(ValueError, match="time budget"):
        render_mod.render(cornell, "path", 0.0, 0, tmp_path / "x.exr")
    assert not list(tmp_path.iterdir())


def test_sppm_is_registered_lazily():
    import sys
    cls = render_mod.algorithm_class("sppm")
    assert cls.name == "sppm" and "trainer.render.mitsuba.sppm" in sys.modules
