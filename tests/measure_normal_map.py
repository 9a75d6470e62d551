"""Converged Cycles vs Mitsuba on the normal-mapped cards of tests/test_normal_map.py (the figures of
docs/conventions.md's normal map row): the cards as the test renders them, and seen from behind,
tilted and scaled (smooth-shaded); each with the map dropped on the Mitsuba side as a negative
control.  Per case: each card's (image half's) and the image's Cycles / Mitsuba mean ratio, and the
worst |z| against its limit.

    PYTHONPATH=. .venv/bin/python tests/measure_normal_map.py [resolution] [cycles_spp] [mitsuba_spp]
"""

import json
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from test_normal_map import LENGTH, cards_scene, flat  # noqa: E402
from testing.agreement import judge, render_both, tagged_path, worst  # noqa: E402


def main(resolution=48, cycles_spp=256, mitsuba_spp=4096):
    for behind in (False, True):
        tmp = pathlib.Path(tempfile.mkdtemp())
        cycles, mitsuba = render_both(cards_scene(tmp, resolution, behind), tmp, 6, cycles_spp, mitsuba_spp, LENGTH)
        half = resolution // 2
        ratios = {name: float(cycles[0][:, part].mean() / mitsuba[0][:, part].mean())
                  for name, part in (("left", slice(0, half)), ("right", slice(half, None)), ("image", slice(None)))}
        z, limit = worst(judge(cycles, mitsuba))
        data = json.loads((tmp / "pkg" / "scene.json").read_text())
        for name in ("MatteBumps", "MetalBumps"):
            flat(data["materials"][name])
        (tmp / "pkg" / "scene.json").write_text(json.dumps(data))
        control, control_limit = worst(judge(cycles, tagged_path(tmp / "pkg", mitsuba_spp)))
        print(f"{'behind' if behind else 'front'}: ratios {', '.join(f'{k} {v:.4f}' for k, v in ratios.items())}; "
              f"max |z| {z:.2f} (limit {limit:.2f}); map dropped: max |z| {control:.1f} (limit {control_limit:.2f})")


if __name__ == "__main__":
    main(*map(int, sys.argv[1:]))
