"""Benchmark figures: are SPPM and the tagged path tracer complementary at equal time?

Scene: a box with a glass sphere on the floor, a mirror on the left wall, and a small, bright light
on that wall above the mirror, shining into the room.  The sphere throws a caustic on the floor;
the mirror shows the directly lit room and the sphere.  The light sits in the mirror's plane and
emits away from it, so no direct light reaches the mirror: a lit mirror would be a second, virtual
light that only BSDF sampling can find, and its L S D light on every wall made path tracing lose
everywhere, specular pixels included (measured: path/SPPM 2-3 on the mirror with the light on the
ceiling).  Both algorithms get the same wall-clock budget (``trainer.render.equal_time.run_for``);
their relMSE against a tagged path-traced reference is compared in two regions defined by the
reference's own class channels (never by the errors):

- *caustic*: pixels whose light mostly (half, ``REGION_SHARE``) arrives through a specular vertex
  onto a diffuse surface seen directly (classes ``L[DS]*SDE``), where photons should win;
- *specular*: pixels where the camera sees, through delta surfaces (the mirror, the glass), diffuse
  surfaces lit through diffuse vertices only (classes ``LD+S+E``, at least 80% of the pixel), where
  SPPM's one camera path per pixel per iteration is its weak point and next-event estimation
  makes path tracing strong.  The stricter share keeps out pixels that also see caustic light
  (through the glass), which is the path tracer's weak point, not SPPM's.

Pixels of neither kind (the walls seen directly, the caustic seen in the mirror) are in no region.

Reference: ``REFERENCE_RUNS`` independent tagged renders.  Their mean is the reference; the spread
between them gives the variance of that mean per pixel, which adds to every measured squared
error (the algorithms' noise and the reference's are independent) and is subtracted:
relMSE = mean over the region of ((x - ref)^2 - var(ref)) / (ref^2 + EPS).  The subtracted term
is reported as ``reference_relmse_*``; where it is not small against the larger error, the ratio
is noisy (a warning names the region).  Firefly-dominated noise is heavy-tailed: one render's error
is often below its expectation, so a corrected error can come out near zero or below it; the
uncorrected error (corrected + reference term) bounds it from above.  The reference is cached
under ``bench-out/`` (``REFERENCE_CACHE``), keyed by the package files, the settings and the code.

Each algorithm's relMSE is the mean over ``runs`` independent equal-time runs (seeds 1..runs).

Figures: ``sppm_over_path_err_caustic`` = relMSE(SPPM) / relMSE(path) on the caustic region and
``path_over_sppm_err_specular`` = relMSE(path) / relMSE(SPPM) on the specular region; both are
below 1 when the pair is complementary.  Timings on a shared machine are noisy, and so are these
figures.  Measured (2 cores, shared): full (64x64, 20 s, 2 runs) caustic 0.12 / 0.07 and specular
0.023 / 0.024 in two calls, per-run path relMSE on the specular region 1.1e-4 - 1.3e-4 against
SPPM's 4.6e-3 - 5.6e-3; quick (32x32, 4 s, SPPM only ~16 iterations) 0.58-0.86 and 0.016-0.94:
one path run in four had a firefly there.
"""

import hashlib
import pathlib
import re
import sys
import tempfile

import mitsuba as mi
import numpy as np
import trimesh

from addon.core import paths
from addon.core.atomic import atomic_path
from addon.core import scene_package as sp
from trainer.algorithms import names
from trainer.render.equal_time import run_for
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.sppm import SPPM
from trainer.render.mitsuba.tagged_path import TaggedPath

# relMSE = (x - ref)^2 / (ref^2 + EPS): the usual guard against near-black reference pixels.
EPS = 1e-2
# Heckbert classes of each region (full names; see the module docstring) and the share of a
# pixel they must carry.  The specular region must be nearly free of caustic light: any of it
# brings path-tracing fireflies (measured at 0.5: ball pixels that see the caustic through the
# glass, L S S D S S E ~40%, got in, and path/SPPM swung 0.02-2.5 between seeds; at 0.8 it
# stayed 0.02-0.04 over 3 seeds, 32x32, 4 s).
REGION_CLASSES = {"caustic": r"L[DS]*SDE", "specular": r"LD+S+E"}
REGION_SHARE = {"caustic": 0.5, "specular": 0.8}
# A ratio is trusted while the reference term stays below this fraction of the larger error.
NOISY_REFERENCE = 0.5
REFERENCE_RUNS = 16
SETTINGS = {  # with a cached reference: quick well under a minute, full about two minutes
    True: {"res": 32, "budget_s": 4.0, "reference_spp": 16384, "runs": 2},
    False: {"res": 64, "budget_s": 20.0, "reference_spp": 16384, "runs": 2},
}
# References are rendered once (quick ~0.5 min, full ~2 min on 2 shared cores) and kept here.
REFERENCE_CACHE = pathlib.Path(__file__).resolve().parents[1] / "bench-out" / "sppm-reference"
# The code that makes a reference: a change to any of these renders a new one.
_REFERENCE_CODE = ("tagged_path.py", "accumulate.py", "scene.py")
_REFERENCE_SPP_PER_PASS = 256
BALL_RADIUS = 0.38
LIGHT_SIZE = 0.06
# Six segments: caustic light seen through the glass (L S S D S S E) stays, caustic light that
# bounces once more (L S S D D S S E) is left out: it reaches every surface, and its rare, huge
# path-tracing samples dominated the specular region's error at 8 (one pixel, 99% of it).
MAX_PATH_LENGTH = 6
# On the left wall (x = -1) above the mirror, behind the sphere; local -Z (emission) -> world +X.
LIGHT_TO_WORLD = ((0, 0, -1, -0.999), (0, 1, 0, 0.55), (1, 0, 0, -0.4), (0, 0, 0, 1))


