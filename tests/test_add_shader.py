"""Blender's Add Shader: what the exporter writes and refuses, the ``autoblend_add`` plugin
(``trainer/render/mitsuba/add.py``) and Cycles against Mitsuba on a box wearing one.

Agreement (``test_cycles_and_mitsuba_agree_on_an_add_shader``): a Cornell box with a block whose
material adds a diffuse and a rough Multiscatter Glossy BSDF, 24x24 px, path length 6, Cycles
6 runs x 384 spp against one tagged path tracer render of 6144 spp (``testing/agreement.py``:
every 8x8 region and the image, per channel, judged by z against Student-t limits; false failure
at most 1e-4), and every mean resolved to 0.2% relative standard error within 1% of the other
renderer's (for a true ratio of 1 that fails with probability below 30 x 5.7e-7: 5 standard
errors).  Negative control: Mitsuba given a Mix Shader at 0.5 of the same two BSDFs (half the
block's light) fails.  Converged figures are in docs/conventions.md (``tests/measure_add.py``).
"""

import json

import mitsuba as mi
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing import blender_parts as parts  # noqa: E402
from testing import packages as scenes  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from testing.bsdf_checks import check_sampling, interactions, sampled  # noqa: E402
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba.scene import CAMERA_PATH_MODE, LIGHT_PATH_MODE, load_scene  # noqa: E402
from trainer.render.mitsuba.sppm import SPPM  # noqa: E402
from trainer.render.mitsuba.tagged_path import TaggedPath  # noqa: E402

DIFFUSE = ("ShaderNodeBsdfDiffuse", {"Color": (0.5, 0.25, 0.1, 1.0)})
ROUGH = ("ShaderNodeBsdfGlossy", {"Color": (0.5, 0.5, 0.4, 1.0), "Roughness": 0.4})
MIRROR = ("ShaderNodeBsdfGlossy", {"Roughness": 0.0})
GLASS = ("ShaderNodeBsdfGlass", {"Roughness": 0.0})


