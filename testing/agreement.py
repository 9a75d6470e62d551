"""Cycles against Mitsuba on one exported scene, judged with limits from the statistic's own
distribution (shared by tests/test_scenes.py, tests/test_agreement.py, tests/test_agreement_fuzz.py).

Cycles has no per-pixel variance output, so it renders ``runs`` independent images and a pixel's
variance comes from their spread (``runs - 1`` degrees of freedom).  Mitsuba's tagged path tracer
accumulates every sample's square (``TaggedPath``): one render gives each pixel's mean and the
variance of that mean with ``spp - 1`` degrees of freedom.  A region mean's difference over the
square root of its summed variances is (approximately) Student-t with Welch-Satterthwaite degrees
of freedom: a region whose variance rests on a few bright pixels gets few, and a wide limit.  With
few degrees of freedom per pixel the approximation is optimistic in the tail (on synthetic noise
with lognormal pixel variances: 2.5x the nominal rate with 3 runs, 1.2x with 6;
tests/test_agreement.py checks the rate): the tests give Cycles six runs.  The
limit is that t's quantile at ``FALSE_FAILURE / (2 m)`` for the test's ``m`` comparisons (every
8x8 region and the whole image, per channel: Bonferroni, which holds however the channels are
correlated).  Pure noise therefore fails a test with probability at most ``FALSE_FAILURE``.
A fixed bound on the mean z^2 would not hold that rate: the three channels of a region are nearly
one z, so 27 z^2 of nine regions behave like chi^2_9 / 9, which exceeds 2.5 with probability 7e-3.
"""

import numpy as np
from scipy import stats

import bpy
from bench.blender import BLOCK, FLOAT_FLOOR, region_means
from addon.cycles import render_cycles
from addon.export import export_scene
from trainer.data.exr import read_exr, rgb
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath

FALSE_FAILURE = 1e-4
MITSUBA_SEED = 100
# Samples per pixel of one Mitsuba pass: a first pass that meets new path classes is traced twice
# (trainer/render/mitsuba/accumulate.py), so a render of several passes costs less than one long pass.
MITSUBA_PASS = 128


def quick_world_sampling(scene):
    """Importance-sample an environment texture with a map of the texture's own size.

    Cycles' automatic map is 1024 texels high and is rebuilt for every render: 2.2 s of a 2.5 s
    render of a 64x32 sky at 24x24 px.  The map only shapes Cycles' sampling density, never the
    value it converges to, so a smaller one changes the noise and not what is compared.
    """
    world = scene.world
    textures = [node.image for node in (world.node_tree.nodes if world and world.node_tree else ())
                if node.bl_idname == "ShaderNodeTexEnvironment" and node.image is not None]
    if textures:
        world.cycles.sampling_method = "MANUAL"
        world.cycles.sample_map_resolution = max(max(image.size) for image in textures)


def from_runs(runs):
    """``(mean, variance of the mean, degrees of freedom)`` per pixel of independent (H, W, 3) runs."""
    runs = np.asarray(runs, np.float64)
    return runs.mean(axis=0), runs.var(axis=0, ddof=1) / len(runs), len(runs) - 1


def render_both(scene, tmp_path, runs, cycles_spp, mitsuba_spp, cycles_length, mitsuba_length=None):
    """Export ``scene`` (Mitsuba path length ``mitsuba_length``, default ``cycles_length``) and render
    it: ``runs`` Cycles images and one Mitsuba image, each as ``from_runs``' triple."""
    mitsuba_length = cycles_length if mitsuba_length is None else mitsuba_length
    quick_world_sampling(scene)
    mitsuba = render_mitsuba(scene, tmp_path, mitsuba_spp, mitsuba_length)
    cycles = []
    for seed in range(runs):
        render_cycles(scene, tmp_path / f"c{seed}.exr", samples=cycles_spp, seed=seed,
                      max_path_length=cycles_length)
        cycles.append(rgb(read_exr(tmp_path / f"c{seed}.exr")))
    return from_runs(cycles), mitsuba


