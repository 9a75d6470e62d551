"""Blender's orthographic camera as a Mitsuba 3 sensor plugin (``autoblend_ortho``).

Parallel rays along the view axis from the near plane, through a window ``width`` x ``height``
scene units wide (Blender's Ortho Scale across the sensor-fit axis, the other side by the aspect
ratio), honouring the film's crop window (the render border).  Mitsuba's own ``orthographic``
would do the same, but its state is not visible to the frozen (``dr.freeze``) kernels of
``tagged_path.py`` (recording fails on a variable made before it), like its ``thinlens``
(``thinlens.py``); this one keeps only Python scalars.  The ray weight is 1.
"""

import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


class OrthographicSensor(mi.Sensor):
    """Plugin ``autoblend_ortho``.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``to_world`` | transform | camera frame, Mitsuba's ``look_at`` convention (+Z forward, +Y up), no scale | identity |
    | ``width`` | float > 0 | width of the full frame's view in scene units (its height: width x H / W) | required |
    | ``near_clip``, ``far_clip`` | float | rays start on the near plane and end at the far one | 1e-2, 1e4 |
    | film | | its crop window selects the part of the frame rendered | |
    """

    def __init__(self, props):
        mi.Sensor.__init__(self, props)
        self.width = float(props.get("width"))
        self.near = float(props.get("near_clip", 1e-2))
        self.far = float(props.get("far_clip", 1e4))
        if not (self.width > 0.0 and 0.0 <= self.near < self.far):
            raise ValueError(f"autoblend_ortho {self.id()!r}: need width > 0 and 0 <= near_clip < far_clip, not "
                             f"{self.width}, {self.near}, {self.far}")
        m = np.array(props.get("to_world", mi.ScalarTransform4f()).matrix, dtype=np.float64)
        axes = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
        film = self.film()
        size, offset, crop = (np.array(v, dtype=np.float64) for v in (film.size(), film.crop_offset(), film.crop_size()))
        height = self.width * size[1] / size[0]
        # Film position (0, 0) is the crop's top-left corner; local +X points left in look_at's
        # frame and +Y up, so the image's right and down are -X and -Y.
        corner = m[:3, 3] + axes[:, 2] * self.near + axes[:, 0] * (self.width / 2 - self.width * offset[0] / size[0]) \
            + axes[:, 1] * (height / 2 - height * offset[1] / size[1])
        self.corner = mi.ScalarPoint3f(*corner)
        self.step_x = mi.ScalarVector3f(*(-axes[:, 0] * self.width * crop[0] / size[0]))
        self.step_y = mi.ScalarVector3f(*(-axes[:, 1] * height * crop[1] / size[1]))
        self.direction = mi.ScalarVector3f(*axes[:, 2])

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        origin = mi.Point3f(self.corner) + mi.Vector3f(self.step_x) * sample2.x + mi.Vector3f(self.step_y) * sample2.y
        ray = mi.Ray3f(origin, mi.Vector3f(self.direction), self.far - self.near, time, [])
        return ray, mi.Spectrum(1.0)

    def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
        ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
        return mi.RayDifferential3f(ray), weight

    def to_string(self):
        return f"OrthographicSensor[width={self.width}, near={self.near}, far={self.far}]"


mi.register_sensor("autoblend_ortho", lambda props: OrthographicSensor(props))
