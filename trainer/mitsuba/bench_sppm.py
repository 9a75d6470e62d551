"""Benchmark figures: are SPPM and the tagged path tracer complementary at equal time?

Scene: a box with a small, bright ceiling light, a glass sphere throwing a caustic on the diffuse
floor, and a mirror on the left wall that shows the sphere and the caustic again.  Both algorithms
get the same wall-clock budget (``trainer.mitsuba.render.run_for``); their relMSE against a
high-spp tagged path-traced reference is compared in two regions read off the reference's classes:

- *caustic*: pixels whose light mostly arrives through specular vertices onto a diffuse surface seen
  directly (classes ``L...SDE``), where photons should win;
- *specular*: pixels where the camera first sees a delta surface (classes ``L...SE``: the glass, the
  mirror), where SPPM traces one camera path per pixel per iteration and path tracing should win.

Figures: ``sppm_over_path_err_caustic`` = relMSE(SPPM) / relMSE(path) on the caustic region and
``path_over_sppm_err_specular`` = relMSE(path) / relMSE(SPPM) on the specular region; both are
below 1 when the pair is complementary.  Reference noise adds to both errors and pulls the ratios
towards 1; ``reference_relmse_*`` estimates it from the spread between the reference's two halves.
Timings on a shared machine are noisy, and so are these figures.
"""

import tempfile

import numpy as np
import trimesh

from addon.core import paths
from addon.core import scene_package as sp
from trainer.mitsuba.render import run_for
from trainer.mitsuba.scene import load_scene
from trainer.mitsuba.sppm import SPPM
from trainer.mitsuba.tagged_path import TaggedPath

# relMSE = (x - ref)^2 / (ref^2 + EPS): the usual guard against near-black reference pixels.
EPS = 1e-2
# A pixel belongs to a region when the region's classes carry at least this share of it.
REGION_SHARE = 0.5
SETTINGS = {  # quick: about a minute in all
    True: {"res": 32, "budget_s": 4.0, "reference_spp": 4096},
    False: {"res": 64, "budget_s": 20.0, "reference_spp": 8192},
}
_REFERENCE_SPP_PER_PASS = 256
BALL_RADIUS = 0.38
LIGHT_SIZE = 0.12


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
    light = sp.Light("area", "Key", shape="rectangle", size=(size, size),
                     to_world=((1, 0, 0, 0.2), (0, 0, 1, 0.999), (0, -1, 0, 0), (0, 0, 0, 1)),
                     radiance=tuple(c * (0.5 / size) ** 2 for c in (12.0, 11.0, 9.0)))
    camera = sp.Camera(((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 3.6), (0, 0, 0, 1)), 40.0,
                       (res, res), "larger", 0.01, 100.0)
    return sp.ScenePackage(camera, materials, shapes, [light], None, 8), meshes


def _image(channels):
    return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float64)


def _class_share(channels, total, pattern):
    """Per-pixel share of ``total`` carried by the classes whose name ends with ``pattern``."""
    part = np.zeros_like(total)
    for key in channels:
        if key.startswith(paths.CLASS_PREFIX) and key.endswith(".G"):
            name = key[len(paths.CLASS_PREFIX):-2]
            if name.endswith(pattern) and name != "LE":
                part += channels[key]
    return part / np.maximum(total, 1e-12)


def regions(reference):
    """Boolean H x W masks {"caustic", "specular"} from the reference's class channels."""
    total = reference["G"].astype(np.float64)
    lit = total > 1e-3 * total.max()
    return {"caustic": lit & (_class_share(reference, total, "SDE") >= REGION_SHARE),
            "specular": lit & (_class_share(reference, total, "SE") >= REGION_SHARE)}


def rel_mse(image, reference, mask):
    """Mean over ``mask`` pixels and channels of (x - ref)^2 / (ref^2 + EPS)."""
    err = (image - reference) ** 2 / (reference ** 2 + EPS)
    return float(err[mask].mean())


def _reference_halves(loaded, spp):
    """Two independent tagged path-traced renders of ``spp / 2`` samples per pixel each."""
    halves = []
    for seed in (7777, 8888):
        tracer = TaggedPath(loaded, seed, spp_per_pass=_REFERENCE_SPP_PER_PASS)
        for _ in range(max(spp // (2 * _REFERENCE_SPP_PER_PASS), 1)):
            tracer.step()
        halves.append(tracer.result())
    return halves


def _average(a, b):
    """Channel-wise mean of two renders (a class missing from one counts as zero there)."""
    return {k: 0.5 * (a.get(k, 0.0) + b.get(k, 0.0)) for k in set(a) | set(b)
            if not k.startswith(paths.VARIANCE_PREFIX)}


def run(quick=False):
    """Equal-time relMSE ratios on the complementary scene; ``quick`` keeps it near a minute."""
    cfg = SETTINGS[bool(quick)]
    with tempfile.TemporaryDirectory() as folder:
        package, meshes = complementary_scene(cfg["res"])
        sp.write_package(folder, package, meshes)
        loaded = load_scene(folder)
        half_a, half_b = _reference_halves(loaded, cfg["reference_spp"])
        reference = _average(half_a, half_b)
        masks = regions(reference)
        ref_image = _image(reference)
        # The full reference's own relMSE is about a quarter of the one between its halves.
        floor = {r: rel_mse(_image(half_a), _image(half_b), m) / 4 for r, m in masks.items()}
        errors = {}
        for algo in (TaggedPath(loaded, 1, spp_per_pass=4), SPPM(loaded, 1)):
            run_for(algo, cfg["budget_s"])
            image = _image(algo.result())
            errors[algo.name] = {r: rel_mse(image, ref_image, m) for r, m in masks.items()}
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
    import sys
    for figure in run(quick="--quick" in sys.argv):
        print(f"{figure['name']:<30} {figure['value']:>12.5g}  {figure['unit']}")
