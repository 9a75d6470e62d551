"""The world and Cycles' suns of angle > 0 as one Mitsuba 3 environment emitter (``autoblend_sky``).

Cycles' sun of Angle t (``src/kernel/light/distant.h``, ``scene/light.cpp``) is a cone of half-angle
a = t / 2 around the direction towards the sun, of uniform radiance L = E / (pi sin^2 a) (Strength
E with Normalize on: ``eval_fac`` = 1 / ``Light::area``), so the irradiance on a surface facing it
is E.  Cycles samples it uniformly in the cone (pdf 1 / (2 pi (1 - cos a))) and BSDF rays that
leave the scene inside the cone see it (with MIS).  Mitsuba allows one environment emitter per
scene (``Infinite`` and not ``Delta``), so the world (``constant`` or ``envmap``, given as a child)
and the cones are one emitter here: its radiance towards a direction is the world's plus every
cone's containing it, and it is sampled from the mixture of the world's own sampling and each
cone's uniform one, picked in proportion to their irradiance (``weight``: pi x the world's mean
radiance, E for a sun); ``pdf_direction`` is that mixture's density, so MIS with BSDF sampling
stays exact.  Photons (``sample_ray``) take a direction the same way and start on the disk of the
scene's bounding sphere perpendicular to it (``set_bounds``, called by the loader once the scene
exists: a Python emitter's ``set_scene`` is not called by Mitsuba).  A sun of angle 0 is a delta
direction and stays Mitsuba's ``directional`` (scene.py).
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


class SkyEmitter(mi.Emitter):
    """Plugin ``autoblend_sky``.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``world`` | emitter | the world (``constant`` or ``envmap``) | none (black) |
    | ``world_weight`` | float >= 0 | its sampling weight: pi x its mean radiance | 0 |
    | ``suns`` | int >= 0 | number of suns | 0 |
    | ``sun<i>_to`` | vector | unit direction towards sun i | required |
    | ``sun<i>_cos`` | float in (-1, 1) | cosine of its half-angle | required |
    | ``sun<i>_radiance`` | RGB | its radiance inside the cone | required |
    """

    def __init__(self, props):
        mi.Emitter.__init__(self, props)
        self.world = props.get("world", None)
        weights = [float(props.get("world_weight", 0.0)) if self.world is not None else 0.0]
        self.suns = []
        for i in range(int(props.get("suns", 0))):
            axis = np.array(props.get(f"sun{i}_to"), dtype=np.float64)
            cos_a = float(props.get(f"sun{i}_cos"))
            radiance = np.array(props.get(f"sun{i}_radiance"), dtype=np.float64)
            if not (abs(np.linalg.norm(axis) - 1.0) < 1e-5 and -1.0 < cos_a < 1.0 and (radiance >= 0).all()):
                raise ValueError(f"autoblend_sky {self.id()!r}: sun {i} needs a unit direction, a cosine in (-1, 1) "
                                 f"and a radiance >= 0, not {axis}, {cos_a}, {radiance}")
            self.suns.append((mi.ScalarVector3f(*axis), cos_a, mi.ScalarColor3f(*radiance)))
            weights.append(float(radiance.max()) * np.pi * (1.0 - cos_a * cos_a))   # its irradiance E
        total = sum(weights)
        self.probabilities = [w / total for w in weights] if total > 0 else [1.0] + [0.0] * len(self.suns)
        self.center, self.radius = mi.ScalarPoint3f(0.0), 1.0
        self.m_flags = +mi.EmitterFlags.Infinite

    def set_bounds(self, bbox):
        """Photons start on the disk of this bounding box's sphere (Mitsuba's ``set_scene`` rule)."""
        sphere = bbox.bounding_sphere()
        self.center = mi.ScalarPoint3f(sphere.center)
        self.radius = max(float(mi.math.RayEpsilon), float(sphere.radius) * (1.0 + float(mi.math.RayEpsilon)))

    # ---- radiance and density towards a direction ----
    def _radiance(self, d, active):
        value = mi.Color3f(0.0)
        if self.world is not None:
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = -d
            value += self.world.eval(si, active)
        for axis, cos_a, radiance in self.suns:
            value += dr.select(dr.dot(d, mi.Vector3f(axis)) >= cos_a, mi.Color3f(radiance), 0.0)
        return dr.select(active, value, 0.0)

    def _pdf(self, it, d, active):
        pdf = mi.Float(0.0)
        if self.world is not None and self.probabilities[0] > 0.0:
            ds = dr.zeros(mi.DirectionSample3f)
            ds.d = d
            pdf += self.probabilities[0] * self.world.pdf_direction(it, ds, active)
        for (axis, cos_a, _), p in zip(self.suns, self.probabilities[1:]):
            inside = dr.dot(d, mi.Vector3f(axis)) >= cos_a
            pdf += dr.select(inside, p / (2.0 * dr.pi * (1.0 - cos_a)), 0.0)
        return dr.select(active, pdf, 0.0)

    def _sample(self, it, sample, active):
        """A direction from the mixture: ``sample.x`` picks the part and is reused within it."""
        d = mi.Vector3f(0.0, 0.0, 1.0)
        low = 0.0
        parts = [(p, k) for k, p in enumerate(self.probabilities) if p > 0.0]
        for n, (p, k) in enumerate(parts):
            pick = (sample.x >= low) if n == len(parts) - 1 else (sample.x >= low) & (sample.x < low + p)
            inner = mi.Point2f(dr.clip((sample.x - low) / p, 0.0, 1.0 - 2.0 ** -24), sample.y)
            if k == 0:
                dk = self.world.sample_direction(it, inner, active & pick)[0].d
            else:
                axis, cos_a, _ = self.suns[k - 1]
                dk = mi.Frame3f(mi.Vector3f(axis)).to_world(mi.warp.square_to_uniform_cone(inner, cos_a))
            d = dr.select(pick, dk, d)
            low += p
        return d

    # ---- the Emitter interface ----
    def eval(self, si, active=True):
        return self._radiance(-si.wi, active)

    def sample_direction(self, it, sample, active=True):
        d = self._sample(it, sample, active)
        pdf = self._pdf(it, d, active)
        distance = 2.0 * dr.maximum(self.radius, dr.norm(it.p - mi.Point3f(self.center)))
        ds = dr.zeros(mi.DirectionSample3f)
        ds.p, ds.n, ds.d, ds.dist = it.p + d * distance, -d, d, distance
        ds.pdf, ds.delta, ds.time = pdf, mi.Bool(False), it.time
        ds.emitter = mi.EmitterPtr(self)
        weight = dr.select(pdf > 0.0, self._radiance(d, active) / pdf, 0.0)
        return ds, weight

    def pdf_direction(self, it, ds, active=True):
        return self._pdf(it, ds.d, active)

    def eval_direction(self, it, ds, active=True):
        return self._radiance(ds.d, active)

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        it = dr.zeros(mi.Interaction3f)
        it.p = mi.Point3f(self.center)
        d = self._sample(it, sample3, active)
        pdf = self._pdf(it, d, active)
        offset = mi.warp.square_to_uniform_disk_concentric(sample2)
        origin = mi.Point3f(self.center) + (mi.Frame3f(d).to_world(mi.Vector3f(offset.x, offset.y, 0.0)) + d) \
            * self.radius
        weight = dr.select(pdf > 0.0, self._radiance(d, active) * (dr.pi * self.radius ** 2) / pdf, 0.0)
        return mi.Ray3f(origin, -d, time), weight

    def bbox(self):
        return mi.ScalarBoundingBox3f()

    def to_string(self):
        return f"SkyEmitter[world={self.world is not None}, suns={len(self.suns)}, probabilities={self.probabilities}]"


mi.register_emitter("autoblend_sky", lambda props: SkyEmitter(props))
