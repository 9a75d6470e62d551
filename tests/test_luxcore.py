"""LuxCore backend: per-pixel agreement with Mitsuba's tagged path tracer, budgets, headers, errors.

Agreement is a z-test per pixel and channel: ``z = (lux - mitsuba) / sqrt(var_lux + var_mitsuba)``
with both variances from the renders themselves (LuxCore: the spread of 16 independent chunks, 15
degrees of freedom; Mitsuba: its per-sample variance over 2048-6144 samples).  Every render is a fixed
amount of work (samples per pixel, seeds), never a time budget, so the statistics are the same on a
quiet and on a loaded machine; only ``test_time_budget_is_kept`` renders for a time.  Agreeing
renders give mean z^2 ~ 1 (t_15: 1.15) and a bounded max |z|; the same images moved by one row
(LuxCore's uncorrected camera offset) or one column, or made ``DARKER``, must fail the same test.
"""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from testing import packages as scenes
from addon.core import scene_package as sp
from trainer.data.exr import read_exr, rgb
from trainer.render.luxcore import render as lux
from trainer.render.luxcore.scene import convert, luxcore_fov, screen_window
from trainer.render.dispatch import render as render_any

RES = 16
# algorithm -> (samples per pixel per chunk, chunks): a fixed amount of work, so that every machine,
# loaded or not, sees the same statistics (LuxCore halts at batch.haltspp; it overshoots by a few
# samples, which only lowers the noise).  The spread of 16 independent chunks gives each pixel's
# variance with 15 degrees of freedom.
RUNS = {"lux_bdpt": (32, 16), "lux_mlt": (16, 16), "lux_vcm": (16, 16)}
# Consistent or normalised engines leave a bias that fixed work keeps fixed while the noise shrinks,
# so "within the noise" alone would not be a property of the engine.  Their z-tests allow a relative
# bias of this much as one more standard deviation, (b * reference)^2; the 5% darker control still
# has to fail.  Vertex merging: its merge radius (+0.3% +- 0.1% image mean measured on the Cornell box,
# mean z^2 2.9 on the edge card without the allowance).  Metropolis: each chunk normalises its image by
# its own running mean-luminance estimate, still in LuxCore's warm-up at these chunk sizes
# (docs/luxcore.md): image mean +0.6% to +3.3% over 9 renders of 16-256 spp per chunk.
BIAS_ALLOWANCE = {"lux_vcm": 0.01, "lux_mlt": 0.05}
MLT_BIAS_BOUND = 0.15
# Reference passes of 256 spp per scene: 6144 spp for the glass caustic, whose skewed samples need
# many; 2048 elsewhere (still 4x the samples of the LuxCore side, whose 16 chunks cost the time).
MITSUBA_PASSES, MITSUBA_SPP = {"cornell": 8, "edge": 8, "glass_caustic": 24}, 256
DARKER = 0.95
# How far past its time budget a render may stop, on a machine whose cores are busy with other
# work: LuxCore's halt check (~0.03 s) and our 5 ms polling per chunk; vertex merging stops only at
# the end of a pass, and its first pass in a session takes 0.2-0.45 s on a quiet machine, about
# twice that with both cores busy (1 s in 2 chunks took 1.57 s there), so it may overrun by about two
# such passes.  The overrun so far is taken off the later chunks (lux.halt_time).
TIMED_S, TIMED_CHUNKS = 1.0, 4
OVERRUN_S = {"lux_bdpt": 0.5, "lux_mlt": 0.5, "lux_vcm": 2.0}
HEADER = ("algorithm", "time_s", "render_time", "compile_s", "samples", "seed",
          "resolution", "scene", "luxcore_version")


