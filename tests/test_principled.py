"""The Principled BSDF plugin (``trainer/render/mitsuba/principled.py``) and its tables, without Blender.

The tables are checked against a second, independent integration of their definitions (over
outgoing directions instead of visible normals); the plugin's sampling against its own ``eval``
and ``pdf``; its energy compensation by a white furnace; its adjoint (photon) mode by swapping the
directions.  That it matches Cycles is tests/test_principled_agreement.py.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from addon.core import scene_package as sp
from testing import packages as scenes
from testing.bsdf_checks import check_sampling, interactions
from trainer.render.luxcore.scene import convert as luxcore_convert
from trainer.render.mitsuba import principled, principled_tables as pt
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, LIGHT_PATH_MODE, load_scene
from trainer.render.mitsuba.sppm import SPPM
from trainer.render.mitsuba.tagged_path import TaggedPath


def _hemisphere(n_cos=768, n_phi=512):
    """Midpoint quadrature of the upper hemisphere: directions (3, N) and their solid angle."""
    cos = (np.arange(n_cos) + 0.5) / n_cos
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    cos, phi = (a.ravel() for a in np.meshgrid(cos, phi, indexing="ij"))
    sin = np.sqrt(1 - cos * cos)
    return np.stack([sin * np.cos(phi), sin * np.sin(phi), cos]), 2 * np.pi / (n_cos * n_phi)


def _direct(alpha, mu, blend=None):
    """int over reflected directions of GGX f cos (blend None) or of the visible-normal pdf x blend."""
    wo, d_omega = _hemisphere()
    wi = np.array([np.sqrt(1 - mu * mu), 0.0, mu])[:, None]
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=0)
    a2 = alpha * alpha
    d = a2 / (np.pi * (h[2] ** 2 * (a2 - 1) + 1) ** 2)
    lam_i, lam_o = pt.smith_lambda(alpha, mu), pt.smith_lambda(alpha, wo[2])
    if blend is None:
        return float(np.sum(d / (1 + lam_i + lam_o) / (4 * mu)) * d_omega)
    return float(np.sum(d / (1 + lam_i) / (4 * mu) * blend(np.sum(h * wi, axis=0))) * d_omega)


GRID = [(12, 6), (20, 16), (31, 31), (31, 3)]


@pytest.mark.parametrize("rough_i, mu_i", GRID)
def test_albedo_table_matches_a_direct_integration(rough_i, mu_i):
    table = principled.tables()["ggx_E"]
    rough, mu = rough_i / 31, mu_i / 31
    assert table[mu_i, rough_i] == pytest.approx(_direct(rough ** 2, mu), abs=2e-3)
    # The check can tell: the same integral with alpha = roughness (not squared) is far off.
    assert abs(table[mu_i, rough_i] - _direct(rough, mu)) > 1e-2 or rough_i == 31


@pytest.mark.parametrize("rough_i, mu_i, z_i", [(6, 4, 3), (10, 12, 8), (15, 15, 12)])
def test_fresnel_blend_tables_match_a_direct_integration(rough_i, mu_i, z_i):
    t = principled.tables()
    rough, mu, z = rough_i / 15, mu_i / 15, z_i / 15
    dielectric = _direct(rough ** 2, mu, lambda c: pt.dielectric_blend(np.clip(c, 0, 1), z))
    assert t["ggx_gen_schlick_ior_s"][z_i, mu_i, rough_i] == pytest.approx(dielectric, abs=2e-3)
    schlick = _direct(rough ** 2, mu, lambda c: pt.schlick_blend(np.clip(c, 0, 1), z))
    assert t["ggx_gen_schlick_s"][z_i, mu_i, rough_i] == pytest.approx(schlick, abs=2e-3)


def test_eavg_is_the_cosine_weighted_mean_of_the_albedo():
    t = principled.tables()
    mu = (np.arange(31) + 0.5) / 31  # midpoints between the E table's mu nodes 0..1
    e_mid = 0.5 * (t["ggx_E"][:-1] + t["ggx_E"][1:])
    np.testing.assert_allclose(t["ggx_Eavg"], np.sum(2 * mu[:, None] * e_mid, axis=0) / 31, atol=3e-3)


def _bsdf(**props):
    props.setdefault("base_color", {"type": "rgb", "value": [0.8, 0.8, 0.8]})
    return mi.load_dict({"type": "autoblend_principled", **props})


CONFIGS = {
    "default": {},
    "tinted metal": {"metallic": 0.7, "roughness": 0.35, "specular_tint": mi.ScalarColor3f(1.0, 0.6, 0.3),
                     "base_color": {"type": "rgb", "value": [0.9, 0.6, 0.3]}},
    "rough ggx": {"roughness": 0.9, "specular_ior_level": 1.0, "multiscatter": False},
    "oren-nayar under specular": {"diffuse_roughness": 1.0},
    "oren-nayar alone": {"specular_ior_level": 0.0, "diffuse_roughness": 0.6},
}
VIEWS = [(0.6, 0.0, 0.8), (0.0, 0.95, -0.3122499), (0.2, 0.1, 0.9747)]


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("wi", VIEWS, ids=["oblique", "grazing-back", "near-normal"])
def test_sampling_agrees_with_eval_and_pdf(config, wi):
    """Sampled weights are eval / pdf of the sampled direction, and their mean is eval's integral
    (a fixed seed, 2^18 samples; limit 5 standard errors: false failure 6e-7 per check)."""
    wo, d_omega = _hemisphere(256, 256)
    wo[2] *= np.sign(wi[2])   # the hemisphere on the side of wi
    check_sampling(_bsdf(**CONFIGS[config]), mi.BSDFContext(CAMERA_PATH_MODE), wi, wo, d_omega, 2e-3)


@pytest.mark.parametrize("mu", [0.2, 0.5, 0.9])
def test_white_metal_keeps_all_energy_with_multiscatter_only(mu):
    """Base colour 1, Metallic 1: Fresnel is 1, so Multiscatter GGX reflects everything (its 1 / E
    compensation, from the table) and plain GGX only the table's single-scattering albedo E."""
    wi = (np.sqrt(1 - mu * mu), 0.0, mu)
    wo, d_omega = _hemisphere()
    albedos = {}
    for multiscatter in (True, False):
        bsdf = _bsdf(metallic=1.0, base_color={"type": "rgb", "value": [1.0, 1.0, 1.0]}, multiscatter=multiscatter)
        value = bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), interactions(wi, wo.shape[1]), mi.Vector3f(*wo))
        albedos[multiscatter] = float(np.asarray(value)[0].sum() * d_omega)
    assert albedos[True] == pytest.approx(1.0, abs=5e-3)
    assert albedos[False] == pytest.approx(_direct(0.25, mu), abs=3e-3) and albedos[False] < 0.95