def _quad(center, u, v):
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (center, u, v))
    return sp.MeshData(np.array([c - u - v, c + u - v, c + u + v, c - u + v]),
                       np.array([[0, 1, 2], [0, 2, 3]]))


def complementary_scene(res):
    """The benchmark's scene package and meshes (see the module docstring)."""
    materials = {"White": sp.Material("diffuse", (0.75, 0.75, 0.75)),
                 "Red": sp.Material("diffuse", (0.7, 0.15, 0.1)),
                 "Glass": sp.Material("dielectric", (1, 1, 1), ior=1.5),
                 "Mirror": sp.Material("conductor", (0.95, 0.95, 0.95))}
    walls = {"Floor": ((0, -1, 0), (1, 0, 0), (0, 0, 1), "White"),
             "Ceiling": ((0, 1, 0), (1, 0, 0), (0, 0, 1), "White"),
             "Back": ((0, 0, -1), (1, 0, 0), (0, 1, 0), "White"),
             "Left": ((-1, 0, 0), (0, 0, 1), (0, 1, 0), "Red"),
             "Right": ((1, 0, 0), (0, 0, 1), (0, 1, 0), "White"),
             "Mirror": ((-0.99, -0.35, -0.2), (0, 0, 0.7), (0, 0.6, 0), "Mirror")}
    meshes = {name: _quad(c, u, v) for name, (c, u, v, _) in walls.items()}
    ball = trimesh.creation.icosphere(subdivisions=3, radius=BALL_RADIUS)
    meshes["Ball"] = sp.MeshData(np.asarray(ball.vertices) + (0.2, BALL_RADIUS - 1.0, 0.0),
                                 np.asarray(ball.faces))
    shapes = [sp.Shape(name, sp.mesh_path(name), mat) for name, (*_, mat) in walls.items()]
    shapes.append(sp.Shape("Ball", sp.mesh_path("Ball"), "Glass"))
    size = LIGHT_SIZE  # small and bright: the power of a 0.5 x 0.5 light of radiance 12
    light = sp.Light("area", "Key", shape="rectangle", size=(size, size), to_world=LIGHT_TO_WORLD,
                     radiance=tuple(c * (0.5 / size) ** 2 for c in (12.0, 11.0, 9.0)))
    camera = sp.Camera(((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 3.6), (0, 0, 0, 1)), 40.0,
                       (res, res), "larger", 0.01, 100.0)
    return sp.ScenePackage(camera, materials, shapes, [light], None, MAX_PATH_LENGTH), meshes


def _image(channels):
    return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float64)


def _class_share(channels, total, pattern):
    """Per-pixel share of ``total`` carried by the classes whose full name matches ``pattern``."""
    part = np.zeros_like(total)
    for key in channels:
        if key.startswith(paths.CLASS_PREFIX) and key.endswith(".G"):
            if re.fullmatch(pattern, key[len(paths.CLASS_PREFIX):-2]):
                part += channels[key]
    return part / np.maximum(total, 1e-12)


def regions(reference):
    """Boolean H x W masks {"caustic", "specular"} from the reference's class channels."""
    total = reference["G"].astype(np.float64)
    lit = total > 1e-3 * total.max()
    return {name: lit & (_class_share(reference, total, pattern) >= REGION_SHARE[name])
            for name, pattern in REGION_CLASSES.items()}


def rel_mse(image, reference, mask, reference_variance=0.0):
    """Mean over ``mask`` of ((x - ref)^2 - var(ref)) / (ref^2 + EPS), over pixels and channels."""
    err = ((image - reference) ** 2 - reference_variance) / (reference ** 2 + EPS)
    return float(err[mask].mean())


def _reference_key(folder, spp, runs):
    """Digest of the scene package's files, the settings and the code that renders a reference."""
    digest = hashlib.sha256(f"{spp} {runs} {mi.__version__} {mi.variant()}".encode())
    here = pathlib.Path(__file__).resolve().parents[1] / "trainer" / "render" / "mitsuba"
    files = sorted(p for p in pathlib.Path(folder).rglob("*") if p.is_file())
    for path in files + [here / name for name in _REFERENCE_CODE]:
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:16]


