"""The Glossy / Glass plugin (``trainer/render/mitsuba/microfacet.py``) and the glass albedo tables, without Blender.

The glass tables are checked against a second integration of their definition (over outgoing
directions: reflected and refracted, instead of visible normals); the plugin's sampling against
its ``eval`` and ``pdf``; its Multiscatter compensation by white furnaces (white glass and a white
glossy keep all energy, plain GGX does not); its photon mode as the adjoint; the Heckbert letters of
rough and smooth glass in a render.  That it matches
Cycles is tests/test_principled_agreement.py.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from testing import packages as scenes
from testing.bsdf_checks import check_sampling, interactions, sampled
from trainer.render.mitsuba import microfacet, principled, principled_tables as pt
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, LIGHT_PATH_MODE, load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath


def _sphere(n_cos=512, n_phi=256):
    """Midpoint quadrature of the whole sphere in cos theta: directions (3, N) and their solid angle."""
    cos = -1.0 + 2.0 * (np.arange(2 * n_cos) + 0.5) / (2 * n_cos)
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    cos, phi = (a.ravel() for a in np.meshgrid(cos, phi, indexing="ij"))
    sin = np.sqrt(1 - cos * cos)
    return np.stack([sin * np.cos(phi), sin * np.sin(phi), cos]), 4 * np.pi / (2 * n_cos * n_phi)


def _direct_glass(alpha, mu, eta):
    """int over all outgoing directions of Walter's GGX glass (real Fresnel) x |cos|, height-correlated G."""
    wo, d_omega = _sphere()
    wi = np.array([np.sqrt(1 - mu * mu), 0.0, mu])[:, None]
    a2 = alpha * alpha
    lam_i, lam_o = pt.smith_lambda(alpha, mu), pt.smith_lambda(alpha, np.where(wo[2] == 0, 1.0, wo[2]))
    g2 = 1.0 / (1.0 + lam_i + lam_o)
    up = wo[2] > 0
    h = np.where(up, wi + wo, -(eta * wo + wi))
    length = np.linalg.norm(h, axis=0)
    h = h / length
    h = h * np.sign(h[2])
    d = a2 / (np.pi * (h[2] ** 2 * (a2 - 1) + 1) ** 2)
    cos_hi, cos_ho = np.sum(h * wi, axis=0), np.sum(h * wo, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):  # grazing half vectors: masked out below
        f = pt.fresnel_dielectric(np.clip(cos_hi, 0.0, 1.0), eta)
    reflection = f * d * g2 / (4 * mu)
    refraction = (1 - f) * d * g2 * eta * eta * np.abs(cos_hi * cos_ho) / (length * length * mu)
    valid = np.where(up, cos_hi > 0, (cos_hi > 0) & (cos_ho < 0))
    return float(np.sum(np.where(valid, np.where(up, reflection, refraction), 0.0)) * d_omega)


@pytest.mark.parametrize("rough_i, mu_i, z_i", [(6, 4, 3), (10, 12, 8), (15, 7, 12), (8, 2, 5)])
@pytest.mark.parametrize("inverse", [False, True], ids=["outside", "inside"])
def test_glass_tables_match_a_direct_integration(rough_i, mu_i, z_i, inverse):
    t = principled.tables()
    rough, mu, z = rough_i / 15, mu_i / 15, z_i / 15
    ior = float(pt.ior_from_f0(z ** 4))
    eta = 1.0 / ior if inverse else ior
    table = t["ggx_glass_inv_E" if inverse else "ggx_glass_E"][z_i, mu_i, rough_i]
    assert table == pytest.approx(_direct_glass(rough ** 2, mu, eta), abs=3e-3)
    # The check can tell: from the other side of the interface the albedo is not the same.
    assert abs(table - _direct_glass(rough ** 2, mu, 1.0 / eta)) > 5e-3


def test_glass_eavg_is_the_cosine_weighted_mean_of_the_albedo():
    t = principled.tables()
    mu = (np.arange(15) + 0.5) / 15
    for name in ("ggx_glass", "ggx_glass_inv"):
        e_mid = 0.5 * (t[f"{name}_E"][:, :-1] + t[f"{name}_E"][:, 1:])
        np.testing.assert_allclose(t[f"{name}_Eavg"], np.sum(2 * mu[None, :, None] * e_mid, axis=1) / 15, atol=5e-3)


def _bsdf(**props):
    props.setdefault("color", {"type": "rgb", "value": [1.0, 1.0, 1.0]})
    return mi.load_dict({"type": "autoblend_microfacet", **props})


