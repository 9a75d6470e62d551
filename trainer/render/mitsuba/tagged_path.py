"""Path tracer that tags every contribution with its full Heckbert class (``autoblend_path``).

One wavefront of pixels x spp camera paths per pass, traced in a single symbolic Dr.Jit loop;
each contribution (emission found by a BSDF-sampled ray, or next-event estimation) is
scatter-added into a (class slot, pixel) buffer from ``trainer.render.mitsuba.accumulate``, so the cost
per sample does not depend on how many classes occur.  A next-event estimate and the emission
found by the non-delta BSDF sample leaving the same vertex share a class and are scattered
together, about one scatter per bounce.  The pass is frozen (``dr.freeze``): Python traces it
once per scene and configuration.  ``TaggedPath`` is the progressive ``Algorithm`` of the
equal-time driver (``trainer.render.dispatch``).
"""

import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import mis_weight

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.mitsuba.accumulate import Accumulator, PassBuffers
from trainer.render.mitsuba.photons import MAX_NULL_CROSSINGS
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, hidden_from_camera, partly_transparent, transparent_choice
from trainer.render.seeds import derived_seed

SITES = 3  # buffers.add call sites in one trace (each needs its own overflow counter)
MAX_OVERFLOW = 1 << 22  # contributions of unmapped classes one pass can hold per site


