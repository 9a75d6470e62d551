"""Cycles' rough Glossy and Glass BSDF nodes (GGX or Multiscatter GGX) as a Mitsuba 3 BSDF plugin.

Plugin ``autoblend_microfacet``: the closures the two nodes build (``src/kernel/svm/closure.h``,
``src/kernel/closure/bsdf_microfacet.h``), isotropic GGX with alpha = roughness^2 and Cycles'
height-correlated Smith term ``G2 = 1 / (1 + Lambda(view) + Lambda(light))`` (Mitsuba's own rough
BSDFs use the separable ``G1 G1``, which the albedo tables do not describe).

- *Glossy* (no ``ior``): reflection with a constant Fresnel, the Color.  Two-sided like every
  opaque Cycles BSDF.
- *Glass* (``ior`` > 0): reflection with the real dielectric Fresnel F and refraction with 1 - F,
  both times the Color (the reflection times ``reflection_color`` when given: a Principled BSDF's
  glass reflects white and tints only what it transmits, by sqrt(Base Color) per crossing); the relative IOR is ``ior`` from the front (outside) and ``1 / ior`` from
  the back.  The refraction is Cycles', Walter's BTDF times ``eta^2``: no 1/eta^2 per crossing
  (docs/conventions.md, "Dielectric radiance scaling").

Multiscatter GGX (Blender's default for a new node) scales each closure by
``1 + Fms (1 - E) / E`` (``microfacet_ggx_preserve_energy``), per channel, with
``Fms = Fss E_avg / (1 - Fss (1 - E_avg))`` and ``Fss`` the Color (both nodes: the glossy's
constant Fresnel, the glass' transmission tint).  ``E(roughness, mu)`` is ``ggx_E`` for the glossy,
``ggx_glass_E(roughness, mu, z)`` for the glass seen from outside and ``ggx_glass_inv_E`` from
inside (``z = sqrt((ior - 1) / (ior + 1))``; a relative IOR below 1 reads the other table at its
inverse), ``E_avg`` their means; the tables are ``principled_tables.py``'s, computed by
quadrature.  White glass gets exactly ``1 / E``.

View direction: the factor (and which side the view is on) belongs to the direction towards the
camera, as in ``principled.py``: ``si.wi`` for camera paths (``CAMERA_MODE``), ``wo`` for photons,
whose ``eval`` is the adjoint ``f(wo, si.wi) |cos wo|``.  Sampling is from ``si.wi`` in both modes:
a visible normal of GGX, then reflection with probability F (always, for the glossy).

Roughness may be a texture (an Image Texture on the node's Roughness; its ``eval_1``, the
luminance, as Cycles converts a colour into a float): alpha = roughness^2 and the albedo tables are
then read per lookup (``principled.Table``: linear in roughness, then in mu), the same code as a constant.

Lobes are glossy (``D`` vertices, never delta): the loader uses this plugin only for alpha >=
``SMOOTH_ALPHA`` (a texture: the exporter checked every texel); smooth glass and mirrors stay Mitsuba's delta ``dielectric`` / ``conductor``.
Limitations: isotropic; a refraction that no microfacet of the upper hemisphere produces evaluates
to 0 (Cycles' eval does not check it).
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.mitsuba.principled import (CAMERA_MODE, Table, energy_factors, fresnel_dielectric,
                                               smith_lambda, table_axis, tables)


class MicrofacetBSDF(mi.BSDF):
    """Plugin ``autoblend_microfacet``: Cycles' rough Glossy (no ``ior``) or Glass BSDF.

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``color`` | texture | Color | white |
    | ``roughness`` | float or texture in (0, 1] | Roughness (alpha = roughness^2 per lookup; a texture: its luminance) | 0.5 |
    | ``ior`` | float > 0, != 1, or 0 | IOR of the glass (inside over outside); 0 is the Glossy BSDF | 0 |
    | ``multiscatter`` | bool | Multiscatter GGX (Blender's default) or GGX | true |
    | ``reflection_color`` | texture | glass: the reflection's tint instead of Color (the energy compensation keeps Color's) | Color |
    """

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.color = props.get_texture("color", 1.0)
        self.reflection_color = props.get_texture("reflection_color") if props.has_property("reflection_color") \
            else self.color
        self.roughness = props.get_texture("roughness", 0.5)
        self.ior = float(props.get("ior", 0.0))
        self.multiscatter = bool(props.get("multiscatter", True))
        self.glass = self.ior != 0.0
        if self.glass and (self.ior < 0.0 or self.ior == 1.0):
            raise ValueError(f"autoblend_microfacet {self.id()!r}: ior {self.ior} must be > 0 and != 1 "
                             "(or 0 for glossy)")
        self._setup_energy()
        both = mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
        reflection = mi.BSDFFlags.GlossyReflection | both
        self.m_components = [reflection]
        self.m_flags = reflection | mi.BSDFFlags.NonSymmetric
        if self.glass:
            transmission = mi.BSDFFlags.GlossyTransmission | both
            self.m_components.append(transmission)
            self.m_flags = self.m_flags | transmission

    def _setup_energy(self):
        """The albedo tables over (mu, roughness) (front and back for glass; the glass' IOR axis
        interpolated here, a constant of the material) and their means over roughness."""
        t = tables()
        if not self.glass:
            self.e_front = self.e_back = Table(t["ggx_E"])
            self.avg_front = self.avg_back = Table(t["ggx_Eavg"][None, :])
            return
        (self.e_front, self.avg_front), (self.e_back, self.avg_back) = (
            _glass_tables(t, eta) for eta in (self.ior, 1.0 / self.ior))

    def _rough(self, si, active):
        """Roughness and GGX alpha^2 at ``si`` (Cycles: alpha = roughness^2 per shading point)."""
        roughness = dr.clip(self.roughness.eval_1(si, active), 0.0, 1.0)
        return roughness, dr.square(dr.square(roughness))

    # ---- Cycles' closure for a view in the upper hemisphere ------------------------------------
    def _energy(self, color, roughness, mu, front):
        """The Multiscatter factor of the closure seen from ``mu`` on the front (or back) side."""
        if not self.multiscatter:
            return mi.Color3f(1.0)
        zero = mi.Float(0.0)
        if self.e_front is self.e_back:
            return energy_factors(self.e_front.lookup(mu, roughness), self.avg_front.lookup(zero, roughness),
                                  color)[0]
        e = dr.select(front, self.e_front.lookup(mu, roughness), self.e_back.lookup(mu, roughness))
        avg = dr.select(front, self.avg_front.lookup(zero, roughness), self.avg_back.lookup(zero, roughness))
        return energy_factors(e, avg, color)[0]

    def _f_cos(self, si, view, light, front, active):
        """Cycles' eval (BSDF x |cos light|) for ``view.z > 0``; ``front``: the view is outside."""
        color = mi.Color3f(dr.maximum(self.color.eval(si, active), 0.0))
        roughness, a2 = self._rough(si, active)
        lambda_v, lambda_l = smith_lambda(a2, view.z), smith_lambda(a2, light.z)
        g2 = 1.0 / (1.0 + lambda_v + lambda_l)
        reflect = light.z > 0.0
        eta = self._eta(front)
        h, inv_len = _half_vector(view, light, reflect, eta)
        cos_hv, cos_hl = dr.dot(h, view), dr.dot(h, light)
        d = _ggx_d(a2, h.z)
        if self.glass:
            f = fresnel_dielectric(dr.clip(cos_hv, 0.0, 1.0), eta)
            refraction = (1.0 - f) * d * g2 * dr.square(eta * inv_len) * dr.abs(cos_hv * cos_hl) / view.z
            valid = dr.select(reflect, cos_hv > 0.0, (cos_hv > 0.0) & (cos_hl < 0.0))
            value = dr.select(reflect, f * d * g2 / (4.0 * view.z), refraction)
        else:
            valid = reflect
            value = d * g2 / (4.0 * view.z)
        if self.reflection_color is not self.color:
            color_r = mi.Color3f(dr.maximum(self.reflection_color.eval(si, active), 0.0))
            value = dr.select(reflect, color_r, color) * self._energy(color, roughness, view.z, front) * value
        else:
            value = color * self._energy(color, roughness, view.z, front) * value
        return dr.select(active & valid & (view.z > 0.0), value, 0.0)

    def _eta(self, front):
        return dr.select(front, self.ior, 1.0 / self.ior) if self.glass else mi.Float(1.0)

    def _pdf_up(self, si, wi, wo, front, active):
        """Cycles' sampling density of ``wo`` from ``wi`` (``wi.z > 0``): visible normal, then F."""
        a2 = self._rough(si, active)[1]
        reflect = wo.z > 0.0
        eta = self._eta(front)
        h, inv_len = _half_vector(wi, wo, reflect, eta)
        cos_hi, cos_ho = dr.dot(h, wi), dr.dot(h, wo)
        visible = _ggx_d(a2, h.z) / (wi.z * (1.0 + smith_lambda(a2, wi.z)))
        if not self.glass:
            return dr.select(active & reflect & (wi.z > 0.0), visible * 0.25, 0.0)
        f = fresnel_dielectric(dr.clip(cos_hi, 0.0, 1.0), eta)
        refraction = (1.0 - f) * visible * dr.square(eta * inv_len) * dr.abs(cos_hi * cos_ho)
        pdf = dr.select(reflect, f * visible * 0.25, refraction)
        valid = dr.select(reflect, cos_hi > 0.0, (cos_hi > 0.0) & (cos_ho < 0.0))
        return dr.select(active & valid & (wi.z > 0.0), pdf, 0.0)

    # ---- Mitsuba's interface -------------------------------------------------------------------
    def eval(self, ctx, si, wo, active=True):
        camera = ctx.mode == CAMERA_MODE
        view, light = (si.wi, wo) if camera else (wo, si.wi)
        flip = dr.select(view.z < 0.0, -1.0, 1.0)
        view_up, light_up = _flipped(view, flip), _flipped(light, flip)
        value = self._f_cos(si, view_up, light_up, flip > 0.0, active)
        if camera:
            return value
        # The adjoint: Cycles' value carries |cos| of its light direction (si.wi here); eval wants |cos wo|.
        ratio = dr.abs(mi.Frame3f.cos_theta(wo)) / dr.maximum(dr.abs(mi.Frame3f.cos_theta(si.wi)), 1e-12)
        return value * ratio

    def pdf(self, ctx, si, wo, active=True):
        flip = dr.select(si.wi.z < 0.0, -1.0, 1.0)
        return self._pdf_up(si, _flipped(si.wi, flip), _flipped(wo, flip), flip > 0.0, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        flip = dr.select(si.wi.z < 0.0, -1.0, 1.0)
        front = flip > 0.0
        wi = _flipped(si.wi, flip)
        alpha = dr.sqrt(self._rough(si, active)[1])
        m, _ = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True).sample(wi, sample2)
        wo = mi.reflect(wi, m)
        refract = mi.Bool(False)
        eta = self._eta(front)
        if self.glass:
            cos_hi = dr.dot(wi, m)
            f = fresnel_dielectric(dr.clip(cos_hi, 0.0, 1.0), eta)
            refract = sample1 >= f
            cos_t = dr.safe_sqrt(1.0 - (1.0 - dr.square(cos_hi)) / dr.square(eta))
            wo = dr.select(refract, (cos_hi / eta - cos_t) * m - wi / eta, wo)
        wo_local = _flipped(wo, flip)
        # A reflection below the surface or a refraction above it is lost (Cycles' LABEL_NONE),
        # not evaluated as the other lobe.
        active = active & ((wo.z < 0.0) == refract)
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = wo_local
        bs.pdf = self._pdf_up(si, wi, wo, front, active)
        bs.eta = dr.select(refract, eta, 1.0)
        bs.sampled_type = mi.UInt32(dr.select(refract, mi.UInt32(+mi.BSDFFlags.GlossyTransmission),
                                              mi.UInt32(+mi.BSDFFlags.GlossyReflection)))
        bs.sampled_component = dr.select(refract, mi.UInt32(1), mi.UInt32(0))
        value = self.eval(ctx, si, wo_local, active)
        ok = active & (bs.pdf > 0.0)
        return bs, dr.select(ok, value / dr.select(ok, bs.pdf, 1.0), 0.0)

    def traverse(self, callback):
        callback.put("color", self.color, mi.ParamFlags.NonDifferentiable)
        callback.put("roughness", self.roughness, mi.ParamFlags.NonDifferentiable)
        if self.reflection_color is not self.color:
            callback.put("reflection_color", self.reflection_color, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        kind = f"glass, ior={self.ior}" if self.glass else "glossy"
        return (f"MicrofacetBSDF[{kind}, roughness={self.roughness}, multiscatter={self.multiscatter}, "
                f"color={self.color}]")


def _half_vector(v, l, reflect, eta):
    """The microfacet normal (upper hemisphere) taking ``v`` to ``l`` and 1 / the unnormalised length.

    A refraction's ``-(eta l + v)`` points down when leaving the glass (eta < 1): flipped up, a
    valid refraction then has ``v . h > 0 > l . h`` on either side.
    """
    h = dr.select(reflect, v + l, -(eta * l + v))
    inv_len = dr.rcp(dr.norm(h))
    return dr.mulsign(h * inv_len, h.z), inv_len


def _flipped(v, flip):
    return mi.Vector3f(v.x, v.y, v.z * flip)


def _ggx_d(a2, cos_h):
    cos2 = dr.minimum(dr.square(cos_h), 1.0)
    return a2 / (dr.pi * dr.square(1.0 - cos2 + a2 * cos2))


def _glass_tables(t, eta):
    """(E over [mu, rough], E_avg over rough) of glass at relative IOR ``eta``: Cycles reads the
    inverse tables at 1 / eta below 1."""
    suffix, ior = ("", eta) if eta > 1.0 else ("_inv", 1.0 / eta)
    z = np.sqrt(abs((ior - 1.0) / (ior + 1.0)))
    return Table(_at(t[f"ggx_glass{suffix}_E"], z)), Table(_at(t[f"ggx_glass{suffix}_Eavg"], z)[None, :])


def _at(table, z):
    """A ``[z, rough]`` table's row at ``z`` (linear, as Cycles' 2-D lookup)."""
    k0, k1, t = table_axis(z, table.shape[0])
    return (1.0 - t) * table[k0] + t * table[k1]


mi.register_bsdf("autoblend_microfacet", lambda props: MicrofacetBSDF(props))
