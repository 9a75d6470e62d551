"""The Principled BSDF's partial transmission and Alpha: what the exporter writes and refuses, the
package, LuxCore's refusal and Cycles against Mitsuba on the material board ``transmission_partial``,
whose panel wears the ``alpha`` board's material (one board for both: the test suite's time is
short; each board alone is measured by ``tests/measure_principled_alpha.py``).

Agreement: the board (``blend_files/material_board.py``) at 24x24 px, path length 6, Cycles 6 runs x
384 spp against one tagged path tracer render of 6144 spp (``testing/agreement.py``: every 8x8 region and the image, per channel, judged by z against
Student-t limits; false failure at most 1e-4), and every mean resolved to 0.2% relative standard
error within 1% of the other renderer's (for a true ratio of 1 that fails with probability below
30 x 5.7e-7: 5 standard errors).  Negative controls render Mitsuba again (1/8 the samples) from an
edited package and must disagree with the same Cycles runs: the panel opaque (Alpha exported as 1)
and the block without its glass lobe (Transmission Weight exported as 0).  Converged figures are
in docs/conventions.md (``tests/measure_principled_alpha.py``).  Besides: a transparent pass adds no
Heckbert letter in either tracer, and next-event MIS at a mask vertex is checked where it matters,
beside a lamp, against a checkerboard of opaque cells (an error only this scene showed).
"""

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from blend_files.material_board import board  # noqa: E402
from testing import blender_parts as parts  # noqa: E402
from testing import packages as scenes  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check  # noqa: E402
from tests.test_principled_coat import _mix_of, control_packages  # noqa: E402
from tests import test_principled_coat as coat_tests  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba.tagged_path import TaggedPath  # noqa: E402

GLASS = {"Base Color": (0.81, 0.36, 0.25, 1.0), "Roughness": 0.4, "IOR": 1.45}


def _gather(**inputs):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return gather_material(parts.principled("Part", **inputs), {})


# Negative controls: a board material as Mitsuba gets it instead (material name -> edit of its JSON).
CONTROLS = {
    # Alpha exported as 1: the panel opaque.
    "Alpha": lambda m: {k: v for k, v in m.items() if k != "opacity"},
    # The glass lobe left out: the metal mix over the t = 0 layers alone.
    "Transmission_Partial": lambda m: {**m, "layers": [m["layers"][0]["layers"][0], m["layers"][1]]},
}
coat_tests.CONTROLS.update(CONTROLS)   # control_packages looks its edits up there


# ---- partial transmission ------------------------------------------------------------------------
def test_partial_transmission_is_a_mix_of_the_layers_and_the_glass():
    """Cycles: (1 - t) x the layers + t x the glass, each set up as alone."""
    part = _gather(**GLASS, **{"Transmission Weight": 0.3})
    assert (part.type, part.factor) == ("mix", pytest.approx(0.3))
    layers, glass = part.layers
    assert (layers.type, layers.metallic, layers.roughness) == ("principled", 0.0, pytest.approx(0.4))
    assert glass == _gather(**GLASS, **{"Transmission Weight": 1.0})
    assert glass.type == "dielectric" and glass.color == pytest.approx((0.9, 0.6, 0.5))


def test_metallic_transmission_mixes_the_metal_outside():
    """Cycles: m x metal + (1 - m) x (t x glass + (1 - t) x layers); at t = 1 the glass alone inside."""
    part = _gather(**GLASS, **{"Transmission Weight": 0.5, "Metallic": 0.25})
    assert (part.type, part.factor) == ("mix", pytest.approx(0.25))
    inner, metal = part.layers
    assert (inner.type, inner.factor, metal.type, metal.metallic) == ("mix", pytest.approx(0.5), "principled", 1.0)
    full = _gather(**GLASS, **{"Transmission Weight": 1.0, "Metallic": 0.25})
    assert (full.type, full.layers[0].type) == ("mix", "dielectric")


