"""Cycles' spot light with its Spot Blend as Mitsuba 3 emitter plugins: ``autoblend_spot`` (radius 0)
and ``autoblend_spot_sphere`` (radius > 0, Soft Falloff off).

Cycles scales a spot's intensity by ``smoothstep((cos t - cos c) / ((1 - cos c) b))``
(``src/kernel/light/spot.h``, ``spot_light_attenuation``; ``spot_smooth`` from ``scene/light.cpp``):
``t`` the angle from the axis, ``c`` half the Spot Size, ``b`` the Spot Blend; b = 0 is a hard
edge.  Mitsuba's own ``spot`` blends linearly in angle instead, so the package's
``beam_width_deg`` (the angle inside which the intensity is full: ``cos w = cos c + (1 - cos c) b``)
is read as the end of Cycles' smoothstep in cosine here.

``autoblend_spot`` is a point (delta position) emitter: ``sample_direction`` for next-event
estimation, ``sample_ray`` for photons (directions uniform in the cone of half-angle ``c``), never
hit by rays.

``autoblend_spot_sphere`` is Cycles' spot of radius r > 0 (``spot_light_sample`` and
``spot_light_sample_from_intersection`` with ``is_sphere``): the sphere light of a point light
of that radius, radiance L = Power / (4 pi^2 r^2) x Color, whose every ray is attenuated by the
same smoothstep of the angle between **the ray's direction** and the axis (not the direction from
the centre), so every point of the sphere emits the same cone of directions.  It is the emitter of
a ``sphere`` shape with a ``null`` BSDF (the loader's light objects): BSDF and camera rays hit it
(Cycles' ``spot_light_intersect``; from outside a ray meets the front, the side it emits from), and
``eval`` reads the direction from the hit.  Next-event estimation samples, as Cycles, the sphere's
visible cone uniformly, or the cone of directions that can carry light (half-angle c around the
reversed axis) where that is the narrower one, samples of it that miss the sphere carrying nothing;
``pdf_direction`` is that density, so MIS with BSDF sampling is exact.  Photons (``sample_ray``)
take a direction uniform in the spot's cone and start on the half of the sphere facing it, from a
uniform point of its projected disk (weight L x falloff x pi r^2 x the cone's solid angle).
Shading points inside the sphere get no light from it here (Cycles gives them the unattenuated
radiance), as for the loader's ``sphere`` lights, whose Mitsuba area emitter is one-sided too.
"""

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


def _cone(props, plugin, name):
    """``(position, frame columns, cos cutoff, cos beam)`` of a spot plugin's properties, validated."""
    m = np.array(props.get("to_world", mi.ScalarTransform4f()).matrix, dtype=np.float64)
    frame = [mi.ScalarVector3f(*(m[:3, k] / np.linalg.norm(m[:3, k]))) for k in range(3)]
    cutoff = float(props.get("cutoff_angle", 20.0))
    beam = float(props.get("beam_width", cutoff))
    if not (0.0 < cutoff <= 90.0 and 0.0 <= beam <= cutoff):
        raise ValueError(f"{plugin} {name!r}: need 0 < cutoff_angle <= 90 and 0 <= beam_width <= "
                         f"cutoff_angle, not {cutoff} and {beam}")
    return mi.ScalarPoint3f(*m[:3, 3]), frame, math.cos(math.radians(cutoff)), math.cos(math.radians(beam))


