"""Stochastic progressive photon mapping (Hachisuka & Jensen 2009) on Mitsuba 3, Heckbert-tagged.

The second renderer of the pair: it sees caustics (L...S D ... E paths) that a path tracer finds
only by chance, and it tags every contribution with its full Heckbert class so that the blend's path
features can be computed from its image as well as from the path tracer's.

One iteration (``SPPM.step``):

1. *Eye pass* (one Dr.Jit loop, one lane per pixel): a camera ray jittered in the pixel (box
   filter) is followed through delta vertices to the first vertex with a non-delta lobe, the
   *visible point*.  Emission met on the way (the world too, when the ray escapes) is added directly
   with class ``L S^n E``.
2. *Photon pass* (one Dr.Jit loop, Russian roulette): photons
   leave the emitters and are stored at every non-delta vertex in a preallocated buffer (one slot
   per photon and path length) with position, power, incoming direction and class bits.
   Photons of an ``envmap`` start on a disk rebuilt perpendicular to their direction
   (``SPPM._envmap_origins``): Mitsuba 3.9.1 tilts that disk by the map's ``to_world``, which
   made a rotated map's photons start inside closed rooms (window_envmap: 6x too bright).
3. *Gather*: photons within the radius of each visible point, ``bsdf.eval / |cos|`` times power.
4. *Progressive update*, per pixel: ``N' = N + alpha M``, ``R' = R sqrt(N' / (N + M))``, and the
   flux scaled by ``R'^2 / R^2``.  Dividing the flux by ``pi R^2`` shows that the estimate is the
   mean over iterations of ``Phi_t / (pi R_t^2)``, ``R_t`` the radius used at iteration ``t``: that
   is how it is accumulated here, so per-class sums need no rescaling and stay sparse.

Transport modes: eye paths use ``CAMERA_PATH_MODE`` (Mitsuba's Importance mode, whose dielectrics
refract without the 1/eta^2 radiance factor, as Cycles' do) and photons its adjoint,
``LIGHT_PATH_MODE`` (Radiance mode): a photon leaving a glass of IOR 1.5 gains 2.25x, as a Cycles
camera path that meets an emitter inside glass does (``trainer/mitsuba/scene.py``).  Lights
hidden from the camera are left out of the emission met before the first S vertex.

Classes: the photon's letters from the light (``code = 2 code + bit`` per vertex, ``S`` = the
sampled lobe was delta), then the gather vertex ``D``, then the eye prefix of ``n`` S vertices.
Null interfaces (lights that do not block rays) add no letter and no path length.  Paths longer than
``max_depth`` segments (photon segments + eye segments) are not counted.

Materials with both delta and non-delta lobes (not produced by our scene package, whose materials
are all-delta or all-non-delta): the eye path stops at the first vertex with *any* non-delta lobe and
gathers there with ``bsdf.eval``, which leaves out the delta lobes, so their light is missing
(a bias); such a BSDF gets a warning naming the shape.  Photons stop being stored only at vertices
without a non-delta lobe, and their letter is the lobe actually sampled.

Gather structure, chosen by measurement: a hash grid in Dr.Jit (``HashGrid``) rather than scipy's
``cKDTree``.  Both found exactly the same (pixel, photon) pairs; time to find them, Cornell box,
median of 5 on 2 cores shared with other renders (noisy): 64x64 px and 300k stored photons, KD-trees
(one per side, ``sparse_distance_matrix``) 485 ms, grid 141 ms; 32x32 and 150k photons, 238 ms vs
78 ms.  Building a KD-tree over the photons alone took 70-145 ms (single-threaded); the grid is
built over the visible points (one per pixel, cheap in numpy) and walked by the photons in Dr.Jit.
Only the pairs cross to numpy, once per iteration, never per bounce.

Variance (``variance.R/G/B``): the estimate is the mean of per-iteration terms
``x_t = E_t + Phi_t / (pi R_t^2)``; the reported value is the sample variance of ``x_t`` divided by
the number of iterations.  Limits: the terms are not iid (the radius shrinks, so their bias and
spread drift, and they are correlated through the radius schedule); it measures noise only, never
the density-estimation bias; below two iterations it is +inf; beyond float32 it saturates.
Measured on the 16x16 Cornell box over 6 runs of 8 iterations: its pixel mean was 0.7-0.9 of the
variance between the runs' images (median per-pixel ratio ~1.1).

Contributions that come out NaN or Inf are dropped and counted in ``SPPM.nonfinite``.
"""

