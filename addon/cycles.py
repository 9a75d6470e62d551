"""Cycles as algorithm A: an unbiased, comparable render with its light-path passes, as one EXR.

``render_cycles`` configures Cycles so that its image converges to the same value as the Mitsuba
render of the exported scene package (CPU, box filter 1 px, no denoising / adaptive sampling /
clamping / glossy blur / light threshold / shadow-terminator offsets, every bounce limit from the
maximum path length), renders,
and restores every setting it touched, whatever happens.

Output file (multi-part OpenEXR written by a temporary compositor File Output node, float32):
- part ``""``: channels ``R, G, B, A`` = the Combined pass (the image);
- part ``group.<G>``: channels ``group.<G>.R/G/B/A``, the *contribution* of the light-path pass
  ``GROUPS[G]`` (``addon/core/paths.py``).  Cycles stores its Direct / Indirect passes as light only,
  already divided by the matching Color pass (albedo at the first hit); the contribution to the image
  is ``Color x Direct`` and ``Color x Indirect``, which the compositor multiplies here.  Emission and
  Environment are contributions as stored.  Without volumes, holdouts or subsurface the groups sum to
  the image.  The alpha channels are Blender's (always written with RGBA sockets) and carry nothing.
Cycles has no per-pixel variance output.  ``variance=True`` renders two independent halves of the
budget and writes their mean with ``variance.R/G/B``, the variance of that mean estimated from the
two halves' difference (one degree of freedom per pixel; ``_combine``), as the in-job agreement
check (``addon/core/agreement.py``) needs.  Without it the file has no ``variance.*`` channels.
"""

import contextlib
import os
import re
import tempfile
import threading
import time

import bpy

from .core import memory
from .core.paths import DEFAULT_MAX_LENGTH, GROUP_PREFIX, GROUPS

# Cycles passes are "light only" and get multiplied by this Color pass to give a contribution.
_COLOR_PASS = {"Diff": "Diffuse Color", "Gloss": "Glossy Color", "Trans": "Transmission Color"}
_VIEW_LAYER_PASSES = (
    "use_pass_combined", "use_pass_emit", "use_pass_environment",
    "use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
    "use_pass_glossy_direct", "use_pass_glossy_indirect", "use_pass_glossy_color",
    "use_pass_transmission_direct", "use_pass_transmission_indirect", "use_pass_transmission_color",
)
# Cycles' shadow-terminator fixes (object settings; the geometry offset is 0.1 by default) move the
# shadow rays of smooth-shaded triangles off the flat faces, so the terminator of a coarse smooth mesh
# is lit where Mitsuba's flat triangles shadow themselves: an 80-face ball was 6.8 standard errors
# brighter in Cycles with the default, 2.8 (within noise) with 0 (docs/conventions.md).
_TERMINATOR = {"shadow_terminator_geometry_offset": 0.0, "shadow_terminator_normal_offset": 0.0,
               "shadow_terminator_shading_offset": 0.0}
_TRANSPARENT_BOUNCES = 1024  # Blender's largest
_SAMPLE_RE = re.compile(r"Sample (\d+)/(\d+)")
# With a time budget the sample count only has to be out of reach; Cycles stops on the clock.
_UNBOUNDED_SAMPLES = 1 << 24


class CyclesRenderError(RuntimeError):
    """A Cycles render that could not be set up or did not produce its file."""


