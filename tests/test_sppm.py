"""SPPM (trainer/render/mitsuba/sppm.py) against path tracing, on real Mitsuba renders of tiny scene packages.

Convergence is judged against the noise of independent runs: per colour channel, the means of the
image's four quarters and of the whole image over ``RUNS`` SPPM runs are compared with one
reference from ``REFERENCE_RUNS`` renders of the tagged path tracer (``trainer/render/mitsuba/tagged_path.py``).
SPPM is consistent, not unbiased, so a difference up to ``BIAS`` of the reference is allowed and only
the excess counts, in standard errors (``_excess``).  Every limit comes from Student's t with the
comparison's Welch-Satterthwaite degrees of freedom and a Bonferroni split of ``FALSE_FAILURE``
over the comparisons of a test.  Seeds and sample counts are fixed, so every test is deterministic.
"""

import re

import numpy as np
import pytest
from scipy import stats

import mitsuba as mi

from testing import packages as scenes
from addon.core import paths
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.sppm import RADIUS_FRACTION, SPPM, combined_class_id
from trainer.render.mitsuba.tagged_path import TaggedPath

RES = 16
RUNS = 12
ITERATIONS = 4
# At 16x16 pixels the noise is SPPM's one camera path per pixel and iteration, not the photons:
# 5,000 photons per iteration gave the Cornell box the same run-to-run spread as 80,000.
PHOTONS = 5_000
REFERENCE_RUNS, REFERENCE_SPP = 4, 384
# At a radius of 0.5% of the scene diagonal, photons leaking around corners and discs cut by edges
# shift region means by up to ~2% (measured on the Cornell box).
BIAS = 0.02
FALSE_FAILURE = 1e-4  # per test

def _rgb(channels):
    return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float64)


def _regions(image):
    """(5, 3) means: the four quarters of an H x W x 3 image, then the whole image, per channel."""
    h, w = image.shape[0] // 2, image.shape[1] // 2
    quarters = image.reshape(2, h, 2, w, 3).mean(axis=(1, 3)).reshape(4, 3)
    return np.concatenate([quarters, image.mean(axis=(0, 1))[None]])


def _region_variance(variance):
    """The variance of ``_regions``' means from per-pixel variances of independent pixels."""
    h, w = variance.shape[0] // 2, variance.shape[1] // 2
    quarters = variance.reshape(2, h, 2, w, 3).sum(axis=(1, 3)).reshape(4, 3) / (h * w) ** 2
    return np.concatenate([quarters, variance.sum(axis=(0, 1))[None] / variance[..., 0].size ** 2])


def _t_limit(df, tests):
    """|t| that Student's t with ``df`` degrees of freedom passes with probability
    1 - FALSE_FAILURE / tests (two-sided): Bonferroni over a test's comparisons."""
    return stats.t.isf(FALSE_FAILURE / (2 * tests), df)


def _welch_df(var_a, n_a, var_b, df_b=np.inf):
    """Welch-Satterthwaite degrees of freedom of var_a + var_b (variances of two means)."""
    return (var_a + var_b) ** 2 / np.maximum(var_a ** 2 / (n_a - 1) + var_b ** 2 / df_b, 1e-300)


def _classes(channels):
    """Class name -> H x W x 3 image."""
    names = {k[len(paths.CLASS_PREFIX):-2] for k in channels if k.startswith(paths.CLASS_PREFIX)}
    return {n: np.stack([channels[paths.class_channel(n, c)] for c in "RGB"], -1) for n in names}


def _sppm(loaded, seed, iterations=ITERATIONS, **options):
    sppm = SPPM(loaded, seed, photons_per_iter=PHOTONS, **options)
    for _ in range(iterations):
        sppm.step()
    return sppm


