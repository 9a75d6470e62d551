"""SPPM's photon pass: photons leave the emitters and are stored at every non-delta vertex.

One Dr.Jit loop with Russian roulette traces every photon of an iteration; a photon is stored in a
preallocated buffer (one slot per photon and path length) with its position, power, incoming
direction and class bits (``code = 2 code + bit`` per vertex, ``S`` = the sampled lobe was delta).
Photons travel in ``LIGHT_PATH_MODE``, the adjoint of the eye paths' transport
(``trainer/render/mitsuba/scene.py``).  Photons of an ``envmap`` start on a disk rebuilt
perpendicular to their direction (``PhotonTracer._envmap_origins``).
"""

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.mitsuba.scene import LIGHT_PATH_MODE, partly_transparent, transparent_choice

RR_DEPTH = 5
RR_MAX = 0.95
# Bound on null interfaces crossed by one path: a ray grazing a stack of light rectangles.
MAX_NULL_CROSSINGS = 16


@dataclasses.dataclass
class Photons:
    store: dict  # the preallocated photon buffers (Dr.Jit), one slot per photon and path length
    index: object  # mi.UInt32: buffer slots holding a photon
    position: object  # mi.Point3f of the stored photons
    segments: np.ndarray  # path length from the light to the stored hit
    code: np.ndarray  # letters before the hit, nearest the light most significant
    letters: np.ndarray  # number of those letters


# Dr.Jit buffers of 3-vectors are stored flat (x0 y0 z0 x1 ...); SPPM's eye pass and gather use them too.
def scatter3(buffer, value, index, active):
    for c in range(3):
        dr.scatter(buffer, value[c], index * 3 + c, active)


def scatter_add3(buffer, value, index, active):
    for c in range(3):
        dr.scatter_reduce(dr.ReduceOp.Add, buffer, value[c], index * 3 + c, active)


def gather3(cls, buffer, index):
    return cls(*(dr.gather(mi.Float, buffer, index * 3 + c) for c in range(3)))


def to_numpy3(vec):
    return np.stack([np.asarray(vec[c]) for c in range(3)], axis=1)


class PhotonTracer:
    """Traces ``count`` photons per iteration through ``scene``, paths of at most ``max_depth``
    segments (a stored photon leaves room for one eye segment)."""

    def __init__(self, scene, max_depth, count):
        self._scene, self._max_depth, self._photons = scene, int(max_depth), int(count)
        self._envmaps = [e for e in scene.emitters() if e.class_name() == "EnvironmentMapEmitter"]

    @dr.syntax
    def _kernel(self, sampler, store):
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
        transparent = partly_transparent(scene)   # a Python-level branch: other scenes trace as before
        while active:
            si = scene.ray_intersect(ray, active)
            active &= si.is_valid()
            bsdf = si.bsdf(ray)
            passing, pass_weight, rest = mi.Bool(False), mi.Spectrum(1.0), mi.Float(1.0)
            if dr.hint(transparent, mode="scalar"):  # a mask's transparent part (scene.transparent_choice)
                passing, pass_weight, rest = transparent_choice(bsdf, si, sampler.next_1d(active), active)
            # --- store at non-delta vertices that leave room for at least one eye segment
            # (a mask's vertex: power / rest, gathered with the mask's eval, which is rest x the nested one)
            keep = active & ~passing & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            slot = lane * slots + segments - 1
            scatter3(store["position"], si.p, slot, keep)
            scatter3(store["power"], power * beta / dr.select(keep, rest, 1.0), slot, keep)
            scatter3(store["wi"], -ray.d, slot, keep)
            dr.scatter(store["code"], code, slot, keep)
            dr.scatter(store["letters"], letters, slot, keep)
            dr.scatter(store["segments"], segments, slot, keep)
            dr.scatter(store["kept"], True, slot, keep)
            # --- BSDF sampling, the adjoint of the eye paths' transport
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(active) * rest, sampler.next_2d(active),
                                          active)
            bs.wo[passing] = -si.wi
            bs.sampled_type[passing] = mi.UInt32(+mi.BSDFFlags.Null)
            bsdf_weight[passing] = pass_weight
            crossed = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            beta *= bsdf_weight
            bit = dr.select(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta), 1, 0)
            code = dr.select(crossed, code, code * 2 + mi.UInt32(bit))
            letters = dr.select(crossed, letters, letters + 1)
            segments = dr.select(crossed, segments, segments + 1)
            nulls = dr.select(crossed, nulls + 1, nulls)
            ray = si.spawn_ray(si.to_world(bs.wo))
            # --- Russian roulette, then stop when no eye segment would fit
            q = dr.minimum(dr.max(beta), RR_MAX)
            roulette = active & ~crossed & (letters >= RR_DEPTH)
            beta = dr.select(roulette, beta / q, beta)
            active &= ~roulette | (sampler.next_1d(active) < q)
            active &= (segments + 1 <= max_depth) & (nulls <= MAX_NULL_CROSSINGS)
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

    def trace(self, sampler):
        """Trace and store one iteration's photons (``sampler``: one lane per photon); None when
        no photon was stored."""
        size = self._photons * (self._max_depth - 1)
        store = {"position": dr.zeros(mi.Float, 3 * size), "power": dr.zeros(mi.Float, 3 * size),
                 "wi": dr.zeros(mi.Float, 3 * size), "code": dr.zeros(mi.UInt32, size),
                 "letters": dr.zeros(mi.UInt32, size), "segments": dr.zeros(mi.UInt32, size),
                 "kept": dr.zeros(mi.Bool, size)}
        self._kernel(sampler, store)
        dr.eval(store)
        index = dr.compress(store["kept"])
        if dr.width(index) == 0:
            return None
        return Photons(
            store=store, index=index, position=gather3(mi.Point3f, store["position"], index),
            segments=np.asarray(dr.gather(mi.UInt32, store["segments"], index)).astype(np.int64),
            code=np.asarray(dr.gather(mi.UInt32, store["code"], index)).astype(np.int64),
            letters=np.asarray(dr.gather(mi.UInt32, store["letters"], index)).astype(np.int64))
