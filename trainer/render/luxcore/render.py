"""Equal-time LuxCore renders (BDPT, Metropolis BDPT, vertex merging) of a scene package.

``render(package_dir, algorithm, time_s, seed, out_exr)`` writes the EXR layout and header fields
of the Mitsuba backend (``trainer.render.dispatch``): ``R/G/B``, ``variance.R/G/B`` and the
first-hit groups ``group.<G>.R/G/B`` (``AOV_GROUPS``) where the engine fills LuxCore's AOVs.

LuxCore runs in a child process (``python -m trainer.render.luxcore.render JOB``): ``pyluxcore``'s
bundled ``tbbmalloc_proxy`` replaces ``malloc`` when it loads, and a library loaded after it
(Mitsuba, OpenEXR) then crashes with ``free(): invalid pointer``; nothing in the trainer's own
process imports it.  The parent converts the package (``trainer.render.luxcore.scene``; unsupported
features fail there, before any render), the child defines the meshes, renders and returns the
images; the parent writes the EXR atomically.

The budget is split into ``chunks`` independent sessions (seeds derived from ``seed``), each
halted at its share of what is left of the budget less the overruns so far (``halt_time``): their
spread gives ``variance.R/G/B`` (the variance of the chunk-weighted mean,
``chunks - 1`` degrees of freedom, +inf with one chunk).  ``time_s`` is the measured wall time
of the sessions, set-up included (summed; an engine stops at the end of its current pass: see the
engine settings in ``trainer/algorithms.py``), and ``compile_s`` the part of it spent setting
sessions up (scene preprocessing): the budget is the wall time of the whole render, set-up
included (issue #12).  With set-up left out, a busy machine once stopped at 0.86 of a 1 s budget;
the halt-time shares then saw less overrun than there was.  Unbiased settings for every engine: Russian roulette starts beyond the longest
path (LuxCore's BIDIR engines weight roulette inconsistently, NOTES.md), no clamping, the linear
``RGB`` output (no image pipeline), path depth = ``max_path_length - 1`` bounces.  Vertex
merging renders the scene ``SCENE_SCALE`` times larger (``at_scale``): that makes a LuxCore MIS
defect negligible.
"""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

# Render threads (tests set 1: LuxCore's Metropolis chains share work in thread order, so only a
# single thread gives the same image for the same seed and work).
THREADS = os.cpu_count() or 1

import numpy as np

from trainer.render.seeds import derived_seed
from trainer.algorithms import ALGORITHMS, algorithm_version, names

ROOT = pathlib.Path(__file__).resolve().parents[3]
# LuxCore's BIDIRVMCPU starts every camera subpath with the MIS quantities dVC = dVM = 1
# (bidirvmcputhread.cpp, BiDirVMCPURenderThread::RenderFuncVM) where SmallVCM, which it follows,
# and LuxCore's own BIDIRCPU start with 0: the weights then give a share to a technique that does
# not exist (a light subpath reaching the pinhole), through a constant that stands where a term
# with units of area belongs.  The real terms grow with the square of the scene's size and the
# constant does not: rendering the scene this many times larger makes the share negligible
# (measured at unit size: a card close under its light 6.5% too dark, mean z -14).
SCENE_SCALE = {"lux_vcm": 1000.0}
# LuxCore AOV -> project group (addon/core/paths.py GROUPS); docs/luxcore.md has the reasoning.
AOV_GROUPS = {
    "DIRECT_DIFFUSE": "DiffDir",
    "INDIRECT_DIFFUSE": "DiffInd",
    "DIRECT_GLOSSY": "GlossDir",
    "INDIRECT_GLOSSY": "GlossInd",
    "INDIRECT_SPECULAR_REFLECT": "GlossInd",
    "INDIRECT_SPECULAR_TRANSMIT": "TransInd",
    "EMISSION": "Emit",
}
DEFAULT_CHUNKS = 4
# The shortest session worth starting, per engine: BIDIRVMCPU's first pass in a session takes
# ~3.5x its later ones (0.2-0.45 s measured at 1024 light paths, 16x16, 2 threads) and cannot be
# interrupted, so shorter chunks overrun the budget (docs/luxcore.md).
MIN_CHUNK_S = {"lux_vcm": 0.5}
POLL_S = 0.005
MIN_HALT_S = 0.01   # LuxCore reads a halt time of 0 as "never"


