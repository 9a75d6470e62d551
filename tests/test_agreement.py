"""Cycles and Mitsuba agree on every exported test scene: the converged Cycles image and the tagged
path tracer's image of the exported package differ by no more than their noise: z-scores of the
image mean and of 8x8 region means, against Student-t limits (``testing/agreement.py``).
24x24 pixels (nine 8x8 regions), path length 6.

The scenes ``emitter_in_glass``, ``water_sheet`` and ``hidden_light`` are the regression tests of
the dielectric radiance convention and of lights hidden from the camera: before those were
matched they failed here with ratios of 2.2 (every region), 0.8-1.2 (regions) and a bright light
in Mitsuba only.
"""

import numpy as np
import pytest

from testing import blender_scenes
from testing.agreement import from_runs, judge, render_both, summary

# testing/agreement.py states the limits (false failure at most 1e-4 per test).
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP = 24, 6, 32, 384
pytestmark = pytest.mark.slow


def _judged(name, tmp_path, cycles_length, mitsuba_length):
    scene = blender_scenes.build(name, RESOLUTION, tmp_path)
    return judge(*render_both(scene, tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, cycles_length, mitsuba_length))


@pytest.mark.parametrize("name", list(blender_scenes.SCENES))
def test_cycles_and_mitsuba_agree(name, tmp_path):
    judged = _judged(name, tmp_path, 6, 6)
    assert judged["agree"], summary(judged)


def test_one_bounce_more_is_detected(tmp_path):
    """The check can fail: Mitsuba max_depth L + 1 against Cycles' L (the off-by-one of NOTES.md)."""
    judged = _judged("cornell", tmp_path, 3, 4)
    assert not judged["agree"], summary(judged)


def test_limits_keep_their_false_failure_rate_on_pure_noise():
    """The limits fit the statistic's distribution: synthetic pure noise with these tests' degrees
    of freedom (Cycles runs, Mitsuba samples) and pixel variances spread like a caustic's
    (lognormal, sigma 1) fails a judge at false-failure 0.2 in 20-60 of 200 trials (nominal 36:
    Bonferroni over 30 independent comparisons; fixed seed, bounds 3 binomial sd away).  At
    sigma 2 and 0.01 the rate was 1.2x nominal with 6 runs, 2.5x with 3: hence 6 runs."""
    rng = np.random.default_rng(11)
    failures = 0
    for _ in range(200):
        sd = rng.lognormal(0.0, 1.0, (24, 24, 1)) * np.ones(3)
        cycles = 1.0 + sd * rng.standard_normal((RUNS, 24, 24, 3))
        variance = (0.5 * sd) ** 2
        estimate = variance * rng.chisquare(MITSUBA_SPP - 1, variance.shape) / (MITSUBA_SPP - 1)
        mitsuba = (1.0 + np.sqrt(variance) * rng.standard_normal(variance.shape), estimate, MITSUBA_SPP - 1)
        failures += not judge(from_runs(cycles), mitsuba, false_failure=0.2)["agree"]
    assert 20 <= failures <= 60, failures
