"""The Principled BSDF's emission and coat: what the exporter writes and refuses, the package, the
Mitsuba side and Cycles against Mitsuba on the material board ``coat``, whose panel glows with the
``emission`` board's material (one board for both: the test suite's time is short; the emission
board alone is measured by ``tests/measure_principled_coat.py``).

Agreement: the board (``blend_files/material_board.py``) at 24x24 px, path length 6, Cycles 6 runs x
384 spp against one tagged path tracer render of 6144 spp (``testing/agreement.py``: every 8x8
region and the image, per channel, judged by z against Student-t limits; false failure at most
1e-4), and every mean resolved to 0.2% relative standard error within 1% of the other renderer's
(for a true ratio of 1 that fails with probability below 30 x 5.7e-7: 5 standard errors).
Negative controls render Mitsuba again (1/8 the samples) from an edited package and must disagree
with the same Cycles runs (converged, their worst |z| are 17 and 345 against limits near 4.7).  Converged figures are in docs/conventions.md (``tests/measure_principled_coat.py``).
"""

import json
import shutil

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from blend_files.material_board import board  # noqa: E402
from testing import blender_parts as parts  # noqa: E402
from testing import packages as scenes  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from testing.bsdf_checks import check_sampling, interactions  # noqa: E402
from tests.test_principled import _hemisphere  # noqa: E402
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, LIGHT_PATH_MODE, load_scene  # noqa: E402

GLOW = {"Emission Color": (1.0, 0.5, 0.25, 1.0), "Emission Strength": 2.0}


def _gather(**inputs):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return gather_material(parts.principled("Glow", **inputs), {})