class LuxCoreError(RuntimeError):
    """A LuxCore child process that failed; the message names the scene and carries its stderr."""


def algorithm_config(algorithm):
    """Engine properties of a LuxCore algorithm name."""
    if algorithm not in names("luxcore"):
        raise ValueError(f"unknown LuxCore algorithm {algorithm!r}; known: {', '.join(names('luxcore'))}")
    return dict(ALGORITHMS[algorithm].settings)


def render_config(algorithm, resolution, max_path_length, halt_s, seed, spp=0):
    """The render-configuration properties of one chunk (everything but the scene): halted at
    ``halt_s`` seconds, or at ``spp`` samples per pixel when that is > 0 (fixed work)."""
    width, height = resolution
    bounces = int(max_path_length) - 1
    no_roulette = bounces + 2
    config = {
        **algorithm_config(algorithm),
        "renderengine.seed": int(seed) % (2 ** 31 - 1) + 1,
        "batch.halttime": 0.0 if spp else float(halt_s),
        "batch.haltspp": int(spp),
        "film.width": int(width), "film.height": int(height),
        "film.filter.type": "NONE",
        "film.imagepipelines.0.0.type": "NOP",
        "path.pathdepth.total": bounces, "path.pathdepth.diffuse": bounces,
        "path.pathdepth.glossy": bounces, "path.pathdepth.specular": bounces,
        "path.maxdepth": bounces, "light.maxdepth": bounces,
        "path.russianroulette.depth": no_roulette, "light.russianroulette.depth": no_roulette,
        "path.russianroulette.cap": 1.0, "light.russianroulette.cap": 1.0,
        "path.clamping.variance.maxvalue": 0.0, "path.clamping.pdf.value": 0.0,
        "native.threads.count": THREADS,
    }
    for i, output in enumerate(("RGB",) + tuple(AOV_GROUPS)):
        config[f"film.outputs.{i}.type"] = output
        config[f"film.outputs.{i}.filename"] = f"{output}.exr"   # never saved; LuxCore wants one
    return config


# The scene properties trainer.render.luxcore.scene writes that are lengths (the others are directions,
# angles, colours, IORs); the meshes hold the other lengths.
LENGTH_PROPERTIES = ("scene.camera.lookat.orig", "scene.camera.lookat.target",
                     "scene.camera.cliphither", "scene.camera.clipyon")


def at_scale(scene, factor):
    """``scene`` (a ``LuxScene``) with every length times ``factor``: the same image with area
    lights and a constant or envmap world (directions only), the only lights the converter passes."""
    if factor == 1.0:
        return scene
    props = dict(scene.props)
    for key in LENGTH_PROPERTIES:
        props[key] = (np.asarray(props[key], dtype=np.float64) * factor).tolist()
    meshes = {name: (positions * np.float32(factor), faces)
              for name, (positions, faces) in scene.meshes.items()}
    return dataclasses.replace(scene, props=props, meshes=meshes)