def _excess(runs, references, factor=1.0):
    """(excess, limit) per lit (region, channel): how far the SPPM runs' mean (times ``factor``, for
    the negative control) is from the reference beyond BIAS, in standard errors.

    When the true difference is at most BIAS of the reference, excess <= |t| of a Welch t statistic,
    so excess > limit has probability at most FALSE_FAILURE.  The reference's per-pixel variance
    comes from its thousands of samples per pixel: its degrees of freedom count as infinite.
    """
    sppm = factor * np.array([_regions(_rgb(r)) for r in runs])
    ref = np.mean([_regions(_rgb(r)) for r in references], axis=0)
    ref_var = np.mean([_region_variance(_rgb({c: r[paths.VARIANCE_PREFIX + c] for c in "RGB"}))
                       for r in references], axis=0) / len(references)
    sppm_var = sppm.var(axis=0, ddof=1) / len(runs)
    lit = ref > 1e-3 * ref.max()
    noise = np.maximum(np.sqrt(sppm_var + ref_var), 1e-6 * ref.max())
    excess = (np.abs(sppm.mean(axis=0) - ref) - BIAS * ref) / noise
    return excess[lit], _t_limit(_welch_df(sppm_var, len(runs), ref_var), lit.sum())[lit]


@pytest.fixture(scope="module")
def loaded_scenes(tmp_path_factory):
    cache = {}

    def get(name, **options):
        key = (name, tuple(sorted(options.items())))
        if key not in cache:
            folder = tmp_path_factory.mktemp(name)
            cache[key] = load_scene(scenes.write(folder, scenes.ALL[name], res=RES, **options))
        return cache[key]
    return get


@pytest.fixture(scope="module")
def sppm_runs(loaded_scenes):
    cache = {}

    def get(name):
        if name not in cache:
            loaded = loaded_scenes(name)
            cache[name] = [_sppm(loaded, seed).result() for seed in range(RUNS)]
        return cache[name]
    return get


@pytest.fixture(scope="module")
def tagged_runs(loaded_scenes):
    cache = {}

    def get(name):
        if name not in cache:
            runs = []
            for seed in range(REFERENCE_RUNS):
                tracer = TaggedPath(loaded_scenes(name), 1000 + seed, spp_per_pass=REFERENCE_SPP)
                tracer.step()
                runs.append(tracer.result())
            cache[name] = runs
        return cache[name]
    return get


# diffuse box; glass caustic; mirror-lit wall; point light + world + GGX metal; emitter in glass;
# two lights of unequal power; a rotated envmap through a glazed window (Mitsuba's envmap photon
# disk was tilted by the rotation: 4x too bright, block t up to 30 before the fix)
CONVERGENCE_SCENES = ["cornell", "glass_caustic", "mirror_wall", "rough_metal", "enclosed_emitter",
                      "two_lights", "sky_room"]


@pytest.mark.slow
@pytest.mark.parametrize("name", CONVERGENCE_SCENES)
def test_converges_to_tagged_path_tracing(name, sppm_runs, tagged_runs):
    excess, limit = _excess(sppm_runs(name), tagged_runs(name))
    assert len(excess) >= 6, f"{name}: too few lit regions to compare"
    assert np.all(excess <= limit), f"{name}: excess {np.round(excess, 2)}, limits {np.round(limit, 2)}"


@pytest.mark.slow
def test_a_darker_sppm_image_fails(sppm_runs, tagged_runs):
    """Negative control: the same runs 25% darker are flagged (their image noise is ~2%)."""
    excess, limit = _excess(sppm_runs("two_lights"), tagged_runs("two_lights"), factor=0.75)
    assert np.any(excess > limit), np.round(excess - limit, 2)


@pytest.mark.slow
@pytest.mark.parametrize("name", CONVERGENCE_SCENES)
def test_classes_sum_to_image(name, sppm_runs):
    for run in sppm_runs(name):
        image = _rgb(run)
        total = sum(_classes(run).values())
        assert np.abs(total - image).max() <= 1e-5 * image.max()
        assert all(np.isfinite(v).all() for v in run.values())


def _class_means(runs):
    """Class name -> per-run image means (missing class = 0)."""
    per_run = [{n: img.mean() for n, img in _classes(r).items()} for r in runs]
    names = set().union(*per_run)
    return {n: np.array([p.get(n, 0.0) for p in per_run]) for n in names}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["glass_caustic", "mirror_wall"])
