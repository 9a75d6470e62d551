"""Blender's tangent-space Normal Map node as a Mitsuba 3 BSDF plugin (``autoblend_normalmap``).

It wraps the material's BSDF and, at each lookup, builds the shading normal Cycles builds
(``svm_node_normal_map``, tangent space) and evaluates / samples the nested BSDF in that frame:

- the texel ``c`` (``autoblend_image``: Cycles' interpolation and colour decoding) gives
  ``m = 2 c - 1``; Strength ``s`` scales ``m.xy`` and moves ``m.z`` from 1 towards itself by
  ``clamp(s, 0, 1)``;
- ``N = normalize(m.x T + m.y B + m.z n)`` with the *unnormalised* barycentric interpolations of
  the corners' unit tangents ``T`` and normals ``n`` (a flat face's: its geometric normal) and
  ``B = sign x cross(n, T)``, the sign interpolated too (mesh attributes ``vertex_nmap_*``, written
  by ``scene.py``); on a back face ``N`` is negated (it faces the viewer, as Cycles' ``sd->N``);
  a zero ``N`` falls back to the shading normal;
- a ``specular`` lobe (Glossy, Glass: ``lobe`` "specular") gets Cycles'
  ``ensure_valid_specular_reflection``: ``N`` tilted towards the geometric normal just enough that
  the mirror direction of the incident one lies above the surface;
- a ``diffuse`` lobe is multiplied by Cycles' ``bump_shadowing_term`` (Bump Map Correction on: the
  exporter requires it), which is 0 where the outgoing direction and ``N`` lie on different sides of
  the shading normal, and otherwise a GGX shadowing of alpha^2 = tan^2(angle(N, shading normal)) / 8;
  its samples below the geometric normal are dropped (``bsdf_diffuse_sample``), and the incident
  direction is taken on ``N``'s side (Lambert does not depend on it; Cycles does not test it);
- a specular lobe's reflections must leave on the incident side of the geometric normal when
  sampled (of the shading normal when evaluated), its refractions on the other side, as Cycles'
  microfacet closures test.

``eval`` and ``sample`` weights include the cosine to the mapped normal (Mitsuba's convention);
``pdf`` is the nested BSDF's in the mapped frame.  Photons (``PHOTON_MODE``) are weighted with the
adjoint of that (``_photon_weight``).  Flags and components are the nested BSDF's, so
delta and non-delta lobes keep their Heckbert letters; SPPM's gathering calls ``eval`` as well.

Limitations: the nested BSDF must not depend on ``si.n`` (none of the package's does); the frame's
tangent is Mitsuba's choice (the package's lobes are isotropic).
"""

import drjit as dr
import mitsuba as mi

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)

LOBES = ("diffuse", "specular")
# The transport modes of the project's camera paths and photons (``scene.py``: CAMERA_PATH_MODE,
# LIGHT_PATH_MODE; it checks that they are these).
CAMERA_MODE, PHOTON_MODE = mi.TransportMode.Importance, mi.TransportMode.Radiance
TANGENT, SIGN, NORMAL = "vertex_nmap_tangent", "vertex_nmap_sign", "vertex_nmap_normal"


def mapped_normal(m, strength, tangent, sign, normal):
    """Cycles' tangent-space normal (unit, or zero) from the decoded texel ``m = 2c - 1``."""
    x, y = m.x * strength, m.y * strength
    z = dr.lerp(1.0, m.z, dr.clip(strength, 0.0, 1.0))
    bitangent = sign * dr.cross(normal, tangent)
    n = x * tangent + y * bitangent + z * normal
    length = dr.norm(n)
    return dr.select(length > 0.0, n / dr.select(length > 0.0, length, 1.0), 0.0)