@pytest.mark.parametrize("sigma", [0.5, 1.0])
def test_white_oren_nayar_keeps_all_energy_and_is_not_lambert(sigma):
    """Cycles' Oren-Nayar with its multiple-scattering term reflects all light of a white base at
    every view (to the accuracy of its E_avg fit), yet backscatters more than it scatters forward."""
    bsdf = _bsdf(specular_ior_level=0.0, diffuse_roughness=sigma, base_color={"type": "rgb", "value": [1.0] * 3})
    ctx = mi.BSDFContext(CAMERA_PATH_MODE)
    wo, d_omega = _hemisphere()
    for mu in (0.1, 0.5, 0.95):
        wi = (np.sqrt(1 - mu * mu), 0.0, mu)
        albedo = float(np.asarray(bsdf.eval(ctx, interactions(wi, wo.shape[1]), mi.Vector3f(*wo)))[0].sum()) * d_omega
        assert albedo == pytest.approx(1.0, abs=1e-3)
    wi = (0.8, 0.0, 0.6)
    back, forward = (float(np.asarray(bsdf.eval(ctx, interactions(wi, 1), mi.Vector3f(*d)))[0, 0])
                     for d in ((0.8, 0.0, 0.6), (-0.8, 0.0, 0.6)))
    assert back > 1.1 * forward


def test_photon_mode_is_the_adjoint():
    """In the light-path mode ``eval(wi, wo)`` is Cycles' f with the view along wo: the camera
    mode's ``eval(wo, wi)`` times |cos wo| / |cos wi| (the BSDF is not reciprocal)."""
    bsdf = _bsdf(**CONFIGS["tinted metal"])
    rng = np.random.default_rng(3)
    a = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.random(64), rng.random(64)))
    b = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.random(64), rng.random(64)))
    si_a, si_b = dr.zeros(mi.SurfaceInteraction3f, 64), dr.zeros(mi.SurfaceInteraction3f, 64)
    si_a.wi, si_b.wi = a, b
    photon = np.asarray(bsdf.eval(mi.BSDFContext(LIGHT_PATH_MODE), si_a, b))
    camera = np.asarray(bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), si_b, a))
    np.testing.assert_allclose(photon, camera * np.asarray(b.z / a.z), rtol=1e-4)
    assert not np.allclose(photon, np.asarray(bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), si_a, b)), rtol=1e-3)
    assert principled.CAMERA_MODE == CAMERA_PATH_MODE


def test_lobes_are_glossy_and_diffuse_never_delta():
    flags = _bsdf().flags()
    assert mi.has_flag(flags, mi.BSDFFlags.Smooth) and not mi.has_flag(flags, mi.BSDFFlags.Delta)