def cached_reference(loaded, folder, spp, runs=REFERENCE_RUNS, cache=REFERENCE_CACHE):
    """``reference_render`` of the package in ``folder``, kept in ``cache`` (written atomically)."""
    path = pathlib.Path(cache) / f"{_reference_key(folder, spp, runs)}.npz"
    if path.exists():
        with np.load(path) as stored:
            channels = {k: stored[k] for k in stored.files if k != "variance"}
            return channels, stored["variance"]
    channels, variance = reference_render(loaded, spp, runs)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as partial:  # np.savez appends .npz to any other name
        np.savez(partial, variance=variance, **channels)
    return channels, variance


def reference_render(loaded, spp, runs=REFERENCE_RUNS):
    """Mean of ``runs`` independent tagged renders (``spp`` in all) and the variance of that mean.

    Returns (channels, H x W x 3 variance of the mean RGB image).
    """
    total, images = {}, []
    for run in range(runs):
        tracer = TaggedPath(loaded, 7777 + run, spp_per_pass=_REFERENCE_SPP_PER_PASS)
        for _ in range(max(spp // (runs * _REFERENCE_SPP_PER_PASS), 1)):
            tracer.step()
        result = tracer.result()
        images.append(_image(result))
        for key, value in result.items():
            if not key.startswith(paths.VARIANCE_PREFIX):
                total[key] = total.get(key, 0.0) + value.astype(np.float64) / runs
    return total, np.var(images, axis=0, ddof=1) / runs


def _region_errors(loaded, cfg, ref_image, ref_variance, masks):
    """Algorithm name -> region -> reference-corrected relMSE, the mean over ``cfg["runs"]``
    independent equal-time runs (firefly errors are heavy-tailed: one run says little)."""
    errors = {name: {r: [] for r in masks} for name in names("mitsuba")}
    for seed in range(1, cfg["runs"] + 1):
        for algo in (TaggedPath(loaded, seed, spp_per_pass=4), SPPM(loaded, seed)):
            run_for(algo, cfg["budget_s"])
            image = _image(algo.result())
            for r, m in masks.items():
                errors[algo.name][r].append(rel_mse(image, ref_image, m, ref_variance))
            per_region = ", ".join(f"{r} {errors[algo.name][r][-1]:.4g}" for r in masks)
            print(f"{algo.name} run {seed}: {algo.samples} samples, relMSE {per_region}",
                  file=sys.stderr)
    return {name: {r: float(np.mean(v)) for r, v in per.items()} for name, per in errors.items()}


def _report(errors, floor, masks):
    """Per-region table on stderr, with a warning where the reference term is not small."""
    for region, mask in masks.items():
        path, sppm = errors["path"][region], errors["sppm"][region]
        print(f"{region:<9} {int(mask.sum()):>5} px  relMSE path {path:.4g}  sppm {sppm:.4g}  "
              f"(reference term {floor[region]:.3g} subtracted)", file=sys.stderr)
        if floor[region] > NOISY_REFERENCE * max(path, sppm):
            print(f"warning: {region} region: the reference's own error is not small against "
                  f"the errors measured there; its ratio is noisy", file=sys.stderr)


def run(quick=False):
    """Equal-time relMSE ratios on the complementary scene; ``quick`` keeps it under a minute."""
    cfg = SETTINGS[bool(quick)]
    with tempfile.TemporaryDirectory() as folder:
        package, meshes = complementary_scene(cfg["res"])
        sp.write_package(folder, package, meshes)
        loaded = load_scene(folder)
        reference, ref_variance = cached_reference(loaded, folder, cfg["reference_spp"])
        masks = regions(reference)
        ref_image = _image(reference)
        floor = {r: rel_mse(ref_image, ref_image, m, -ref_variance) for r, m in masks.items()}
        errors = _region_errors(loaded, cfg, ref_image, ref_variance, masks)
    _report(errors, floor, masks)
    return [
        {"name": "sppm_over_path_err_caustic",
         "value": errors["sppm"]["caustic"] / errors["path"]["caustic"], "unit": "relMSE ratio"},
        {"name": "path_over_sppm_err_specular",
         "value": errors["path"]["specular"] / errors["sppm"]["specular"], "unit": "relMSE ratio"},
        {"name": "sppm_relmse_caustic", "value": errors["sppm"]["caustic"], "unit": "relMSE"},
        {"name": "path_relmse_caustic", "value": errors["path"]["caustic"], "unit": "relMSE"},
        {"name": "sppm_relmse_specular", "value": errors["sppm"]["specular"], "unit": "relMSE"},
        {"name": "path_relmse_specular", "value": errors["path"]["specular"], "unit": "relMSE"},
        {"name": "reference_relmse_caustic", "value": floor["caustic"], "unit": "relMSE"},
        {"name": "reference_relmse_specular", "value": floor["specular"], "unit": "relMSE"},
        {"name": "caustic_region_pixels", "value": int(masks["caustic"].sum()), "unit": "pixels"},
        {"name": "specular_region_pixels", "value": int(masks["specular"].sum()), "unit": "pixels"},
    ]


if __name__ == "__main__":
    for figure in run(quick="--quick" in sys.argv):
        print(f"{figure['name']:<30} {figure['value']:>12.5g}  {figure['unit']}")