def cycles_settings(max_path_length=DEFAULT_MAX_LENGTH, samples=None, time_s=None, seed=0, guiding=False):
    """The ``scene.cycles`` values of a comparable render, as a plain dict (attribute -> value).

    Cycles counts *bounces* after the first hit: ``max_bounces = 0`` is direct lighting, a path of
    2 segments (``LDE``).  A path of length ``L`` segments (Mitsuba's ``max_depth``) therefore needs
    ``max_bounces = L - 2``; every per-type limit gets the same value so that none truncates earlier,
    and the transparent one (passes through lights) is unlimited.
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
        "transmission_bounces": bounces, "volume_bounces": bounces,
        # Cycles counts a ray passing through a light as a transparent bounce, Mitsuba no step at all
        # (the exporter refuses transparent materials): at path length 3 a spot's sphere cut Cycles'
        # paths short, 0.99x with z = -13 (tests/test_spot_radius.py).  So this limit never truncates.
        "transparent_max_bounces": _TRANSPARENT_BOUNCES,
        "min_light_bounces": 0, "min_transparent_bounces": 0,
        "use_guiding": bool(guiding), "use_layer_samples": "IGNORE",
    }
    return settings


# The render border is kept (the exporter writes it as the package's crop) and always cropped:
# the pipeline works on the border's pixels, never on a full frame with black around them.
_RENDER_SETTINGS = {
    "engine": "CYCLES", "use_compositing": True, "film_transparent": False,
    "use_motion_blur": False, "use_crop_to_border": True,
}


def render_cycles(scene, out_exr, time_s=None, samples=None, seed=0, max_path_length=DEFAULT_MAX_LENGTH,
                  guiding=False, progress=None, variance=False):
    """Render ``scene`` with Cycles into ``out_exr`` (see the module docstring for the channels).

    Give a time budget ``time_s`` (seconds of rendering, Cycles' ``time_limit``), a sample count, or
    both (whichever ends first).  ``progress(share)`` is called from Cycles' status updates, in
    Cycles' own threads, with the share of the call done so far (``_Progress``).  Returns
    ``{"render_s", "samples", "seed", "max_path_length", "guiding", "path"}`` with the wall time the
    render took and the samples Cycles reported reaching.

    ``variance=True`` renders two halves (half the samples each, or the time budget shared as
    ``_half_limit`` says; seeds ``2 seed`` and ``2 seed + 1``), writes their sample-weighted mean and
    adds ``variance.R/G/B`` (see ``_combine``); the result then also has ``"halves"``: each half's
    ``render_s``, ``samples``, ``seed`` and ``limit_s`` (its Cycles ``time_limit``).
    """
    if time_s is None and samples is None:
        raise ValueError("render_cycles needs a time budget (time_s) or a sample count (samples)")
    if time_s is not None and not time_s > 0:
        raise ValueError(f"time_s must be positive, got {time_s}")
    if samples is not None and int(samples) < (2 if variance else 1):
        raise ValueError(f"samples must be at least {2 if variance else 1}"
                         f"{' (two halves)' if variance else ''}, got {samples}")
    out_exr = os.path.abspath(os.fspath(out_exr))
    layer = _render_layer(scene)
    with tempfile.TemporaryDirectory(prefix=".cycles-", dir=os.path.dirname(out_exr) or ".") as tmp:
        with _saved_settings(scene, layer):
            _apply(scene.render, _RENDER_SETTINGS)
            for owner in _terminator_owners(scene):
                _apply(owner, {name: value for name, value in _TERMINATOR.items() if hasattr(owner, name)})
            _enable_passes(scene, layer)
            render = _Renderer(scene, layer, tmp, _Progress(progress, time_s, samples))
            if variance:
                halves = []
                for i in range(2):
                    halves.append(render.pass_(f"half{i}", cycles_settings(
                        max_path_length, None if samples is None else (int(samples) + 1 - i) // 2,
                        None if time_s is None else _half_limit(time_s, halves), 2 * int(seed) + i, guiding),
                        _half_sockets))
                combined = _combine(render, halves, "render")
                info = {"render_s": sum(h["render_s"] for h in halves) + combined["render_s"],
                        "samples": sum(h["samples"] for h in halves), "halves": halves}
            else:
                info = render.pass_("render", cycles_settings(max_path_length, samples, time_s, seed, guiding),
                                    _image_sockets)
        os.replace(os.path.join(tmp, "render.exr"), out_exr)
    memory.trim()   # the render's passes, halves and compositor images, while the service renders
    return dict(info, seed=int(seed), max_path_length=int(max_path_length), guiding=bool(guiding), path=out_exr)


# Cycles' time_limit needs a positive value (0 is no limit); it renders at least one sample anyway.
_MIN_LIMIT_S = 0.01


def _half_limit(time_s, halves):
    """``time_limit`` of the next half render so that the whole call, set-up and writing included,
    keeps ``time_s``.  Cycles' limit counts only its sampling: scene sync, reading the film and
    writing the file come on top (at 1920x1080 a 15 s half took 30 s, and the job's Cycles 2.3x its
    budget).  The first half gets half the budget; the second what is left once the first half's
    overhead is charged again for itself and again for combining the two."""
    if not halves:
        return time_s / 2
    first = halves[0]
    overhead = max(first["render_s"] - first["limit_s"], 0.0)
    return max(time_s - first["render_s"] - 2 * overhead, _MIN_LIMIT_S)


class _Renderer:
    """One ``bpy.ops.render.render`` per call, writing ``<name>.exr`` in ``directory`` through a
    temporary compositor group; the samples Cycles reached come from its status line."""

    def __init__(self, scene, layer, directory, progress):
        self.scene, self.layer, self.directory, self.progress = scene, layer, directory, progress
        self.samples_before = 0  # samples of the passes rendered before, for the progress

    def pass_(self, name, cycles, sockets):
        """Render with the ``scene.cycles`` values ``cycles``; ``sockets(tree, passes)`` gives the
        file's items (name -> socket) from the Render Layers node (None: a compositor-only pass)."""
        if cycles is not None:
            _apply(self.scene.cycles, cycles)
        tree = bpy.data.node_groups.new(".autoblend-cycles-output", "CompositorNodeTree")
        reached = []
        try:
            passes = None
            if cycles is not None:  # without a Render Layers node Blender only composites
                passes = tree.nodes.new("CompositorNodeRLayers")
                passes.scene, passes.layer = self.scene, self.layer.name
            _file_output(tree, self.directory, name, sockets(tree, passes))
            self.scene.compositing_node_group = tree
            start = time.perf_counter()
            with _status_handler(reached, lambda done: self.progress.status(self.samples_before, done)):
                bpy.ops.render.render(write_still=False, scene=self.scene.name, layer=self.layer.name)
            render_s = time.perf_counter() - start
            self.samples_before += max(reached, default=0)
        finally:
            self.scene.compositing_node_group = None
            bpy.data.node_groups.remove(tree)
        written = os.path.join(self.directory, f"{name}.exr")
        if not os.path.isfile(written):
            raise CyclesRenderError(f"Cycles render of scene {self.scene.name!r} wrote no file (expected {written})")
        info = {"render_s": render_s, "samples": max(reached, default=0)}
        return info if cycles is None else dict(info, seed=cycles["seed"], name=name, limit_s=cycles["time_limit"])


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
    saved += [(owner, {name: getattr(owner, name) for name in _TERMINATOR if hasattr(owner, name)})
              for owner in _terminator_owners(scene)]
    compositor = scene.compositing_node_group
    try:
        yield
    finally:
        for owner, values in saved:
            _apply(owner, values)
        scene.compositing_node_group = compositor


def _terminator_owners(scene):
    """The objects (and their older ``cycles`` copies of the settings) whose shadow-terminator offsets
    the render sets to 0; linked objects cannot be changed and keep theirs."""
    for obj in scene.objects:
        if obj.library is None and obj.type in {"MESH", "CURVE", "SURFACE", "META", "FONT"}:
            yield obj
            if any(hasattr(obj.cycles, name) for name in _TERMINATOR):
                yield obj.cycles


class _Progress:
    """The share of a ``render_cycles`` call done, for ``report(share)``: the larger of the share of
    its time budget spent and the share of its samples rendered, only ever increasing (Cycles' status
    line returns to "Sample 0" as each render ends).  Status updates come from several of Cycles'
    threads at once: the lock keeps the reports in increasing order."""

    def __init__(self, report, time_s, samples):
        self.report, self.time_s, self.samples = report, time_s, samples
        self.start, self.share, self.lock = time.perf_counter(), 0.0, threading.Lock()

    def status(self, samples_before, done=None):
        """One status update; ``done``: the samples the running pass has reached, when it says."""
        if self.report is None:
            return
        shares = [0.0]
        if self.time_s:
            shares.append((time.perf_counter() - self.start) / self.time_s)
        if self.samples and done is not None:
            shares.append((samples_before + done) / int(self.samples))
        with self.lock:
            share = min(max(shares), 1.0)
            if share > self.share:
                self.share = share
                self.report(share)


@contextlib.contextmanager
def _status_handler(reached, progress):
    """Collect the sample numbers from Cycles' status line ("Sample 12/4096"); ``progress(done)``
    on every status update, ``done`` None when the line names no sample."""
    def on_stats(status):
        match = _SAMPLE_RE.search(str(status))
        done = int(match.group(1)) if match else None
        if done is not None:
            reached.append(done)
        progress(done)

    bpy.app.handlers.render_stats.append(on_stats)
    try:
        yield
    finally:
        bpy.app.handlers.render_stats.remove(on_stats)


def _image_sockets(tree, passes):
    """The file of a plain render: the image as bare R, G, B, A (an item with an empty name) and
    every group contribution as ``group.<G>``."""
    return {"": passes.outputs["Image"],
            **{GROUP_PREFIX + group: _contribution(tree, passes, group, name) for group, name in GROUPS.items()}}


def _half_sockets(tree, passes):
    """A half render's file, read back by ``_combine``: Blender reads a multilayer file back only
    when every pass has a plain name (no empty name, no dots)."""
    return {_HALF_NAMES.get(name, name): socket for name, socket in _image_sockets(tree, passes).items()}


_HALF_NAMES = {"": "image", **{GROUP_PREFIX + group: group for group in GROUPS}}


def _combine(render, halves, name):
    """A compositor-only pass: the halves' sample-weighted mean of every item, and the variance of
    that mean, ``(a1 - a2)^2 n1 n2 / (n1 + n2)^2``, as ``variance`` (channels ``variance.R/G/B``).

    Each half is the mean of ``n_i`` independent samples of variance ``s^2``: ``a1 - a2`` has
    variance ``s^2 (1/n1 + 1/n2)`` and the mean ``s^2 / (n1 + n2)``, so the factor makes
    ``(a1 - a2)^2`` an unbiased estimate of the mean's variance (one degree of freedom per pixel;
    ``1/4`` for equal halves).  Writes ``<name>.exr``; returns the pass's ``render_s``.
    """
    n1, n2 = (half["samples"] for half in halves)
    if n1 < 1 or n2 < 1:
        raise CyclesRenderError(f"a half render of scene {render.scene.name!r} reported no samples "
                                f"({n1} and {n2}): no variance can be estimated")
    images = [bpy.data.images.load(os.path.join(render.directory, f"{half.pop('name')}.exr")) for half in halves]
    try:
        def sockets(tree, _):
            halves = [tree.nodes.new("CompositorNodeImage") for _ in images]
            for node, image in zip(halves, images):
                node.image = image
            items = {name: _weighted_sum(tree, [h.outputs[half] for h in halves], (n1, n2))
                     for name, half in _HALF_NAMES.items()}
            difference = _vector_math(tree, "SUBTRACT", *(h.outputs["image"] for h in halves))
            square = _vector_math(tree, "MULTIPLY", difference, difference)
            items["variance"] = _scaled(tree, square, n1 * n2 / (n1 + n2) ** 2)
            return items

        return render.pass_(name, None, sockets)
    finally:
        for image in images:
            bpy.data.images.remove(image)


def _vector_math(tree, operation, *sockets):
    node = tree.nodes.new("ShaderNodeVectorMath")
    node.operation = operation
    for target, socket in zip(node.inputs, sockets):
        tree.links.new(socket, target)
    return node.outputs["Vector"]


def _scaled(tree, socket, factor):
    node = tree.nodes.new("ShaderNodeVectorMath")
    node.operation = "SCALE"
    tree.links.new(socket, node.inputs[0])
    node.inputs["Scale"].default_value = factor
    return node.outputs["Vector"]


def _weighted_sum(tree, sockets, samples):
    """(n1 a1 + n2 a2) / (n1 + n2)."""
    total = sum(samples)
    return _vector_math(tree, "ADD", *(_scaled(tree, s, n / total) for s, n in zip(sockets, samples)))


def _file_output(tree, directory, name, sockets):
    """A File Output node writing ``sockets`` (item name -> socket) to ``directory/<name>.exr``."""
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.directory, out.file_name = directory + os.sep, name
    out.format.file_format, out.format.color_depth, out.format.exr_codec = "OPEN_EXR_MULTILAYER", "32", "ZIP"
    out.save_as_render = False
    for item_name, socket in sockets.items():
        item = out.file_output_items.new("RGBA", item_name)
        item.name = item_name
        tree.links.new(socket, out.inputs[len(out.file_output_items) - 1])


def _contribution(tree, passes, group, pass_name):
    """Socket carrying the contribution of a light-path pass: Color x light, or the pass itself."""
    color = _COLOR_PASS.get(group[:-3]) if group.endswith(("Dir", "Ind")) else None
    if color is None:
        return passes.outputs[pass_name]
    return _vector_math(tree, "MULTIPLY", passes.outputs[pass_name], passes.outputs[color])