def add_material(name, first, second):
    """A material whose surface is an Add Shader of two shader nodes (None leaves an input empty)."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.clear()
    add = tree.nodes.new("ShaderNodeAddShader")
    for i, (idname, inputs) in enumerate((first, second)):
        if idname is None:
            continue
        node = tree.nodes.new(idname)
        for socket, value in inputs.items():
            node.inputs[socket].default_value = value
        tree.links.new(node.outputs[0], add.inputs[i])
    tree.links.new(add.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


# ---- export ------------------------------------------------------------------------------------
def test_an_add_is_its_two_layers():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    material = gather_material(add_material("Sum", DIFFUSE, ROUGH), {})
    assert material.type == "add" and [layer.type for layer in material.layers] == ["diffuse", "conductor"]
    assert material.layers[1].multiscatter   # the Glossy node's default distribution
    both_delta = gather_material(add_material("Shine", MIRROR, GLASS), {})
    assert [layer.type for layer in both_delta.layers] == ["conductor", "dielectric"] and both_delta.delta()
    # An empty input adds nothing in Cycles: the other shader alone.
    alone = gather_material(add_material("Half", (None, {}), DIFFUSE), {})
    assert alone.type == "diffuse" and alone.color == pytest.approx(DIFFUSE[1]["Color"][:3])


@pytest.mark.parametrize("first, second, reason", [
    (DIFFUSE, MIRROR, "Add Shader 'Add Shader' adds a smooth"),
    (DIFFUSE, ("ShaderNodeEmission", {"Strength": 2.0}), "adds an emission"),
    ((None, {}), (None, {}), "Add Shader 'Add Shader' has an empty Shader input"),
    (DIFFUSE, ("ShaderNodeBsdfTranslucent", {}), "'Translucent BSDF' .*ShaderNodeBsdfTranslucent"),
])
def test_adds_it_cannot_reproduce_are_refused(first, second, reason):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match=reason):
        gather_material(add_material("Sum", first, second), {})


# ---- package -----------------------------------------------------------------------------------
def _with_block(material):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = material
    return package, meshes


def test_the_package_round_trips_an_add_and_refuses_what_the_exporter_does(tmp_path):
    rough = sp.Material("conductor", (0.5, 0.5, 0.4), roughness=0.4, multiscatter=True)
    nested = sp.Material("add", layers=(sp.Material("mix", factor=0.3, layers=(sp.Material("diffuse"), rough)),
                                        sp.Material("diffuse", (0.1, 0.2, 0.3))))
    sp.write_package(tmp_path / "ok", *_with_block(nested))
    loaded = sp.load_package(tmp_path / "ok").materials["White"]
    assert loaded.type == "add" and [layer.type for layer in loaded.layers] == ["mix", "diffuse"]
    assert loaded.layers[0].layers[1].roughness == pytest.approx(0.4)
    mirror = sp.Material("conductor", (1, 1, 1))
    for layers, message in (((sp.Material("diffuse"), mirror), "adds a smooth"),
                            ((sp.Material("diffuse"), sp.Material("emission", radiance=(1, 1, 1))),
                             "an emission inside an add")):
        with pytest.raises(sp.ScenePackageError, match=f"material 'White'.*{message}"):
            sp.write_package(tmp_path / "bad", *_with_block(sp.Material("add", layers=layers)))
    deep = sp.Material("diffuse")
    for _ in range(sp.MAX_MIX_DEPTH + 1):
        deep = sp.Material("add", layers=(deep, sp.Material("diffuse")))
    with pytest.raises(sp.ScenePackageError, match="nested deeper than"):
        sp.write_package(tmp_path / "deep", *_with_block(deep))


def test_luxcore_refuses_an_add(tmp_path):
    sp.write_package(tmp_path / "p", *_with_block(sp.Material("add", layers=(sp.Material("diffuse"),) * 2)))
    with pytest.raises(sp.ScenePackageError, match=r"material 'White'.*Add Shader.*not supported by the LuxCore"):
        luxcore_convert(tmp_path / "p")


# ---- the plugin --------------------------------------------------------------------------------
def _diffuse(albedo):
    return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": albedo}}


def _add(first, second):
    return mi.load_dict({"type": "autoblend_add", "bsdf_0": first, "bsdf_1": second})


def _sphere(n_cos=256, n_phi=256):
    """Midpoint quadrature of the whole sphere in cos theta: directions (3, N) and their solid angle."""
    cos = -1.0 + (np.arange(2 * n_cos) + 0.5) / n_cos
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    cos, phi = (a.ravel() for a in np.meshgrid(cos, phi, indexing="ij"))
    sin = np.sqrt(1 - cos * cos)
    return np.stack([sin * np.cos(phi), sin * np.sin(phi), cos]), 4 * np.pi / (2 * n_cos * n_phi)


def test_two_diffuse_halves_are_one_white_diffuse():
    """White furnace: Add of two diffuse BSDFs of albedo 0.5 is a diffuse of albedo 1, exactly: the
    same eval and pdf, and every sampled weight 1 (sum / mixture pdf of one cosine lobe)."""
    halves, white = _add(_diffuse(0.5), _diffuse(0.5)), mi.load_dict(_diffuse(1.0))
    ctx = mi.BSDFContext(CAMERA_PATH_MODE)
    wi = (0.3, -0.2, 0.93)
    si, bs, weight = sampled(halves, ctx, wi, 1 << 14, 3)
    np.testing.assert_allclose(np.asarray(weight), 1.0, rtol=1e-5)
    for bsdf in (halves, white):
        value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
        np.testing.assert_allclose(np.asarray(pdf), np.asarray(bs.pdf), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(halves.eval(ctx, si, bs.wo)), np.asarray(white.eval(ctx, si, bs.wo)),
                               rtol=1e-5)
    assert halves.flags() == white.flags()


@pytest.mark.parametrize("mode", [CAMERA_PATH_MODE, LIGHT_PATH_MODE], ids=["camera", "photon"])
def test_sampling_a_sum_agrees_with_eval_and_pdf(mode):
    """A diffuse plus a rough glass (reflection and refraction): sampled weights are eval / pdf, and
    their mean is eval's integral over the sphere (2^18 samples, 5 standard errors: false failure
    6e-7 per check), in both transport modes."""
    glass = {"type": "autoblend_microfacet", "color": {"type": "rgb", "value": [0.9, 0.8, 0.7]},
             "roughness": 0.5, "ior": 1.5, "multiscatter": True}
    bsdf = _add(_diffuse({"type": "rgb", "value": [0.6, 0.3, 0.2]}), glass)
    assert mi.has_flag(bsdf.flags(), mi.BSDFFlags.GlossyTransmission)
    assert mi.has_flag(bsdf.flags(), mi.BSDFFlags.DiffuseReflection)
    wo, d_omega = _sphere()
    check_sampling(bsdf, mi.BSDFContext(mode), (0.4, 0.1, 0.91), wo, d_omega, 3e-3)


def test_a_sum_of_delta_lobes_samples_each_by_its_pick_probability():
    """A mirror of reflectance 0.3 plus a white smooth glass: every sample is delta, and the mean
    weight is 0.3 + F + (1 - F) = 1.3 (Cycles' glass transmits 1 - F, camera paths' mode)."""
    mirror = {"type": "twosided", "bsdf": {"type": "conductor", "material": "none", "specular_reflectance": 0.3}}
    bsdf = _add(mirror, {"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0})
    _, bs, weight = sampled(bsdf, mi.BSDFContext(CAMERA_PATH_MODE), (0.6, 0.0, 0.8), 1 << 16, 5)
    assert np.asarray(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)).all()
    weights = np.asarray(weight)[0]
    assert abs(weights.mean() - 1.3) <= 5 * weights.std() / np.sqrt(weights.size)
    mirrored = bsdf.eval(mi.BSDFContext(CAMERA_PATH_MODE), interactions((0.6, 0.0, 0.8), 1), mi.Vector3f(-0.6, 0.0, 0.8))
    assert not np.asarray(mirrored).any()   # delta lobes evaluate to 0, even in their direction


# ---- both integrators ---------------------------------------------------------------------------
def _cornell_image(folder, algorithm, halves):
    """The Cornell box package at 16x16, each wall's diffuse colour c as itself or as c/2 + c/2."""
    package, meshes = scenes.cornell(res=16)
    if halves:
        package.materials = {name: sp.Material("add", layers=(sp.Material("diffuse", tuple(v / 2 for v in m.color)),) * 2)
                             if m.type == "diffuse" else m for name, m in package.materials.items()}
    sp.write_package(folder, package, meshes)
    loaded = load_scene(folder)
    if algorithm == "sppm":
        renderer = SPPM(loaded, seed=2, photons_per_iter=20000)
        renderer.step()
        renderer.step()
    else:
        renderer = TaggedPath(loaded, 2, spp_per_pass=16)
        renderer.step()
    result = renderer.result()
    return np.stack([result[c] for c in "RGB"], -1), {k for k in result if k.startswith("class.")}