@pytest.mark.parametrize("inputs, reason", [
    ({"Transmission Weight": 0.5, "Roughness": 0.0}, "its smooth glass lobe beside the diffuse and specular layers"),
    ({"Transmission Weight": 0.5, "Specular Tint": (1.0, 0.5, 0.5, 1.0)}, "only white is supported"),
    ({"Transmission Weight": 0.5, "Emission Strength": 1.0}, "an emitting glass"),
])
def test_partial_transmission_it_cannot_reproduce_is_refused(inputs, reason):
    with pytest.raises(Unsupported, match=reason):
        _gather(**inputs)


# ---- alpha -----------------------------------------------------------------------------------------
def test_alpha_is_the_whole_materials_opacity():
    assert _gather(**{"Alpha": 0.4}).opacity == pytest.approx(0.4)
    assert _gather(**{"Alpha": 1.0}).opacity is None
    plain = _gather(**{"Alpha": -0.5, "Specular IOR Level": 0.0})
    assert (plain.type, plain.opacity) == ("diffuse", 0.0)   # Cycles clamps Alpha to [0, 1]
    part = _gather(**GLASS, **{"Transmission Weight": 0.5, "Alpha": 0.5})
    assert part.type == "mix" and part.opacity == 0.5 and all(layer.opacity is None for layer in part.layers)


def test_alpha_it_cannot_reproduce_is_refused():
    with pytest.raises(Unsupported, match="emits and has Alpha 0.5"):
        _gather(**{"Alpha": 0.5, "Emission Strength": 1.0})
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match="mixes a Principled BSDF with Alpha < 1"):
        gather_material(_mix_of({"Alpha": 0.5}, {}), {})


