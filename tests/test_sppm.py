"""SPPM (trainer/mitsuba/sppm.py) against path tracing, on real Mitsuba renders of tiny scene packages.

Convergence is judged against the noise of independent runs: the image is cut into 4x4 blocks,
each block's mean over ``RUNS`` SPPM runs is compared with its mean over ``RUNS`` renders of the
tagged path tracer (``trainer/mitsuba/tagged_path.py``), and the difference is expressed in standard errors from both run-to-run spreads (Welch's
t statistic), with SPPM's density-estimation bias allowed for as ``BIAS`` of the block mean.  The path tracer needs the spread too: on the mirror scene its caustic-lit blocks stay
noisy at thousands of samples.  Seeds are fixed, so every test is deterministic.
"""

import numpy as np
import pytest

import mitsuba as mi

import scenes
from addon.core import paths
from trainer.mitsuba.scene import load_scene
from trainer.mitsuba.sppm import SPPM, combined_class_id
from trainer.mitsuba.tagged_path import TaggedPath

RES = 16
RUNS = 6
ITERATIONS = 8
PHOTONS = 20_000
REFERENCE_SPP = 512  # per path-traced run
BLOCKS = 4
# SPPM is consistent, not unbiased: at a radius of 0.5% of the scene diagonal, photons leaking
# around corners and discs cut by edges shift blocks by up to ~2% (measured on the Cornell box).
BIAS = 0.02
# For t with 5 degrees of freedom, E[t^2] = 5/3 and P(|t| > 6) ~ 2e-3: the bounds leave room for
# that spread and fail on any real error (a missing cosine, a photon power 10% off, a lost class).
MAX_MEAN_T2 = 4.0
MAX_ABS_T = 6.0


def _rgb(channels):
    return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float64)


def _blocks(image):
    """Means of BLOCKS x BLOCKS tiles of the luminance-ish channel sum."""
    h = image.shape[0] // BLOCKS
    return image.sum(-1).reshape(BLOCKS, h, BLOCKS, h).mean(axis=(1, 3))


def _classes(channels):
    """Class name -> H x W x 3 image."""
    names = {k[len(paths.CLASS_PREFIX):-2] for k in channels if k.startswith(paths.CLASS_PREFIX)}
    return {n: np.stack([channels[paths.class_channel(n, c)] for c in "RGB"], -1) for n in names}


def _sppm(loaded, seed, iterations=ITERATIONS, **options):
    sppm = SPPM(loaded, seed, photons_per_iter=PHOTONS, **options)
    for _ in range(iterations):
        sppm.step()
    return sppm


def _mean_and_se(images):
    blocks = np.array([_blocks(image) for image in images])
    return blocks.mean(axis=0), blocks.std(axis=0, ddof=1) / np.sqrt(len(images))


def _t_statistics(runs, references):
    """Welch's t per lit block: SPPM runs (channel dicts) against path-traced runs (H x W x 3)."""
    mean, se = _mean_and_se([_rgb(r) for r in runs])
    ref, ref_se = _mean_and_se(references)
    scale = max(ref.max(), mean.max())
    lit = (ref > 1e-4 * scale) | (mean > 1e-4 * scale)
    noise = np.sqrt(se ** 2 + ref_se ** 2 + (BIAS * ref) ** 2)
    return ((mean - ref) / np.maximum(noise, 1e-6 * scale))[lit]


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
            for seed in range(RUNS):
                tracer = TaggedPath(loaded_scenes(name), 1000 + seed, spp_per_pass=REFERENCE_SPP)
                tracer.step()
                runs.append(tracer.result())
            cache[name] = runs
        return cache[name]
    return get


@pytest.fixture(scope="module")
def reference(tagged_runs):
    return lambda name: [_rgb(run) for run in tagged_runs(name)]


# diffuse box; glass caustic; mirror-lit wall; point light + world + GGX metal; emitter in glass;
# two lights of unequal power; a rotated envmap through a glazed window (Mitsuba's envmap photon
# disk was tilted by the rotation: 4x too bright, block t up to 30 before the fix)
CONVERGENCE_SCENES = ["cornell", "glass_caustic", "mirror_wall", "rough_metal", "enclosed_emitter",
                      "two_lights", "sky_room"]


@pytest.mark.slow
@pytest.mark.parametrize("name", CONVERGENCE_SCENES)
def test_converges_to_tagged_path_tracing(name, sppm_runs, reference):
    t = _t_statistics(sppm_runs(name), reference(name))
    assert len(t) >= 4, f"{name}: too few lit blocks to compare"
    assert np.mean(t ** 2) <= MAX_MEAN_T2, f"{name}: block t statistics {np.round(t, 2)}"
    assert np.abs(t).max() <= MAX_ABS_T, f"{name}: block t statistics {np.round(t, 2)}"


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
        noise = np.sqrt((mine.var(ddof=1) + theirs[n].var(ddof=1)) / RUNS
                        + (BIAS * theirs[n].mean()) ** 2)
        t = (mine.mean() - theirs[n].mean()) / noise
        assert abs(t) <= MAX_ABS_T, f"{name} {n}: share {mine.mean() / total:.4f} vs " \
                                    f"{theirs[n].mean() / total:.4f} (t = {t:.2f})"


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


@pytest.fixture(scope="module")
def scaled_runs(loaded_scenes):
    cache = {}

    def get(scale):
        if scale not in cache:
            loaded = loaded_scenes("cornell", scale=scale)
            cache[scale] = [_sppm(loaded, seed).result() for seed in range(RUNS)]
        return cache[scale]
    return get


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e3], ids=["mm", "cm", "km"])
def test_scale_does_not_change_the_image(scale, scaled_runs, reference):
    """An area-lit scene scaled by s renders the same image: the loader brings every scene to
    unit size (Mitsuba's absolute ray offsets once moved light around a mm box's corners)."""
    t = _t_statistics(scaled_runs(scale), reference("cornell"))
    assert np.mean(t ** 2) <= MAX_MEAN_T2, f"scale {scale}: block t statistics {np.round(t, 2)}"
    assert np.abs(t).max() <= MAX_ABS_T, f"scale {scale}: block t statistics {np.round(t, 2)}"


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


def test_later_iterations_compile_no_kernel(loaded_scenes, capfd):
    """Seeds and grid constants are opaque: iteration 3 reuses the kernels of iterations 1-2."""
    import drjit as dr
    sppm = _sppm(loaded_scenes("glass_caustic"), 11, iterations=2)
    capfd.readouterr()
    level = dr.log_level()
    dr.set_log_level(dr.LogLevel.Debug)
    try:
        sppm.step()
    finally:
        dr.set_log_level(level)
    captured = capfd.readouterr()
    log = captured.out + captured.err
    assert "launching" in log  # the log was captured at all
    assert "cache miss" not in log


def test_radius_shrinks_where_photons_arrive(loaded_scenes):
    sppm = _sppm(loaded_scenes("cornell"), 0, iterations=2)
    first = sppm.radius.copy()
    sppm.step()
    assert sppm.radius.shape == (RES, RES)
    assert np.all(sppm.radius <= first) and np.any(sppm.radius < first)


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