def _mix_of(first, second):
    material = bpy.data.materials.new("Mixed")
    tree = material.node_tree
    tree.nodes.clear()
    mix = tree.nodes.new("ShaderNodeMixShader")
    for i, inputs in enumerate((first, second)):
        node = tree.nodes.new("ShaderNodeBsdfPrincipled")
        for socket, value in inputs.items():
            node.inputs[socket].default_value = value
        tree.links.new(node.outputs[0], mix.inputs[1 + i])
    tree.links.new(mix.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def _replace(package_dir, name, edit):
    """Rewrite the package's material ``name`` as ``edit(its JSON)`` returns it."""
    scene_json = package_dir / "scene.json"
    data = json.loads(scene_json.read_text())
    data["materials"][name] = edit(data["materials"][name])
    scene_json.write_text(json.dumps(data))


# Negative controls: a board material as Mitsuba gets it instead (material name -> edit of its JSON).
CONTROLS = {
    # The same emission from a black surface: without the reflection of the emitting BSDF.
    "Emission": lambda m: {"type": "emission", "radiance": m["radiance"]},
    # The coat's lobe added on top of the base, which it then neither attenuates by its albedo nor tints.
    "Coat": lambda m: {"type": "add", "layers": [
        {**m, "coat_weight": 0.0},
        {**m, "color": [0.0, 0.0, 0.0], "specular_ior_level": 0.0, "coat_tint": [1.0, 1.0, 1.0]}]},
}
# The board materials each board's controls edit (the coat board's panel glows).
BOARD_CONTROLS = {"emission": ("Emission",), "coat": ("Coat", "Emission")}


def control_packages(package_dir, materials):
    """Copies of the package beside it, one per material of ``materials`` edited by its ``CONTROLS`` entry."""
    copies = []
    for name in materials:
        copy = package_dir.with_name(f"{package_dir.name}-{name}")
        shutil.copytree(package_dir, copy)
        _replace(copy, name, CONTROLS[name])
        copies.append(copy)
    return copies


# ---- emission ----------------------------------------------------------------------------------
def test_emission_is_the_principled_material_with_its_radiance():
    glow = _gather(**GLOW)
    assert glow.type == "principled" and glow.emits()
    assert glow.radiance == pytest.approx((2.0, 1.0, 0.5))
    assert glow.specular_ior_level == pytest.approx(0.5)   # the default layers stay
    # With the specular layer off it would be a plain diffuse, which cannot emit: still principled.
    matte = _gather(**GLOW, **{"Specular IOR Level": 0.0})
    assert matte.type == "principled" and matte.specular_ior_level == 0.0 and matte.emits()
    # Strength 0 emits nothing, whatever drives the colour.
    assert not _gather(**{"Emission Color": (1.0, 1.0, 1.0, 1.0), "Specular IOR Level": 0.0}).emits()


@pytest.mark.parametrize("inputs, reason", [
    ({**GLOW, "Transmission Weight": 1.0}, "emits and has Transmission Weight 1; an emitting glass"),
    ({"Emission Strength": 1.0, "Emission Color": (2.0, 1.0, 0.5, 1.0), "Alpha": 0.5}, "emits and has Alpha 0.5"),
])
def test_emission_it_cannot_reproduce_is_refused(inputs, reason):
    with pytest.raises(Unsupported, match=reason):
        _gather(**inputs)


def test_emission_inside_a_mix_is_refused_by_the_exporter_and_the_package(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match="mixes an emission"):
        gather_material(_mix_of(GLOW, {}), {})
    package, meshes = scenes.cornell(res=16)
    glow = sp.Material("principled", roughness=0.5, radiance=(1.0, 1.0, 1.0))
    package.materials["White"] = sp.Material("mix", factor=0.5, layers=(glow, sp.Material("diffuse")))
    with pytest.raises(sp.ScenePackageError, match="an emission inside a mix"):
        sp.write_package(tmp_path / "p", package, meshes)


def test_an_emitting_principled_is_two_emitting_copies_that_reflect(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = sp.Material("principled", color=(0.5, 0.5, 0.5), roughness=0.5,
                                             radiance=(1.0, 2.0, 3.0))
    sp.write_package(tmp_path / "p", package, meshes)
    assert sp.load_package(tmp_path / "p").materials["White"].radiance == (1.0, 2.0, 3.0)
    users = [s for s in package.shapes if s.material == "White"]
    shapes = load_scene(tmp_path / "p").mi_scene.shapes()
    glowing = [s for s in shapes if s.emitter() is not None and "PrincipledBSDF" in str(s.bsdf())]
    assert users and len(glowing) == 2 * len(users)
    with pytest.raises(sp.ScenePackageError, match=r"Principled BSDF with emission .*not supported by the LuxCore"):
        luxcore_convert(tmp_path / "p")




# ---- coat: export and package -------------------------------------------------------------------
COAT = {"Coat Weight": 1.0, "Coat Roughness": 0.2, "Coat IOR": 1.6, "Coat Tint": (1.0, 0.8, 0.5, 1.0)}


def test_a_coat_is_exported_with_its_four_inputs():
    coated = _gather(**COAT)
    assert coated.type == "principled" and coated.specular_ior_level == pytest.approx(0.5)
    assert (coated.coat_weight, coated.coat_roughness, coated.coat_ior) == pytest.approx((1.0, 0.2, 1.6))
    assert coated.coat_tint == pytest.approx((1.0, 0.8, 0.5))
    # A coat over a bare diffuse base is no plain diffuse.
    assert _gather(**COAT, **{"Specular IOR Level": 0.0}).type == "principled"


@pytest.mark.parametrize("inputs, reason", [
    ({"Coat Weight": 1.0}, r"Coat Roughness 0.03 \(Blender's default is 0.03\); at least 0.0316"),
    ({**COAT, "Coat IOR": 1.0}, "Coat IOR 1; it must be > 1"),
    ({**COAT, "Transmission Weight": 1.0}, "has a coat and has Transmission Weight 1; a coated glass"),
    ({**COAT, **GLOW}, "emits under a coat"),
])
def test_coats_it_cannot_reproduce_are_refused(inputs, reason):
    with pytest.raises(Unsupported, match=reason):
        _gather(**inputs)


def test_a_linked_coat_normal_is_refused():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    material = parts.principled("Bumpy", **COAT)
    tree = material.node_tree
    bump = tree.nodes.new("ShaderNodeBump")
    tree.links.new(bump.outputs["Normal"], tree.nodes["Principled BSDF"].inputs["Coat Normal"])
    with pytest.raises(Unsupported, match="Coat Normal linked"):
        gather_material(material, {})


@pytest.mark.parametrize("fields, message", [
    ({"coat_weight": 1.0, "coat_roughness": 0.03}, r"\.coat_roughness: 0.03 is below 0.0316"),
    ({"coat_weight": 0.5, "coat_roughness": 0.2, "coat_ior": 1.0}, r"\.coat_ior: 1.0 must be > 1 for a coat"),
    ({"coat_weight": 1.5}, r"\.coat_weight: 1.5 is outside"),
    ({"coat_weight": 1.0, "coat_roughness": 0.2, "radiance": (1.0, 1.0, 1.0)}, "emission under a coat"),
])
def test_the_package_refuses_coats_it_cannot_render(tmp_path, fields, message):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = sp.Material("principled", roughness=0.5, **fields)
    with pytest.raises(sp.ScenePackageError, match=message):
        sp.write_package(tmp_path / "p", package, meshes)


def test_a_coat_round_trips_and_older_packages_have_none(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = sp.Material("principled", roughness=0.5, coat_weight=0.7, coat_roughness=0.3,
                                             coat_ior=1.4, coat_tint=(0.9, 0.8, 0.7))
    sp.write_package(tmp_path / "p", package, meshes)
    back = sp.load_package(tmp_path / "p").materials["White"]
    assert (back.coat_weight, back.coat_roughness, back.coat_ior, *back.coat_tint) == \
        pytest.approx((0.7, 0.3, 1.4, 0.9, 0.8, 0.7))
    with pytest.raises(sp.ScenePackageError, match=r"Principled BSDF with a coat .*not supported by the LuxCore"):
        luxcore_convert(tmp_path / "p")
    data = json.loads((tmp_path / "p" / "scene.json").read_text())
    for key in ("coat_weight", "coat_roughness", "coat_ior", "coat_tint", "radiance"):
        del data["materials"]["White"][key]
    data["version"] = 6
    (tmp_path / "p" / "scene.json").write_text(json.dumps(data))
    old = sp.load_package(tmp_path / "p").materials["White"]
    assert old.coat_weight == 0.0 and not old.emits()


# ---- coat: the plugin ---------------------------------------------------------------------------
def _bsdf(**props):
    props.setdefault("base_color", {"type": "rgb", "value": [0.7, 0.3, 0.2]})
    return mi.load_dict({"type": "autoblend_principled", **props})


CLEAR = {"coat_weight": 1.0, "coat_roughness": 0.2, "coat_ior": 1.6}
TINT = (1.0, 0.8, 0.5)
COATS = {
    "over default": CLEAR,
    "tinted, half weight, over tinted metal": {
        "coat_weight": 0.5, "coat_roughness": 0.35, "coat_tint": mi.ScalarColor3f(*TINT), "metallic": 0.7,
        "roughness": 0.35, "specular_tint": mi.ScalarColor3f(1.0, 0.6, 0.3)},
    "tinted, over bare diffuse": {**CLEAR, "coat_tint": mi.ScalarColor3f(*TINT), "specular_ior_level": 0.0},
}


def _values(bsdf, mode, wi, wo):
    return np.asarray(bsdf.eval(mi.BSDFContext(mode), interactions(wi, wo.shape[1]), mi.Vector3f(*wo)))


@pytest.mark.parametrize("config", COATS)
@pytest.mark.parametrize("mode", [CAMERA_PATH_MODE, LIGHT_PATH_MODE], ids=["camera", "photon"])
def test_sampling_a_coat_agrees_with_eval_and_pdf(config, mode):
    """Sampled weights are eval / pdf, and their mean is eval's integral (2^18 samples, 5 standard
    errors: false failure 6e-7 per check), from an oblique view, in both transport modes."""
    wo, d_omega = _hemisphere(256, 256)
    check_sampling(_bsdf(**COATS[config]), mi.BSDFContext(mode), (0.6, 0.0, 0.8), wo, d_omega, 2e-3)


def test_a_coat_adds_its_lobe_and_tints_the_layers_below_along_the_refracted_view():
    """Coat over a base = the coat alone (over a black, specular-free base) + T(mu) x the base's
    layers, exactly; with a tint t, those layers' share is multiplied by t^(1 / cos_t) per channel,
    cos_t the view's cosine refracted into the coat (IOR 1.6).  Coat Weight 0 is no coat."""
    wo, _ = _hemisphere(64, 64)
    mu = 0.5
    wi = (np.sqrt(1 - mu * mu), 0.0, mu)
    alone = _values(_bsdf(**CLEAR, base_color={"type": "rgb", "value": [0.0] * 3}, specular_ior_level=0.0),
                    CAMERA_PATH_MODE, wi, wo)
    clear, tinted = (_values(_bsdf(**CLEAR, coat_tint=mi.ScalarColor3f(*t)), CAMERA_PATH_MODE, wi, wo)
                     for t in ((1.0, 1.0, 1.0), TINT))
    bare = _values(_bsdf(), CAMERA_PATH_MODE, wi, wo)
    assert (alone > 0).any() and not np.allclose(clear, bare + alone, rtol=1e-3)   # the base is attenuated
    below = (clear - alone)[:, bare[0] > 0] / bare[:, bare[0] > 0]
    # float32 differences beside the coat's highlight (~200 where the base is ~0.2): 1e-3
    np.testing.assert_allclose(below, np.broadcast_to(below[:, :1], below.shape), rtol=1e-3)   # by a factor of the view only
    assert 0.85 < below[0, 0] < 0.99
    cos_t = np.sqrt(1 - (1 - mu * mu) / 1.6 ** 2)
    np.testing.assert_allclose(tinted - alone, (clear - alone) * np.asarray(TINT)[:, None] ** (1 / cos_t),
                               rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(_values(_bsdf(coat_weight=0.0, coat_roughness=0.2), CAMERA_PATH_MODE, wi, wo), bare)


@pytest.mark.parametrize("mu", [0.15, 0.5, 0.95])
def test_a_clear_coat_over_a_white_base_keeps_the_energy_its_albedo_estimate_promises(mu):
    """White furnace: a clear coat over a white Lambertian base reflects its lobe's albedo plus
    1 - A_coat(mu), Cycles' estimate of that albedo from the tables: 0.994 at mu 0.15, 0.9995 at
    0.5, 0.9999 at 0.95 (measured), while the coat lobe alone reflects 39%, 11% and 5%.  Only at
    grazing views does the estimate drift (mu 0.05: 0.84; the tables' first mu node is at 0, where
    the Fresnel is 1), as it does in Cycles, whose tables have the same grid."""
    wi = (np.sqrt(1 - mu * mu), 0.0, mu)
    wo, d_omega = _hemisphere()
    white = {"type": "rgb", "value": [1.0] * 3}
    albedo = _values(_bsdf(**CLEAR, base_color=white, specular_ior_level=0.0), CAMERA_PATH_MODE, wi, wo).sum(1)
    coat = _values(_bsdf(**CLEAR, base_color={"type": "rgb", "value": [0.0] * 3}, specular_ior_level=0.0),
                   CAMERA_PATH_MODE, wi, wo).sum(1)
    np.testing.assert_allclose(albedo * d_omega, 1.0, atol=1e-2)
    assert 0.03 < coat[0] * d_omega < 0.5


def test_a_coat_is_glossy_never_delta_and_its_photon_mode_is_the_adjoint():
    bsdf = _bsdf(**COATS["tinted, half weight, over tinted metal"])
    flags = bsdf.flags()
    assert mi.has_flag(flags, mi.BSDFFlags.GlossyReflection) and not mi.has_flag(flags, mi.BSDFFlags.Delta)
    rng = np.random.default_rng(3)
    a = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.random(64), rng.random(64)))
    b = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.random(64), rng.random(64)))
    si_a, si_b = dr.zeros(mi.SurfaceInteraction3f, 64), dr.zeros(mi.SurfaceInteraction3f, 64)
    si_a.wi, si_b.wi = a, b
    photon = np.asarray(bsdf.eval(mi.BSDFContext(LIGHT_PATH_MODE), si_a, b))
    camera = np.asarray(bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), si_b, a))
    np.testing.assert_allclose(photon, camera * np.asarray(b.z / a.z), rtol=1e-4)


# ---- coat: Cycles against Mitsuba ---------------------------------------------------------------
@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_a_tinted_coat_beside_an_emitting_panel(tmp_path):
    """The ``coat`` board (its panel glows): it agrees, and each negative control (Mitsuba at 1/8
    the samples, against the same Cycles runs) fails: the coat not attenuating the base, the
    panel's emission from a black surface."""
    cycles, mitsuba = render_both(board("coat", RESOLUTION), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    _check(cycles, mitsuba)
    for control in control_packages(tmp_path / "pkg", BOARD_CONTROLS["coat"]):
        crossed = judge(cycles, tagged_path(control, MITSUBA_SPP // 8))
        assert not crossed["agree"], f"{control.name}: {summary(crossed)}"
