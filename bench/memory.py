"""Benchmark figures of memory at production frame sizes (#12): SPPM's peak resident memory and its
time per iteration on the glass-caustic package (``testing.packages.glass_caustic``: a glass ball,
a small light), 100k photons per iteration, 3 iterations, each frame size in a process of its own
so that its peak is its own.

- ``sppm_peak_rss_gb_<N>``: peak resident memory of that process, N x N pixels (1024: about 720p's
  pixel count; 1440: about 1080p's);
- ``sppm_s_per_iter_<N>``: the fastest of iterations 2 and 3 (the first compiles its kernels);
- ``sppm_classes_<N>``: the Heckbert classes the render holds (each one is a full image per channel).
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
res = int(sys.argv[1])
with tempfile.TemporaryDirectory() as tmp:
    sppm = SPPM(load_scene(packages.write(pathlib.Path(tmp) / "p", packages.glass_caustic, res=res)), 1)
    times = []
    for _ in range(3):
        start = time.perf_counter(); sppm.step(); times.append(time.perf_counter() - start)
    channels = sppm.result()
print(json.dumps({"rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
                  "s_per_iter": min(times[1:]), "classes": sum(1 for name in channels if name.startswith("class.") and name.endswith(".R"))}))
"""


def _measure(res):
    done = subprocess.run([sys.executable, "-c", _CHILD, str(res)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(quick=False):
    figures = []
    for res in (256,) if quick else (1024, 1440):
        got = _measure(res)
        figures += [{"name": f"sppm_peak_rss_gb_{res}", "value": got["rss_gb"], "unit": "GB"},
                    {"name": f"sppm_s_per_iter_{res}", "value": got["s_per_iter"], "unit": "s"},
                    {"name": f"sppm_classes_{res}", "value": got["classes"], "unit": "classes"}]
    return figures
