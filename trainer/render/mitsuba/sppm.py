"""Stochastic progressive photon mapping (Hachisuka & Jensen 2009) on Mitsuba 3, Heckbert-tagged.

The second renderer of the pair: it sees caustics (L...S D ... E paths) that a path tracer finds
only by chance, and it tags every contribution with its full Heckbert class so that the blend's path
features can be computed from its image as well as from the path tracer's.

One iteration (``SPPM.step``):

1. *Eye pass* (one Dr.Jit loop, one lane per pixel): a camera ray jittered in the pixel (box
   filter) is followed through delta vertices to the first vertex with a non-delta lobe, the
   *visible point*.  Emission met on the way (the world too, when the ray escapes) is added directly
   with class ``L S^n E``.
2. *Photon pass* (``trainer.render.mitsuba.photons``): photons leave the emitters and are stored
   at every non-delta vertex.
3. *Gather*: photons within the radius of each visible point, ``bsdf.eval / |cos|`` times power.
4. *Progressive update*, per pixel: ``N' = N + alpha M``, ``R' = R sqrt(N' / (N + M))``, and the
   flux scaled by ``R'^2 / R^2``.  Dividing the flux by ``pi R^2`` shows that the estimate is the
   mean over iterations of ``Phi_t / (pi R_t^2)``, ``R_t`` the radius used at iteration ``t``: that
   is how it is accumulated here, so per-class sums need no rescaling and stay sparse.

Transport modes: eye paths use ``CAMERA_PATH_MODE`` (Mitsuba's Importance mode, whose dielectrics
refract without the 1/eta^2 radiance factor, as Cycles' do) and photons its adjoint,
``LIGHT_PATH_MODE`` (Radiance mode): a photon leaving a glass of IOR 1.5 gains 2.25x, as a Cycles
camera path that meets an emitter inside glass does (``trainer/render/mitsuba/scene.py``).  Lights
hidden from the camera are left out of the emission met before the first S vertex.

Classes: the photon's letters from the light (``code = 2 code + bit`` per vertex, ``S`` = the
sampled lobe was delta), then the gather vertex ``D``, then the eye prefix of ``n`` S vertices.
Null interfaces (lights that do not block rays) add no letter and no path length, nor does the
transparent part of a ``mask`` (a material's ``opacity``), which eye paths and photons pass with
probability 1 - opacity (``scene.transparent_choice``).  Paths longer than
``max_depth`` segments (photon segments + eye segments) are not counted.

Materials with both delta and non-delta lobes (not produced by our scene package, whose materials
are all-delta or all-non-delta): the eye path stops at the first vertex with *any* non-delta lobe and
gathers there with ``bsdf.eval``, which leaves out the delta lobes, so their light is missing
(a bias); such a BSDF gets a warning naming the shape.  Photons stop being stored only at vertices
without a non-delta lobe, and their letter is the lobe actually sampled.

Gather: a hash grid in Dr.Jit (``trainer.render.mitsuba.hash_grid``; docs/sppm.md has the
measurements that chose it).  Only the pairs cross to numpy, once per iteration, never per bounce.

Variance (``variance.R/G/B``): the estimate is the mean of per-iteration terms
``x_t = E_t + Phi_t / (pi R_t^2)``; the reported value is the sample variance of ``x_t`` divided by
the number of iterations.  Limits: the terms are not iid (the radius shrinks, so their bias and
spread drift, and they are correlated through the radius schedule); it measures noise only, never
the density-estimation bias; below two iterations it is +inf; beyond float32 it saturates.
Measured against the spread between runs in docs/sppm.md.

Contributions that come out NaN or Inf are dropped and counted in ``SPPM.nonfinite``.
"""

import dataclasses
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from addon.core import paths
from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.columns import class_sums
from trainer.render.mitsuba.hash_grid import HashGrid
from trainer.render.mitsuba.photons import MAX_NULL_CROSSINGS, PhotonTracer, gather3, scatter_add3, to_numpy3
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, hidden_from_camera, partly_transparent, transparent_choice

