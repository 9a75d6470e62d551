"""Blender's Principled BSDF as Cycles evaluates it, as a Mitsuba 3 BSDF plugin (``autoblend_principled``).

Cycles builds the node into closures top down (``src/kernel/svm/closure.h``) and sums them; this
plugin sums the same four (sheen and subsurface are refused by the exporter, so they are absent;
the emission is the shape's ``area`` emitter, ``scene.py``; a Transmission Weight and the Alpha
are the package's mixes with the glass and its ``opacity``, a ``mask``, outside this plugin):

0. *Coat*, weight ``coat_weight`` ``c``: a dielectric GGX reflection of its own roughness and IOR
   (the real Fresnel), always energy-compensated like Multiscatter GGX
   (``bsdf_microfacet_setup_fresnel_dielectric`` calls ``microfacet_ggx_preserve_energy`` whatever
   the node's distribution).  Everything below is multiplied by
   ``T = saturate(1 - c A_coat) x mix(1, tint^(1 / cos_t), c)``: ``A_coat`` the coat's estimated
   albedo for the view (``bsdf_albedo``, as for the specular layer below), ``cos_t`` the view's
   cosine refracted into the coat (Beer's law along the view only, Cycles' approximation).
1. *Metal*, weight ``metallic``: GGX (alpha = roughness^2) with the F82-tint Fresnel
   ``saturate(mix(F0, 1, (1 - c)^5) - B c (1 - c)^6)``, F0 = the base colour clamped to [0, 1],
   ``B`` from the Specular Tint (0 when it is white).  The layers below keep ``1 - metallic``.
2. *Dielectric specular*, weight ``w = 1 - metallic``: GGX with the real dielectric Fresnel at
   ``eta`` remapped from [F0(eta), 1] to [F0 x Specular Tint, 1]; Specular IOR Level ``l`` scales
   F0(IOR) by ``2 l`` and ``eta`` is the IOR of that F0 (l = 0.5 keeps the IOR; F0 = 0 removes the layer).
3. *Diffuse*, weight ``base colour x w x saturate(1 - max_c(A_c / w))``, where ``A`` is
   the specular layer's estimated albedo for the view direction (``bsdf_albedo``): its energy
   factor below times ``mix(F0 x tint, 1, S(roughness, mu, eta))``, ``S`` a table.  Lambert, or
   with Diffuse Roughness ``sigma`` > 0 Cycles' Oren-Nayar (``bsdf_oren_nayar.h``: Fujii's
   improved model ``A + B t`` plus OpenPBR's energy-preserving multiple-scattering term).

With Blender's default Multiscatter GGX, each GGX closure is scaled by
``1 + Fms (1 - E) / E`` (Kulla and Conty's compensation as Cycles applies it,
``microfacet_ggx_preserve_energy``), ``E(roughness, mu)`` the single-scattering albedo,
``Fms = Fss E_avg / (1 - Fss (1 - E_avg))``, ``Fss`` the closure's mean Fresnel; the specular
albedo ``A`` then carries ``E + Fms (1 - E)``.  Plain GGX leaves both factors at 1.  The tables
(``principled_tables.py``) are looked up multilinearly on Cycles' grids.

View direction: every factor that depends on ``mu`` is evaluated for the direction towards the
camera, as Cycles does (the BSDF is not reciprocal).  That is ``si.wi`` for paths traced in
``CAMERA_PATH_MODE`` (Importance, see ``scene.py``) and the outgoing ``wo`` for photons (the other
mode), whose ``eval`` is the adjoint ``f(wo, wi) |cos wo|``.  Two-sided like every opaque Cycles
BSDF (the frame flips to the view's side).  All lobes are non-delta (``Smooth``): the scene
package refuses roughness whose alpha is below ``SMOOTH_ALPHA``, so every vertex on it is a ``D``.

Sampling: the coat lobe, the glossy lobe (GGX visible normals of their roughness) or a
cosine-weighted diffuse direction, chosen by their estimated albedos at ``si.wi``; ``pdf`` is that
one-sample mixture.

The Diffuse BSDF node with a Roughness is the same plugin with the specular layer off
(Specular IOR Level 0, Metallic 0).
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.mitsuba.principled_tables import (TABLE_FILE, f0_from_ior, ior_from_f0)

CAMERA_MODE = mi.TransportMode.Importance  # == scene.CAMERA_PATH_MODE (tested)
_TABLES = None


def tables():
    """The albedo tables (``principled_tables.npz``), loaded once."""
    global _TABLES
    if _TABLES is None:
        with np.load(TABLE_FILE) as data:
            _TABLES = {name: data[name].astype(np.float64) for name in data.files}
    return _TABLES


def table_axis(x, n):
    """Cycles' lookup position on an axis of ``n`` points: (index, next index, fraction)."""
    x = min(max(float(x), 0.0), 1.0) * (n - 1)
    i = min(int(x), n - 1)
    return i, min(i + 1, n - 1), x - i


