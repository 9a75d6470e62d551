"""Cycles' spot light (radius 0) with its Spot Blend as a Mitsuba 3 emitter plugin (``autoblend_spot``).

Cycles scales a spot's intensity by ``smoothstep((cos t - cos c) / ((1 - cos c) b))``
(``src/kernel/light/spot.h``, ``spot_light_attenuation``; ``spot_smooth`` from ``scene/light.cpp``):
``t`` the angle from the axis, ``c`` half the Spot Size, ``b`` the Spot Blend; b = 0 is a hard
edge.  Mitsuba's own ``spot`` blends linearly in angle instead, so the package's
``beam_width_deg`` (the angle inside which the intensity is full: ``cos w = cos c + (1 - cos c) b``)
is read as the end of Cycles' smoothstep in cosine here.

A point (delta position) emitter: ``sample_direction`` for next-event estimation, ``sample_ray``
for photons (directions uniform in the cone of half-angle ``c``), never hit by rays.
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


class SpotEmitter(mi.Emitter):
    """Plugin ``autoblend_spot``: a point emitting along its local +Z (Mitsuba's spot frame).

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``to_world`` | transform | position and frame (no scale) | identity |
    | ``intensity`` | RGB | W/sr on the axis | 1 |
    | ``cutoff_angle`` | degrees in (0, 90] | half the Spot Size | 20 |
    | ``beam_width`` | degrees in [0, cutoff] | full intensity inside it | cutoff |
    """

    def __init__(self, props):
        mi.Emitter.__init__(self, props)
        m = np.array(props.get("to_world", mi.ScalarTransform4f()).matrix, dtype=np.float64)
        self.position = mi.ScalarPoint3f(*m[:3, 3])
        self.frame = [mi.ScalarVector3f(*(m[:3, k] / np.linalg.norm(m[:3, k]))) for k in range(3)]
        self.intensity = mi.ScalarColor3f(*np.asarray(props.get("intensity", mi.ScalarColor3f(1.0)), np.float64))
        cutoff = float(props.get("cutoff_angle", 20.0))
        beam = float(props.get("beam_width", cutoff))
        if not (0.0 < cutoff <= 90.0 and 0.0 <= beam <= cutoff):
            raise ValueError(f"autoblend_spot {self.id()!r}: need 0 < cutoff_angle <= 90 and 0 <= beam_width <= "
                             f"cutoff_angle, not {cutoff} and {beam}")
        self.cos_cutoff = float(np.cos(np.radians(cutoff)))
        self.cos_beam = float(np.cos(np.radians(beam)))
        self.m_flags = +mi.EmitterFlags.DeltaPosition

    def _falloff(self, cos_theta):
        """Cycles' attenuation at the cosine to the axis: a hard edge, or its smoothstep in cosine."""
        if self.cos_beam <= self.cos_cutoff:
            return dr.select(cos_theta > self.cos_cutoff, 1.0, 0.0)
        x = dr.clip((cos_theta - self.cos_cutoff) / (self.cos_beam - self.cos_cutoff), 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)

    def _axis_cos(self, d):
        return dr.dot(d, mi.Vector3f(self.frame[2]))

    def sample_direction(self, it, sample, active=True):
        ds = dr.zeros(mi.DirectionSample3f)
        ds.p = mi.Point3f(self.position)
        d = ds.p - it.p
        dist2 = dr.squared_norm(d)
        ds.dist = dr.sqrt(dist2)
        ds.d = d / ds.dist
        ds.n = -ds.d
        ds.pdf = 1.0
        ds.delta = True
        ds.time = it.time
        ds.emitter = mi.EmitterPtr(self)
        weight = mi.Color3f(self.intensity) * self._falloff(self._axis_cos(-ds.d)) / dist2
        return ds, dr.select(active, weight, 0.0)

    def pdf_direction(self, it, ds, active=True):
        return mi.Float(0.0)

    def eval_direction(self, it, ds, active=True):
        return mi.Color3f(self.intensity) * self._falloff(self._axis_cos(-ds.d)) / dr.square(ds.dist)

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        local = mi.warp.square_to_uniform_cone(sample3, self.cos_cutoff)
        pdf = mi.warp.square_to_uniform_cone_pdf(local, self.cos_cutoff)
        x, y, z = (mi.Vector3f(v) for v in self.frame)
        d = x * local.x + y * local.y + z * local.z
        ray = mi.Ray3f(mi.Point3f(self.position), d, time)
        return ray, mi.Color3f(self.intensity) * self._falloff(local.z) / pdf

    def eval(self, si, active=True):
        return mi.Color3f(0.0)

    def bbox(self):
        return mi.ScalarBoundingBox3f(self.position)

    def to_string(self):
        return (f"SpotEmitter[position={self.position}, intensity={self.intensity}, "
                f"cos_cutoff={self.cos_cutoff}, cos_beam={self.cos_beam}]")


mi.register_emitter("autoblend_spot", lambda props: SpotEmitter(props))