# ---------------------------------------------------------------------------------------------
# Parent side
# ---------------------------------------------------------------------------------------------
def render(package_dir, algorithm, time_s, seed, out_exr, progress=None, chunks=DEFAULT_CHUNKS, spp=None):
    """Render a package with LuxCore for ``time_s`` seconds and write ``out_exr``; return the header.

    ``spp`` instead of ``time_s`` (which is then None) renders a fixed amount of work: every chunk
    halts at ``spp`` samples per pixel, so the noise does not depend on the machine's speed (the
    tests).  ``progress(spent_s, budget_s, samples)`` is called after every chunk.  Vertex merging
    renders fewer chunks when ``chunks`` of them would be shorter than ``MIN_CHUNK_S`` (one chunk
    below twice that: infinite variance); the header's ``options`` names the count used.
    """
    from trainer.data.exr import write_exr
    from trainer.render.luxcore.scene import convert
    algorithm_config(algorithm)
    if (time_s is None) == (spp is None):
        raise ValueError(f"give a time budget or a sample count, not both or neither (time_s={time_s}, spp={spp})")
    if spp is not None and not int(spp) >= 1:
        raise ValueError(f"spp must be >= 1, got {spp}")
    if time_s is not None and not float(time_s) > 0:
        raise ValueError(f"time budget must be > 0 s, got {time_s}")
    if int(chunks) < 1:
        raise ValueError(f"chunks must be >= 1, got {chunks}")
    if time_s is not None:
        chunks = chunk_count(algorithm, time_s, chunks)
    package_dir = pathlib.Path(package_dir)
    scale = SCENE_SCALE.get(algorithm, 1.0)
    scene = at_scale(convert(package_dir), scale)
    share = float(time_s) / int(chunks) if time_s is not None else 0.0
    configs = [render_config(algorithm, scene.resolution, scene.max_path_length, share, derived_seed(seed, k, bits=31),
                             int(spp or 0)) for k in range(int(chunks))]
    with tempfile.TemporaryDirectory(prefix="autoblend-lux-") as job:
        job = pathlib.Path(job)
        np.savez(job / "meshes.npz", **{f"{name}.{part}": array for name, (p, f) in scene.meshes.items()
                                         for part, array in (("p", p), ("f", f))})
        (job / "job.json").write_text(json.dumps({"scene": scene.props, "chunks": configs}), "utf-8")
        stats = _run_child(job, package_dir, share * int(chunks), progress)
        with np.load(job / "result.npz") as result:
            images = {name: result[name] for name in result.files}
    width, height = scene.resolution
    samples = np.array([s["spp"] for s in stats])
    header = {
        "algorithm": algorithm,
        "algorithm_version": algorithm_version(algorithm),
        **({"budget_s": float(time_s)} if time_s is not None else {"budget_spp": int(spp) * int(chunks)}),
        "time_s": sum(s["time_s"] for s in stats),
        "render_time": sum(s["time_s"] for s in stats),
        "compile_s": sum(s["setup_s"] for s in stats),
        "samples": int(round(samples.sum())),
        "seed": int(seed),
        "resolution": f"{width}x{height}",
        "scene": str(package_dir.resolve()),
        "luxcore_version": stats[0]["version"],
        "engine": configs[0]["renderengine.type"],
        "sampler": configs[0]["sampler.type"],
        "options": f"chunks={int(chunks)}, scene_scale={scale:g}",
    }
    write_exr(out_exr, _channels(images, samples), header)
    return header