# Initial radius as a fraction of the scene's bounding-box diagonal: scale-free, so mm and km
# scenes get the same number of photons per visible point.
RADIUS_FRACTION = 0.005
# ... but at most this many pixel footprints at the median visible point.  The fraction is ~0.3 px
# at 64x64 (the cap does not bind) and ~6 px at 720p, where a photon met ~100 visible points, the
# gather took 90% of an iteration and the estimate blurred over 12 pixels (docs/sppm.md).
RADIUS_MAX_PIXELS = 1.5
# Photons per iteration: what a 64x64 frame gets (25 per pixel), and never more than PHOTONS_MAX.
# Tiny test frames then trace photons for their pixels only (16x16: 6,400, not 100,000); 64x64
# frames (the training set) and larger are unchanged.
PHOTONS_PER_PIXEL = 25
PHOTONS_MAX = 100_000


@dataclasses.dataclass
class _SceneView:
    """The part of a ``LoadedScene`` SPPM reads; the plugin builds one from a bare Mitsuba scene."""

    mi_scene: object
    resolution: tuple
    max_depth: int
    extent: float
    full_resolution: tuple  # the film's full frame, of which ``resolution`` may be a crop


@dataclasses.dataclass
class _VisiblePoints:
    si: object  # mi.SurfaceInteraction3f, one lane per pixel, evaluated
    beta: object  # mi.Spectrum: eye throughput up to the visible point
    prefix: np.ndarray  # S vertices before the visible point, per pixel
    found: np.ndarray  # bool per pixel: the eye path reached a non-delta vertex
    emission: dict  # n -> (npix, 3) float64 emission seen after n S vertices, for the n that have any


def default_photons(resolution):
    """Photons per iteration for a (width, height) frame: PHOTONS_PER_PIXEL each, at most PHOTONS_MAX."""
    width, height = (int(v) for v in resolution)
    return max(1, min(PHOTONS_MAX, PHOTONS_PER_PIXEL * width * height))


def combined_class_id(code, letters, prefix):
    """Class id of photon letters (``code``/``letters``) + gather vertex D + ``prefix`` S vertices."""
    code = np.asarray(code, np.int64)
    letters = np.asarray(letters, np.int64)
    prefix = np.asarray(prefix, np.int64)
    k = letters + 1 + prefix
    full = ((code << 1) << prefix) | ((np.int64(1) << prefix) - 1)
    return (np.int64(1) << k) - 1 + full


