"""Optimal weights (eq. 8), the blend, inverse-variance weights and the no-feature fallback."""
import numpy as np
import pytest

from addon.core.blend import (FIREFLY_FACTOR, blend, firefly_weights, inverse_variance_weights, masked_weights,
                              optimal_weights, weight_defined)
from addon.core.features import luminance

W_GRID = np.linspace(0.0, 1.0, 41)


def _images(rng, n=200):
    I = rng.gamma(1.0, 1.0, (n, 3))
    return I, I + rng.normal(0, 0.5, (n, 3)), I + rng.normal(0, 1.0, (n, 3)) * rng.random((n, 1))


@pytest.mark.parametrize("per_channel", [False, True])
def test_optimal_weight_beats_every_weight_on_a_grid_for_every_pixel(rng, per_channel):
    I, Ia, Ib = _images(rng)
    w = optimal_weights(I, Ia, Ib, per_channel=per_channel)
    assert np.all((w >= 0) & (w <= 1))
    signal = (lambda x: x) if per_channel else luminance
    err_opt = (signal(blend(w, Ia, Ib).astype(np.float64)) - signal(I)) ** 2
    for v in W_GRID:
        err = (signal(blend(np.full_like(w, v), Ia, Ib).astype(np.float64)) - signal(I)) ** 2
        assert np.all(err_opt <= err + 1e-6 * (1 + signal(I) ** 2))


def test_optimal_weight_reproduces_a_reference_between_the_estimates(rng):
    Ia, Ib = rng.random((50, 3)) + 1.0, rng.random((50, 3))
    t = rng.random((50, 1))
    w = optimal_weights(t * Ia + (1 - t) * Ib, Ia, Ib, per_channel=True)
    np.testing.assert_allclose(w, np.broadcast_to(t, w.shape), atol=1e-12)


def _pixel(v):
    return np.full((1, 3), v, dtype=np.float64)


@pytest.mark.parametrize("I, Ia, Ib, expected", [
    (1.0, 2.0, 2.0, 0.5),           # Ia == Ib
    (0.0, 0.0, 0.0, 0.5),           # all black
    (1.0, np.nan, 3.0, 0.0),        # only A broken -> all B
    (1.0, np.inf, 3.0, 0.0),
    (1.0, 3.0, -np.inf, 1.0),       # only B broken -> all A
    (1.0, np.nan, np.inf, 0.5),     # both broken
    (np.nan, 1.0, 2.0, 0.5),        # no reference
    (1e30, 1e30, 0.0, 1.0),         # would overflow in float32 arithmetic
    (0.0, 1e30, 0.0, 0.0),
    (-1.0, -2.0, 0.0, 0.5),         # negative values are ordinary numbers
    (5.0, 1.0, 2.0, 0.0),           # clamped below
    (5.0, 2.0, 1.0, 1.0),           # clamped above
])
def test_stiff_pixels_have_defined_weights(I, Ia, Ib, expected):
    for per_channel in (False, True):
        w = optimal_weights(_pixel(I), _pixel(Ia), _pixel(Ib), per_channel=per_channel)
        np.testing.assert_array_equal(w, np.full(w.shape, expected))


def test_blend_replaces_a_non_finite_estimate_by_the_finite_one():
    Ia = np.array([[np.nan, 1.0, 1e30], [np.inf, np.nan, 2.0]])
    Ib = np.array([[2.0, np.inf, 0.0], [np.inf, 4.0, 1.0]])
    out = blend(np.array([0.7, 0.2]), Ia, Ib)
    assert out.dtype == np.float32
    assert out[0, 0] == 2.0 and out[0, 1] == 1.0 and out[1, 1] == 4.0
    assert out[0, 2] == pytest.approx(0.7e30, rel=1e-6)
    assert out[1, 2] == pytest.approx(0.2 * 2 + 0.8 * 1)
    assert not np.isfinite(out[1, 0])   # both non-finite: stays non-finite, honestly


def test_weight_defined_marks_training_targets():
    I = np.array([[1.0] * 3, [1.0] * 3, [np.nan] * 3, [1.0] * 3])
    Ia = np.array([[2.0] * 3, [3.0] * 3, [2.0] * 3, [np.inf] * 3])
    Ib = np.array([[0.0] * 3, [3.0] * 3, [0.0] * 3, [0.0] * 3])
    np.testing.assert_array_equal(weight_defined(I, Ia, Ib), [True, False, False, False])


