"""Independent rebuilds of the sets (``bench/rebuilds.py``) on a tiny recipe: a rebuild renders new
captures and copies the first build's references, each build's figures are kept and not redone,
and the summary is the median and range of the builds' figures."""

import json

import pytest

from bench import rebuilds
from trainer.data import trainset
from trainer.data.dataset import render_path
from trainer.data.exr import read_exr

TINY_LOW = trainset.Config(resolution=8, budgets=(0.05, 0.1), runs=1, reference_time_s=0.1)
TINY = rebuilds.Recipe(low=TINY_LOW, high=trainset.Config(resolution=12, budgets=(0.05, 0.1), runs=1,
                                                          reference_time_s=0.1),
                       scenes=("cornell_diffuse", "caustic_sphere"), random_seeds=(), test_seeds=(1000,))


def test_summary_is_the_median_and_range_of_each_figure():
    builds = [[{"name": "x", "value": v, "unit": "u"}] for v in (3.0, 1.0, 2.0)]
    assert {f["name"]: f["value"] for f in rebuilds.summary(builds)} == \
        {"x_median": 2.0, "x_min": 1.0, "x_max": 3.0, "rebuilds": 3}


@pytest.mark.slow
def test_two_tiny_builds(tmp_path, capsys):
    result = {f["name"]: f["value"] for f in rebuilds.run(builds=2, root=tmp_path, recipe=TINY)}
    assert result["rebuilds"] == 2
    first, second = (json.loads(rebuilds.figures_file(tmp_path, k).read_text()) for k in (0, 1))
    names = {f["name"] for f in first}
    assert {"loo_scenes_blend_lt_average_256", "test_scenes_blend_lt_average"} <= names == {f["name"] for f in second}
    for name in names:
        values = [f["value"] for f in first + second if f["name"] == name]
        assert result[f"{name}_min"] == min(values) and result[f"{name}_max"] == max(values)
    for one, two in zip(rebuilds.build_dirs(tmp_path, 0), rebuilds.build_dirs(tmp_path, 1)):
        scene = "random_1000" if one.name == "testset" else "cornell_diffuse"
        assert (two / scene / "reference.exr").read_bytes() == (one / scene / "reference.exr").read_bytes()
        seeds = [read_exr(root / render_path(scene, 0.05, 0, "b")).header["seed"] for root in (one, two)]
        assert seeds[1] >= rebuilds.CAPTURE_STRIDE > seeds[0], "the rebuild's captures are its own"
    # Done builds are read back, not redone.
    stamp = rebuilds.figures_file(tmp_path, 1).stat().st_mtime_ns
    capsys.readouterr()
    rebuilds.run(builds=2, root=tmp_path, recipe=TINY)
    assert rebuilds.figures_file(tmp_path, 1).stat().st_mtime_ns == stamp
    assert "== build 1 ==" in capsys.readouterr().out