def edge(res=RES, fx=0.3, fy=0.6):
    """A lit white card whose left and top edges cut pixels at fractions ``fx`` and ``fy``."""
    half = 3.6 * np.tan(np.radians(20.0))
    px = 2 * half / res
    x0, y1 = -half + (res // 2 + fx) * px, half - (res // 2 + fy) * px
    x1, y0 = 3.0, -3.0
    meshes = {"Card": scenes.quad(((x0 + x1) / 2, (y0 + y1) / 2, 0), ((x1 - x0) / 2, 0, 0),
                                  (0, (y1 - y0) / 2, 0))}
    light = sp.Light("area", "Key", to_world=scenes.translate(0.0, 0.0, 2.0), shape="rectangle",
                     size=(0.4, 0.4), radiance=(20.0, 20.0, 20.0))
    return sp.ScenePackage(scenes.camera(res), {"White": sp.Material("diffuse", (0.8, 0.8, 0.8))},
                           [sp.Shape("Card", sp.mesh_path("Card"), "White")], [light], None, 4), meshes


def caustic(res=RES):
    """The glass sphere under the 0.5 light: a path-traced reference converges in seconds."""
    return scenes.glass_caustic(res, light_size=0.5)


SCENES = {"cornell": scenes.cornell, "edge": edge, "glass_caustic": caustic}


@pytest.fixture(scope="module")
def packages(tmp_path_factory):
    root = tmp_path_factory.mktemp("lux")
    return {name: scenes.write(root / name, builder, res=RES) for name, builder in SCENES.items()}


@pytest.fixture(scope="module")
def reference(packages):
    """scene -> Mitsuba tagged path tracing of it, (image, variance), rendered on first use."""
    cache = {}

    def get(name):
        if name not in cache:
            exr = packages[name].parent / f"{name}_mitsuba.exr"
            render_any(packages[name], "path", None, 7, exr, passes=MITSUBA_PASSES[name], spp_per_pass=MITSUBA_SPP)
            image = read_exr(exr)
            cache[name] = rgb(image), rgb(image, "variance.")
        return cache[name]
    return get


@pytest.fixture(scope="module")
def lux_renders(packages):
    """(algorithm, scene) -> (image, variance, header, channel names), rendered on first use."""
    cache = {}

    def get(algorithm, name):
        if (algorithm, name) not in cache:
            exr = packages[name].parent / f"{name}_{algorithm}.exr"
            spp, chunks = RUNS[algorithm]
            threads = lux.THREADS
            # One thread for Metropolis: its chains share work in thread order, so only one thread
            # gives the same image for the same seed and work (test_metropolis_bias_is_within_its_bound).
            lux.THREADS = 1 if algorithm == "lux_mlt" else threads
            try:
                header = render_any(packages[name], algorithm, None, 3, exr, chunks=chunks, spp=spp)
            finally:
                lux.THREADS = threads
            image = read_exr(exr)
            cache[algorithm, name] = rgb(image), rgb(image, "variance."), header, set(image.channels)
        return cache[algorithm, name]
    return get


def z_scores(a, var_a, b, var_b, shift=(0, 0)):
    """Per-pixel, per-channel z of ``a`` (moved by ``shift`` rows, columns) against ``b``, on the
    pixels where either image has light (pixels black in both carry no test)."""
    a, var_a = (np.roll(x, shift, (0, 1))[1:-1, 1:-1] for x in (a, var_a))
    b, var_b = b[1:-1, 1:-1], var_b[1:-1, 1:-1]
    lit = (a > 0) | (b > 0)
    return ((a - b) / np.sqrt(var_a + var_b + 1e-30))[lit]


def z_limits(n):
    """(mean z^2 limit, max |z| limit) for ``n`` z-scores whose variances have 15 degrees of freedom,
    each exceeded by chance with probability < 1e-4 / 2.

    max |z|: Bonferroni over the ``n`` t_15 scores.  mean z^2: for independent pixels it has mean
    15/13 and standard deviation sqrt(Var(t_15^2) / n) = sqrt(3.39 / n) (~0.08 here); the limit is
    that mean plus 6 standard deviations (a normal tail of 1e-9), doubled less 1 for what the
    independence misses (Metropolis chunks share a normalisation per chunk, which correlates pixels),
    and never below 2."""
    t_max = stats.t.ppf(1 - 1e-4 / 2 / 2 / n, 15)
    mean_z2 = 15 / 13 + 6 * np.sqrt(3.39 / n)
    return max(2.0, 2 * mean_z2 - 1), t_max


# Metropolis only on the Cornell box: on the edge card and the caustic its chunks' images are skewed
# (a few bright chunks), so the chunk spread underestimates the noise and z is not t_15 (mean z
# +0.8 on the edge card at an image mean ratio of 0.998); its bias bound is tested on all three.
AGREEMENT = [(a, n) for a in ("lux_bdpt", "lux_vcm") for n in SCENES] + [("lux_mlt", "cornell")]


@pytest.mark.parametrize("algorithm,name", AGREEMENT)
def test_agrees_per_pixel_with_mitsuba(algorithm, name, reference, lux_renders):
    """Fixed seeds and sample counts: each run sees (up to LuxCore's few samples of halt overshoot)
    the same numbers, so a pass is not luck of the machine's speed; the limits' false-failure
    probability is below 1e-4 per test (``z_limits``; the mean-z limit 0.5 is > 10 standard
    deviations of the mean of hundreds of independent z-scores)."""
    image, var, _, _ = lux_renders(algorithm, name)
    ref, ref_var = reference(name)
    plain = z_scores(image, var, ref, ref_var)   # a bias only raises z^2: the variances are not too large
    assert plain.size > 100 and np.mean(plain ** 2) > 0.5, f"{algorithm} {name}: mean z^2 {np.mean(plain ** 2):.2f}"
    ref_var = ref_var + (BIAS_ALLOWANCE.get(algorithm, 0.0) * ref) ** 2
    z = z_scores(image, var, ref, ref_var)
    mean_z2_limit, max_z_limit = z_limits(z.size)
    assert np.mean(z ** 2) < mean_z2_limit, f"{algorithm} {name}: mean z^2 {np.mean(z ** 2):.2f}"
    assert np.abs(z).max() < max_z_limit, f"{algorithm} {name}: max |z| {np.abs(z).max():.1f}"
    assert abs(np.mean(z)) < 0.5, f"{algorithm} {name}: mean z {np.mean(z):+.2f} (a bias)"
    for shift in ((1, 0), (-1, 0), (0, 1)):   # negative controls: one row / column off
        moved = z_scores(image, var, ref, ref_var, shift)
        assert np.mean(moved ** 2) > 4.0, f"{algorithm} {name}: shift {shift} not detected"
    # Negative control, a bias: 5% darker, or three times the allowance where that is more (a
    # bias allowance of 5% cannot see a 5% darker image).
    factor = min(DARKER, 1 - 3 * BIAS_ALLOWANCE.get(algorithm, 0.0))
    darker = z_scores(image * factor, var * factor ** 2, ref, ref_var)
    assert np.mean(darker) < -0.5, f"{algorithm} {name}: {factor}x not detected"


@pytest.mark.parametrize("bucket,covered", [(1, True), (16, False)])
def test_vcm_pass_covers_the_image(bucket, covered, packages, reference, tmp_path, monkeypatch):
    """One pass (the shortest halt): with one-pixel Sobol buckets every pixel has eye samples and
    the image is right on average; LuxCore's default 16-pixel buckets (the negative control) leave
    15 pixels in 16 without one, far too dark."""
    vcm = lux.ALGORITHMS["lux_vcm"]
    monkeypatch.setitem(lux.ALGORITHMS, "lux_vcm", dataclasses.replace(
        vcm, settings={**vcm.settings, "sampler.sobol.bucketsize": bucket}))
    lux.render(packages["cornell"], "lux_vcm", None, 5, tmp_path / "pass.exr", chunks=1, spp=1)
    ratio = rgb(read_exr(tmp_path / "pass.exr")).mean() / reference("cornell")[0].mean()
    assert (0.9 < ratio < 1.1) if covered else (ratio < 0.6), ratio


def test_vcm_needs_the_scene_scale(packages, reference, tmp_path, monkeypatch):
    """Negative control for lux.SCENE_SCALE: at the converter's unit size LuxCore's spurious
    camera-vertex MIS term darkens the edge scene's card, close under its light (measured mean
    z -14).  If this fails, LuxCore fixed it and the scale can go."""
    monkeypatch.setitem(lux.SCENE_SCALE, "lux_vcm", 1.0)
    spp, chunks = RUNS["lux_vcm"]
    lux.render(packages["edge"], "lux_vcm", None, 5, tmp_path / "unit.exr", chunks=chunks // 4, spp=spp)
    image = read_exr(tmp_path / "unit.exr")
    z = z_scores(rgb(image), rgb(image, "variance."), *reference("edge"))
    assert np.mean(z) < -3.0, np.mean(z)


def test_bdpt_sees_fractional_pixel_edges(reference, lux_renders):
    """The card's edges cut pixels at 0.3 (columns) and 0.6 (rows): the partly covered pixels
    must hold the same fraction of the light in both renderers (no sub-pixel shift)."""
    image, var, _, _ = lux_renders("lux_bdpt", "edge")
    ref, ref_var = reference("edge")
    column, row = RES // 2, RES // 2
    for lux_px, ref_px, full in ((image[row + 3, column], ref[row + 3, column], ref[row + 3, column + 1]),
                                 (image[row, column + 3], ref[row, column + 3], ref[row + 1, column + 3])):
        assert 0.05 * full[1] < ref_px[1] < 0.95 * full[1]  # really a partial pixel
        assert abs(lux_px[1] - ref_px[1]) < 0.05 * full[1]


@pytest.mark.parametrize("name", list(SCENES))
def test_metropolis_bias_is_within_its_bound(name, reference, lux_renders):
    """lux_mlt is biased in short chunks: its image mean stays within MLT_BIAS_BOUND of the
    path-traced one.  The bound is measured, not derived, so this test states no false-failure
    rate: 14 renders of these scenes at 16-4096 spp per chunk gave ratios 0.985-1.045, and the
    chunk spread understates how much a ratio varies (two seeds differed by 4.6% where the chunks
    gave a standard error of 0.3%).  Fixed seed and work did not fix the ratio on two threads:
    LuxCore's render threads share the Metropolis chains' work in whatever order they run (a quiet
    stress run gave 1.080 on the edge card, a clean-clone ``make test`` 1.182).  The renders here
    use one thread (``lux_renders``): two runs of the edge card then differed by 0.08% in the image
    mean (still not bit for bit).  The bound is about twice the largest ratio seen on two threads
    before that."""
    image, _, header, _ = lux_renders("lux_mlt", name)
    assert header["sampler"] == "METROPOLIS"
    ratio = image.mean() / reference(name)[0].mean()
    assert abs(ratio - 1) < MLT_BIAS_BOUND, ratio
    assert abs(0.7 * ratio - 1) > MLT_BIAS_BOUND   # negative control: 30% darker is refused


@pytest.fixture(scope="module")
def timed(packages):
    """algorithm -> header of a Cornell box render for TIMED_S seconds in TIMED_CHUNKS chunks."""
    out = {}
    for algorithm in RUNS:
        exr = packages["cornell"].parent / f"timed_{algorithm}.exr"
        out[algorithm] = render_any(packages["cornell"], algorithm, TIMED_S, 3, exr, chunks=TIMED_CHUNKS)
    return out


@pytest.mark.parametrize("algorithm", list(RUNS))
def test_time_budget_is_kept(algorithm, timed):
    """The one test of budget keeping (wall clock): LuxCore halts on the clock whatever the load."""
    header = timed[algorithm]
    assert header["budget_s"] == pytest.approx(TIMED_S)
    assert 0.9 * TIMED_S < header["time_s"] < TIMED_S + OVERRUN_S[algorithm], header
    chunks = lux.chunk_count(algorithm, TIMED_S, TIMED_CHUNKS)   # vertex merging: fewer, >= 0.5 s each
    assert header["options"] == f"chunks={chunks}, scene_scale={lux.SCENE_SCALE.get(algorithm, 1.0):g}"


def test_headers_and_channels(lux_renders):
    for algorithm, (spp, chunks) in RUNS.items():
        _, var, header, channels = lux_renders(algorithm, "cornell")
        assert set(HEADER) <= set(header)
        assert header["algorithm"] == algorithm and header["seed"] == 3
        assert header["budget_spp"] == spp * chunks and "budget_s" not in header
        assert header["render_time"] == header["time_s"]
        assert header["samples"] >= spp * chunks and header["compile_s"] >= 0
        assert header["resolution"] == f"{RES}x{RES}"
        assert {"R", "G", "B", "variance.R", "variance.G", "variance.B"} <= channels
        assert not any(c.startswith(("class.", "group.")) for c in channels)  # BIDIR fills no AOV
        assert np.isfinite(var).all() and (var >= 0).all()
        scale = lux.SCENE_SCALE.get(algorithm, 1.0)
        assert header["options"] == f"chunks={chunks}, scene_scale={scale:g}"


def test_one_chunk_has_infinite_variance(packages, tmp_path):
    header = lux.render(packages["cornell"], "lux_bdpt", None, 1, tmp_path / "one.exr", chunks=1, spp=4)
    image = read_exr(tmp_path / "one.exr")
    assert np.isinf(rgb(image, "variance.")).all()
    assert image.header["samples"] == header["samples"] > 0


def test_unknown_algorithm_and_bad_budget(packages, tmp_path):
    with pytest.raises(ValueError, match="unknown LuxCore algorithm 'lux_nope'"):
        lux.render(packages["cornell"], "lux_nope", 0.5, 0, tmp_path / "x.exr")
    with pytest.raises(ValueError, match="budget"):
        lux.render(packages["cornell"], "lux_bdpt", 0.0, 0, tmp_path / "x.exr")
    with pytest.raises(ValueError, match="not both or neither"):
        lux.render(packages["cornell"], "lux_bdpt", 1.0, 0, tmp_path / "x.exr", spp=4)
    with pytest.raises(ValueError, match="spp must be >= 1"):
        lux.render(packages["cornell"], "lux_bdpt", None, 0, tmp_path / "x.exr", spp=0)
    assert not (tmp_path / "x.exr").exists()


# ---- unsupported features: each a ScenePackageError naming the entry, before any render ----------

def _package(tmp_path, change, builder=scenes.cornell):
    package, meshes = builder(res=RES)
    textures = change(package) or {}
    sp.write_package(tmp_path / "pkg", package, meshes, textures)
    return tmp_path / "pkg"


def _texture(tmp_path):
    source = tmp_path / "t.png"
    source.write_bytes(b"\x89PNG not really")
    return {"textures/t.png": source}


UNSUPPORTED = {
    "rough conductor": (lambda p, t: p.materials.__setitem__(
        "White", sp.Material("conductor", (0.9, 0.9, 0.9), roughness=0.5)),
        r"material 'White' \(used by shape 'Floor'\): rough conductor"),
    "rough dielectric": (lambda p, t: p.materials.__setitem__(
        "Red", sp.Material("dielectric", (1, 1, 1), roughness=0.4)), r"material 'Red'.*rough dielectric"),
    "texture": (lambda p, t: (p.materials.__setitem__(
        "Green", sp.Material("diffuse", sp.Texture("textures/t.png"))), _texture(t))[1],
        r"material 'Green'.*image texture 'textures/t.png'"),
    "mix": (lambda p, t: p.materials.__setitem__("White", sp.Material(
        "mix", factor=0.5, layers=(sp.Material("diffuse"), sp.Material("diffuse", (0.2, 0.2, 0.2))))),
        r"material 'White'.*Mix Shader"),
    "point light": (lambda p, t: p.lights.append(sp.Light("point", "Bulb")), r"light 'Bulb': point light"),
    "spot light": (lambda p, t: p.lights.append(sp.Light("spot", "Spot")), r"light 'Spot': spot light"),
    "sun light": (lambda p, t: p.lights.append(sp.Light("sun", "Sun")), r"light 'Sun': sun light"),
    "orthographic camera": (lambda p, t: setattr(p.camera, "type", "orthographic"), r"camera: orthographic camera"),
    "render border": (lambda p, t: setattr(p.camera, "crop", (2, 3, 8, 6)), r"camera: render border"),
    # LuxCore's glass scales radiance by 1/IOR^2 per crossing, Cycles' does not.
    "open dielectric": (lambda p, t: p.materials.__setitem__("Red", sp.Material("dielectric", (1, 1, 1))),
                        r"dielectric shape 'Left': an open surface"),
    "light inside glass": (lambda p, t: p.lights.append(sp.Light("area", "Inner", to_world=scenes.translate(0, -0.45, 0.1))),
                           r"light 'Inner': inside dielectric shape\(s\) 'Ball'"),
}


@pytest.mark.parametrize("feature", list(UNSUPPORTED))
def test_unsupported_feature_is_a_clear_error(feature, tmp_path):
    change, message = UNSUPPORTED[feature]
    builder = scenes.glass_caustic if feature == "light inside glass" else scenes.cornell
    folder = _package(tmp_path, lambda p: change(p, tmp_path), builder)
    with pytest.raises(sp.ScenePackageError, match=message) as err:
        convert(folder)
    assert "not supported by the LuxCore backend" in str(err.value)
    with pytest.raises(sp.ScenePackageError):
        lux.render(folder, "lux_bdpt", 0.5, 0, tmp_path / "x.exr")
    assert not (tmp_path / "x.exr").exists()


# ---- conversions that need no render ------------------------------------------------------------

def test_supported_scene_description(packages):
    scene = convert(packages["glass_caustic"])
    props = scene.props
    assert props["scene.camera.fieldofview"] == pytest.approx(40.0)   # square: every axis alike
    ball = next(k for k, v in props.items() if k.endswith(".type") and v == "glass"
                and props[k.replace(".type", ".interiorior")] == 1.5)
    assert props[ball.replace(".type", ".kt")] == [1.0, 1.0, 1.0]
    light = [k for k in props if k.endswith(".emission")]
    assert len(light) == 1 and props[light[0].replace(".emission", ".interiorior")] == 1.0
    # Unit size, as the Mitsuba loader: every vertex within a unit-diagonal box around the origin.
    allp = np.concatenate([p for p, _ in scene.meshes.values()])
    assert np.linalg.norm(allp.max(0) - allp.min(0)) == pytest.approx(1.0, rel=1e-5)


@pytest.mark.parametrize("axis,res,expected", [
    ("x", (64, 32), 2 * np.degrees(np.arctan(np.tan(np.radians(25)) / 2))),
    ("y", (64, 32), 50.0), ("larger", (32, 64), 2 * np.degrees(np.arctan(np.tan(np.radians(25)) / 2))),
    ("larger", (32, 32), 50.0)])
def test_field_of_view_spans_the_smaller_axis(axis, res, expected):
    cam = sp.Camera(scenes.translate(0, 0, 3), 50.0, res, axis)
    assert luxcore_fov(cam) == pytest.approx(expected)


def test_at_scale_multiplies_every_length(packages):
    scene = convert(packages["glass_caustic"])
    big = lux.at_scale(scene, 1000.0)
    for key in lux.LENGTH_PROPERTIES:
        np.testing.assert_allclose(big.props[key], np.asarray(scene.props[key]) * 1000.0, rtol=1e-6)
    others = set(scene.props) - set(lux.LENGTH_PROPERTIES)
    assert {k: big.props[k] for k in others} == {k: scene.props[k] for k in others}
    for name, (positions, faces) in scene.meshes.items():
        np.testing.assert_allclose(big.meshes[name][0], positions * 1000.0, rtol=1e-6)
        np.testing.assert_array_equal(big.meshes[name][1], faces)
    assert lux.at_scale(scene, 1.0) is scene


def test_halt_time_keeps_the_budget():
    assert lux.halt_time(4.0, 4, []) == pytest.approx(1.0)                 # no overrun yet: a share
    assert lux.halt_time(3.0, 3, [0.1, 0.3]) == pytest.approx(0.8)         # less the mean overrun
    assert lux.halt_time(0.1, 2, [0.5]) == lux.MIN_HALT_S > 0              # never 0 (= no halt)


def test_vcm_chunks_are_never_shorter_than_its_first_pass():
    shortest = lux.MIN_CHUNK_S["lux_vcm"]
    assert lux.chunk_count("lux_vcm", 16 * shortest, 16) == 16
    assert lux.chunk_count("lux_vcm", 2.5 * shortest, 4) == 2
    assert lux.chunk_count("lux_vcm", 0.5 * shortest, 4) == 1
    assert lux.chunk_count("lux_bdpt", 0.1, 4) == 4                      # no minimum for BDPT


def test_screen_window_moves_down_one_pixel():
    x0, x1, y0, y1 = screen_window((64, 32))
    assert (x1 - x0) / 64 == pytest.approx((y1 - y0) / 32)        # square pixels
    assert (y0 + y1) / 2 == pytest.approx(-(y1 - y0) / 32)        # centre one pixel down
