"""Synthetic scenes in the real dataset layout (real EXR files), for tests, the demo and the bench.

Each scene is an image whose pixels mix a few Heckbert classes with smooth, scene-specific
intensities: diffuse light everywhere, caustic-like blobs, a visible light, a specular surface seen
from the camera, and a black rectangle.  The reference is the noise-free image.  A render of class
``k`` by algorithm ``g`` at budget ``T`` multiplies the true contribution by gamma noise of mean 1
and variance ``NOISE[g][k]**2 / T`` (so variance ~ 1/T); where that shape ``T / s**2`` is below 1 the
noise is mostly near 0 with rare large values: fireflies.  Algorithm A (a path tracer) is noisy on
caustic classes, algorithm B (a photon-density-like method) on diffuse ones, so the right weight
depends on which classes a pixel holds, which the forest must learn from held-out scenes.
"""

import dataclasses

import numpy as np

from addon.core.paths import class_channel
from trainer.data.dataset import DatasetWriter

DIFFUSE = ("LDE", "LDDE", "LDDDE")
CAUSTIC = ("LSDE", "LSDDE", "LDSDE")
OTHER = ("LE", "LDSE")
CLASSES = DIFFUSE + CAUSTIC + OTHER
# Relative standard deviation of one unit of budget, per algorithm and class family.
NOISE = {
    "a": {**{k: 0.25 for k in DIFFUSE}, **{k: 2.5 for k in CAUSTIC}, "LE": 0.05, "LDSE": 0.6},
    "b": {**{k: 2.0 for k in DIFFUSE}, **{k: 0.3 for k in CAUSTIC}, "LE": 0.05, "LDSE": 1.2},
}


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Size of a synthetic dataset; the defaults make one in about a second."""

    n_scenes: int = 6
    size: int = 32
    budgets: tuple = (1.0, 2.0, 4.0, 8.0)
    runs: int = 2
    seed: int = 0


def _bumps(rng, shape, count, width):
    """A smooth non-negative field: a sum of ``count`` Gaussian bumps of relative ``width``."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    field = np.zeros(shape)
    for _ in range(count):
        cy, cx, s = rng.random(), rng.random(), width * (0.5 + rng.random())
        field += rng.uniform(0.5, 1.5) * np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * s * s))
    return field


def scene_contributions(rng, size):
    """True per-class RGB contributions, {class: (H, W, 3) float64}, of one random scene."""
    shape = (size, size)
    intensity = {
        "LDE": 0.3 + _bumps(rng, shape, 3, 0.4),
        "LDDE": 0.2 * (0.3 + _bumps(rng, shape, 3, 0.4)),
        "LDDDE": 0.05 * (0.3 + _bumps(rng, shape, 2, 0.5)),
        "LSDE": 6.0 * _bumps(rng, shape, rng.integers(2, 5), 0.1),
        "LSDDE": 0.5 * _bumps(rng, shape, rng.integers(1, 3), 0.15),
        "LDSDE": 0.8 * _bumps(rng, shape, rng.integers(1, 3), 0.1),
        "LE": np.zeros(shape),
        "LDSE": np.zeros(shape),
    }
    _rectangle(rng, intensity["LE"], 8.0, 0.2)
    _rectangle(rng, intensity["LDSE"], 0.6, 0.35)
    black = np.zeros(shape, dtype=bool)
    _rectangle(rng, black, True, 0.25)
    contributions = {}
    for name, field in intensity.items():
        tint = rng.uniform(0.4, 1.0, 3)
        contributions[name] = np.where(black[..., None], 0.0, field[..., None] * tint)
    return contributions


def _rectangle(rng, image, value, max_fraction):
    """Set a random axis-aligned rectangle of ``image`` to ``value``."""
    size = image.shape[0]
    h, w = (max(1, int(size * max_fraction * rng.uniform(0.4, 1.0))) for _ in range(2))
    y, x = rng.integers(0, size - h + 1), rng.integers(0, size - w + 1)
    image[y:y + h, x:x + w] = value


def noisy_render(rng, contributions, algorithm, budget):
    """Per-class contributions of one render: each class times mean-1 gamma noise, var s^2 / T."""
    noisy = {}
    for name, true in contributions.items():
        shape_k = budget / NOISE[algorithm][name] ** 2
        noisy[name] = true * rng.gamma(shape_k, 1.0 / shape_k, true.shape[:2])[..., None]
    return noisy


def to_channels(contributions, with_classes=True):
    """EXR channels: the image R, G, B (sum over classes) and, optionally, ``class.<K>.R/G/B``."""
    total = sum(contributions.values())
    channels = {c: total[..., i] for i, c in enumerate("RGB")}
    if with_classes:
        for name, image in contributions.items():
            channels.update({class_channel(name, c): image[..., i] for i, c in enumerate("RGB")})
    return channels


def make_dataset(root, config=SyntheticConfig()):
    """Write a synthetic dataset under ``root``; returns the opened ``Dataset``."""
    writer = DatasetWriter(root, {"a": "synthetic path tracer", "b": "synthetic photon density"})
    for index in range(config.n_scenes):
        rng = np.random.default_rng([config.seed, index])
        scene = f"synthetic{index:02d}"
        truth = scene_contributions(rng, config.size)
        writer.add_reference(scene, to_channels(truth, with_classes=False), {"algorithm": "exact"})
        for budget in config.budgets:
            for run in range(config.runs):
                writer.add_render(scene, budget, run, {
                    g: (to_channels(noisy_render(rng, truth, g, budget)),
                        {"render_time": float(budget), "algorithm": f"synthetic-{g}", "seed": run})
                    for g in ("a", "b")})
    return writer.finish()
