"""Cycles as algorithm A: an unbiased, comparable render with its light-path passes, as one EXR.

``render_cycles`` configures Cycles so that its image converges to the same value as the Mitsuba
render of the exported scene package (CPU, box filter 1 px, no denoising / adaptive sampling /
clamping / glossy blur / light threshold, every bounce limit from the maximum path length), renders,
and restores every setting it touched, whatever happens.

Output file (multi-part OpenEXR written by a temporary compositor File Output node, float32):
- part ``""``: channels ``R, G, B, A`` = the Combined pass (the image);
- part ``group.<G>``: channels ``group.<G>.R/G/B/A``, the *contribution* of the light-path pass
  ``GROUPS[G]`` (``addon/core/paths.py``).  Cycles stores its Direct / Indirect passes as light only,
  already divided by the matching Color pass (albedo at the first hit); the contribution to the image
  is ``Color x Direct`` and ``Color x Indirect``, which the compositor multiplies here.  Emission and
  Environment are contributions as stored.  Without volumes, holdouts or subsurface the groups sum to
  the image.  The alpha channels are Blender's (always written with RGBA sockets) and carry nothing.
Cycles has no per-pixel variance output: the file has no ``variance.*`` channels.
"""

import contextlib
import os
import re
import tempfile
import time

import bpy

from .core.paths import DEFAULT_MAX_LENGTH, GROUP_PREFIX, GROUPS

# Cycles passes are "light only" and get multiplied by this Color pass to give a contribution.
_COLOR_PASS = {"Diff": "Diffuse Color", "Gloss": "Glossy Color", "Trans": "Transmission Color"}
_VIEW_LAYER_PASSES = (
    "use_pass_combined", "use_pass_emit", "use_pass_environment",
    "use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
    "use_pass_glossy_direct", "use_pass_glossy_indirect", "use_pass_glossy_color",
    "use_pass_transmission_direct", "use_pass_transmission_indirect", "use_pass_transmission_color",
)
_SAMPLE_RE = re.compile(r"Sample (\d+)/(\d+)")
# With a time budget the sample count only has to be out of reach; Cycles stops on the clock.
_UNBOUNDED_SAMPLES = 1 << 24


class CyclesRenderError(RuntimeError):
    """A Cycles render that could not be set up or did not produce its file."""


def cycles_settings(max_path_length=DEFAULT_MAX_LENGTH, samples=None, time_s=None, seed=0, guiding=False):
    """The ``scene.cycles`` values of a comparable render, as a plain dict (attribute -> value).

    Cycles counts *bounces* after the first hit: ``max_bounces = 0`` is direct lighting, a path of
    2 segments (``LDE``).  A path of length ``L`` segments (Mitsuba's ``max_depth``) therefore needs
    ``max_bounces = L - 2``; every per-type limit gets the same value so that none truncates earlier.
    """
    if int(max_path_length) < 2:
        raise ValueError(f"Cycles cannot render paths shorter than 2 segments, got max_path_length={max_path_length}")
    bounces = int(max_path_length) - 2
    settings = {
        "device": "CPU", "samples": _UNBOUNDED_SAMPLES if samples is None else int(samples),
        "time_limit": float(time_s or 0.0),
        "seed": int(seed), "use_animated_seed": False,
        "use_adaptive_sampling": False, "use_denoising": False,
        "sample_clamp_direct": 0.0, "sample_clamp_indirect": 0.0,
        "blur_glossy": 0.0, "light_sampling_threshold": 0.0,
        "caustics_reflective": True, "caustics_refractive": True,
        "pixel_filter_type": "BOX", "filter_width": 1.0, "film_exposure": 1.0,
        "max_bounces": bounces, "diffuse_bounces": bounces, "glossy_bounces": bounces,
        "transmission_bounces": bounces, "volume_bounces": bounces, "transparent_max_bounces": bounces,
        "min_light_bounces": 0, "min_transparent_bounces": 0,
        "use_guiding": bool(guiding), "use_layer_samples": "IGNORE",
    }
    return settings


_RENDER_SETTINGS = {
    "engine": "CYCLES", "use_compositing": True, "film_transparent": False,
    "use_motion_blur": False, "use_border": False,
}