def test_inverse_variance_weights_favour_the_less_noisy_estimate(rng):
    var_a, var_b = rng.random((30, 3)), rng.random((30, 3))
    w = inverse_variance_weights(var_a, var_b, per_channel=True)
    np.testing.assert_allclose(w, var_b / (var_a + var_b))
    lum_w = inverse_variance_weights(var_a, var_b)
    assert lum_w.shape == (30,)
    np.testing.assert_array_equal(inverse_variance_weights(var_a, var_a), 0.5)
    smaller_a = (var_a < var_b).all(axis=1)
    assert np.all(lum_w[smaller_a] > 0.5)


@pytest.mark.parametrize("var_a, var_b, expected", [
    (0.0, 0.0, 0.5), (0.0, 1.0, 1.0), (1.0, 0.0, 0.0),
    (np.nan, 1.0, 0.0), (1.0, np.nan, 1.0), (np.nan, np.inf, 0.5), (-1.0, 2.0, 0.0), (1e30, 1e30, 0.5),
])
def test_inverse_variance_stiff_cases(var_a, var_b, expected):
    for per_channel in (False, True):
        w = inverse_variance_weights(_pixel(var_a), _pixel(var_b), per_channel=per_channel)
        np.testing.assert_array_equal(w, np.full(w.shape, expected))


def test_masked_weights_fall_back_to_half():
    valid = np.array([[True, True, False], [True, True, True]])
    predicted = np.array([0.3, 1.4, 0.9, -0.2, np.nan, 0.0])
    np.testing.assert_allclose(masked_weights(predicted, valid), [[0.3, 1.0, 0.5], [0.0, 0.5, 0.0]], rtol=1e-6)


def _noisy_pair(rng, shape=(20, 30)):
    """Two smooth renders of one grey image with mild noise: no fireflies in either."""
    base = 0.3 + 0.05 * rng.random(shape + (3,))
    return base * (1 + 0.1 * rng.standard_normal(shape + (1,))), base * (1 + 0.1 * rng.standard_normal(shape + (1,)))


def test_a_firefly_in_one_render_takes_the_other(rng):
    a, b = _noisy_pair(rng)
    w = np.full(a.shape[:2], 0.4, np.float32)
    a[5, 7] *= 40.0                       # A alone: all B there
    b[12, 20] *= 40.0                     # B alone: all A
    a[3, 3] *= 40.0; b[3, 3] *= 40.0      # both (a small light seen by both): unchanged
    a[0, 0] *= 40.0                       # at a corner, its edge repeated
    a[9, 10] *= 40.0; a[9, 11] *= 40.0    # two side by side: the neighbours' median still sees it
    ruled = firefly_weights(w, a, b)
    expected = w.copy()
    expected[5, 7] = expected[0, 0] = expected[9, 10] = expected[9, 11] = 0.0
    expected[12, 20] = 1.0
    np.testing.assert_array_equal(ruled, expected)
    assert ruled.dtype == np.float32
    # Nine times the neighbours is not a firefly; pixels without features keep their 0.5.
    a2, b2 = _noisy_pair(rng)
    a2[5, 7] = 0.9 * FIREFLY_FACTOR * a2[4:7, 6:9].reshape(-1, 3).min(axis=0)
    valid = np.ones(w.shape, bool)
    valid[12, 20] = False
    b2[12, 20] *= 40.0
    np.testing.assert_array_equal(firefly_weights(w, a2, b2, valid), w)


def test_firefly_rule_on_stiff_values():
    shape = (6, 6)
    w = np.full(shape, 0.5, np.float32)
    black = np.zeros(shape + (3,))
    assert np.array_equal(firefly_weights(w, black, black), w)          # all black: none
    a = np.full(shape + (3,), 1.0)
    b = a.copy()
    a[1, 1], a[2, 4], a[4, 1] = np.nan, np.inf, -50.0                   # non-finite, negative: not fireflies
    a[4, 4] = 1e30                                                      # huge: one like any other
    ruled = firefly_weights(w, a, b)
    assert ruled[4, 4] == 0.0 and np.count_nonzero(ruled != 0.5) == 1
    # On a black background a lone lit pixel is one (the floor is the smallest positive float32).
    lone = black.copy()
    lone[2, 2] = 0.01
    assert firefly_weights(w, lone, black)[2, 2] == 0.0 and firefly_weights(w, black, lone)[2, 2] == 1.0
    with pytest.raises(ValueError, match="same pixels"):
        firefly_weights(w[:5], a, b)
    assert firefly_weights(np.zeros((0, 4), np.float32), np.zeros((0, 4, 3)), np.zeros((0, 4, 3))).shape == (0, 4)