import dataclasses
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from addon.core import paths
from trainer import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.mitsuba.scene import CAMERA_PATH_MODE, LIGHT_PATH_MODE, hidden_from_camera

# Initial radius as a fraction of the scene's bounding-box diagonal: scale-free, so mm and km
# scenes get the same number of photons per visible point.
RADIUS_FRACTION = 0.005
# Photons per iteration: what a 64x64 frame gets (25 per pixel), and never more than PHOTONS_MAX.
# Tiny test frames then trace photons for their pixels only (16x16: 6,400, not 100,000); 64x64
# frames (the training set) and larger are unchanged.
PHOTONS_PER_PIXEL = 25
PHOTONS_MAX = 100_000
RR_DEPTH = 5
_RR_MAX = 0.95
# Bound on null interfaces crossed by one path: a ray grazing a stack of light rectangles.
_MAX_NULL_CROSSINGS = 16


@dataclasses.dataclass
class _SceneView:
    """The part of a ``LoadedScene`` SPPM reads; the plugin builds one from a bare Mitsuba scene."""

    mi_scene: object
    resolution: tuple
    max_depth: int
    extent: float


@dataclasses.dataclass
class _VisiblePoints:
    si: object  # mi.SurfaceInteraction3f, one lane per pixel, evaluated
    beta: object  # mi.Spectrum: eye throughput up to the visible point
    prefix: np.ndarray  # S vertices before the visible point, per pixel
    found: np.ndarray  # bool per pixel: the eye path reached a non-delta vertex
    emission: np.ndarray  # (npix, max_depth, 3): emission seen after n S vertices


@dataclasses.dataclass
class _Photons:
    store: dict  # the preallocated photon buffers (Dr.Jit), one slot per photon and path length
    index: object  # mi.UInt32: buffer slots holding a photon
    position: object  # mi.Point3f of the stored photons
    segments: np.ndarray  # path length from the light to the stored hit
    code: np.ndarray  # letters before the hit, nearest the light most significant
    letters: np.ndarray  # number of those letters


def _scatter3(buffer, value, index, active):
    for c in range(3):
        dr.scatter(buffer, value[c], index * 3 + c, active)


def _scatter_add3(buffer, value, index, active):
    for c in range(3):
        dr.scatter_reduce(dr.ReduceOp.Add, buffer, value[c], index * 3 + c, active)


def default_photons(resolution):
    """Photons per iteration for a (width, height) frame: PHOTONS_PER_PIXEL each, at most PHOTONS_MAX."""
    width, height = (int(v) for v in resolution)
    return max(1, min(PHOTONS_MAX, PHOTONS_PER_PIXEL * width * height))


def _gather3(cls, buffer, index):
    return cls(*(dr.gather(mi.Float, buffer, index * 3 + c) for c in range(3)))