def _principled_package(**fields):
    package, meshes = scenes.rough_metal()
    package.materials = {name: sp.Material("principled", color=(0.8, 0.7, 0.6), roughness=0.5, **fields)
                         for name in package.materials}
    return package, meshes


def test_principled_and_sphere_light_round_trip_and_load(tmp_path):
    package, meshes = _principled_package(metallic=0.4, specular_ior_level=0.7, specular_tint=(1.0, 0.5, 0.25),
                                          multiscatter=False, ior=1.45)
    package.lights.append(sp.Light("sphere", "Globe", position=(0.1, 0.2, 0.3), radius=0.05,
                                   radiance=(9.0, 8.0, 7.0), visible_camera=False))
    sp.write_package(tmp_path / "p", package, meshes)
    back = sp.load_package(tmp_path / "p")
    back.root = package.root = None
    assert sp.to_dict(back) == sp.to_dict(package)
    shapes = [s.id() for s in load_scene(tmp_path / "p").mi_scene.shapes()]
    assert any(name.endswith("_camera_hidden") for name in shapes)


@pytest.mark.parametrize("fields, message", [
    ({"roughness": 0.01}, r"\.roughness: 0.01 is below 0.0316"),
    ({"ior": 0.8}, r"\.ior: 0.8 must be > 1 for a principled material"),
    ({"metallic": 1.5}, r"\.metallic: 1.5 is outside"),
    ({"multiscatter": 1}, r"\.multiscatter: must be true or false"),
])
def test_principled_validation_errors_name_the_material(tmp_path, fields, message):
    package, meshes = _principled_package()
    for material in package.materials.values():
        for key, value in fields.items():
            setattr(material, key, value)
    with pytest.raises(sp.ScenePackageError, match=message):
        sp.write_package(tmp_path / "p", package, meshes)


def test_sphere_light_of_radius_zero_is_refused(tmp_path):
    package, meshes = scenes.cornell()
    package.lights = [sp.Light("sphere", "Bulb", position=(0, 0, 0), radius=0.0)]
    with pytest.raises(sp.ScenePackageError, match=r"light 'Bulb'\.radius: must be > 0"):
        sp.write_package(tmp_path / "p", package, meshes)


def _cornell_image(tmp_path, algorithm, **principled_fields):
    """The Cornell box package at 16x16, its diffuse walls as given principled materials (none: diffuse)."""
    package, meshes = scenes.cornell(res=16)
    if principled_fields:
        package.materials = {name: sp.Material("principled", color=m.color, **principled_fields)
                             for name, m in package.materials.items()}
    sp.write_package(tmp_path, package, meshes)
    loaded = load_scene(tmp_path)
    if algorithm == "sppm":
        renderer = SPPM(loaded, seed=2, photons_per_iter=20000)
        renderer.step()
        renderer.step()
    else:
        renderer = TaggedPath(loaded, 2, spp_per_pass=16)
        renderer.step()
    result = renderer.result()
    return np.stack([result[c] for c in "RGB"], -1)


@pytest.mark.parametrize("algorithm", ["path", "sppm"])
def test_integrators_see_a_lambertian_principled_as_diffuse(tmp_path, algorithm):
    """With its specular layer off the plugin is Mitsuba's diffuse, down to the sampled directions
    (cosine-weighted from the same random numbers): both integrators, photons included, give the
    same image to float rounding.  The specular layer on (Blender's default level) changes it."""
    diffuse = _cornell_image(tmp_path / "d", algorithm)
    lambertian = _cornell_image(tmp_path / "l", algorithm, specular_ior_level=0.0)
    np.testing.assert_allclose(lambertian, diffuse, rtol=1e-5, atol=1e-6 * diffuse.max())
    layered = _cornell_image(tmp_path / "s", algorithm, specular_ior_level=0.5, roughness=0.5)
    assert abs(layered.mean() / diffuse.mean() - 1.0) > 0.01


def test_luxcore_refuses_principled_materials_and_sphere_lights(tmp_path):
    package, meshes = _principled_package()
    sp.write_package(tmp_path / "m", package, meshes)
    with pytest.raises(sp.ScenePackageError, match=r"material '.*' \(used by shape .*Principled BSDF.*not supported by "
                                                    r"the LuxCore backend"):
        luxcore_convert(tmp_path / "m")
    package, meshes = scenes.cornell()
    package.lights = [sp.Light("sphere", "Globe", position=(0, 0, 0.5), radius=0.1, radiance=(5, 5, 5))]
    sp.write_package(tmp_path / "l", package, meshes)
    with pytest.raises(sp.ScenePackageError, match=r"light 'Globe': sphere light \(not supported by the LuxCore"):
        luxcore_convert(tmp_path / "l")