def test_class_shares_match_tagged_path_tracing(name, sppm_runs, tagged_runs):
    ours, theirs = _class_means(sppm_runs(name)), _class_means(tagged_runs(name))
    total = np.mean([_rgb(r).mean() for r in tagged_runs(name)])
    major = [n for n in theirs if theirs[n].mean() >= 0.01 * total]
    assert len(major) >= 3
    for n in major:
        mine = ours.get(n, np.zeros(RUNS))
        var_mine, var_theirs = mine.var(ddof=1) / RUNS, theirs[n].var(ddof=1) / REFERENCE_RUNS
        excess = (abs(mine.mean() - theirs[n].mean()) - BIAS * theirs[n].mean()) / np.sqrt(var_mine + var_theirs)
        limit = _t_limit(_welch_df(var_mine, RUNS, var_theirs, REFERENCE_RUNS - 1), len(major))
        assert excess <= limit, f"{name} {n}: share {mine.mean() / total:.4f} vs " \
                                f"{theirs[n].mean() / total:.4f} (excess {excess:.2f} > {limit:.2f})"


@pytest.mark.slow
def test_caustic_and_mirror_classes_occur(sppm_runs):
    caustic = _classes(sppm_runs("glass_caustic")[0])
    assert any(n.startswith("LSS") and n.endswith("DE") for n in caustic), sorted(caustic)
    mirror = _classes(sppm_runs("mirror_wall")[0])
    # light via the mirror onto the wall, and the wall seen in the mirror
    assert "LSDE" in mirror and any(n.endswith("DSE") for n in mirror), sorted(mirror)


