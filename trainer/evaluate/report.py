"""Reports of error records: a plain-text table, and errors.csv / errors.json / plots written
atomically."""

import csv
import io
import pathlib

import numpy as np

from addon.core.atomic import write_bytes
from trainer.data.dataset import RELMSE_EPSILON, write_json
from trainer.evaluate.records import FIELDS, METHODS, method_table, per_scene_ratios, scaled


def format_table(records, metric="relmse"):
    """A plain-text table: one row per (scene, budget), one column per method."""
    table = method_table(records, metric)
    lines = [f"{metric} by scene and budget T (blends use A_T + B_T; a_full/b_full use 2T)",
             f"{'scene':<14}{'T':>6}" + "".join(f"{m:>17}" for m in METHODS)]
    for (scene, budget), row in sorted(table.items()):
        cells = "".join(f"{row[m]:>17.4g}" if m in row else f"{'-':>17}" for m in METHODS)
        lines.append(f"{scene:<14}{budget:>6g}{cells}")
    ratios = [row["forest"] for row in scaled(records, metric).values()]
    lines.append(f"median forest / average {metric}: {np.median(ratios):.3f}")
    return "\n".join(lines)


def write_results(records, out_dir):
    """errors.csv, errors.json, errors.png (error vs total time) and scaled.png, each atomically."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(records)
    write_bytes(out / "errors.csv", buffer.getvalue().encode())
    write_json(out / "errors.json", {"methods": list(METHODS), "relmse_epsilon": RELMSE_EPSILON,
                                     "records": records})
    _plot_errors(records, out / "errors.png")
    _plot_scaled(records, out / "scaled.png")


def _save_figure(figure, path):
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    write_bytes(path, buffer.getvalue())


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# The paper's Fig. 5: each algorithm alone against the average and the blend at the same total time.
ERROR_TIME_METHODS = {"a_full": "A alone, 2T", "b_full": "B alone, 2T", "average": "average of A_T and B_T",
                      "forest": "blend of A_T and B_T"}


def plot_error_against_time(records, path, methods=ERROR_TIME_METHODS, title=None):
    """Per scene, relMSE against total render time 2T, one line per method (log-log), written
    atomically; ``methods``: method -> legend label (every method of the records by default in
    ``write_results``)."""
    plt = _pyplot()
    scenes = sorted({r["scene"] for r in records})
    if not scenes:
        raise ValueError("no error records to plot")
    figure, axes = plt.subplots(1, len(scenes), figsize=(3.2 * len(scenes), 3.4), squeeze=False)
    for axis, scene in zip(axes[0], scenes):
        for method, label in methods.items():
            points = sorted((r["total_time"], r["relmse"]) for r in records
                            if r["scene"] == scene and r["method"] == method)
            if points:
                axis.loglog(*zip(*points), marker="o", label=label)
        times = sorted({r["total_time"] for r in records if r["scene"] == scene})
        axis.set_xticks(times, [f"{t:g}" for t in times])
        axis.minorticks_off()
        axis.set_title(scene, fontsize=9)
        axis.set_xlabel("total render time 2T (s)")
    axes[0][0].set_ylabel("relMSE")
    axes[0][-1].legend(fontsize=7)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def _plot_errors(records, path):
    plot_error_against_time(records, path, {method: method for method in METHODS})


def _plot_scaled(records, path):
    """Per scene, each method's relMSE divided by the average's (geometric mean over budgets)."""
    plt = _pyplot()
    ratios = {method: per_scene_ratios(records, method, "average") for method in METHODS}
    scenes = sorted(ratios["average"])
    figure, axis = plt.subplots(figsize=(max(4.0, 1.2 * len(scenes)), 3.2))
    width = 0.8 / len(METHODS)
    for i, method in enumerate(METHODS):
        heights = [ratios[method].get(s, 0.0) for s in scenes]
        axis.bar(np.arange(len(scenes)) + i * width, heights, width, label=method)
    axis.axhline(1.0, color="black", linewidth=0.8)
    axis.set_xticks(np.arange(len(scenes)) + 0.4 - width / 2, scenes, rotation=30, fontsize=7)
    axis.set_ylabel("relMSE / average's")
    axis.legend(fontsize=7)
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)