def along_mu(table, rough, z=None):
    """The 1-D curve over mu of a ``[mu, rough]`` (or ``[z, mu, rough]`` at ``z``) table at ``rough``.

    For a constant roughness (the coat's) and z: interpolating them here, on the CPU, and mu in the
    kernel gives Cycles' multilinear lookup exactly (each step is linear in its own axis); a
    roughness that may vary per lookup uses ``Table``.
    """
    if z is not None:
        k0, k1, t = table_axis(z, table.shape[0])
        table = (1.0 - t) * table[k0] + t * table[k1]
    i0, i1, t = table_axis(rough, table.shape[1])
    return (1.0 - t) * table[:, i0] + t * table[:, i1]


def lookup(curve, mu):
    n = dr.width(curve)
    x = dr.clip(mu, 0.0, 1.0) * (n - 1)
    i = dr.minimum(mi.UInt32(x), n - 1)
    j = dr.minimum(i + 1, n - 1)
    t = x - mi.Float(i)
    return dr.gather(mi.Float, curve, i) * (1.0 - t) + dr.gather(mi.Float, curve, j) * t


class Table:
    """A ``[mu, rough]`` albedo table looked up per lane as Cycles does: linear along each axis
    (``lookup_table_read_2D``), roughness first, then mu (``along_mu``'s order)."""

    def __init__(self, table):
        self.rows, self.columns = table.shape
        self.values = mi.Float(np.ravel(table))

    def lookup(self, mu, rough):
        i0, i1, t = _axis(rough, self.columns)
        k0, k1, s = _axis(mu, self.rows)

        def row(k):
            base = k * self.columns
            return (dr.gather(mi.Float, self.values, base + i0) * (1.0 - t)
                    + dr.gather(mi.Float, self.values, base + i1) * t)
        return row(k0) * (1.0 - s) + row(k1) * s


def _axis(x, n):
    """``table_axis`` per lane: (index, next index, fraction) of ``x`` in [0, 1] on ``n`` points."""
    x = dr.clip(x, 0.0, 1.0) * (n - 1)
    i = dr.minimum(mi.UInt32(x), n - 1)
    return i, dr.minimum(i + 1, n - 1), x - mi.Float(i)


def fresnel_dielectric_fss(eta):
    """Cycles' fit of the cosine-weighted mean dielectric Fresnel (Kulla and Conty), eta > 1."""
    return (eta - 1.0) / (4.08567 + 1.00071 * eta)


def f82_tint_b(f0, tint):
    """The B of F82-tint: Schlick's value at cos = 1/7 times ``tint`` (``fresnel_f82tint_B``)."""
    f = 6.0 / 7.0
    schlick = f0 + (1.0 - f0) * f ** 5
    return schlick * (7.0 / f ** 6) * (1.0 - tint)


def fresnel_dielectric(cos_i, eta):
    g2 = eta * eta - 1.0 + cos_i * cos_i
    g = dr.safe_sqrt(g2)
    a = (g - cos_i) / (g + cos_i)
    b = (cos_i * (g + cos_i) - 1.0) / (cos_i * (g - cos_i) + 1.0)
    return dr.select(g2 > 0.0, 0.5 * a * a * (1.0 + b * b), 1.0)