@pytest.mark.parametrize("algorithm", ["path", "sppm"])
def test_integrators_see_two_diffuse_halves_as_one_diffuse(tmp_path, algorithm):
    """Energy and letters in the tagged path tracer and SPPM (photons included): walls of colour c
    as an Add of c/2 and c/2 give the image of the walls themselves, to float rounding (the same
    random numbers pick the same cosine-weighted directions), and the same Heckbert classes."""
    (plain, plain_classes), (halves, halves_classes) = (
        _cornell_image(tmp_path / str(h), algorithm, h) for h in (False, True))
    np.testing.assert_allclose(halves, plain, rtol=1e-5, atol=1e-6 * plain.max())
    assert halves_classes == plain_classes


# ---- Cycles against Mitsuba --------------------------------------------------------------------
def add_scene(resolution):
    """A Cornell box and a block of diffuse + rough Multiscatter Glossy (Add Shader)."""
    scene = parts.new_scene(resolution)
    parts.cornell_box(scene, 40.0, light_size=0.6)
    parts.box(scene, "Block", (0.9, 0.9, 0.9), (-0.1, 0.0, 0.452), add_material("Sum", DIFFUSE, ROUGH),
              rotation_deg=(0, 0, 25))
    return scene


@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_an_add_shader(tmp_path):
    cycles, mitsuba = render_both(add_scene(RESOLUTION), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    _check(cycles, mitsuba)
    # Negative control: the same two BSDFs as a Mix Shader at 0.5 (half the block's light).
    scene_json = tmp_path / "pkg" / "scene.json"
    data = json.loads(scene_json.read_text())
    data["materials"]["Sum"].update(type="mix", factor=0.5)
    scene_json.write_text(json.dumps(data))
    crossed = judge(cycles, tagged_path(tmp_path / "pkg", 128))
    assert not crossed["agree"], summary(crossed)
