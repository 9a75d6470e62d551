"""addon/core/agreement.py on synthetic renders with known noise: the stated false-alarm rate holds,
a 5% scaling and a local 2.25x are found, and the edge cases have their defined results."""

import math

import numpy as np
import pytest
import scipy.stats

from addon.core import agreement

SHAPE = (48, 40, 3)  # 6 x 5 regions of 8 px: 30 regions, 90 tests
# Tests that assert which regions disagree use this false-alarm level: a region flagged by noise
# alone, which would fail them, has probability at most 1e-4 (the check's Bonferroni bound).
TEST_FALSE_ALARM = 1e-4


def _scene(rng, shape=SHAPE):
    """A smooth positive image: what both renderers converge to."""
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    base = 0.2 + 0.8 * np.exp(-((x - shape[1] / 3) ** 2 + (y - shape[0] / 2) ** 2) / 300.0)
    return base[..., None] * rng.uniform(0.5, 1.0, 3)


def _cycles_like(rng, truth, sigma):
    """Mean of two half renders and its variance estimate (a1 - a2)^2 / 4: 1 degree of freedom."""
    halves = truth + rng.normal(0.0, sigma * math.sqrt(2), (2,) + truth.shape)
    return halves.mean(0), (halves[0] - halves[1]) ** 2 / 4


def _mitsuba_like(rng, truth, sigma, samples):
    """Mean of ``samples`` samples and the sample variance of that mean (samples - 1 dof)."""
    draws = truth + rng.normal(0.0, sigma * math.sqrt(samples), (samples,) + truth.shape)
    return draws.mean(0), draws.var(0, ddof=1) / samples


def _pair(seed, scale=1.0, sigma=0.02, samples=8):
    rng = np.random.default_rng(seed)
    truth = _scene(rng)
    a, var_a = _cycles_like(rng, truth, sigma)
    b, var_b = _mitsuba_like(rng, truth * scale, sigma, samples)
    return a, var_a, b, var_b, samples - 1


def _compare(a, var_a, b, var_b, dof_b, false_alarm=TEST_FALSE_ALARM):
    return agreement.compare(a, var_a, 1, b, var_b, dof_b, false_alarm=false_alarm)


def test_t_tail_matches_scipy():
    for nu in (1, 2.5, 7, 64, 900):
        t = np.array([0.0, 0.5, 2.0, 5.0, 12.0, 40.0])
        np.testing.assert_allclose(agreement.t_two_sided(t, nu), 2 * scipy.stats.t.sf(t, nu), rtol=1e-9)
    t = np.array([0.0, 0.5, 2.0, 5.0])  # the normal tail past 1e4 dof, where the limits lie
    np.testing.assert_allclose(agreement.t_two_sided(t, 2e4), 2 * scipy.stats.t.sf(t, 2e4), rtol=1e-2)
    assert agreement.t_two_sided(np.inf, 3.0) == 0.0 and agreement.t_two_sided(0.0, np.inf) == 1.0


def test_agreeing_renders_rarely_alarm_at_the_stated_rate():
    # 200 fixed seeds at the default 1e-3 per job: at most 0.2 alarms expected; P(Binomial(200, 1e-3)
    # >= 4) = 5.5e-5 < 1e-4 is this test's false-failure probability (Bonferroni bounds each job).
    alarms = sum(not _compare(*_pair(seed), false_alarm=agreement.FALSE_ALARM).agrees for seed in range(200))
    assert alarms <= 3


def test_the_limit_is_not_vacuously_loose_or_tight():
    """At false_alarm = 0.2 the rate is near 0.2 (Bonferroni over 90 nearly independent tests
    gives 1 - (1 - 0.2/90)^90 = 0.181 at most): the t limit with Satterthwaite's degrees of freedom
    is calibrated, neither loose nor so conservative that the check could never fire."""
    results = [_compare(*_pair(seed), false_alarm=0.2) for seed in range(300)]
    rate = np.mean([not r.agrees for r in results])
    # Binomial(300, 0.181): sd 0.022; [0.08, 0.27] is beyond 4 sd on either side (p < 1e-4).
    assert 0.08 <= rate <= 0.27, rate


def test_b_scaled_by_5_percent_is_found_everywhere():
    a, var_a, b, var_b, dof = _pair(7, scale=1.05, sigma=0.002, samples=64)
    result = _compare(a, var_a, b, var_b, dof)
    assert not result.agrees and result.fraction > 0.9
    assert result.ratio == pytest.approx(1 / 1.05, rel=0.01)
    assert "disagree by 0.952x in" in result.message("Cycles", "Mitsuba")
    assert all(r.ratio == pytest.approx(1 / 1.05, rel=0.03) for r in result.regions)
    # The same pair unscaled agrees (negative control).
    assert _compare(*_pair(7, sigma=0.002, samples=64)).agrees