def energy_factors(e, e_avg, fss):
    """Multiscatter factor of a closure's eval and of its albedo estimate: (1 + Fms (1-E)/E, E + Fms (1-E))."""
    fms = fss * e_avg / (1.0 - fss * (1.0 - e_avg))
    return 1.0 + fms * (1.0 - e) / e, e + fms * (1.0 - e)


class PrincipledBSDF(mi.BSDF):
    """Plugin ``autoblend_principled``: Cycles' Principled BSDF (metal, dielectric specular, diffuse).

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``base_color`` | texture | Base Color | 0.8 grey |
    | ``metallic`` | float in [0, 1] | Metallic | 0 |
    | ``roughness`` | float or texture in [0, 1] | Roughness (alpha = roughness^2 per lookup, at least ``SMOOTH_ALPHA``; a texture: its luminance) | 0.5 |
    | ``ior`` | float > 1 | IOR | 1.5 |
    | ``specular_ior_level`` | float >= 0 | Specular IOR Level | 0.5 |
    | ``specular_tint`` | RGB, >= 0 | Specular Tint | white |
    | ``multiscatter`` | bool | Multiscatter GGX (Blender's default) or GGX | true |
    | ``diffuse_roughness`` | float in [0, 1] | Diffuse Roughness (Oren-Nayar sigma; 0 is Lambert) | 0 |
    | ``coat_weight`` | float in [0, 1] | Coat Weight (0: no coat) | 0 |
    | ``coat_roughness`` | float in [0, 1] | Coat Roughness (alpha = roughness^2, at least ``SMOOTH_ALPHA``) | 0.03 |
    | ``coat_ior`` | float > 1 | Coat IOR | 1.5 |
    | ``coat_tint`` | RGB, >= 0 | Coat Tint (the absorption at normal incidence) | white |

    Limitations: isotropic; no normal map; Cycles' corrections for shading normals that differ
    from the geometric one (``ensure_valid_specular_reflection``, bump and shadow-terminator terms)
    are not applied, so smooth-shaded meshes carry the open question of docs/conventions.md.
    """

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.base_color = props.get_texture("base_color", 0.8)
        self.metallic = min(max(float(props.get("metallic", 0.0)), 0.0), 1.0)
        self.roughness = props.get_texture("roughness", 0.5)
        self.ior = float(props.get("ior", 1.5))
        self.specular_ior_level = max(float(props.get("specular_ior_level", 0.5)), 0.0)
        self.specular_tint = np.clip(np.asarray(props.get("specular_tint", [1.0, 1.0, 1.0]), np.float64), 0.0, None)
        self.multiscatter = bool(props.get("multiscatter", True))
        self.sigma = min(max(float(props.get("diffuse_roughness", 0.0)), 0.0), 1.0)
        self.coat_weight = min(max(float(props.get("coat_weight", 0.0)), 0.0), 1.0)
        self.coat_roughness = min(max(float(props.get("coat_roughness", 0.03)), 0.0), 1.0)
        self.coat_ior = float(props.get("coat_ior", 1.5))
        self.coat_tint = np.clip(np.asarray(props.get("coat_tint", [1.0, 1.0, 1.0]), np.float64), 0.0, None)
        if self.ior <= 1.0:
            raise ValueError(f"autoblend_principled {self.id()!r}: ior {self.ior} must be > 1")
        self.has_coat = self.coat_weight > 1e-5   # Cycles' CLOSURE_WEIGHT_CUTOFF
        if self.has_coat and self.coat_ior <= 1.0:
            raise ValueError(f"autoblend_principled {self.id()!r}: coat_ior {self.coat_ior} must be > 1")
        self._setup_specular()
        self._setup_energy()
        self._setup_oren_nayar()
        self._setup_coat()
        self.has_glossy = self.metallic > 0.0 or self.has_specular
        glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
        diffuse = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
        # Components: diffuse, then the glossy layers' lobe and the coat's, when present.
        self.m_components = [diffuse] + [glossy] * (int(self.has_glossy) + int(self.has_coat))
        self.coat_component = len(self.m_components) - 1
        self.m_flags = (diffuse | glossy if len(self.m_components) > 1 else diffuse) | mi.BSDFFlags.NonSymmetric

    # ---- constants of the material (Cycles' closure setup) -------------------------------------
    def _setup_specular(self):
        f0 = f0_from_ior(self.ior)
        self.eta = self.ior
        if self.specular_ior_level != 0.5:
            f0 *= 2.0 * self.specular_ior_level
            self.eta = float(ior_from_f0(f0))
        self.has_specular = self.eta != 1.0
        self.f0_real = float(f0_from_ior(self.eta))
        self.spec_f0 = _color(np.clip(f0 * self.specular_tint, 0.0, 1.0))
        self.metal_tint = _color(np.minimum(self.specular_tint, 1.0))
        self.metal_tinted = not np.all(self.specular_tint >= 1.0)

    def _setup_energy(self):
        t = tables()
        z = np.sqrt(abs((self.eta - 1.0) / (self.eta + 1.0)))
        k0, k1, frac = table_axis(z, t["ggx_gen_schlick_ior_s"].shape[0])
        self.s_spec = Table((1.0 - frac) * t["ggx_gen_schlick_ior_s"][k0] + frac * t["ggx_gen_schlick_ior_s"][k1])
        self.e_mu = Table(t["ggx_E"] if self.multiscatter else np.ones((32, 32)))
        self.e_avg = Table(t["ggx_Eavg"][None, :])
        s = min(max((fresnel_dielectric_fss(self.eta) - self.f0_real) / (1.0 - self.f0_real), 0.0), 1.0)
        self.spec_fss = self.spec_f0 + (1.0 - self.spec_f0) * s

    def _setup_coat(self):
        """The coat's albedo curves over mu at its roughness and IOR (Cycles' ``bsdf_albedo`` and
        ``microfacet_ggx_preserve_energy`` for a dielectric Fresnel) and the log of its tint."""
        if not self.has_coat:
            return
        t = tables()
        eta = self.coat_ior
        self.coat_alpha = self.coat_roughness ** 2
        self.coat_f0 = float(f0_from_ior(eta))
        z = np.sqrt((eta - 1.0) / (eta + 1.0))
        self.coat_s = mi.Float(along_mu(t["ggx_gen_schlick_ior_s"], self.coat_roughness, z))
        self.coat_e = mi.Float(along_mu(t["ggx_E"], self.coat_roughness))
        i0, i1, frac = table_axis(self.coat_roughness, 32)
        self.coat_e_avg = float((1.0 - frac) * t["ggx_Eavg"][i0] + frac * t["ggx_Eavg"][i1])
        self.coat_fss = float(fresnel_dielectric_fss(eta))
        self.coat_tinted = not np.all(self.coat_tint == 1.0)
        # tint^(1 / cos_t) as exp(log(tint) / cos_t); a black channel stays black.
        self.coat_log_tint = _color(np.log(np.maximum(self.coat_tint, 1e-30)))

    def _coat(self, mu):
        """(coat closure weight with its energy factor, coat albedo estimate, T of the layers below)."""
        e = lookup(self.coat_e, mu)
        scale, darkening = energy_factors(e, self.coat_e_avg, self.coat_fss)
        f0 = self.coat_f0
        albedo = darkening * (f0 + (1.0 - f0) * lookup(self.coat_s, mu))
        below = mi.Color3f(dr.clip(1.0 - self.coat_weight * albedo, 0.0, 1.0))
        if self.coat_tinted:
            # Cycles: the view refracted into the coat (no total reflection from outside).
            cos_t = dr.sqrt(1.0 - (1.0 - dr.square(mu)) / (self.coat_ior * self.coat_ior))
            absorbed = dr.exp(self.coat_log_tint / cos_t)
            below = below * ((1.0 - self.coat_weight) + self.coat_weight * absorbed)
        return self.coat_weight * scale, self.coat_weight * albedo, below

    def _setup_oren_nayar(self):
        """Fujii's A and B and OpenPBR's mean single-scattering albedo (``bsdf_oren_nayar_setup``)."""
        self.on_a = 1.0 / (np.pi + self.sigma * (np.pi / 2.0 - 2.0 / 3.0))
        self.on_b = self.sigma * self.on_a
        self.on_e_avg = self.on_a * np.pi + (2.0 * np.pi - 5.6) / 3.0 * self.on_b

    def _diffuse_lobe(self, base, view, light):
        """The diffuse closure's value per unit weight (no cosine): 1 / pi, or Oren-Nayar."""
        if self.sigma < 1e-5:  # Cycles' CLOSURE_WEIGHT_CUTOFF: Lambert below it
            return mi.Color3f(dr.inv_pi)
        nv, nl = dr.maximum(view.z, 0.0), dr.maximum(light.z, 0.0)
        t = dr.dot(light, view) - nl * nv
        t = dr.select(t > 0.0, t / (dr.maximum(nl, nv) + 1e-30), t)
        albedo = dr.clip(base, 0.0, 1.0)
        e_avg = self.on_e_avg
        e_ms = dr.inv_pi * dr.square(albedo) * (e_avg / (1.0 - e_avg)) / (1.0 - albedo * (1.0 - e_avg))
        e_view = self.on_a * dr.pi + self.on_b * _oren_nayar_g(nv)
        e_light = self.on_a * dr.pi + self.on_b * _oren_nayar_g(nl)
        return (self.on_a + self.on_b * t) + e_ms * (1.0 - e_view) * (1.0 - e_light)

    # ---- the closures at a view direction ------------------------------------------------------
    def _alpha(self, si, active):
        """(roughness, GGX alpha) at ``si``: Cycles takes alpha = roughness^2 per shading point."""
        roughness = dr.clip(self.roughness.eval_1(si, active), 0.0, 1.0)
        return roughness, dr.square(roughness)

    def _layers(self, si, mu, active):
        """Weights (eval factors included) of the coat, metal, specular and diffuse, the coat's
        albedo estimate, the specular one (per unit weight), and the metal's F0 and B and the base colour."""
        base = mi.Color3f(dr.maximum(self.base_color.eval(si, active), 0.0))
        roughness = self._alpha(si, active)[0]
        e_avg = self.e_avg.lookup(mi.Float(0.0), roughness)
        w_coat, coat_albedo, below = mi.Float(0.0), mi.Float(0.0), mi.Color3f(1.0)
        if self.has_coat:
            w_coat, coat_albedo, below = self._coat(mu)
        metal_f0 = dr.minimum(base, 1.0)
        metal_b = f82_tint_b(metal_f0, self.metal_tint) if self.metal_tinted else mi.Color3f(0.0)
        e = self.e_mu.lookup(mu, roughness)
        w_metal = mi.Color3f(0.0)
        if self.metallic > 0.0:
            fss = metal_f0 + (1.0 - metal_f0) / 21.0 - metal_b / 126.0
            w_metal = below * self.metallic * energy_factors(e, e_avg, fss)[0]
        weight = below * (1.0 - self.metallic)
        w_spec, w_diffuse, spec_albedo = mi.Color3f(0.0), base * weight, mi.Color3f(0.0)
        if self.has_specular:
            scale, darkening = energy_factors(e, e_avg, self.spec_fss)
            f0 = self.spec_f0
            spec_albedo = darkening * (f0 + (1.0 - f0) * self.s_spec.lookup(mu, roughness))
            w_spec = weight * scale
            w_diffuse = w_diffuse * dr.clip(1.0 - dr.max(spec_albedo), 0.0, 1.0)
        return w_coat, w_metal, w_spec, w_diffuse, coat_albedo, spec_albedo, metal_f0, metal_b, base

    def _f(self, si, view, light, active):
        """Cycles' BSDF value (no cosine) for directions in the view's hemisphere (z > 0)."""
        w_coat, w_metal, w_spec, w_diffuse, _, _, metal_f0, metal_b, base = self._layers(si, view.z, active)
        value = w_diffuse * self._diffuse_lobe(base, view, light)
        h = dr.normalize(view + light)
        c = dr.clip(dr.dot(h, view), 0.0, 1.0)
        if self.has_glossy:
            ggx = _ggx(self._alpha(si, active)[1], h, view, light)
            value += self._glossy(c, ggx, w_metal, w_spec, metal_f0, metal_b)
        if self.has_coat:
            value += w_coat * fresnel_dielectric(c, self.coat_ior) * _ggx(self.coat_alpha, h, view, light)
        return dr.select(active & (view.z > 0.0) & (light.z > 0.0), value, 0.0)

    def _glossy(self, c, ggx, w_metal, w_spec, metal_f0, metal_b):
        """The metal and specular closures' value (no cosine): their GGX lobe ``ggx`` times their
        Fresnel at ``c``, the cosine between the half vector and the view."""
        m = 1.0 - c
        m5 = dr.square(dr.square(m)) * m
        f_metal = dr.clip(metal_f0 + (1.0 - metal_f0) * m5 - metal_b * c * m5 * m, 0.0, 1.0)
        s = dr.clip((fresnel_dielectric(c, self.eta) - self.f0_real) / (1.0 - self.f0_real), 0.0, 1.0)
        f0 = self.spec_f0
        f_spec = f0 + (1.0 - f0) * s
        return (w_metal * f_metal + w_spec * f_spec) * ggx

    def _view_light(self, ctx, si, wo):
        """(view, light, |cos wo|) in the view's hemisphere (the two-sided flip)."""
        camera = ctx.mode == CAMERA_MODE
        view, light = (si.wi, wo) if camera else (wo, si.wi)
        flip = dr.select(view.z < 0.0, -1.0, 1.0)
        return (mi.Vector3f(view.x, view.y, view.z * flip), mi.Vector3f(light.x, light.y, light.z * flip),
                dr.abs(mi.Frame3f.cos_theta(wo)))

    # ---- sampling ------------------------------------------------------------------------------
    def _lobe_probabilities(self, si, mu, active):
        """Probabilities of sampling the coat and the glossy lobe (the rest: diffuse), by their albedo estimates."""
        if not (self.has_glossy or self.has_coat):
            return mi.Float(0.0), mi.Float(0.0)
        w_coat, w_metal, w_spec, w_diffuse, coat_albedo, _, _, _, _ = self._layers(si, mu, active)
        glossy = mi.Float(0.0)
        if self.has_glossy:
            f0 = self.spec_f0
            s_spec = self.s_spec.lookup(mu, self._alpha(si, active)[0])
            glossy = dr.mean(w_metal) + dr.mean(w_spec * (f0 + (1.0 - f0) * s_spec))
        total = coat_albedo + glossy + dr.mean(w_diffuse)
        ok = total > 0.0
        return (dr.select(ok, coat_albedo / total, 0.0),
                dr.select(ok, glossy / total, 0.5 if self.has_glossy else 0.0))

    def _pdf_up(self, si, wi, wo, active):
        """Mixture pdf for ``wi`` and ``wo`` flipped to the upper hemisphere."""
        pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)
        if self.has_glossy or self.has_coat:
            p_coat, p_glossy = self._lobe_probabilities(si, wi.z, active)
            h = dr.normalize(wi + wo)
            pdf = (1.0 - p_coat - p_glossy) * pdf
            if self.has_glossy:
                pdf += p_glossy * _visible_pdf(self._alpha(si, active)[1], wi, wo, h)
            if self.has_coat:
                pdf += p_coat * _visible_pdf(self.coat_alpha, wi, wo, h)
        return dr.select(active & (wi.z > 0.0) & (wo.z > 0.0), pdf, 0.0)

    def _up(self, si):
        return dr.select(si.wi.z < 0.0, -1.0, 1.0)

    def sample(self, ctx, si, sample1, sample2, active=True):
        flip = self._up(si)
        wi = mi.Vector3f(si.wi.x, si.wi.y, si.wi.z * flip)
        wo = mi.warp.square_to_cosine_hemisphere(sample2)
        glossy, coat = mi.Bool(False), mi.Bool(False)
        if self.has_glossy or self.has_coat:
            p_coat, p_glossy = self._lobe_probabilities(si, wi.z, active)
            coat = sample1 < p_coat
            glossy = ~coat & (sample1 < p_coat + p_glossy)
        if self.has_glossy:
            alpha = self._alpha(si, active)[1]
            m, _ = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True).sample(wi, sample2)
            wo = dr.select(glossy, mi.reflect(wi, m), wo)
        if self.has_coat:
            m, _ = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.coat_alpha, True).sample(wi, sample2)
            wo = dr.select(coat, mi.reflect(wi, m), wo)
        pdf = self._pdf_up(si, wi, wo, active)
        wo_local = mi.Vector3f(wo.x, wo.y, wo.z * flip)
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = wo_local
        bs.pdf = pdf
        bs.eta = 1.0
        bs.sampled_type = mi.UInt32(dr.select(glossy | coat, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                              mi.UInt32(+mi.BSDFFlags.DiffuseReflection)))
        bs.sampled_component = dr.select(coat, mi.UInt32(self.coat_component),
                                         dr.select(glossy, mi.UInt32(1), mi.UInt32(0)))
        value = self.eval(ctx, si, wo_local, active)
        ok = active & (pdf > 0.0)
        return bs, dr.select(ok, value / dr.select(ok, pdf, 1.0), 0.0)

    def eval(self, ctx, si, wo, active=True):
        view, light, cos_wo = self._view_light(ctx, si, wo)
        return self._f(si, view, light, active) * cos_wo

    def pdf(self, ctx, si, wo, active=True):
        flip = self._up(si)
        wi = mi.Vector3f(si.wi.x, si.wi.y, si.wi.z * flip)
        return self._pdf_up(si, wi, mi.Vector3f(wo.x, wo.y, wo.z * flip), active)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def traverse(self, callback):
        callback.put("base_color", self.base_color, mi.ParamFlags.NonDifferentiable)
        callback.put("roughness", self.roughness, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return (f"PrincipledBSDF[metallic={self.metallic}, roughness={self.roughness}, ior={self.ior}, "
                f"specular_ior_level={self.specular_ior_level}, specular_tint={self.specular_tint.tolist()}, "
                f"multiscatter={self.multiscatter}, diffuse_roughness={self.sigma}, coat_weight={self.coat_weight}, "
                f"coat_roughness={self.coat_roughness}, coat_ior={self.coat_ior}, "
                f"coat_tint={self.coat_tint.tolist()}, base_color={self.base_color}]")


def _color(values):
    """A constant colour of the kernel (a literal: no host-to-device copy inside frozen kernels)."""
    return mi.ScalarColor3f(*(float(v) for v in values))


def _oren_nayar_g(cos_theta):
    """Cycles' ``bsdf_oren_nayar_G``: the directional part of the Oren-Nayar albedo (Taylor near 0)."""
    sin_theta = dr.safe_sqrt(1.0 - dr.square(cos_theta))
    theta = dr.safe_acos(cos_theta)
    exact = (sin_theta * (theta - 2.0 / 3.0 - sin_theta * cos_theta)
             + 2.0 / 3.0 * (sin_theta / dr.maximum(cos_theta, 1e-6)) * (1.0 - dr.square(sin_theta) * sin_theta))
    return dr.select(cos_theta < 1e-6, (dr.pi / 2.0 - 2.0 / 3.0) - cos_theta, exact)


def _ggx(alpha, h, view, light):
    """GGX with the height-correlated Smith term, D G2 / (4 cos_v cos_l), of roughness ``alpha``."""
    a2 = alpha * alpha
    d = a2 / (dr.pi * dr.square(h.z * h.z * (a2 - 1.0) + 1.0))
    g2 = 1.0 / (1.0 + smith_lambda(a2, view.z) + smith_lambda(a2, light.z))
    return d * g2 / (4.0 * view.z * light.z)


def _visible_pdf(alpha, wi, wo, h):
    """Density of ``wo`` reflected about a GGX visible normal ``h`` seen from ``wi``."""
    distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
    return distr.pdf(wi, h) / (4.0 * dr.abs(dr.dot(wo, h)))


def smith_lambda(a2, cos_v):
    tan2 = dr.maximum(1.0 / dr.square(cos_v) - 1.0, 0.0)
    return 0.5 * (dr.sqrt(1.0 + a2 * tan2) - 1.0)


mi.register_bsdf("autoblend_principled", lambda props: PrincipledBSDF(props))