def ensure_valid_specular_reflection(ng, wi, n):
    """Cycles' lift of ``n`` towards ``ng`` so that the reflection of ``wi`` is at least
    ``min(0.9 wi.ng, 0.01)`` above the surface (all world-space unit vectors, ``wi.ng >= 0``)."""
    r = 2.0 * dr.dot(n, wi) * n - wi
    iz = dr.dot(wi, ng)
    threshold = dr.minimum(0.9 * iz, 0.01)
    valid = dr.dot(ng, r) >= threshold
    x = n - dr.dot(n, ng) * ng
    x_length = dr.norm(x)
    x = dr.select(x_length > 0.0, x / dr.select(x_length > 0.0, x_length, 1.0), n)
    ix = dr.dot(wi, x)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * threshold)
    c = dr.square(threshold + iz)
    root = dr.safe_sqrt(b * b - 4.0 * a * c)
    nz2 = 0.25 * dr.select(ix < 0.0, b + root, b - root) / a
    lifted = dr.safe_sqrt(1.0 - nz2) * x + dr.safe_sqrt(nz2) * ng
    return dr.select(valid, n, lifted)


def bump_shadowing_term(ns, n, wo):
    """Cycles' ``bump_shadowing_term`` (with Bump Map Correction) for shading normal ``ns``, mapped
    normal ``n`` and outgoing direction ``wo``."""
    cos_i, cos_d, cos_ni = dr.dot(ns, wo), dr.dot(ns, n), dr.dot(n, wo)
    rejected = cos_i * cos_d * cos_ni < 0.0
    cos_i, cos_d = dr.abs(cos_i), dr.abs(cos_d)
    alpha2 = dr.clip(0.125 * (1.0 / dr.square(dr.maximum(cos_d, 1e-30)) - 1.0), 0.0, 1.0)
    c2 = dr.square(dr.maximum(cos_i, 1e-30))
    g = 2.0 / (1.0 + dr.sqrt(1.0 + alpha2 * (1.0 - c2) / c2))
    g = dr.select((cos_d >= 1.0) | (cos_i >= 1.0), 1.0, dr.select(cos_i < 1e-6, 0.0, g))
    return dr.select(rejected, 0.0, g)