def render_cycles(scene, out_exr, time_s=None, samples=None, seed=0, max_path_length=DEFAULT_MAX_LENGTH,
                  guiding=False, progress=None):
    """Render ``scene`` with Cycles into ``out_exr`` (see the module docstring for the channels).

    Give a time budget ``time_s`` (seconds of rendering, Cycles' ``time_limit``), a sample count, or
    both (whichever ends first).  ``progress(samples_done, samples_asked)`` is called from Cycles'
    status updates.  Returns ``{"render_s", "samples", "seed", "max_path_length", "guiding", "path"}``
    with the wall time the render took and the samples Cycles reported reaching.
    """
    if time_s is None and samples is None:
        raise ValueError("render_cycles needs a time budget (time_s) or a sample count (samples)")
    if time_s is not None and not time_s > 0:
        raise ValueError(f"time_s must be positive, got {time_s}")
    if samples is not None and int(samples) < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    out_exr = os.path.abspath(os.fspath(out_exr))
    layer = _render_layer(scene)
    cycles = cycles_settings(max_path_length, samples, time_s, seed, guiding)
    reached = []
    with tempfile.TemporaryDirectory(prefix=".cycles-", dir=os.path.dirname(out_exr) or ".") as tmp:
        with _saved_settings(scene, layer), _status_handler(reached, progress):
            _apply(scene.render, _RENDER_SETTINGS)
            _apply(scene.cycles, cycles)
            _enable_passes(scene, layer)
            tree = _build_compositor(scene, layer, tmp)
            try:
                scene.compositing_node_group = tree
                start = time.perf_counter()
                bpy.ops.render.render(write_still=False, scene=scene.name, layer=layer.name)
                render_s = time.perf_counter() - start
            finally:
                scene.compositing_node_group = None
                bpy.data.node_groups.remove(tree)
        written = os.path.join(tmp, "render.exr")
        if not os.path.isfile(written):
            raise CyclesRenderError(f"Cycles render of scene {scene.name!r} wrote no file (expected {written})")
        os.replace(written, out_exr)
    return {"render_s": render_s, "samples": max(reached, default=0), "seed": int(seed),
            "max_path_length": int(max_path_length), "guiding": bool(guiding), "path": out_exr}


def _render_layer(scene):
    """The view layer to render: the active one when it belongs to ``scene``, else the first used."""
    active = bpy.context.view_layer
    if active is not None and scene.view_layers.get(active.name) == active and active.use:
        return active
    for layer in scene.view_layers:
        if layer.use:
            return layer
    raise CyclesRenderError(f"scene {scene.name!r} has no view layer enabled for rendering")


def _apply(owner, values):
    for name, value in values.items():
        setattr(owner, name, value)


def _enable_passes(scene, layer):
    _apply(layer, {name: True for name in _VIEW_LAYER_PASSES})
    # Only the chosen layer renders: the others would cost time and are not in the file.
    for other in scene.view_layers:
        other.use = other == layer


@contextlib.contextmanager
def _saved_settings(scene, layer):
    """Restore every setting ``render_cycles`` changes, on success and on error."""
    saved = [(owner, {name: getattr(owner, name) for name in names}) for owner, names in (
        (scene.render, _RENDER_SETTINGS),
        (scene.cycles, cycles_settings()),
        (layer, _VIEW_LAYER_PASSES),
    )]
    saved += [(other, {"use": other.use}) for other in scene.view_layers]
    compositor = scene.compositing_node_group
    try:
        yield
    finally:
        for owner, values in saved:
            _apply(owner, values)
        scene.compositing_node_group = compositor


@contextlib.contextmanager
def _status_handler(reached, progress):
    """Collect the sample numbers from Cycles' status line ("Sample 12/4096")."""
    def on_stats(status):
        match = _SAMPLE_RE.search(str(status))
        if match:
            done, asked = int(match.group(1)), int(match.group(2))
            reached.append(done)
            if progress is not None:
                progress(done, asked)

    bpy.app.handlers.render_stats.append(on_stats)
    try:
        yield
    finally:
        bpy.app.handlers.render_stats.remove(on_stats)


def _build_compositor(scene, layer, directory):
    """A compositor node group writing the Combined pass and every group contribution to one EXR."""
    tree = bpy.data.node_groups.new(".autoblend-cycles-output", "CompositorNodeTree")
    passes = tree.nodes.new("CompositorNodeRLayers")
    passes.scene, passes.layer = scene, layer.name
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.directory, out.file_name = directory + os.sep, "render"
    out.format.file_format, out.format.color_depth, out.format.exr_codec = "OPEN_EXR_MULTILAYER", "32", "ZIP"
    out.save_as_render = False
    # An item with an empty name is written as bare R, G, B, A: the project's name for the image.
    _link_output(tree, out, "", passes.outputs["Image"])
    for group, pass_name in GROUPS.items():
        _link_output(tree, out, GROUP_PREFIX + group, _contribution(tree, passes, group, pass_name))
    return tree


def _contribution(tree, passes, group, pass_name):
    """Socket carrying the contribution of a light-path pass: Color x light, or the pass itself."""
    color = _COLOR_PASS.get(group[:-3]) if group.endswith(("Dir", "Ind")) else None
    if color is None:
        return passes.outputs[pass_name]
    product = tree.nodes.new("ShaderNodeVectorMath")
    product.operation = "MULTIPLY"
    tree.links.new(passes.outputs[pass_name], product.inputs[0])
    tree.links.new(passes.outputs[color], product.inputs[1])
    return product.outputs["Vector"]


def _link_output(tree, out, name, socket):
    item = out.file_output_items.new("RGBA", name)
    item.name = name
    tree.links.new(socket, out.inputs[len(out.file_output_items) - 1])
