"""Benchmark figures of memory at production frame sizes (#12): SPPM's peak resident memory and its
time per iteration on the glass-caustic package (``testing.packages.glass_caustic``: a glass ball,
a small light), 100k photons per iteration, 3 iterations, each frame size in a process of its own
so that its peak is its own.  Each size renders twice: reduced for the bundled model (what the
render-and-blend job renders, ``trainer/render/columns.py``) and with every class (a training capture).

- ``sppm_peak_rss_gb_<N>``: peak resident memory of the reduced render's process, N x N pixels
  (1024: about 720p's pixel count; 1440: about 1080p's); ``sppm_full_peak_rss_gb_<N>``: the same
  with every class;
- ``sppm_s_per_iter_<N>``: the fastest of iterations 2 and 3 (the first compiles its kernels);
- ``sppm_classes_<N>``: the Heckbert classes the full render holds (each one is a full image per channel).
Quick runs measure 256 x 256 only.
"""

import json
import subprocess
import sys

_CHILD = """
import json, pathlib, resource, sys, tempfile, time
from testing import packages
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.sppm import SPPM
from addon.core.model import load_model
res, reduced = int(sys.argv[1]), sys.argv[2] == "reduced"
columns = list(load_model("addon/models/default.npz").feature_names) if reduced else None
with tempfile.TemporaryDirectory() as tmp:
    sppm = SPPM(load_scene(packages.write(pathlib.Path(tmp) / "p", packages.glass_caustic, res=res)), 1,
                columns=columns)
    times = []
    for _ in range(3):
        start = time.perf_counter(); sppm.step(); times.append(time.perf_counter() - start)
    channels = sppm.result()
print(json.dumps({"rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
                  "s_per_iter": min(times[1:]), "classes": sum(1 for name in channels if name.startswith("class.") and name.endswith(".R"))}))
"""


def _measure(res, layout):
    done = subprocess.run([sys.executable, "-c", _CHILD, str(res), layout], capture_output=True, text=True,
                          check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(quick=False):
    figures = []
    for res in (256,) if quick else (1024, 1440):
        reduced, full = _measure(res, "reduced"), _measure(res, "full")
        figures += [{"name": f"sppm_peak_rss_gb_{res}", "value": reduced["rss_gb"], "unit": "GB"},
                    {"name": f"sppm_full_peak_rss_gb_{res}", "value": full["rss_gb"], "unit": "GB"},
                    {"name": f"sppm_s_per_iter_{res}", "value": reduced["s_per_iter"], "unit": "s"},
                    {"name": f"sppm_classes_{res}", "value": full["classes"], "unit": "classes"}]
    return figures