def _to_numpy3(vec):
    return np.stack([np.asarray(vec[c]) for c in range(3)], axis=1)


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
                                            ``loaded.scale`` (``RADIUS_FRACTION`` x ``extent``)
    sensor                        Sensor    camera to render (the scene's first)
    ============================= ========= ==========================================================

    Limitations: one eye path per pixel per iteration, so specular surfaces seen by the camera
    converge slowly; the density estimate is biased at any finite radius (corners, edges, thin
    features), consistently vanishing as iterations grow; mixed delta/non-delta BSDFs lose their
    delta lobes (warning).  Scenes are loaded at unit size (``trainer/mitsuba/scene.py``), so
    neither the radius nor Mitsuba's absolute ray offsets depend on the package's units.
    """

    name = "sppm"

    def __init__(self, loaded, seed: int, photons_per_iter: int | None = None, alpha: float = 2 / 3,
                 initial_radius: float | None = None, *, sensor=None):
        self._scene = loaded.mi_scene
        self._sensor = sensor if sensor is not None else self._first_sensor()
        self._width, self._height = (int(v) for v in loaded.resolution)
        self._max_depth = int(loaded.max_depth)
        self._seed = int(seed)
        self._photons = int(default_photons(loaded.resolution) if photons_per_iter is None else photons_per_iter)
        self._alpha = float(alpha)
        self._check_config(loaded)
        r0 = RADIUS_FRACTION * float(loaded.extent) if initial_radius is None else float(initial_radius)
        if not (np.isfinite(r0) and r0 > 0):
            raise ValueError(f"SPPM initial radius must be finite and > 0, got {r0} "
                             f"(scene extent {loaded.extent})")
        npix = self._width * self._height
        self._radius = np.full(npix, r0)
        self._count = np.zeros(npix)
        self._classes = {}  # class id -> (npix, 3) float64 sum over iterations
        self._sum = np.zeros((npix, 3))
        self._sum_sq = np.zeros((npix, 3))
        self.samples = 0
        self.nonfinite = 0  # contributions dropped because they were NaN or Inf
        self._grid = HashGrid()
        _warn_mixed_bsdfs(self._scene)
        self._envmaps = [e for e in self._scene.emitters()
                         if e.class_name() == "EnvironmentMapEmitter"]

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
        estimate = self._add_emission(vps.emission)
        if vps.found.any() and self._max_depth >= 2:
            photons = self._photon_pass(int(photon_seed))
            if photons is not None:
                estimate += self._gather(vps, photons)
        self._sum += estimate
        self._sum_sq += estimate ** 2
        self.samples += 1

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
        while active:
            si = scene.ray_intersect(ray, active)
            # --- emission seen along the eye path (the world when the ray escapes): L S^n E
            seen = active & ((prefix > 0) | ~hidden_from_camera(scene, si))
            le = beta * si.emitter(scene, seen).eval(si, seen)
            _scatter_add3(emission, le, pixel * max_depth + prefix, active)
            valid = active & si.is_valid()
            bsdf = si.bsdf(ray)
            flags = bsdf.flags()
            smooth = valid & mi.has_flag(flags, mi.BSDFFlags.Smooth)
            # --- visible point: the first vertex with any non-delta lobe
            found |= smooth
            vp_o = dr.select(smooth, ray.o, vp_o)
            vp_d = dr.select(smooth, ray.d, vp_d)
            # --- delta vertex (or null interface): follow the sampled direction
            follow = valid & ~smooth
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(follow), sampler.next_2d(follow),
                                          follow)
            crossed = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            beta = dr.select(follow, beta * bsdf_weight, beta)
            prefix = dr.select(follow & ~crossed, prefix + 1, prefix)
            nulls = dr.select(follow & crossed, nulls + 1, nulls)
            ray = dr.select(follow, si.spawn_ray(si.to_world(bs.wo)), ray)
            active = (follow & (prefix + 1 <= max_depth) & (nulls <= _MAX_NULL_CROSSINGS)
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
            emission=np.asarray(emission, np.float64).reshape(npix, self._max_depth, 3))

    @dr.syntax
    def _photon_kernel(self, sampler, store):
        scene, max_depth, slots = self._scene, self._max_depth, self._max_depth - 1
        lane = dr.arange(mi.UInt32, self._photons)
        # --- emission: a photon ray from an emitter chosen by Mitsuba (flux includes its pdf)
        emitter_sample, disk_sample = sampler.next_1d(), sampler.next_2d()
        ray, flux, emitter = scene.sample_emitter_ray(0.0, emitter_sample, disk_sample,
                                                      sampler.next_2d(), True)
        ray = self._envmap_origins(mi.Ray3f(ray), emitter, disk_sample)
        power = mi.Spectrum(flux) / self._photons
        beta = mi.Spectrum(1.0)
        segments = mi.UInt32(1)  # path length from the light to the next hit
        code = mi.UInt32(0)
        letters = mi.UInt32(0)
        nulls = mi.UInt32(0)
        active = dr.any(power != 0.0)
        ctx = mi.BSDFContext(LIGHT_PATH_MODE)
        while active:
            si = scene.ray_intersect(ray, active)
            active &= si.is_valid()
            bsdf = si.bsdf(ray)
            # --- store at non-delta vertices that leave room for at least one eye segment
            keep = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            slot = lane * slots + segments - 1
            _scatter3(store["position"], si.p, slot, keep)
            _scatter3(store["power"], power * beta, slot, keep)
            _scatter3(store["wi"], -ray.d, slot, keep)
            dr.scatter(store["code"], code, slot, keep)
            dr.scatter(store["letters"], letters, slot, keep)
            dr.scatter(store["segments"], segments, slot, keep)
            dr.scatter(store["kept"], True, slot, keep)
            # --- BSDF sampling, the adjoint of the eye paths' transport
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(active), sampler.next_2d(active),
                                          active)
            crossed = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            beta *= bsdf_weight
            bit = dr.select(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta), 1, 0)
            code = dr.select(crossed, code, code * 2 + mi.UInt32(bit))
            letters = dr.select(crossed, letters, letters + 1)
            segments = dr.select(crossed, segments, segments + 1)
            nulls = dr.select(crossed, nulls + 1, nulls)
            ray = si.spawn_ray(si.to_world(bs.wo))
            # --- Russian roulette, then stop when no eye segment would fit
            q = dr.minimum(dr.max(beta), _RR_MAX)
            roulette = active & ~crossed & (letters >= RR_DEPTH)
            beta = dr.select(roulette, beta / q, beta)
            active &= ~roulette | (sampler.next_1d(active) < q)
            active &= (segments + 1 <= max_depth) & (nulls <= _MAX_NULL_CROSSINGS)
            active &= dr.any(beta != 0.0)

    def _envmap_origins(self, ray, emitter, disk_sample):
        """Photon rays of ``envmap`` emitters moved onto the disk perpendicular to their direction.

        Mitsuba 3.9.1's ``envmap.sample_ray`` builds the origin disk perpendicular to the direction
        *before* ``to_world`` (``Frame3f(d)`` with the local ``d``, the ray along the world one):
        with any rotation the disk is tilted, so the photons' cross-section shrinks by the cosine
        between the two (the flux per photon assumes the full ``pi r^2``) and origins fall inside
        the bounding sphere, inside closed rooms.  The origin is rebuilt from the same sample on the
        same disk as Mitsuba's (``set_scene``: the scene's bounding sphere, radius x (1 + eps)), now
        perpendicular to the world direction, which is the distribution the weight is for.
        """
        if not self._envmaps:
            return ray
        bsphere = self._scene.bbox().bounding_sphere()
        radius = max(float(mi.math.RayEpsilon), bsphere.radius * (1 + float(mi.math.RayEpsilon)))
        offset = mi.warp.square_to_uniform_disk_concentric(disk_sample)
        origin = mi.Point3f(bsphere.center) + (mi.Frame3f(ray.d).to_world(
            mi.Vector3f(offset.x, offset.y, 0.0)) - ray.d) * radius
        is_envmap = mi.Bool(False)
        for envmap in self._envmaps:
            is_envmap |= emitter == mi.EmitterPtr(envmap)
        ray.o = dr.select(is_envmap, origin, ray.o)
        return ray

    def _photon_pass(self, seed):
        """Trace and store one iteration's photons; None when no photon was stored."""
        size = self._photons * (self._max_depth - 1)
        store = {"position": dr.zeros(mi.Float, 3 * size), "power": dr.zeros(mi.Float, 3 * size),
                 "wi": dr.zeros(mi.Float, 3 * size), "code": dr.zeros(mi.UInt32, size),
                 "letters": dr.zeros(mi.UInt32, size), "segments": dr.zeros(mi.UInt32, size),
                 "kept": dr.zeros(mi.Bool, size)}
        self._photon_kernel(self._sampler(seed, self._photons), store)
        dr.eval(store)
        index = dr.compress(store["kept"])
        if dr.width(index) == 0:
            return None
        return _Photons(
            store=store, index=index, position=_gather3(mi.Point3f, store["position"], index),
            segments=np.asarray(dr.gather(mi.UInt32, store["segments"], index)).astype(np.int64),
            code=np.asarray(dr.gather(mi.UInt32, store["code"], index)).astype(np.int64),
            letters=np.asarray(dr.gather(mi.UInt32, store["letters"], index)).astype(np.int64))

    # ------------------------------------------------------------------ gather and update
    def _gather(self, vps, photons):
        """Pair photons with visible points, accumulate per class, shrink radii; per-pixel estimate."""
        npix = self._width * self._height
        estimate = np.zeros((npix, 3))
        vp, ph = self._grid.pairs(vps.si.p, np.flatnonzero(vps.found), self._radius, photons.position)
        counts = np.bincount(vp, minlength=npix)
        fits = photons.segments[ph] + vps.prefix[vp] + 1 <= self._max_depth
        vp, ph = vp[fits], ph[fits]
        if len(vp):
            flux = self._pair_flux(vps, photons, vp, ph)
            classes = combined_class_id(photons.code[ph], photons.letters[ph], vps.prefix[vp])
            estimate = self._accumulate(vp, classes, flux / (np.pi * self._radius[vp] ** 2)[:, None])
        self._shrink(counts)
        return estimate

    def _pair_flux(self, vps, photons, vp, ph):
        """beta * f(wo, wi) * Phi per (visible point, photon) pair; ``bsdf.eval`` carries |cos wi|."""
        vp_i = mi.UInt32(vp.astype(np.uint32))
        slot = dr.gather(mi.UInt32, photons.index, mi.UInt32(ph.astype(np.uint32)))
        si = dr.gather(mi.SurfaceInteraction3f, vps.si, vp_i)
        beta = dr.gather(mi.Spectrum, vps.beta, vp_i)
        power = _gather3(mi.Spectrum, photons.store["power"], slot)
        wi = si.to_local(_gather3(mi.Vector3f, photons.store["wi"], slot))
        ctx = mi.BSDFContext(CAMERA_PATH_MODE)
        f_cos = si.bsdf().eval(ctx, si, wi)
        cos = dr.abs(mi.Frame3f.cos_theta(wi))
        flux = dr.select(cos > 1e-7, beta * f_cos * power / cos, 0.0)
        return _to_numpy3(flux).astype(np.float64)

    def _shrink(self, counts):
        """Hachisuka & Jensen's update where photons arrived: N' = N + a M, R' = R sqrt(N'/(N+M))."""
        hit = counts > 0
        n_new = self._count[hit] + self._alpha * counts[hit]
        self._radius[hit] *= np.sqrt(n_new / (self._count[hit] + counts[hit]))
        self._count[hit] = n_new

    def _add_emission(self, emission):
        """Add emission seen after n S vertices as class L S^n E; per-pixel estimate."""
        emission = self._finite(emission)
        for n in range(self._max_depth):
            self._add_class(2 ** (n + 1) - 2, emission[:, n])
        return emission.sum(axis=1)

    def _accumulate(self, pix, classes, rgb):
        """Sparse (pixel, class) sums of this iteration's contributions; per-pixel estimate."""
        npix = self._width * self._height
        rgb = self._finite(rgb)
        ids, inverse = np.unique(classes, return_inverse=True)
        key = inverse * npix + pix
        sums = np.stack([np.bincount(key, weights=rgb[:, c], minlength=len(ids) * npix)
                         for c in range(3)], axis=1).reshape(len(ids), npix, 3)
        for cid, image in zip(ids, sums):
            self._add_class(int(cid), image)
        return sums.sum(axis=0)

    def _finite(self, values):
        bad = ~np.isfinite(values)
        if bad.any():
            self.nonfinite += int(bad.any(axis=-1).sum())
            values = np.where(bad, 0.0, values)
        return values

    def _add_class(self, cid, image):
        if not image.any():
            return
        if cid in self._classes:
            self._classes[cid] += image
        else:
            self._classes[cid] = image.copy()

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
        for cid in sorted(self._classes):
            name = paths.class_name(cid)
            for i, comp in enumerate("RGB"):
                image = self._classes[cid][:, i] / n
                out[paths.class_channel(name, comp)] = image.reshape(shape).astype(np.float32)
        return out