CONFIGS = {
    "glass": {"ior": 1.5, "roughness": 0.5},
    "tinted rough glass": {"ior": 1.33, "roughness": 0.9, "color": {"type": "rgb", "value": [0.9, 0.6, 0.3]}},
    "glass ggx": {"ior": 1.5, "roughness": 0.3, "multiscatter": False},
    "glossy": {"roughness": 0.6, "color": {"type": "rgb", "value": [0.9, 0.6, 0.3]}},
    "principled glass": {"ior": 1.45, "roughness": 0.45, "color": {"type": "rgb", "value": [0.95, 0.77, 0.6]},
                         "reflection_color": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
}
VIEWS = [(0.6, 0.0, 0.8), (0.0, 0.95, -0.3122499), (0.2, 0.1, 0.9747)]


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("wi", VIEWS, ids=["oblique", "inside-grazing", "near-normal"])
def test_sampling_agrees_with_eval_and_pdf(config, wi):
    """Sampled weights are eval / pdf of the sampled direction, and their mean is eval's integral
    over the sphere (a fixed seed, 2^18 samples; limit 5 standard errors: false failure 6e-7 per check)."""
    wo, d_omega = _sphere(256, 256)
    check_sampling(_bsdf(**CONFIGS[config]), mi.BSDFContext(CAMERA_PATH_MODE), wi, wo, d_omega, 3e-3)


@pytest.mark.parametrize("props", [{"ior": 1.5, "roughness": 0.7}, {"ior": 1.45, "roughness": 0.4},
                                   {"roughness": 0.8}], ids=["glass", "glass smoother", "glossy"])
@pytest.mark.parametrize("wi", VIEWS, ids=["oblique", "inside-grazing", "near-normal"])
def test_white_lobe_keeps_all_energy_with_multiscatter_only(props, wi):
    """White glass (reflected + refracted) and a white glossy: Multiscatter GGX scatters everything
    at every view, from either side (its 1 / E from the tables); plain GGX loses energy (0.3-13%
    here).  Fixed seed, 2^18 samples: the sampled albedo's standard error is below 5e-4 (1e-4 near
    normal); limits 5e-3 and 2e-3."""
    ctx = mi.BSDFContext(CAMERA_PATH_MODE)
    albedos = {m: np.asarray(sampled(_bsdf(multiscatter=m, **props), ctx, wi, 1 << 18, 11)[2])[0].mean()
               for m in (True, False)}
    assert albedos[True] == pytest.approx(1.0, abs=5e-3)
    assert albedos[False] < 1.0 - 2e-3


def test_photon_mode_is_the_adjoint():
    """In the light-path mode ``eval(wi, wo)`` is Cycles' f with the view along wo: the camera
    mode's ``eval(wo, wi)`` times |cos wo| / |cos wi|, reflection and refraction alike."""
    bsdf = _bsdf(**CONFIGS["tinted rough glass"])
    rng = np.random.default_rng(3)
    a = mi.warp.square_to_uniform_sphere(mi.Point2f(rng.random(256), rng.random(256)))
    b = mi.warp.square_to_uniform_sphere(mi.Point2f(rng.random(256), rng.random(256)))
    si_a, si_b = dr.zeros(mi.SurfaceInteraction3f, 256), dr.zeros(mi.SurfaceInteraction3f, 256)
    si_a.wi, si_b.wi = a, b
    photon = np.asarray(bsdf.eval(mi.BSDFContext(LIGHT_PATH_MODE), si_a, b))
    camera = np.asarray(bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), si_b, a))
    np.testing.assert_allclose(photon, camera * np.abs(np.asarray(b.z / a.z)), rtol=1e-4, atol=1e-7)
    assert (np.asarray(a.z) * np.asarray(b.z) < 0).any() and (photon > 0).any()
    assert not np.allclose(photon, np.asarray(bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), si_a, b)), rtol=1e-3)
    assert microfacet.CAMERA_MODE == CAMERA_PATH_MODE


def test_lobes_are_glossy_never_delta():
    for props in CONFIGS.values():
        flags = _bsdf(**props).flags()
        assert mi.has_flag(flags, mi.BSDFFlags.Glossy) and not mi.has_flag(flags, mi.BSDFFlags.Delta)


@pytest.mark.parametrize("roughness, letter_s", [(0.0, True), (0.4, False)], ids=["smooth", "rough"])
def test_glass_vertices_are_s_when_smooth_and_d_when_rough(roughness, letter_s, tmp_path):
    """The Heckbert letters of a real render: the caustic scene's smooth glass ball gives ``S``
    vertices (Mitsuba's delta dielectric), the same ball rough (this plugin) only ``D``."""
    loaded = load_scene(scenes.write(tmp_path / "caustic", scenes.glass_caustic, res=12, roughness=roughness))
    bsdf_types = {type(shape.bsdf()).__name__ for shape in loaded.mi_scene.shapes()}
    assert ("MicrofacetBSDF" in bsdf_types) != letter_s
    algo = TaggedPath(loaded, 0, spp_per_pass=4)
    algo.step()
    classes = [name for name in algo.result() if name.startswith("class.") and name.endswith(".R")]
    assert classes and any("S" in name.split(".")[1] for name in classes) == letter_s, classes


def test_a_white_reflection_tint_changes_only_the_reflection():
    """A Principled glass (``reflection_color`` white) against a Glass node of the same Color: the
    reflection loses the Color's tint, the refraction and the energy compensation (by the Color,
    the transmission tint) do not change."""
    color = [0.95, 0.77, 0.6]
    node = _bsdf(ior=1.45, roughness=0.45, color={"type": "rgb", "value": color})
    glass = _bsdf(ior=1.45, roughness=0.45, color={"type": "rgb", "value": color},
                  reflection_color={"type": "rgb", "value": [1.0, 1.0, 1.0]})
    wo, _ = _sphere(64, 32)
    ctx = mi.BSDFContext(CAMERA_PATH_MODE)
    si = interactions((0.6, 0.0, 0.8), wo.shape[1])
    by_node, by_glass = (np.asarray(b.eval(ctx, si, mi.Vector3f(*wo))) for b in (node, glass))
    up = wo[2] > 0
    assert by_node[:, up].max() > 0 and by_node[:, ~up].max() > 0
    np.testing.assert_allclose(by_glass[:, up], by_node[:, up] / np.array(color)[:, None], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(by_glass[:, ~up], by_node[:, ~up], rtol=1e-6, atol=0)