def _run_child(job, package_dir, budget_s, progress):
    """Run the LuxCore child on ``job``; return its per-chunk statistics."""
    command = [sys.executable, "-m", "trainer.render.luxcore.render", str(job)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    stats = []
    with subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as child:
        for line in child.stdout:
            if line.startswith("{"):
                stats.append(json.loads(line))
                if progress is not None:
                    progress(sum(s["time_s"] for s in stats), budget_s,
                             int(round(sum(s["spp"] for s in stats))))
        errors = child.stderr.read()
    if child.returncode != 0 or not (job / "result.npz").is_file():
        tail = "\n".join(errors.strip().splitlines()[-15:])
        raise LuxCoreError(f"{package_dir}: LuxCore render failed (exit {child.returncode}):\n{tail}")
    return stats


def _channels(images, spp):
    """Chunk-weighted means and the variance of the mean from the chunks' spread."""
    weights = spp / max(spp.sum(), 1e-300)
    out = {}
    for name, chunks in images.items():   # RGB and groups with energy in some chunk
        chunks = chunks.astype(np.float64)
        mean = np.tensordot(weights, chunks, axes=1)
        prefix = "" if name == "RGB" else f"group.{name}."
        for c, comp in enumerate("RGB"):
            out[prefix + comp] = mean[..., c]
        if name == "RGB":
            var = _variance_of_mean(chunks, mean, spp)
            for c, comp in enumerate("RGB"):
                out[f"variance.{comp}"] = var[..., c]
    return {name: np.asarray(a, dtype=np.float32) for name, a in out.items()}


def _variance_of_mean(chunks, mean, spp):
    k = len(spp)
    if k < 2 or spp.sum() <= 0:
        return np.full(mean.shape, np.inf)
    per_sample = np.tensordot(spp, (chunks - mean) ** 2, axes=1) / (k - 1)
    return np.minimum(per_sample / spp.sum(), np.finfo(np.float32).max)


def chunk_count(algorithm, time_s, chunks):
    """``chunks``, or as many as fit ``time_s`` at ``MIN_CHUNK_S`` each (at least one)."""
    shortest = MIN_CHUNK_S.get(algorithm)
    if shortest is None:
        return int(chunks)
    return max(1, min(int(chunks), int(float(time_s) // shortest)))


def halt_time(remaining_s, chunks_left, overruns):
    """``batch.halttime`` for the next chunk: an equal share of what is left of the budget, less the
    mean overrun of the chunks so far (an engine stops at the end of a pass, up to one pass past its
    halt time), so that the chunks together keep the budget; never below ``MIN_HALT_S``."""
    share = remaining_s / chunks_left - (float(np.mean(overruns)) if overruns else 0.0)
    return max(share, MIN_HALT_S)


# ---------------------------------------------------------------------------------------------
# Child side (python -m trainer.render.luxcore.render JOB): the only code that imports pyluxcore
# ---------------------------------------------------------------------------------------------
def _child(job):
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()):   # its import prints library diagnostics
        import pyluxcore
    pyluxcore.Init(lambda message: None)
    try:
        spec = json.loads((job / "job.json").read_text("utf-8"))
        images = {}
        budget, spent, overruns = sum(c["batch.halttime"] for c in spec["chunks"]), 0.0, []
        for k, config in enumerate(spec["chunks"]):
            if not config["batch.haltspp"]:   # a time budget: this chunk's share of what is left
                config["batch.halttime"] = halt_time(budget - spent, len(spec["chunks"]) - k, overruns)
            scene = _define_scene(pyluxcore, job, spec["scene"])
            chunk, stats = _render_chunk(pyluxcore, scene, config)
            spent += stats["time_s"]
            overruns.append(stats["time_s"] - config["batch.halttime"])
            stats["version"] = pyluxcore.Version()
            for name, image in _grouped(chunk).items():
                images.setdefault(name, []).append(image)
            print(json.dumps(stats), flush=True)
        np.savez(job / ".result.npz", **{name: np.stack(parts) for name, parts in images.items()
                                         if name == "RGB" or any(p.any() for p in parts)})
        os.replace(job / ".result.npz", job / "result.npz")
    finally:
        pyluxcore.SetLogHandler(None)   # else the interpreter's exit calls into a dead handler


def _define_scene(pyluxcore, job, scene_props):
    scene = pyluxcore.Scene()
    with np.load(job / "meshes.npz") as meshes:
        names = sorted({key.rsplit(".", 1)[0] for key in meshes.files})
        for name in names:
            positions, faces = meshes[f"{name}.p"], meshes[f"{name}.f"]
            scene.DefineMesh(name, [tuple(map(float, p)) for p in positions],
                             [tuple(map(int, f)) for f in faces], None, None, None, None)
    scene.Parse(_properties(pyluxcore, scene_props))
    return scene


def _properties(pyluxcore, values):
    props = pyluxcore.Properties()
    for key, value in values.items():
        props.Set(pyluxcore.Property(key, value))
    return props


def _render_chunk(pyluxcore, scene, config):
    width, height = config["film.width"], config["film.height"]
    start = time.perf_counter()
    session = pyluxcore.RenderSession(pyluxcore.RenderConfig(_properties(pyluxcore, config), scene))
    setup = time.perf_counter()
    session.Start()
    # batch.halttime is checked inside UpdateStats: without polling a session never ends.
    while not session.HasDone():
        time.sleep(POLL_S)
        session.UpdateStats()
    session.Stop()   # joins the render threads, which finish their pass first: charged too
    rendered = time.perf_counter()
    film = session.GetFilm()
    images = {}
    outputs = ["RGB"] + [name for name in AOV_GROUPS]
    for name in outputs:
        buffer = np.zeros((height, width, 3), dtype=np.float32)
        film.GetOutputFloat(getattr(pyluxcore.FilmOutputType, name), buffer)
        images[name] = buffer[::-1].copy()      # LuxCore's film rows run bottom-up
    total = session.GetStats().Get("stats.renderengine.total.samplecount").GetFloat()
    return images, {"time_s": rendered - start, "setup_s": setup - start,
                    "spp": total / (width * height)}


def _grouped(outputs):
    """RGB and the AOVs summed per project group (several AOVs can feed one group)."""
    groups = {"RGB": outputs["RGB"]}
    for name, group in AOV_GROUPS.items():
        groups[group] = groups.get(group, 0.0) + outputs[name]
    return groups


if __name__ == "__main__":
    _child(pathlib.Path(sys.argv[1]))
