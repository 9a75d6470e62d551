"""The feature board (``blend_files/boards/features.blend``) and ``python -m addon.bench``.

The bench's converged figures are ``make bench``'s; here: the region statistic against synthetic
runs, the board's regions (every feature the builder puts on it is there and large enough: the
committed board is the builder's), and the bench end to end at a test's size, where only the z-test
is asserted (the 1% mean check needs converged renders).
"""

import json

import numpy as np
import pytest

import bpy
from addon import bench
from blend_files import feature_board, material_board


def _runs(rng, runs, mean, shape=(32, 32)):
    """Independent runs of a noisy render of per-pixel expectation ``mean`` (H, W, 3): gamma noise
    of relative deviation 0.22, so a region mean of 256 pixels x 4 runs has a standard error of 0.7%."""
    return rng.gamma(20.0, 1 / 20, size=(runs, *shape, 3)) * mean


def test_region_agreement_finds_a_bias_and_not_noise():
    rng = np.random.default_rng(7)
    mean = np.ones((32, 32, 3)) * [0.2, 0.5, 1.0]
    mean[:, 16:] *= 3.0
    labels = np.repeat(np.arange(4, dtype=np.int32), 256).reshape(32, 32)  # four bands of 8 rows
    labels[:2] = -1  # left out
    limit = bench.z_limit(4 * 3)
    a, b = _runs(rng, 4, mean), _runs(rng, 4, mean)
    ratio, z, stderr, pixels = bench.region_agreement(a, b, labels, 4)
    # Same expectation: within the limit (family-wise false alarm 1e-3 for normal z; fixed seed).
    assert np.abs(z).max() < limit
    assert pixels.tolist() == [192, 256, 256, 256]
    np.testing.assert_allclose(ratio, 1.0, atol=6 * stderr.max())
    # 8% brighter B (about 8 standard errors of the difference): found in every region and channel,
    # and its ratio measured.
    ratio, z, stderr, _ = bench.region_agreement(a, b * 1.08, labels, 4)
    assert (z < -limit).all()
    np.testing.assert_allclose(ratio, 1 / 1.08, atol=6 * stderr.max())


def test_black_and_noise_free_regions_have_defined_figures():
    a = np.zeros((2, 8, 8, 3))
    a[:, 4:] = 0.7  # noise-free (a sky seen directly), equal in both
    b = a.copy()
    b[:, 4:] *= 1 + 1e-6  # float rounding: the relative floor keeps z small
    labels = np.repeat(np.arange(2, dtype=np.int32), 32).reshape(8, 8)
    ratio, z, _, _ = bench.region_agreement(a, b, labels, 2)
    np.testing.assert_allclose(ratio[0], 1.0)
    assert np.abs(z).max() < 0.1
    with pytest.raises(ValueError, match="at least two independent runs"):
        bench.region_agreement(a[:1], b, labels, 2)


def test_camera_variants_are_judged_by_blocks():
    labels, names = bench.block_labels(20, 28)
    assert len(names) == 2 * 3 and labels[16:].max() == -1 and labels[:, 24:].max() == -1
    assert np.bincount(labels[labels >= 0]).tolist() == [64] * 6


def test_nan_fails_the_feature():
    rows = [("x", np.array([np.nan, 1, 1]), np.zeros(3), np.zeros(3), 100)]
    figures, failed = bench.figures(rows)
    assert failed == 1


def test_the_board_has_a_region_for_every_feature():
    bpy.ops.wm.open_mainfile(filepath=str(bench.BOARD))
    scene = bpy.context.scene
    labels, names = bench.feature_labels(scene, bpy.context.evaluated_depsgraph_get())
    pixels = dict(zip(names, np.bincount(labels[labels >= 0], minlength=len(names))))
    expected = {*material_board.BOARDS, *material_board.NODE_BOARDS} - feature_board.SKIPPED
    expected |= {*feature_board.CARDS, "sun", bench.WORLD}
    expected |= {feature for feature, *_ in feature_board.LIGHTS}
    assert set(pixels) == expected, "rebuild the board: python -m blend_files.feature_board"
    assert min(pixels.values()) >= 8 * bench.MIN_PIXELS, pixels


@pytest.mark.slow
def test_the_bench_runs_the_job_on_the_board(capsys):
    """Two runs of 8 samples at 128 x 72, through the service: every feature's figures are printed
    and the z-test passes (family-wise false alarm 1e-3 for normal z; fixed seeds)."""
    code = bench.main(["--resolution", "128x72", "--samples", "8", "--camera-samples", "8", "--runs", "2",
                       "--variants", "board", "--json"])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("{")]  # not Blender's
    figures = {row["name"]: row["value"] for row in map(json.loads, lines)}
    assert code in (0, 1)  # 1: the mean check, which these few samples cannot pass
    features = {name[len("agreement_z_"):] for name in figures if name.startswith("agreement_z_")} - {"limit"}
    assert {"metal", "coat", "area_ellipse", "sun", bench.WORLD} <= features
    assert all(f"agreement_mean_ratio_{f}" in figures for f in features)
    worst = max(figures[f"agreement_z_{f}"] for f in features)
    assert worst < figures["agreement_z_limit"], figures