class NormalMapBSDF(mi.BSDF):
    """Plugin ``autoblend_normalmap``: ``bsdf`` seen with Cycles' tangent-space mapped normal.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``bsdf`` | BSDF | the material's BSDF (one Cycles closure) | required |
    | ``normal_map`` | texture | the Image Texture's Color (``autoblend_image``) | required |
    | ``strength`` | float | the Normal Map node's Strength | 1 |
    | ``lobe`` | string | ``diffuse`` (Diffuse, Principled diffuse) or ``specular`` (Glossy, Glass) | required |

    The shapes it is on carry the mesh attributes ``vertex_nmap_tangent`` (3), ``vertex_nmap_sign`` (1)
    and ``vertex_nmap_normal`` (3).
    """

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.nested = props.get("bsdf", None)
        self.texture = props.get("normal_map", None)
        if not isinstance(self.nested, mi.BSDF) or not isinstance(self.texture, mi.Texture):
            raise ValueError(f"autoblend_normalmap {self.id()!r}: needs a bsdf and a normal_map texture")
        self.strength = float(props.get("strength", 1.0))
        self.lobe = props.get("lobe", "")
        if self.lobe not in LOBES:
            raise ValueError(f"autoblend_normalmap {self.id()!r}: lobe {self.lobe!r} is not one of {LOBES}")
        self.m_components = [self.nested.flags(i) for i in range(self.nested.component_count())]
        self.m_flags = self.nested.flags()

    # ---- the mapped frame ----
    def _frame(self, si, active):
        """``(mapped si, facing geometric normal, facing shading normal, mapped normal)``, world space."""
        wi = si.to_world(si.wi)
        back = dr.dot(si.n, wi) < 0.0
        side = dr.select(back, -1.0, 1.0)
        ng, ns = side * si.n, side * si.sh_frame.n
        m = 2.0 * mi.Vector3f(self.texture.eval(si, active)) - 1.0
        tangent = mi.Vector3f(si.shape.eval_attribute_3(TANGENT, si, active))
        sign = si.shape.eval_attribute_1(SIGN, si, active)
        normal = mi.Vector3f(si.shape.eval_attribute_3(NORMAL, si, active))
        n = side * mapped_normal(m, self.strength, tangent, sign, normal)
        n = dr.select(dr.squared_norm(n) > 0.0, n, ns)
        if self.lobe == "specular":
            n = ensure_valid_specular_reflection(ng, wi, n)
        mapped = mi.SurfaceInteraction3f(si)
        # The nested BSDF's frame keeps the geometric front as +z (a glass tells inside from outside
        # by the sign of the incident cosine); two-sided ones mirror themselves on the back.
        mapped.sh_frame = mi.Frame3f(side * n)
        local_wi = mapped.sh_frame.to_local(wi)
        if self.lobe == "diffuse":
            local_wi.z = side * dr.abs(local_wi.z)
        mapped.wi = local_wi
        return mapped, ng, ns, n

    def _eval_factor(self, ns, n, wo_world):
        """The factor Cycles applies to an evaluation (light sampling, gathering) of ``wo``."""
        if self.lobe == "diffuse":
            return bump_shadowing_term(ns, n, wo_world)
        # A microfacet closure evaluated with sd->N as its geometric normal: a reflection must leave
        # above it, a refraction below.
        reflect = dr.dot(n, wo_world) > 0.0
        return dr.select(reflect == (dr.dot(ns, wo_world) > 0.0), 1.0, 0.0)

    def eval(self, ctx, si, wo, active=True):
        mapped, _, ns, n = self._frame(si, active)
        wo_world = si.to_world(wo)
        value = self.nested.eval(ctx, mapped, mapped.sh_frame.to_local(wo_world), active)
        return value * self._eval_factor(ns, n, wo_world)

    def pdf(self, ctx, si, wo, active=True):
        mapped, _, _, _ = self._frame(si, active)
        return self.nested.pdf(ctx, mapped, mapped.sh_frame.to_local(si.to_world(wo)), active)

    def eval_pdf(self, ctx, si, wo, active=True):
        mapped, _, ns, n = self._frame(si, active)
        wo_world = si.to_world(wo)
        value, pdf = self.nested.eval_pdf(ctx, mapped, mapped.sh_frame.to_local(wo_world), active)
        return value * self._eval_factor(ns, n, wo_world), pdf

    def sample(self, ctx, si, sample1, sample2, active=True):
        mapped, ng, ns, n = self._frame(si, active)
        bs, weight = self.nested.sample(ctx, mapped, sample1, sample2, active)
        wo_world = mapped.sh_frame.to_world(bs.wo)
        bs.wo = si.to_local(wo_world)
        if ctx.mode == PHOTON_MODE:
            return bs, self._photon_weight(si, bs, weight, ng, active)
        # ---- Cycles' tests of a sampled direction ----
        above = dr.dot(ng, wo_world) > 0.0
        if self.lobe == "diffuse":
            factor = dr.select(above, bump_shadowing_term(ns, n, wo_world), 0.0)
        else:
            reflect = dr.dot(n, wo_world) > 0.0
            factor = dr.select(reflect == above, 1.0, 0.0)
        return bs, weight * factor

    def _photon_weight(self, si, bs, weight, ng, active):
        """A photon's weight at a mapped surface: the adjoint of the camera paths' BSDF, whose
        frame Cycles builds from the *view* direction (here the sampled one).

        With a shading normal the adjoint is not the BSDF with its directions swapped alone: the
        photon's flux per area follows the geometric normal, so (Veach 1997, 5.3) its weight is
        ``eval(view = wo, light = wi) |wo.ng| / (|wi.ng| pdf)``, ``eval`` carrying Cycles' cosine to
        the mapped normal.  A delta lobe keeps the nested weight (its frame lifted for the photon's
        own direction: an approximation) with the same ratio of geometric cosines."""
        wi_world, wo_world = si.to_world(si.wi), si.to_world(bs.wo)
        ratio = dr.abs(dr.dot(ng, wo_world)) / dr.maximum(dr.abs(dr.dot(ng, wi_world)), 1e-7)
        viewed = mi.SurfaceInteraction3f(si)
        viewed.wi = bs.wo
        camera = mi.BSDFContext(CAMERA_MODE)
        value = self.eval(camera, viewed, si.wi, active & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta))
        smooth = value / dr.select(bs.pdf > 0.0, bs.pdf, 1.0) * ratio
        delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        return dr.select(delta, weight * ratio, dr.select(bs.pdf > 0.0, smooth, 0.0))

    def traverse(self, callback):
        callback.put("bsdf", self.nested, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return f"NormalMapBSDF[lobe={self.lobe}, strength={self.strength}, bsdf={self.nested}]"


mi.register_bsdf("autoblend_normalmap", lambda props: NormalMapBSDF(props))
