"""Benchmark figures of the core pipeline: feature memory and blend quality on synthetic scenes."""

import pathlib
import tempfile

import numpy as np

from addon.core.features import feature_bytes
from addon.core.model import load_model
from trainer.evaluate.loo import leave_one_out
from trainer.evaluate.records import per_scene_ratios
from trainer.data.synthetic import SyntheticConfig, make_dataset

DEFAULT_MODEL = pathlib.Path(__file__).resolve().parent.parent / "addon" / "models" / "default.npz"
QUICK = SyntheticConfig(n_scenes=3, size=16, budgets=(1.0, 2.0), runs=2)
FULL = SyntheticConfig()


def run(quick=False):
    with tempfile.TemporaryDirectory(prefix="autoblend-bench-") as scratch:
        dataset = make_dataset(scratch, QUICK if quick else FULL)
        n_columns = len(dataset.load(dataset.scenes[0], dataset.budgets(dataset.scenes[0])[0], 0).features()[0])
        records = leave_one_out(dataset, max_pixels_per_capture=1024 if quick else 4096)
    ratios = np.array(list(per_scene_ratios(records, "forest", "average").values()))
    return [
        {"name": "feature_columns_synthetic", "value": n_columns, "unit": "columns"},
        {"name": "feature_bytes_720p", "value": feature_bytes(1280, 720, n_columns), "unit": "bytes"},
        {"name": "feature_bytes_720p_dense_512", "value": feature_bytes(1280, 720, 512), "unit": "bytes"},
        # What inference at 720p really holds: the bundled model's columns, trained on the real scenes.
        {"name": "feature_bytes_720p_default_model",
         "value": feature_bytes(1280, 720, len(load_model(DEFAULT_MODEL).feature_names)), "unit": "bytes"},
        {"name": "synthetic_blend_over_average", "value": float(np.median(ratios)), "unit": "relMSE ratio"},
        {"name": "synthetic_scenes_blend_lt_average", "value": float(np.mean(ratios < 1)), "unit": "fraction"},
    ]