class SPPM:
    """Stochastic progressive photon mapping with per-class output (see the module docstring).

    ============================= ========= ==========================================================
    parameter                     type      meaning (default)
    ============================= ========= ==========================================================
    loaded                        object    ``LoadedScene``: ``.mi_scene``, ``.resolution`` (W, H),
                                            ``.max_depth`` (segments, 1..24), ``.extent`` (diagonal)
    seed                          int       base seed; iteration ``t`` uses a seed derived from both
    photons_per_iter              int       photons emitted per iteration (``default_photons``:
                                            25 per pixel, at most 100000)
    alpha                         float     radius reduction in (0, 1) (2/3)
    initial_radius                float     starting radius in Mitsuba units, i.e. package units x
                                            ``loaded.scale`` (``RADIUS_FRACTION`` x ``extent``, at
                                            most ``RADIUS_MAX_PIXELS`` pixel footprints at the
                                            first iteration's median visible point)
    sensor                        Sensor    camera to render (the scene's first)
    columns                       [str]     feature names to render for (a model's): a reduced
                                            render, ``trainer/render/columns.py`` (None: every class)
    ============================= ========= ==========================================================

    Limitations: one eye path per pixel per iteration, so specular surfaces seen by the camera
    converge slowly; the density estimate is biased at any finite radius (corners, edges, thin
    features), consistently vanishing as iterations grow; mixed delta/non-delta BSDFs lose their
    delta lobes (warning).  Scenes are loaded at unit size (``trainer/render/mitsuba/scene.py``), so
    neither the radius nor Mitsuba's absolute ray offsets depend on the package's units.
    """

    name = "sppm"

    def __init__(self, loaded, seed: int, photons_per_iter: int | None = None, alpha: float = 2 / 3,
                 initial_radius: float | None = None, *, sensor=None, columns=None):
        self._scene = loaded.mi_scene
        self._sensor = sensor if sensor is not None else self._first_sensor()
        self._width, self._height = (int(v) for v in loaded.resolution)
        self._max_depth = int(loaded.max_depth)
        self._seed = int(seed)
        # A crop (render border) keeps the full frame's photons: the same photon density per pixel.
        self._photons = int(default_photons(loaded.full_resolution) if photons_per_iter is None
                            else photons_per_iter)
        self._alpha = float(alpha)
        self._check_config(loaded)
        r0 = RADIUS_FRACTION * float(loaded.extent) if initial_radius is None else float(initial_radius)
        if not (np.isfinite(r0) and r0 > 0):
            raise ValueError(f"SPPM initial radius must be finite and > 0, got {r0} "
                             f"(scene extent {loaded.extent})")
        npix = self._width * self._height
        self._radius = np.full(npix, r0)
        self._cap_radius = initial_radius is None   # by the pixel footprint, at the first iteration
        self._count = np.zeros(npix)
        # Per-class sums over iterations, float32 like the EXR they go to (the image sums stay
        # float64): every class, or only what ``columns`` need (trainer/render/columns.py).
        self._classes = class_sums(npix, self._max_depth, columns)
        self._sum = np.zeros((npix, 3))
        self._sum_sq = np.zeros((npix, 3))
        self.samples = 0
        self.nonfinite = 0  # contributions dropped because they were NaN or Inf
        self._grid = HashGrid()
        self._tracer = PhotonTracer(self._scene, self._max_depth, self._photons)
        _warn_mixed_bsdfs(self._scene)

    def _first_sensor(self):
        sensors = self._scene.sensors()
        if not sensors:
            raise ValueError("SPPM: the Mitsuba scene has no sensor")
        return sensors[0]

    def _check_config(self, loaded):
        if not 1 <= self._max_depth <= 24:
            raise ValueError(f"SPPM max_depth must be 1..24 path segments, got {loaded.max_depth}")
        if self._photons < 1:
            raise ValueError(f"SPPM photons_per_iter must be >= 1, got {self._photons}")
        if not 0 < self._alpha < 1:
            raise ValueError(f"SPPM alpha must be in (0, 1), got {self._alpha}")
        film = tuple(int(v) for v in self._sensor.film().crop_size())
        if film != (self._width, self._height):
            raise ValueError(f"SPPM: film is {film[0]}x{film[1]} but the scene's resolution is "
                             f"{self._width}x{self._height}")

    def to_string(self):
        return (f"SPPM[max_depth={self._max_depth}, photons_per_iter={self._photons}, "
                f"alpha={self._alpha:.4g}, initial_radius={self._radius.max():.4g}, "
                f"resolution={self._width}x{self._height}, iterations={self.samples}]")

    @property
    def radius(self) -> np.ndarray:
        """Current gather radius per pixel (H x W, scene units)."""
        return self._radius.reshape(self._height, self._width)

    # ------------------------------------------------------------------ iteration
    def step(self) -> None:
        """One SPPM iteration: eye pass, photon pass, gather, progressive radius update."""
        eye_seed, photon_seed = np.random.SeedSequence([self._seed, self.samples]).generate_state(2)
        vps = self._eye_pass(int(eye_seed))
        if self._cap_radius:
            self._radius = np.minimum(self._radius, RADIUS_MAX_PIXELS * self._pixel_footprint(vps))
            self._cap_radius = False
        estimate = self._add_emission(vps.emission)
        if vps.found.any() and self._max_depth >= 2:
            photons = self._tracer.trace(self._sampler(int(photon_seed), self._photons))
            if photons is not None:
                estimate += self._gather(vps, photons)
        self._sum += estimate
        self._sum_sq += estimate ** 2
        self.samples += 1

    def _pixel_footprint(self, vps):
        """Width of one pixel at the median distance of the visible points from the camera (inf
        when there are none): the distance between the rays through the central pixel and its
        right neighbour there, so perspective and orthographic cameras are both covered."""
        if not vps.found.any():
            return np.inf
        position = np.stack([np.asarray(vps.si.p[c]) for c in range(3)], axis=1)[vps.found]
        film = mi.Point2f(mi.Float([0.5, 0.5 + 1.0 / self._width]), mi.Float([0.5, 0.5]))
        ray, _ = self._sensor.sample_ray(0.0, 0.5, film, mi.Point2f(0.5, 0.5))
        origin = np.stack([np.asarray(ray.o[c]) for c in range(3)], axis=1)
        direction = np.stack([np.asarray(ray.d[c]) for c in range(3)], axis=1)
        distance = float(np.median(np.linalg.norm(position - origin[0], axis=1)))
        ends = origin + direction * distance
        return float(np.linalg.norm(ends[1] - ends[0]))

    def _sampler(self, seed, lanes):
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(dr.opaque(mi.UInt32, seed), lanes)
        return sampler

    @dr.syntax
    def _eye_kernel(self, sampler, emission):
        width, height, max_depth = self._width, self._height, self._max_depth
        scene = self._scene
        pixel = dr.arange(mi.UInt32, width * height)
        film_pos = (mi.Vector2f(mi.Float(pixel % width), mi.Float(pixel // width))
                    + sampler.next_2d()) / mi.ScalarVector2f(width, height)
        ray, weight = self._sensor.sample_ray(0.0, sampler.next_1d(), film_pos, sampler.next_2d())
        ray = mi.Ray3f(ray)
        beta = mi.Spectrum(weight)
        prefix = mi.UInt32(0)
        nulls = mi.UInt32(0)
        found = mi.Bool(False)
        vp_o = mi.Point3f(ray.o)
        vp_d = mi.Vector3f(ray.d)
        active = mi.Bool(True)
        ctx = mi.BSDFContext(CAMERA_PATH_MODE)
        transparent = partly_transparent(scene)   # a Python-level branch: other scenes trace as before
        while active:
            si = scene.ray_intersect(ray, active)
            # --- emission seen along the eye path (the world when the ray escapes): L S^n E
            seen = active & ((prefix > 0) | ~hidden_from_camera(scene, si))
            le = beta * si.emitter(scene, seen).eval(si, seen)
            scatter_add3(emission, le, pixel * max_depth + prefix, active)
            valid = active & si.is_valid()
            bsdf = si.bsdf(ray)
            flags = bsdf.flags()
            passing, pass_weight, rest = mi.Bool(False), mi.Spectrum(1.0), mi.Float(1.0)
            if dr.hint(transparent, mode="scalar"):  # a mask's transparent part (scene.transparent_choice)
                passing, pass_weight, rest = transparent_choice(bsdf, si, sampler.next_1d(valid), valid)
            smooth = valid & ~passing & mi.has_flag(flags, mi.BSDFFlags.Smooth)
            # --- visible point: the first vertex with any non-delta lobe
            found |= smooth
            vp_o = dr.select(smooth, ray.o, vp_o)
            vp_d = dr.select(smooth, ray.d, vp_d)
            beta = dr.select(smooth, beta / dr.select(smooth, rest, 1.0), beta)  # gathered with the mask's eval
            # --- delta vertex (or null interface): follow the sampled direction
            follow = valid & ~smooth
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(follow) * rest, sampler.next_2d(follow),
                                          follow)
            bs.wo[passing] = -si.wi
            bs.sampled_type[passing] = mi.UInt32(+mi.BSDFFlags.Null)
            bsdf_weight[passing] = pass_weight
            crossed = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            beta = dr.select(follow, beta * bsdf_weight, beta)
            prefix = dr.select(follow & ~crossed, prefix + 1, prefix)
            nulls = dr.select(follow & crossed, nulls + 1, nulls)
            ray = dr.select(follow, si.spawn_ray(si.to_world(bs.wo)), ray)
            active = (follow & (prefix + 1 <= max_depth) & (nulls <= MAX_NULL_CROSSINGS)
                      & dr.any(beta != 0.0))
        return found, vp_o, vp_d, beta, prefix

    def _eye_pass(self, seed):
        npix = self._width * self._height
        sampler = self._sampler(seed, npix)
        emission = dr.zeros(mi.Float, npix * self._max_depth * 3)
        found, vp_o, vp_d, beta, prefix = self._eye_kernel(sampler, emission)
        si = self._scene.ray_intersect(mi.Ray3f(vp_o, vp_d), found)
        dr.eval(si, beta, prefix, emission, found)
        return _VisiblePoints(
            si=si, beta=beta, prefix=np.asarray(prefix).astype(np.int64),
            found=np.asarray(found & si.is_valid()),
            emission=_by_depth(np.asarray(emission).reshape(npix, self._max_depth, 3)))

    # ------------------------------------------------------------------ gather and update
    def _gather(self, vps, photons):
        """Pair photons with visible points, accumulate per class, shrink radii; per-pixel estimate."""
        npix = self._width * self._height
        estimate = np.zeros((npix, 3))
        counts = np.zeros(npix, np.int64)
        # Chunk by chunk of photons (``HashGrid.pairs``): the radii change only after all of them.
        for vp, ph in self._grid.pairs(vps.si.p, np.flatnonzero(vps.found), self._radius, photons.position):
            counts += np.bincount(vp, minlength=npix)
            fits = photons.segments[ph] + vps.prefix[vp] + 1 <= self._max_depth
            vp, ph = vp[fits], ph[fits]
            if len(vp):
                flux = self._pair_flux(vps, photons, vp, ph)
                classes = combined_class_id(photons.code[ph], photons.letters[ph], vps.prefix[vp])
                estimate += self._accumulate(vp, classes, flux / (np.pi * self._radius[vp] ** 2)[:, None])
        self._shrink(counts)
        return estimate

    def _pair_flux(self, vps, photons, vp, ph):
        """beta * f(wo, wi) * Phi per (visible point, photon) pair; ``bsdf.eval`` carries |cos wi|."""
        vp_i = mi.UInt32(vp.astype(np.uint32))
        slot = dr.gather(mi.UInt32, photons.index, mi.UInt32(ph.astype(np.uint32)))
        si = dr.gather(mi.SurfaceInteraction3f, vps.si, vp_i)
        beta = dr.gather(mi.Spectrum, vps.beta, vp_i)
        power = gather3(mi.Spectrum, photons.store["power"], slot)
        wi = si.to_local(gather3(mi.Vector3f, photons.store["wi"], slot))
        ctx = mi.BSDFContext(CAMERA_PATH_MODE)
        f_cos = si.bsdf().eval(ctx, si, wi)
        cos = dr.abs(mi.Frame3f.cos_theta(wi))
        flux = dr.select(cos > 1e-7, beta * f_cos * power / cos, 0.0)
        return to_numpy3(flux).astype(np.float64)

    def _shrink(self, counts):
        """Hachisuka & Jensen's update where photons arrived: N' = N + a M, R' = R sqrt(N'/(N+M))."""
        hit = counts > 0
        n_new = self._count[hit] + self._alpha * counts[hit]
        self._radius[hit] *= np.sqrt(n_new / (self._count[hit] + counts[hit]))
        self._count[hit] = n_new

    def _add_emission(self, emission):
        """Add emission seen after n S vertices as class L S^n E; per-pixel estimate."""
        estimate = np.zeros((self._width * self._height, 3))
        for n, image in emission.items():
            image = self._finite(image)
            self._add_class(2 ** (n + 1) - 2, image)
            estimate += image
        return estimate

    def _accumulate(self, pix, classes, rgb):
        """Sparse (pixel, class) sums of this iteration's contributions; per-pixel estimate."""
        npix = self._width * self._height
        rgb = self._finite(rgb)
        order = np.argsort(classes, kind="stable")
        ids, starts = np.unique(classes[order], return_index=True)
        # Added in place, pair by pair: the cost and the memory follow the pairs, not classes x pixels.
        for cid, rows in zip(ids, np.split(order, starts[1:])):
            if rgb[rows].any():
                self._classes.add_pairs(int(cid), pix[rows], rgb[rows])
        return np.stack([np.bincount(pix, weights=rgb[:, c], minlength=npix) for c in range(3)], axis=1)

    def _finite(self, values):
        bad = ~np.isfinite(values)
        if bad.any():
            self.nonfinite += int(bad.any(axis=-1).sum())
            values = np.where(bad, 0.0, values)
        return values

    def _add_class(self, cid, image):
        if image.any():
            self._classes.add_image(cid, image)

    # ------------------------------------------------------------------ output
    def result(self) -> dict[str, np.ndarray]:
        """H x W float32 channels: R, G, B, class.<C>.R/G/B for each occurring class, variance.R/G/B."""
        if self.samples == 0:
            raise RuntimeError("SPPM.result() before any step(): no iteration has been rendered")
        n = self.samples
        shape = (self._height, self._width)
        out = {}
        mean = self._sum / n
        if n >= 2:
            variance = np.maximum(self._sum_sq / n - mean ** 2, 0.0) * (n / (n - 1)) / n
            # 1e30 emitters give variances beyond float32: saturate rather than report +inf,
            # which is reserved for "unknown" (fewer than two iterations).
            variance = np.minimum(variance, np.finfo(np.float32).max)
        else:
            variance = np.full_like(mean, np.inf)
        for i, comp in enumerate("RGB"):
            out[comp] = mean[:, i].reshape(shape).astype(np.float32)
            out[paths.VARIANCE_PREFIX + comp] = variance[:, i].reshape(shape).astype(np.float32)
        out.update(self._classes.channels(n, shape))
        return out


def _by_depth(emission):
    """{n: float64 (npix, 3)} of the S-prefix lengths n that carry any emission (most carry none:
    one float64 copy of all of them is 0.6 GB at 1080p)."""
    lit = np.flatnonzero((emission != 0).any(axis=(0, 2)))
    return {int(n): emission[:, n].astype(np.float64) for n in lit}


def _warn_mixed_bsdfs(scene):
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        flags = bsdf.flags()
        delta = mi.has_flag(flags, mi.BSDFFlags.DeltaReflection) or mi.has_flag(
            flags, mi.BSDFFlags.DeltaTransmission)
        if delta and mi.has_flag(flags, mi.BSDFFlags.Smooth):
            warnings.warn(f"SPPM: shape {shape.id()!r} has a BSDF with delta and non-delta lobes "
                          f"({bsdf.id()!r}); its delta lobes are not gathered (see sppm.py)")


class SPPMIntegrator(mi.SamplingIntegrator):
    """Mitsuba plugin ``autoblend_sppm``: renders the RGB image of ``SPPM`` with ``spp`` iterations.

    ================== ======= ===========================================================
    property           type    meaning (default)
    ================== ======= ===========================================================
    max_depth          int     longest path in segments, 1..24 (10)
    photons_per_iter   int     photons emitted per iteration; <= 0 means
                               ``default_photons`` of the film (-1)
    alpha              float   radius reduction in (0, 1) (2/3)
    initial_radius     float   starting radius in scene units; <= 0 means 0.005 x the
                               scene's bounding-box diagonal (-1)
    ================== ======= ===========================================================

    ``mi.render(scene, spp=n)`` runs ``n`` iterations (the sensor's sample count when 0) and returns
    the H x W x 3 image; ``seed`` is the base seed.  Use ``SPPM`` directly for per-class channels
    and the variance.  Limitations as ``SPPM``; no gradients, no AOVs.
    """

    def __init__(self, props):
        super().__init__(props)
        self.max_depth = int(props.get("max_depth", 10))
        photons = int(props.get("photons_per_iter", -1))
        self.photons_per_iter = photons if photons > 0 else None
        self.alpha = float(props.get("alpha", 2 / 3))
        radius = float(props.get("initial_radius", -1.0))
        self.initial_radius = radius if radius > 0 else None

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        bbox = scene.bbox()
        view = _SceneView(scene, tuple(int(v) for v in sensor.film().crop_size()), self.max_depth,
                          float(dr.norm(bbox.max - bbox.min)), tuple(int(v) for v in sensor.film().size()))
        sppm = SPPM(view, int(seed), self.photons_per_iter, self.alpha, self.initial_radius,
                    sensor=sensor)
        for _ in range(spp or sensor.sampler().sample_count()):
            sppm.step()
        channels = sppm.result()
        return mi.TensorXf(np.stack([channels[c] for c in "RGB"], axis=-1))

    def to_string(self):
        return (f"SPPMIntegrator[max_depth={self.max_depth}, photons_per_iter="
                f"{self.photons_per_iter or 'auto'}, alpha={self.alpha:.4g}, initial_radius="
                f"{self.initial_radius or 'auto'}]")


mi.register_integrator("autoblend_sppm", lambda props: SPPMIntegrator(props))