def _cell_hash(cell):
    """Spatial hash of integer cells (Teschner et al. 2003), the same bits in numpy and Dr.Jit."""
    return (cell[0] * 73856093) ^ (cell[1] * 19349663) ^ (cell[2] * 83492791)


class HashGrid:
    """Fixed-radius neighbours between visible points and photons: a hash grid in Dr.Jit.

    The visible points (one per pixel) are bucketed by cell in numpy; each photon then walks the
    2x2x2 cells that can hold a point within the largest radius, in one Dr.Jit kernel that counts
    its pairs and, after a prefix sum, a second one that writes them.  A point is taken only from
    its own cell (so colliding hashes never count it twice) and only within its own radius.
    """

    # Cells a little wider than the search diameter keep a photon's search box within 2 cells
    # per axis despite float32 rounding.
    _CELL = 2.01
    _REACH = 1.001

    def __init__(self):
        self._pair_vp = self._pair_ph = None

    def pairs(self, position, pixels, radius, photons):
        """(pixel, photon) index pairs closer than the pixel's radius; numpy int64 arrays."""
        if len(pixels) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        reach = float(radius[pixels].max())
        size = self._CELL * reach
        points = dr.gather(mi.Point3f, position, mi.UInt32(pixels.astype(np.uint32)))
        lo = mi.Point3f(*(dr.min(points[c]) - size for c in range(3)))
        grid = self._build(points, pixels, radius, lo, size)
        grid.update(photons=photons, reach=dr.opaque(mi.Float, self._REACH * reach))
        counts = self._walk(grid, write=False)
        offsets = dr.prefix_sum(counts)
        total = int(np.asarray(offsets)[-1] + np.asarray(counts)[-1])
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        grid.update(offsets=offsets, pair_vp=dr.zeros(mi.UInt32, total),
                    pair_ph=dr.zeros(mi.UInt32, total))
        self._walk(grid, write=True)
        return (np.asarray(grid["pair_vp"]).astype(np.int64),
                np.asarray(grid["pair_ph"]).astype(np.int64))

    def _build(self, points, pixels, radius, lo, size):
        cell = mi.Vector3i(dr.floor((points - lo) / dr.opaque(mi.Float, size)))
        cells = np.stack([np.asarray(cell[c]) for c in range(3)]).astype(np.uint32)
        table = 1 << int(np.ceil(np.log2(2 * len(pixels))))
        key = _cell_hash(cells) & np.uint32(table - 1)
        order = np.argsort(key, kind="stable")
        start = np.zeros(table + 1, np.uint32)
        np.cumsum(np.bincount(key, minlength=table), out=start[1:])
        sorted_cells = cells[:, order].astype(np.int32)
        return {"lo": lo, "size": dr.opaque(mi.Float, size), "mask": dr.opaque(mi.UInt32, table - 1),
                "start": mi.UInt32(start), "pixel": mi.UInt32(pixels[order].astype(np.uint32)),
                "cell": mi.Vector3i(*(mi.Int32(sorted_cells[c]) for c in range(3))),
                "point": dr.gather(mi.Point3f, points, mi.UInt32(order.astype(np.uint32))),
                "r2": mi.Float((radius[pixels[order]] ** 2).astype(np.float32))}

    @dr.syntax
    def _walk(self, grid, write):
        # One loop over (neighbour cell, bucket entry): a loop per cell would be launched as one
        # kernel per cell, each recomputing the counts of the cells before it.
        p = grid["photons"]
        lane = dr.arange(mi.UInt32, dr.width(p))
        first = mi.Vector3i(dr.floor((p - grid["reach"] - grid["lo"]) / grid["size"]))
        base = grid["offsets"] if write else mi.UInt32(0)
        count = mi.UInt32(0)
        neighbour = mi.UInt32(0)
        cell = mi.Vector3i(first)
        j = mi.UInt32(0)
        end = mi.UInt32(0)
        while (neighbour < 8) | (j < end):
            # --- bucket exhausted: move to the next of the 2x2x2 cells
            advance = j >= end
            step = mi.Vector3i(mi.Int32(neighbour & 1), mi.Int32((neighbour >> 1) & 1),
                               mi.Int32(neighbour >> 2))
            cell = dr.select(advance, first + step, cell)
            key = mi.UInt32(_cell_hash(mi.Vector3u(cell))) & grid["mask"]
            j = dr.select(advance, dr.gather(mi.UInt32, grid["start"], key, advance), j)
            end = dr.select(advance, dr.gather(mi.UInt32, grid["start"], key + 1, advance), end)
            neighbour = dr.select(advance, neighbour + 1, neighbour)
            # --- one candidate: in its own cell and within its own radius
            test = ~advance & (j < end)
            q = dr.gather(mi.Point3f, grid["point"], j, test)
            hit = (test & dr.all(dr.gather(mi.Vector3i, grid["cell"], j, test) == cell)
                   & (dr.squared_norm(q - p) <= dr.gather(mi.Float, grid["r2"], j, test)))
            if write:
                pixel = dr.gather(mi.UInt32, grid["pixel"], j, hit)
                dr.scatter(grid["pair_vp"], pixel, base + count, hit)
                dr.scatter(grid["pair_ph"], lane, base + count, hit)
            count = dr.select(hit, count + 1, count)
            j = dr.select(test, j + 1, j)
        return count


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
                          float(dr.norm(bbox.max - bbox.min)))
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
