"""Cycles' thin-lens camera (depth of field, round aperture) as a Mitsuba 3 sensor plugin (``autoblend_thinlens``).

Cycles (``camera_sample_perspective``) takes the pinhole ray through the pixel, finds where it
meets the plane in focus (``focus_distance`` along the view axis), and shoots from a point of the
lens disk (radius ``aperture_radius``, sampled uniformly) towards that point; the near clip is
applied along the new ray.  This plugin does the same on top of Mitsuba's ``perspective`` sensor,
so the film, the field of view and the pixel sampling stay the ones of the pinhole scenes.  It
replaces Mitsuba's own ``thinlens``, whose state is not visible to the frozen (``dr.freeze``)
kernels of ``tagged_path.py``.  The ray weight is 1, as for a pinhole.

The lens sample: ``tagged_path.py`` passes a constant aperture sample (0.5, 0.5) to every sensor,
so the lens point is drawn from a TEA hash (8 rounds) of the bits of the film sample instead,
whose sub-pixel jitter is uniform and independent per sample; the hashed pair is uniform and
independent of the jitter for every practical purpose (at 1920 x 1080 the jitter still carries
about 26 random bits).  SPPM's own aperture sample is ignored the same way.
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


class ThinLensSensor(mi.Sensor):
    """Plugin ``autoblend_thinlens``.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``to_world``, ``fov``, ``fov_axis``, ``near_clip``, ``far_clip``, film | as Mitsuba's ``perspective`` | | |
    | ``aperture_radius`` | float > 0 | radius of the lens disk (scene units) | required |
    | ``focus_distance`` | float > 0 | distance of the plane in focus along the view axis | required |
    """

    def __init__(self, props):
        mi.Sensor.__init__(self, props)
        self.radius = float(props.get("aperture_radius"))
        self.focus = float(props.get("focus_distance"))
        self.near = float(props.get("near_clip", 1e-2))
        if not (self.radius > 0.0 and self.focus > 0.0):
            raise ValueError(f"autoblend_thinlens {self.id()!r}: aperture_radius {self.radius} and focus_distance "
                             f"{self.focus} must be > 0")
        to_world = props.get("to_world")
        m = np.array(to_world.matrix, dtype=np.float64)
        self.position = mi.ScalarPoint3f(*m[:3, 3])
        self.axes = [mi.ScalarVector3f(*(m[:3, k] / np.linalg.norm(m[:3, k]))) for k in range(3)]
        self.pinhole = mi.load_dict({"type": "perspective", "fov": float(props.get("fov")),
                                     "fov_axis": props.get("fov_axis", "x"), "to_world": to_world,
                                     "near_clip": self.near, "far_clip": float(props.get("far_clip", 1e4)),
                                     "film": self.film()})

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        ray, weight = self.pinhole.sample_ray(time, sample1, sample2, sample3, active)
        x, y, z = (mi.Vector3f(a) for a in self.axes)
        in_focus = mi.Point3f(self.position) + ray.d * (self.focus / dr.dot(ray.d, z))
        lens = mi.warp.square_to_uniform_disk_concentric(_lens_sample(sample2)) * self.radius
        origin = mi.Point3f(self.position) + x * lens.x + y * lens.y
        d = dr.normalize(in_focus - origin)
        ray.o = origin + d * (self.near / dr.dot(d, z))
        ray.d = d
        return ray, weight

    def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
        ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
        return mi.RayDifferential3f(ray), weight

    def to_string(self):
        return f"ThinLensSensor[aperture_radius={self.radius}, focus_distance={self.focus}, {self.pinhole}]"


def _lens_sample(film_sample):
    """A uniform 2-D sample from the bits of the (jittered) film position."""
    bits_x = dr.reinterpret_array(mi.UInt32, film_sample.x)
    bits_y = dr.reinterpret_array(mi.UInt32, film_sample.y)
    u, v = mi.sample_tea_32(bits_x, bits_y, 8)
    return mi.Point2f(mi.Float(u >> 8), mi.Float(v >> 8)) * (1.0 / (1 << 24))


mi.register_sensor("autoblend_thinlens", lambda props: ThinLensSensor(props))