def test_a_local_mismatch_names_its_regions():
    a, var_a, b, var_b, dof = _pair(3, sigma=0.005, samples=32)
    a[16:32, 8:24] *= 2.25  # an emitter inside glass, four 8 px regions
    result = _compare(a, var_a, b, var_b, dof)
    assert {(r.x, r.y, r.w, r.h) for r in result.regions} == {(8, 16, 8, 8), (16, 16, 8, 8), (8, 24, 8, 8),
                                                              (16, 24, 8, 8)}
    assert result.ratio == pytest.approx(2.25, rel=0.02)
    assert result.fraction == pytest.approx(256 / (48 * 40))
    message = result.message("Cycles", "Mitsuba")
    assert message == "Cycles and Mitsuba disagree by 2.25x in 13% of the image: an unsupported " \
                      "convention, please report it"
    # A biased renderer's warning says what else may explain it.
    assert result.message("Cycles", "Mitsuba", "SPPM's bias") == \
        "Cycles and Mitsuba disagree by 2.25x in 13% of the image: SPPM's bias, or an unsupported " \
        "convention, please report it if it persists with more time"
    disagreement = result.map(a.shape)
    assert disagreement[..., 2].sum() == 256 and disagreement[20, 12, 0] == pytest.approx(2.25, rel=0.05)
    assert disagreement[0, 0, 0] == 1.0 and disagreement[20, 12, 1] > disagreement[0, 0, 1]


def test_invalid_pixels_are_left_out_and_counted():
    a, var_a, b, var_b, dof = _pair(5)
    a[0, 0, 0], b[1, 1, 2], var_a[2, 2, 1], var_b[3, 3, 0] = np.nan, np.inf, -1.0, np.nan
    a[4, 4, 1] = -0.5
    a[9, 9] = 1e30  # a huge value in A only, with a variance that does not cover it
    result = _compare(a, var_a, b, var_b, dof)
    assert result.invalid_pixels == 5
    assert [(r.x, r.y) for r in result.regions] == [(8, 8)]
    json = result.to_json()
    assert json["regions"][0]["ratio"] > 1e20 and json["untested_regions"] == 0


def test_huge_equal_values_agree():
    a, var_a, b, var_b, dof = _pair(6)
    a[9, 9] = b[9, 9] = 1e30  # a light seen directly, in both renders, no noise
    var_a[9, 9] = var_b[9, 9] = 0.0
    assert _compare(a, var_a, b, var_b, dof).agrees


def test_black_and_noise_free_regions():
    zeros = np.zeros(SHAPE)
    black = _compare(zeros, zeros, zeros, zeros, 7)
    assert black.agrees and black.ratio is None and black.tests == 90 and black.region_z.max() == 0
    flat = np.full(SHAPE, 0.5)
    assert _compare(flat, zeros, flat, zeros, 7).agrees  # equal noise-free values
    # Noise-free values 0.05% apart are within the float floor; 5% apart they disagree.
    assert _compare(flat * 1.0005, zeros, flat, zeros, 7).agrees
    off = _compare(flat * 1.05, zeros, flat, zeros, 7)
    assert not off.agrees and off.fraction == 1.0 and off.ratio == pytest.approx(1.05)
    lit = _compare(flat, zeros, zeros, zeros, 7)  # B black where A is lit
    assert not lit.agrees and lit.ratio is None
    assert lit.message("Cycles", "Mitsuba").startswith("Cycles and Mitsuba disagree (Mitsuba is black")


def test_regions_without_valid_pixels_are_untested():
    a, var_a, b, var_b, dof = _pair(8)
    a[:8, :8] = np.nan
    result = _compare(a, var_a, b, var_b, dof)
    assert result.untested_regions == 1 and result.tests == 87 and result.invalid_pixels == 64


@pytest.mark.parametrize("size, block", [((64, 64), 8), ((127, 300), 8), ((128, 128), 16), ((720, 1280), 32)])
def test_block_size_follows_resolution(size, block):
    assert agreement.block_size(*size) == block


def test_partial_edge_regions():
    rng = np.random.default_rng(1)
    truth = _scene(rng, (20, 13, 3))
    a, var_a = _cycles_like(rng, truth, 0.01)
    b, var_b = _mitsuba_like(rng, truth, 0.01, 16)
    b[16:, 8:] *= 3.0
    result = agreement.compare(a, var_a, 1, b, var_b, 15, false_alarm=TEST_FALSE_ALARM)
    assert [(r.x, r.y, r.w, r.h) for r in result.regions] == [(8, 16, 5, 4)]
    assert result.tests == 6 * 3


def test_bad_input_is_refused():
    image = np.zeros(SHAPE)
    with pytest.raises(ValueError, match=r"\(48, 40\)"):
        agreement.compare(image, image, 1, image, image[..., 0], 1)
    with pytest.raises(ValueError, match="degrees of freedom"):
        agreement.compare(image, image, 0, image, image, 1)
    with pytest.raises(ValueError, match="false_alarm"):
        agreement.compare(image, image, 1, image, image, 1, false_alarm=0)
    with pytest.raises(ValueError, match="rel_floor"):
        agreement.compare(image, image, 1, image, image, 1, rel_floor=np.nan)


def test_the_bias_allowance_hides_small_offsets_only():
    """SPPM's floor: a noise-free 5% offset passes at SPPM_REL_FLOOR, 2.25x still fails."""
    flat, zeros = np.full(SHAPE, 0.5), np.zeros(SHAPE)
    floor = agreement.SPPM_REL_FLOOR
    assert agreement.compare(flat * 1.05, zeros, 1, flat, zeros, 7, rel_floor=floor).agrees
    assert not agreement.compare(flat * 2.25, zeros, 1, flat, zeros, 7, rel_floor=floor).agrees
    assert not agreement.compare(flat * 1.05, zeros, 1, flat, zeros, 7).agrees