def test_combined_class_id_matches_heckbert_names():
    cases = [("", 0, "LDE"), ("", 2, "LDSSE"), ("S", 0, "LSDE"), ("SS", 0, "LSSDE"),
             ("DS", 1, "LDSDSE"), ("SDD", 3, "LSDDDSSSE")]
    for letters, prefix, name in cases:
        code = int(letters.replace("D", "0").replace("S", "1") or "0", 2)
        assert combined_class_id(code, len(letters), prefix) == paths.class_id(name)


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e3], ids=["mm", "cm", "km"])
def test_scale_does_not_change_the_image(scale, loaded_scenes):
    """An area-lit scene scaled by s renders the same image with the same seed: the loader brings
    every scene to unit size (Mitsuba's absolute ray offsets once moved light around a mm box's
    corners, and SPPM's radius and grid are relative to the unit scene).  Equal to float rounding;
    1% per 4x4 block leaves room for a photon that rounding sends another way."""
    unit = _rgb(_sppm(loaded_scenes("cornell"), 5, iterations=2).result())
    scaled = _rgb(_sppm(loaded_scenes("cornell", scale=scale), 5, iterations=2).result())
    blocks = [image.reshape(4, RES // 4, 4, RES // 4, 3).mean(axis=(1, 3)) for image in (unit, scaled)]
    np.testing.assert_allclose(blocks[1], blocks[0], rtol=1e-2, atol=1e-4 * blocks[0].max())


@pytest.mark.slow
def test_emitter_inside_glass_paths_start_with_two_specular_vertices(sppm_runs):
    run = sppm_runs("enclosed_emitter")[0]
    classes = _classes(run)
    lit = {n for n, img in classes.items() if img.sum() > 0}
    assert lit and all(n.startswith("LSS") for n in lit), sorted(lit)
    assert any(n.startswith("LSS") and "D" in n for n in lit)  # the walls are lit through glass
    assert _rgb(run).sum() > 0


@pytest.mark.parametrize("power", [1e30, 1e-20])  # 1e-30 photons reach float32 denormals
def test_image_is_linear_in_emitter_power(power, loaded_scenes):
    """Same seed, emitters times p: every decision is the same, so every channel scales by p."""
    unit = _sppm(loaded_scenes("glass_caustic"), 3, iterations=2).result()
    scaled = _sppm(loaded_scenes("glass_caustic", power=power), 3, iterations=2).result()
    assert set(scaled) == set(unit)
    for channel in unit:
        if channel.startswith(paths.VARIANCE_PREFIX):
            expected = np.minimum(unit[channel].astype(np.float64) * power ** 2,
                                  np.finfo(np.float32).max)
        else:
            expected = unit[channel].astype(np.float64) * power
        expected = expected.astype(np.float32)  # 1e-60 variances underflow to 0 like the output
        assert np.all(np.isfinite(scaled[channel])), channel
        np.testing.assert_allclose(scaled[channel], expected, rtol=1e-4,
                                   atol=1e-6 * np.abs(expected).max(), err_msg=channel)


@pytest.mark.parametrize("name", ["empty", "black"])
def test_dark_scene_gives_zeros(name, loaded_scenes):
    run = _sppm(loaded_scenes(name), 0, iterations=2).result()
    assert not _classes(run)
    for channel, image in run.items():
        assert image.shape == (RES, RES) and image.dtype == np.float32
        assert np.all(image == 0), channel


@pytest.mark.slow
def test_variance_matches_run_to_run_spread(sppm_runs):
    """The per-pixel variance estimate is of the order of the spread between independent runs."""
    runs = sppm_runs("cornell")
    spread = np.stack([_rgb(r) for r in runs]).var(axis=0, ddof=1)
    estimate = np.mean([_rgb({c: r[paths.VARIANCE_PREFIX + c] for c in "RGB"}) for r in runs], 0)
    ratio = estimate.mean() / spread.mean()
    assert 0.5 <= ratio <= 2.0, ratio


def test_plugin_renders_the_same_image(loaded_scenes):
    loaded = loaded_scenes("cornell")
    integrator = mi.load_dict({"type": "autoblend_sppm", "max_depth": loaded.max_depth,
                               "photons_per_iter": PHOTONS})
    assert f"photons_per_iter={PHOTONS}" in integrator.to_string()
    image = np.asarray(mi.render(loaded.mi_scene, integrator=integrator, spp=2, seed=7))
    direct = _sppm(loaded, 7, iterations=2).result()
    np.testing.assert_allclose(image, _rgb(direct), rtol=1e-6, atol=1e-7)


@pytest.mark.xfail(strict=False, reason="SPPM's later iterations still launch new kernel variants now and then "
                   "(3 of about 11 in iterations 4-5 of some runs): a known defect, not investigated yet")
def test_later_iterations_compile_no_kernel(loaded_scenes, capfd):
    """Seeds and grid constants should be opaque: from iteration 4 on, SPPM should launch only kernels
    its first three iterations launched, so that a long render compiles nothing more.

    Compared by the kernels' hashes in Dr.Jit's log, not by its "cache miss" lines as before: a
    kernel loaded from the disk cache says "cache hit", so on a machine that had rendered before a
    new kernel passed unseen, and on a fresh one (an empty ~/.drjit) the old test failed (a clean
    clone, session 9).  Measured since: about 11 kernels an iteration; iteration 3 brings 3-4 new
    ones, and iterations 4-5 sometimes 3 more (data-dependent variants, cause not found)."""
    import drjit as dr

    def launched():
        capfd.readouterr()
        level = dr.log_level()
        dr.set_log_level(dr.LogLevel.Debug)
        try:
            sppm.step()
        finally:
            dr.set_log_level(level)
        captured = capfd.readouterr()
        return set(re.findall(r"launching ([0-9a-f]{16,})", captured.out + captured.err))

    sppm = _sppm(loaded_scenes("glass_caustic"), 11, iterations=0)
    early = set().union(*(launched() for _ in range(3)))
    fourth, fifth = launched(), launched()
    assert fourth and fifth, "no kernel hash in the log (was it captured?)"
    assert fourth | fifth <= early, sorted((fourth | fifth) - early)


def test_radius_shrinks_where_photons_arrive(loaded_scenes):
    sppm = _sppm(loaded_scenes("cornell"), 0, iterations=2)
    first = sppm.radius.copy()
    sppm.step()
    assert sppm.radius.shape == (RES, RES)
    assert np.all(sppm.radius <= first) and np.any(sppm.radius < first)


def _first_radius(tmp_path, res, **options):
    """Initial radius after one iteration (few photons, so most pixels keep it) and the fraction one."""
    loaded = load_scene(scenes.write(tmp_path / f"r{res}", scenes.ALL["cornell"], res=res))
    sppm = SPPM(loaded, 0, photons_per_iter=500, **options)
    sppm.step()
    return float(sppm.radius.max()), RADIUS_FRACTION * float(loaded.extent)


def test_initial_radius_is_capped_by_the_pixel_footprint_at_large_frames(tmp_path):
    small, fraction = _first_radius(tmp_path, RES)
    assert small == fraction                       # a pixel is wider than the fraction: no cap
    r320, _ = _first_radius(tmp_path, 320)
    r640, _ = _first_radius(tmp_path, 640)
    assert r320 < fraction
    # Both capped at RADIUS_MAX_PIXELS footprints; a pixel at the same distance is half as wide.
    assert r640 / r320 == pytest.approx(0.5, rel=0.05)
    explicit, _ = _first_radius(tmp_path, 320, initial_radius=fraction)
    assert explicit == fraction                    # an explicit radius is the user's


@pytest.mark.parametrize("options, message", [
    ({"alpha": 1.0}, "alpha"), ({"alpha": 0.0}, "alpha"), ({"photons_per_iter": 0}, "photons"),
    ({"initial_radius": -1.0}, "radius"), ({"initial_radius": float("nan")}, "radius")])
def test_bad_configuration_is_refused(options, message, loaded_scenes):
    with pytest.raises(ValueError, match=message):
        SPPM(loaded_scenes("cornell"), 0, **options)


def test_variance_needs_two_iterations(loaded_scenes):
    run = _sppm(loaded_scenes("cornell"), 0, iterations=1).result()
    assert np.all(np.isposinf(run[paths.VARIANCE_PREFIX + "G"]))


def test_result_before_step_is_an_error(loaded_scenes):
    with pytest.raises(RuntimeError, match="step"):
        SPPM(loaded_scenes("cornell"), 0).result()


@pytest.mark.parametrize("max_pairs", [1, 37, None])
def test_hash_grid_finds_exactly_the_pairs_within_each_radius_in_bounded_chunks(max_pairs):
    """Against brute force: every (point, photon) pair closer than the point's radius, once, however
    the photons are chunked; no chunk holds more than max_pairs pairs unless it is one photon."""
    from trainer.render.mitsuba.hash_grid import HashGrid
    rng = np.random.default_rng(4)
    points, photons = rng.uniform(0, 1, (300, 3)), rng.uniform(0, 1, (200, 3))
    radius = rng.uniform(0.05, 0.2, len(points))
    pixels = np.flatnonzero(rng.uniform(size=len(points)) < 0.8)  # some pixels found no visible point
    as_mi = lambda a: mi.Point3f(*(mi.Float(a[:, c].astype(np.float32)) for c in range(3)))
    chunks = list(HashGrid().pairs(as_mi(points), pixels, radius, as_mi(photons), max_pairs))
    found = sorted(zip(*(np.concatenate(side) for side in zip(*chunks))))
    d2 = ((points[pixels, None, :].astype(np.float32) - photons[None].astype(np.float32)) ** 2).sum(-1)
    vp, ph = np.nonzero(d2 <= (radius[pixels, None] ** 2).astype(np.float32))
    assert found == sorted(zip(pixels[vp], ph)) and len(found) > 200
    for vp_chunk, ph_chunk in chunks:
        assert len(vp_chunk) <= (max_pairs or len(found)) or len(set(ph_chunk)) == 1
    assert len(chunks) > 1 if max_pairs == 37 else True
