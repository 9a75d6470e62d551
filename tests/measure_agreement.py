"""The in-job agreement check's false alarms on the ten bundled scenes (a measurement, not a test:
about a minute per scene, so not part of ``make test``).

    BLENDER_USER_RESOURCES=.blender-user .venv/bin/python tests/measure_agreement.py [--time 4] [--algorithms PAIR] [--out DIR] [SCENE ...]

Each ``blend_files/*.blend`` is set to RESOLUTION x RESOLUTION pixels and blended by the real batch job
(``addon/batch.py``, Cycles + Mitsuba SPPM unless ``--algorithms`` says otherwise, the bundled model,
or for another pair a constant model recording that pair: the blend is not what is measured); the scenes' renderers agree (their
conventions are verified, ``blend_files/README.md``), so every disagreement the check reports is a
false alarm.  Prints one line per scene and ``false alarms: K of 10``.
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESOLUTION = 64


def _at_resolution(blend, folder):
    """A copy of ``blend`` rendering at RESOLUTION x RESOLUTION (a subprocess: bpy is process-wide)."""
    copy = folder / blend.name
    script = ("import bpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); s = bpy.context.scene; "
              f"s.render.resolution_x = s.render.resolution_y = {RESOLUTION}; s.render.resolution_percentage = 100; "
              "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])")
    subprocess.run([sys.executable, "-c", script, str(blend), str(copy)], check=True, capture_output=True)
    return copy


def _model_args(algorithms, out):
    """``--model`` for the pair: none (the bundled model) for the pair it was trained for, else a
    constant w = 0.5 model that records the pair, since the batch job refuses a model of another pair."""
    sys.path.insert(0, str(ROOT))
    from addon import properties
    from addon.core.model import Model, Tree, save_model

    if algorithms == properties.DEFAULT_PAIR:
        return []
    path = out / f"constant-{algorithms}.npz"
    save_model(path, Model(["group.DiffDir"], [Tree([-1], [0], [-1], [-1], [0.5])],
                           {"algorithms": properties.recorded_algorithms(algorithms)}))
    return ["--model", str(path)]


def measure(time_s, algorithms, out, names=()):
    scenes = sorted(ROOT / "blend_files" / f"{n}.blend" for n in names) or sorted((ROOT / "blend_files").glob("*.blend"))
    alarms = 0
    model = _model_args(algorithms, out)
    for blend in scenes:
        folder = out / blend.stem
        folder.mkdir(parents=True, exist_ok=True)
        answer = subprocess.run([sys.executable, str(ROOT / "addon" / "batch.py"), str(_at_resolution(blend, folder)),
                                 "--time", str(time_s), "--algorithms", algorithms, *model, "--out", str(folder / "out")],
                                capture_output=True, text=True, cwd=ROOT)
        if answer.returncode != 0:
            raise SystemExit(f"{blend.name}: batch job failed ({answer.returncode}):\n{answer.stderr[-2000:]}")
        summary = json.loads((folder / "out" / "summary.json").read_text())
        check = summary["agreement"]
        alarms += not check["agrees"]
        worst = max((r["z"] or float("inf") for r in check["regions"]), default=None)
        print(f"{blend.stem:18s} agrees={check['agrees']!s:5s} tests={check['tests']} b_dof={check['b_dof']} "
              f"fraction={check['fraction']:.3f} ratio={check['ratio']} worst_z={worst} "
              f"cycles_spp={summary['budgets']['Cycles']['samples']} "
              f"mitsuba_{summary['budgets']['Mitsuba']['unit']}={summary['budgets']['Mitsuba']['samples']}", flush=True)
    print(f"false alarms: {alarms} of {len(scenes)}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--time", type=float, default=4.0, help="seconds per algorithm (the demo's budget)")
    parser.add_argument("--algorithms", default="PATH_SPPM", help="algorithm pair (batch.py --algorithms)")
    parser.add_argument("--out", help="folder for the runs (default: a temporary one)")
    parser.add_argument("scenes", nargs="*", help="bundled scene names (default: all ten)")
    args = parser.parse_args()
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(ROOT / ".blender-user"))
    if args.out:
        measure(args.time, args.algorithms, pathlib.Path(args.out), args.scenes)
    else:
        with tempfile.TemporaryDirectory(prefix="autoblend-agreement-") as tmp:
            measure(args.time, args.algorithms, pathlib.Path(tmp), args.scenes)


if __name__ == "__main__":
    main()