class TaggedPathIntegrator(mi.SamplingIntegrator):
    r"""Unidirectional path tracer with NEE, MIS and Russian roulette, tagging Heckbert classes.

    .. list-table::
       * - max_depth
         - int
         - Longest path, in segments (1 = emitters seen directly, 2 = direct light).  Same
           meaning as the scene package's ``max_path_length``.  Default 10; -1 is refused
           (the class table needs a bound).
       * - rr_depth
         - int
         - Depth (scattering vertices) from which Russian roulette may stop a path.  Default 5.

    Vertices are tagged from the eye: the vertex just found is nearer the light than all
    earlier ones, so ``code += bit << k; k += 1`` with ``bit = 1`` when a delta lobe was sampled
    (S) and 0 otherwise (D); a contribution ending after ``k`` vertices has class id
    ``2**k - 1 + code`` (``addon/core/paths.py``).  Next-event estimation only evaluates
    non-delta lobes, so it tags its vertex D.

    Transport follows Cycles, not Mitsuba's Radiance mode: camera paths carry Importance-mode
    BSDFs, whose dielectrics leave out the 1/eta^2 per refraction (``scene.CAMERA_PATH_MODE``),
    and lights hidden from the camera (``scene.hidden_from_camera``) are not seen by the camera
    segment, only after a scattering vertex.

    Surfaces with a ``null`` BSDF (the scene loader's light objects) are passed through: they
    emit, they are not vertices and do not count towards ``max_depth`` (a Cycles light is not
    geometry).  Shadow rays stop at them, and the segment behind one then carries the full
    (non-MIS) weight, which keeps the estimate unbiased.  Mitsuba's own ``path`` counts such a
    pass-through as a bounce, the only difference between the two.  A partly transparent surface
    (a ``mask``: the Principled BSDF's Alpha) is passed in the same way with probability 1 - opacity
    (``scene.transparent_choice``) and is otherwise a vertex of its nested BSDF.  In a scene with
    one, shadow rays instead pass every such surface and light object with weight its null
    transmission (``shadow_transmission``: Cycles' transparent shadows), and MIS holds across
    passes: blocked shadow rays left the light behind a panel of Alpha 0.5 to BSDF samples alone,
    4x the variance of the board's blue channel.

    Limitations: RGB variants only, pinhole sensors with a 1 px box filter (each sample lands
    in the pixel that contains it), no media, non-finite samples are dropped (counted as 0).
    ``render()`` returns the untagged image so that ``mi.render`` works; the class buffers come
    from ``trace()``.
    """

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.max_depth = props.get("max_depth", 10)
        self.rr_depth = props.get("rr_depth", 5)
        if not isinstance(self.max_depth, int) or self.max_depth < 1:
            raise ValueError(f"autoblend_path: max_depth must be an integer >= 1, got "
                             f"{self.max_depth!r}")
        if not isinstance(self.rr_depth, int) or self.rr_depth < 1:
            raise ValueError(f"autoblend_path: rr_depth must be an integer >= 1, got "
                             f"{self.rr_depth!r}")

    def to_string(self):
        return f"TaggedPathIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}]"

    # -----------------------------------------------------------------------------------------
    def trace(self, scene, sensor, seed, spp, buffers):
        """Trace one wavefront of ``spp`` samples per pixel into ``buffers`` (PassBuffers).

        ``seed``: an int, or a ``mi.UInt32`` (what a frozen caller passes, so that a new seed
        does not mean a new trace).
        """
        width, height = sensor.film().crop_size()
        sampler = sensor.sampler().clone()
        sampler.set_sample_count(spp)
        sampler.set_samples_per_wavefront(spp)
        sampler.seed(seed if isinstance(seed, mi.UInt32) else dr.opaque(mi.UInt32, seed),
                     width * height * spp)
        pixel = dr.arange(mi.UInt32, width * height * spp) // dr.opaque(mi.UInt32, spp)
        pos = mi.Vector2f(mi.Float(pixel % width), mi.Float(pixel // width)) + sampler.next_2d()
        ray, weight = sensor.sample_ray(0.0, 0.0, pos / mi.ScalarVector2f(width, height),
                                        mi.Point2f(0.5))
        radiance = self._sample(scene, sampler, ray, mi.Spectrum(weight), pixel, buffers)
        buffers.add_sample(pixel, radiance)

    @dr.syntax
    def _sample(self, scene, sampler, ray, beta, pixel, buffers):
        ctx = mi.BSDFContext(CAMERA_PATH_MODE)  # Cycles' dielectric convention (scene.py)
        ray = mi.Ray3f(ray)
        L = mi.Spectrum(0.0)
        depth = mi.UInt32(0)          # scattering vertices so far (Heckbert k)
        code = mi.UInt32(0)           # their S/D bits, the latest most significant
        prev_si = dr.zeros(mi.SurfaceInteraction3f)
        prev_pdf = mi.Float(1.0)
        prev_delta = mi.Bool(True)
        # The next-event estimate at a vertex and the emission found by the BSDF sample leaving
        # it have the same class when that sample was not delta: they are summed per lane and
        # scattered once ("pending"), which halves the scatters.
        pend = mi.Spectrum(0.0)
        pend_class = mi.UInt32(0)
        active = mi.Bool(True)
        max_depth = mi.UInt32(self.max_depth)
        transparent = partly_transparent(scene)   # a Python-level branch: other scenes trace as before
        while dr.hint(active, max_iterations=-1, label="autoblend_path"):
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=depth == 0)
            bsdf = si.bsdf(ray)
            if dr.hint(transparent, mode="scalar"):
                passing, pass_weight, rest = transparent_choice(bsdf, si, sampler.next_1d(), si.is_valid())
                beta[passing] = beta * pass_weight
            else:
                passing, rest = si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null), mi.Float(1.0)

            # ---- Emission found by the previous BSDF sample (class of the path so far) ----
            ds = mi.DirectionSample3f(scene, si, prev_si)
            em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_delta)
            mis = mis_weight(prev_pdf, dr.select(prev_delta, 0.0, em_pdf))
            seen = (depth > 0) | ~hidden_from_camera(scene, si)
            Le = _finite(beta * mis * ds.emitter.eval(si, seen & (prev_pdf > 0.0)))
            em_class = (mi.UInt32(1) << depth) - 1 + code
            join = em_class == pend_class
            buffers.add(pixel, pend_class, pend, active & ~join, site=0)  # only mixed BSDFs
            pend = dr.select(join, pend, 0.0) + Le
            pend_class = em_class
            L += Le

            # ---- Pass through null surfaces: not a vertex, full weight beyond ----
            ray[passing] = si.spawn_ray(ray.d)
            if dr.hint(not transparent, mode="scalar"):  # else shadow rays pass too: MIS stays
                prev_delta |= passing
            active &= si.is_valid()
            vertex = active & ~passing
            vertex &= depth + 1 < max_depth

            # ---- Emitter sampling (next-event estimation: this vertex is D) ----
            active_em = vertex & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), not transparent,
                                                           active_em)
            active_em &= ds.pdf != 0.0
            if dr.hint(transparent, mode="scalar"):
                em_weight *= shadow_transmission(scene, si, ds, active_em)
            wo = si.to_local(ds.d)
            bsdf_val, bsdf_pdf, bs, bsdf_weight = bsdf.eval_pdf_sample(
                ctx, si, wo, sampler.next_1d() * rest, sampler.next_2d(), vertex)
            if dr.hint(transparent, mode="scalar"):  # the vertex of a mask's nested BSDF (scene.transparent_choice)
                bsdf_val = bsdf_val / dr.select(vertex, rest, 1.0)   # its pdf stays: MIS with bs.pdf
            mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf))
            Ld = dr.select(active_em, _finite(beta * bsdf_val * em_weight * mis_em), 0.0)
            buffers.add(pixel, pend_class, pend, vertex, site=1)
            pend[vertex] = Ld
            pend_class[vertex] = (mi.UInt32(2) << depth) - 1 + code
            L += Ld

            # ---- BSDF sampling: the new vertex gets its S/D bit ----
            delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            code[vertex] = code + dr.select(delta, mi.UInt32(1) << depth, 0)
            depth[vertex] = depth + 1
            ray[vertex] = si.spawn_ray(si.to_world(bs.wo))
            beta[vertex] = beta * bsdf_weight
            prev_si[vertex] = si
            prev_pdf[vertex] = bs.pdf
            prev_delta[vertex] = delta

            # ---- Stopping: depth limit, zero throughput, Russian roulette ----
            beta_max = dr.max(beta)
            rr_prob = dr.minimum(beta_max, 0.95)
            rr_active = depth >= self.rr_depth
            survive = sampler.next_1d() < rr_prob
            beta[vertex & rr_active] = beta * dr.rcp(rr_prob)
            active &= passing | (vertex & (~rr_active | survive) & (beta_max != 0.0))
            buffers.add(pixel, pend_class, pend, ~active, site=2)  # the path ends here
        return L

    def render(self, scene, sensor=None, seed=0, spp=0, develop=True, evaluate=True):
        """Untagged RGB image (H, W, 3), so that ``mi.render(scene, integrator=...)`` works."""
        sensor = scene.sensors()[0] if sensor is None or isinstance(sensor, int) else sensor
        width, height = sensor.film().crop_size()
        spp = spp or sensor.sampler().sample_count()
        accumulator = Accumulator(width * height, self.max_depth)
        accumulator.run_pass(lambda buffers: self.trace(scene, sensor, seed, spp, buffers),
                             width * height * spp, SITES, spp)
        return mi.TensorXf(accumulator.total.ravel() / spp, shape=(height, width, 3))