def test_opacity_round_trips_and_the_package_refuses_it_where_it_cannot_be_rendered(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = sp.Material("diffuse", opacity=0.25)
    sp.write_package(tmp_path / "p", package, meshes)
    assert json.loads((tmp_path / "p" / "scene.json").read_text())["version"] == sp.VERSION
    assert sp.load_package(tmp_path / "p").materials["White"].opacity == 0.25
    with pytest.raises(sp.ScenePackageError, match=r"Principled BSDF Alpha 0.25 .*not supported by the LuxCore"):
        luxcore_convert(tmp_path / "p")
    for material, message in [
            (sp.Material("mix", layers=(sp.Material("diffuse", opacity=0.5), sp.Material("diffuse"))),
             "an opacity .* inside a mix"),
            (sp.Material("principled", roughness=0.5, radiance=(1.0, 1.0, 1.0), opacity=0.5),
             "partly transparent emitting"),
            (sp.Material("diffuse", opacity=1.5), r"\.opacity: 1.5 is outside")]:
        package.materials["White"] = material
        with pytest.raises(sp.ScenePackageError, match=message):
            sp.write_package(tmp_path / "q", package, meshes)


# ---- Cycles against Mitsuba ------------------------------------------------------------------------
@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_partial_transmission_before_a_partly_transparent_panel(tmp_path):
    cycles, mitsuba = render_both(board("transmission_partial", RESOLUTION), tmp_path, RUNS, CYCLES_SPP,
                                  MITSUBA_SPP, LENGTH)
    _check(cycles, mitsuba)
    for control in control_packages(tmp_path / "pkg", CONTROLS):
        crossed = judge(cycles, tagged_path(control, MITSUBA_SPP // 8))
        assert not crossed["agree"], f"{control.name}: {summary(crossed)}"


def test_a_transparent_pass_adds_no_letter_and_no_path_length(tmp_path):
    """A Cornell box of diffuse walls whose left wall has opacity 0.5: both tracers see only D
    vertices (a pass tagged S, or counted as a vertex, would make L...S...E classes or shorten the
    paths), the light passing the wall leaves the box, so the image is less red than the opaque box's,
    and SPPM (8 iterations of 4000 photons) stays within 15% of the tagged path tracer: a check
    against gross errors only, since SPPM's own bias there is +6% on the opaque box and +8-9% with
    the wall at 0.5 (at 64 iterations of 20k photons: 0.975-0.980 opaque, 0.972-0.979 at opacity
    0.5, 0.977-0.980 at 0; measured against 2048 spp)."""
    from trainer.render.mitsuba.scene import load_scene
    from trainer.render.mitsuba.sppm import SPPM
    package, meshes = scenes.cornell(res=16, max_path_length=4)
    images = {}
    for opacity in (None, 0.5):
        package.materials["Red"] = sp.Material("diffuse", (0.6, 0.1, 0.1), opacity=opacity)
        folder = tmp_path / str(opacity)
        sp.write_package(folder, package, meshes)
        images[opacity] = tagged_path(folder, 128)[0].mean(axis=(0, 1))
    loaded = load_scene(folder)
    path = TaggedPath(loaded, 7, spp_per_pass=64)
    path.step()
    sppm = SPPM(loaded, seed=3, photons_per_iter=4000)
    for _ in range(8):
        sppm.step()
    for result in (path.result(), sppm.result()):
        names = {key.split(".")[1] for key in result if key.startswith("class.")}
        assert names and all(set(name) <= set("LDE") and len(name) <= 5 for name in names), names
    assert images[0.5][0] < 0.95 * images[None][0]   # red: the left wall's light (0.92x measured)
    sppm_mean = np.stack([sppm.result()[c] for c in "RGB"], -1).mean(axis=(0, 1))
    np.testing.assert_allclose(sppm_mean, images[0.5], rtol=0.15)


def _panel_beside_a_lamp(tmp_path, checker):
    """A grey panel 0.4 m in front of a lamp facing it, against a far wall: Alpha 0.5, or opaque
    cells of a 48x48 checkerboard (half its area, so the same light in the mean)."""
    scene = parts.new_scene(16)
    parts.camera(scene, (0, -4, 1.5), (90, 0, 0))
    parts.box(scene, "Wall", (4, 0.1, 4), (0, 2, 1.5), parts.diffuse("Wall", (0.8, 0.8, 0.8)))
    parts.area_light(scene, "Lamp", (0, -1.5, 1.5), 30.0, 0.6, rotation_deg=(90, 0, 0)).visible_camera = False
    inputs = {"Base Color": (0.8, 0.8, 0.8, 1.0), "Specular IOR Level": 0.0, "Alpha": 1.0 if checker else 0.5}
    n, half = (48, 0.6) if checker else (1, 0.6)
    side = 2 * half / n
    cells = [(i, j) for i in range(n) for j in range(n) if not checker or (i + j) % 2 == 0]
    vertices = [(-half + (i + di) * side, 0.0, -half + (j + dj) * side)
                for i, j in cells for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1))]
    faces = [tuple(range(4 * k, 4 * k + 4)) for k in range(len(cells))]
    parts.mesh_object(scene, "Panel", vertices, faces, parts.principled("Panel", **inputs), (0, -1.1, 1.5))
    from addon.export import export_scene
    return export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / ("checker" if checker else "alpha"), 4)


def test_next_event_mis_at_a_mask_keeps_a_panels_light_beside_a_lamp(tmp_path):
    """Where MIS matters (a lamp 0.4 m from the panel), the Alpha-0.5 panel reflects what a
    checkerboard of opaque cells of half its area does (z-test of the regions and the image,
    false failure 1e-4; dividing only the next-event pdf by 1 - P made the panel 10% dark: z -9.2 here)."""
    alpha = tagged_path(_panel_beside_a_lamp(tmp_path, False), 1024)
    checker = tagged_path(_panel_beside_a_lamp(tmp_path, True), 1024)
    judged = judge(alpha, checker)
    assert judged["agree"], summary(judged)