def falloff(cos_theta, cos_cutoff, cos_beam):
    """Cycles' attenuation at the cosine to the axis: a hard edge, or its smoothstep in cosine."""
    if cos_beam <= cos_cutoff:
        return dr.select(cos_theta > cos_cutoff, 1.0, 0.0)
    x = dr.clip((cos_theta - cos_cutoff) / (cos_beam - cos_cutoff), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def uniform_cone(sample, one_minus_cos):
    """A direction uniform in the cone around +Z whose half-angle t has 1 - cos t = ``one_minus_cos``
    (pdf 1 / (2 pi one_minus_cos)); parametrised by 1 - cos, so a tiny cone keeps its precision
    in float32 (Cycles' ``sample_uniform_cone``)."""
    u = sample.x * one_minus_cos
    sin_t = dr.sqrt(dr.maximum(u * (2.0 - u), 0.0))
    phi = 2.0 * dr.pi * sample.y
    return mi.Vector3f(dr.cos(phi) * sin_t, dr.sin(phi) * sin_t, 1.0 - u)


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
        self.position, self.frame, self.cos_cutoff, self.cos_beam = _cone(props, "autoblend_spot", self.id())
        self.intensity = mi.ScalarColor3f(*np.asarray(props.get("intensity", mi.ScalarColor3f(1.0)), np.float64))
        self.m_flags = +mi.EmitterFlags.DeltaPosition

    def _falloff(self, cos_theta):
        return falloff(cos_theta, self.cos_cutoff, self.cos_beam)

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


class SpotSphereEmitter(mi.Emitter):
    """Plugin ``autoblend_spot_sphere``: the emitter of a ``sphere`` shape of the same centre and
    radius; its cone along the local +Z of ``to_world`` (the spot frame of ``autoblend_spot``).

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``to_world`` | transform | centre and frame (no scale) | identity |
    | ``radius`` | float > 0 | the sphere's radius | required |
    | ``radiance`` | RGB | leaving the sphere along the axis | 1 |
    | ``cutoff_angle`` | degrees in (0, 90] | half the Spot Size | 20 |
    | ``beam_width`` | degrees in [0, cutoff] | full radiance inside it | cutoff |
    """

    def __init__(self, props):
        mi.Emitter.__init__(self, props)
        self.center, frame, self.cos_cutoff, self.cos_beam = _cone(props, "autoblend_spot_sphere", self.id())
        self.axis = frame[2]
        self.radius = float(props.get("radius", 0.0))
        if not self.radius > 0.0:
            raise ValueError(f"autoblend_spot_sphere {self.id()!r}: need a radius > 0, not {self.radius}")
        self.radiance = mi.ScalarColor3f(*np.asarray(props.get("radiance", mi.ScalarColor3f(1.0)), np.float64))
        # 1 - cos of the cone of directions that carry light.
        self.spread = 2.0 * math.sin(math.acos(self.cos_cutoff) / 2.0) ** 2
        self.m_flags = +mi.EmitterFlags.Surface

    def _radiance(self, w, active):
        """Radiance leaving the sphere along the unit direction ``w``."""
        attenuation = falloff(dr.dot(w, mi.Vector3f(self.axis)), self.cos_cutoff, self.cos_beam)
        return dr.select(active, mi.Color3f(self.radiance) * attenuation, 0.0)

    def _strategy(self, p):
        """Cycles' choice of directions to sample from ``p``: ``(cone axis, its 1 - cos, the
        sphere's visible cone?, p outside the sphere?)``."""
        towards = mi.Point3f(self.center) - p
        dist2 = dr.squared_norm(towards)
        sin2 = self.radius ** 2 / dist2
        visible = sin2 / (1.0 + dr.sqrt(dr.maximum(1.0 - sin2, 0.0)))   # 1 - cos, without cancellation
        narrower = visible < self.spread
        axis = dr.select(narrower, towards * dr.rsqrt(dist2), -mi.Vector3f(self.axis))
        return axis, dr.select(narrower, visible, self.spread), narrower, dist2 > self.radius ** 2

    def sample_direction(self, it, sample, active=True):
        axis, one_minus_cos, narrower, outside = self._strategy(it.p)
        d = mi.Frame3f(axis).to_world(uniform_cone(sample, one_minus_cos))
        # ---- the first hit of the sphere along d (always, up to rounding, in its visible cone)
        towards = mi.Point3f(self.center) - it.p
        along = dr.dot(towards, d)
        gap = self.radius ** 2 - dr.squared_norm(towards - along * d)
        hit = mi.Bool(active) & outside & (along > 0.0) & (narrower | (gap >= 0.0))
        t = along - dr.sqrt(dr.maximum(gap, 0.0))
        n = dr.normalize(it.p + t * d - mi.Point3f(self.center))
        ds = dr.zeros(mi.DirectionSample3f)
        ds.p = mi.Point3f(self.center) + n * self.radius   # on the sphere, as Cycles remaps it
        ds.n = n
        ds.d = d
        ds.dist = dr.norm(ds.p - it.p)
        ds.pdf = dr.select(hit, dr.rcp(2.0 * dr.pi * one_minus_cos), 0.0)
        ds.delta = mi.Bool(False)
        ds.time = it.time
        ds.emitter = mi.EmitterPtr(self)
        return ds, self._radiance(-d, hit) * (2.0 * dr.pi * one_minus_cos)

    def pdf_direction(self, it, ds, active=True):
        _, one_minus_cos, narrower, outside = self._strategy(it.p)
        inside_cone = narrower | (dr.dot(ds.d, -mi.Vector3f(self.axis)) >= self.cos_cutoff)
        return dr.select(mi.Bool(active) & outside & inside_cone, dr.rcp(2.0 * dr.pi * one_minus_cos), 0.0)

    def eval_direction(self, it, ds, active=True):
        outside = dr.squared_norm(mi.Point3f(self.center) - it.p) > self.radius ** 2
        return self._radiance(-ds.d, mi.Bool(active) & outside)

    def eval(self, si, active=True):
        w = si.to_world(si.wi)   # towards the ray's origin: the direction the light leaves in
        return self._radiance(w, mi.Bool(active) & (dr.dot(w, si.n) > 0.0))

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        w = mi.Frame3f(mi.Vector3f(self.axis)).to_world(uniform_cone(sample3, self.spread))
        disk = mi.warp.square_to_uniform_disk_concentric(sample2)
        height = dr.sqrt(dr.maximum(1.0 - dr.squared_norm(disk), 0.0))
        origin = mi.Point3f(self.center) + mi.Frame3f(w).to_world(mi.Vector3f(disk.x, disk.y, height)) * self.radius
        weight = self._radiance(w, active) * (dr.pi * self.radius ** 2 * 2.0 * dr.pi * self.spread)
        return mi.Ray3f(origin, w, time), weight

    def bbox(self):
        return mi.ScalarBoundingBox3f(self.center - self.radius, self.center + self.radius)

    def to_string(self):
        return (f"SpotSphereEmitter[center={self.center}, radius={self.radius}, radiance={self.radiance}, "
                f"cos_cutoff={self.cos_cutoff}, cos_beam={self.cos_beam}]")


mi.register_emitter("autoblend_spot", lambda props: SpotEmitter(props))
mi.register_emitter("autoblend_spot_sphere", lambda props: SpotSphereEmitter(props))