@dr.syntax
def shadow_transmission(scene, si, ds, active):
    """Null transmission along the shadow ray from ``si`` to the emitter sample ``ds``: the product
    over the surfaces it crosses (1 for a light object, 1 - opacity for a ``mask``, 0 for an opaque
    surface, which ends it), at most ``MAX_NULL_CROSSINGS`` of them."""
    ray = si.spawn_ray_to(ds.p)
    transmission = mi.Spectrum(1.0)
    crossings = mi.UInt32(0)
    active = mi.Bool(active)
    while active:
        hit = scene.ray_intersect(ray, mi.RayFlags.All, False, active)
        crossed = active & hit.is_valid()
        transmission[crossed] = transmission * hit.bsdf(ray).eval_null_transmission(hit, crossed)
        ray[crossed] = hit.spawn_ray_to(ds.p)
        crossings += 1
        active = crossed & dr.any(transmission != 0.0)
        transmission[active & (crossings > MAX_NULL_CROSSINGS)] = 0.0
        active &= crossings <= MAX_NULL_CROSSINGS
    return transmission


def _finite(value):
    """Drop a non-finite contribution (a degenerate sample) instead of poisoning the pixel."""
    return dr.select(dr.all(dr.isfinite(value)), value, 0.0)


mi.register_integrator("autoblend_path", lambda props: TaggedPathIntegrator(props))


class TaggedPath:
    """Progressive tagged path tracing of a loaded scene package (the ``path`` Algorithm)."""

    name = "path"

    def __init__(self, loaded, seed, spp_per_pass=4, rr_depth=5, columns=None):
        if int(spp_per_pass) < 1:
            raise ValueError(f"spp_per_pass must be >= 1, got {spp_per_pass}")
        self.loaded = loaded
        self.seed = int(seed)
        self.spp_per_pass = int(spp_per_pass)
        self.integrator = mi.load_dict({"type": "autoblend_path", "max_depth": loaded.max_depth,
                                        "rr_depth": int(rr_depth)})
        width, height = loaded.resolution
        # ``columns``: a reduced render for those feature names (trainer/render/columns.py).
        self.accumulator = Accumulator(width * height, loaded.max_depth, columns)
        # Room for one unmapped contribution per camera path, at most MAX_OVERFLOW (a list that
        # overflows costs a re-trace, not a loss; 256 spp per pass at 720p asked for 14 GB).  A reduced
        # render maps every class, so it never overflows.
        self.overflow_capacity = 1 if columns is not None else min(width * height * self.spp_per_pass,
                                                                   MAX_OVERFLOW)
        self.reruns = 0

    @property
    def samples(self):
        return self.accumulator.samples

    def step(self):
        """One pass of ``spp_per_pass`` samples per pixel with a fresh seed."""
        seed = mi.UInt32(derived_seed(self.seed, self.accumulator.passes))
        scene = self.loaded.mi_scene

        def trace(buffers):
            arrays, static = buffers.state()
            buffers.update(_frozen_trace(self.integrator, scene, seed, self.spp_per_pass,
                                         arrays, static + (self.loaded.serial,)))

        self.reruns += self.accumulator.run_pass(trace, self.overflow_capacity, SITES,
                                                 self.spp_per_pass)

    def result(self):
        width, height = self.loaded.resolution
        return self.accumulator.channels(width, height)


# One recording per (scene, resolution, spp, slot-buffer size): keep the recent ones only, and
# do not warn about re-recording, which every new scene or class-slot growth legitimately causes.
@dr.freeze(limit=16, warn_after=1 << 30)
def _frozen_trace(integrator, scene, seed, spp, arrays, static):
    """One pass, traced in Python once and replayed afterwards: Python tracing of the loop
    body cost more than the kernel itself on small passes (32x32 px, 16 spp: 66 ms -> 30 ms
    per pass, measured on the shared machine)."""
    buffers = PassBuffers.view(arrays, static[:-1])   # the last entry only keys the scene
    integrator.trace(scene, scene.sensors()[0], seed, spp, buffers)
    return buffers.state()[0]