def render_mitsuba(scene, tmp_path, mitsuba_spp, length):
    """Export ``scene`` (path length ``length``) and render it with the tagged path tracer alone:
    ``from_runs``' triple (a negative control needs no Cycles render of its changed scene)."""
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg", length)
    return tagged_path(package, mitsuba_spp)


def tagged_path(package, spp, seed=MITSUBA_SEED):
    """``from_runs``' triple of one tagged path-traced render of a package, ``spp`` samples."""
    mitsuba = TaggedPath(load_scene(package), seed, spp_per_pass=min(spp, MITSUBA_PASS))
    while mitsuba.samples < spp:
        mitsuba.step()
    channels = mitsuba.result()
    mean, variance = (np.stack([channels[prefix + c] for c in "RGB"], -1).astype(np.float64)
                      for prefix in ("", "variance."))
    return mean, variance, mitsuba.samples - 1


def sppm_mean(package, photons, iterations, seed=3):
    """SPPM's image mean per channel after ``iterations`` of ``photons`` (the measure scripts' check
    against the tagged path tracer)."""
    from trainer.render.mitsuba.sppm import SPPM
    sppm = SPPM(load_scene(package), seed=seed, photons_per_iter=photons)
    for _ in range(iterations):
        sppm.step()
    return np.stack([sppm.result()[c] for c in "RGB"], -1).mean(axis=(0, 1))


def worst(judged):
    """(|z|, limit) of ``judge``'s comparison nearest its limit."""
    k = np.argmax(np.abs(judged["z"]) / judged["limit"])
    return float(np.abs(judged["z"]).flat[k]), float(judged["limit"].flat[k])


def judge(first, second, false_failure=FALSE_FAILURE):
    """z-scores and limits of every 8x8 region mean and of the image mean, per channel, of two
    renderers given as ``from_runs``' triples.

    Returns ``{"z", "limit", "dof"}`` ((comparisons, 3) each) and ``"agree"``: no |z| beyond its
    limit.  A relative ``FLOAT_FLOOR`` (as in ``bench.blender.agreement``) stands in for noise where
    there is none (it only widens the spread); regions black in both renderers get z = 0.
    """
    height, width, _ = first[0].shape
    z, dof = [], []
    for block in (BLOCK, min(height, width)):
        pixels = block ** 2
        means = [region_means(mean[None], block)[0] for mean, _, _ in (first, second)]
        variance = sum(region_means(v[None], block)[0] / pixels for _, v, _ in (first, second))
        # Welch-Satterthwaite: (sum of the pixels' variance terms)^2 / sum(term^2 / its dof).
        squares = sum(region_means((v * v)[None], block)[0] / pixels ** 3 / k for _, v, k in (first, second))
        floor = FLOAT_FLOOR * np.maximum(np.abs(means[0]), np.abs(means[1]))
        spread = np.sqrt(variance + floor ** 2)
        difference = means[0] - means[1]
        z.append(np.divide(difference, spread, out=np.zeros_like(difference), where=spread > 0))
        dof.append(np.divide(variance ** 2, squares, out=np.full_like(variance, np.inf), where=squares > 0))
    z, dof = np.concatenate(z), np.concatenate(dof)
    limit = stats.t.isf(false_failure / (2 * z.size), dof)
    return {"z": z, "limit": limit, "dof": dof, "agree": bool((np.abs(z) <= limit).all())}


def summary(judged):
    """The worst comparison of ``judge``'s result, for an assertion message."""
    worst = np.unravel_index(np.argmax(np.abs(judged["z"]) / judged["limit"]), judged["z"].shape)
    return (f"worst of {judged['z'].size}: z {judged['z'][worst]:.2f} against limit "
            f"{judged['limit'][worst]:.2f} ({judged['dof'][worst]:.0f} dof), region {worst[0]} channel {worst[1]}")
