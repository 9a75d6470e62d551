"""Checks of a Mitsuba BSDF plugin shared by its tests: interactions seen from one direction, and
importance sampling against ``eval`` / ``pdf`` and against ``eval``'s integral."""

import drjit as dr
import mitsuba as mi
import numpy as np


def interactions(wi, n):
    """``n`` surface interactions at the origin, all seen from the local direction ``wi``."""
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*(float(c) for c in wi))
    return si


def sampled(bsdf, ctx, wi, n, seed):
    """(interactions, BSDFSample, weight) of ``n`` samples with a fixed seed."""
    rng = np.random.default_rng(seed)
    si = interactions(wi, n)
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.random(n)), mi.Point2f(rng.random(n), rng.random(n)))
    return si, bs, weight


def check_sampling(bsdf, ctx, wi, wo, d_omega, rel_bias, n=1 << 18, seed=7):
    """Sampled weights are eval / pdf of the sampled direction, no lobe is delta, and the weights'
    mean is eval's integral over the quadrature ``wo`` (3, m) with cells ``d_omega``, within 5
    standard errors plus ``rel_bias`` of the integral (the quadrature's own error)."""
    si, bs, weight = sampled(bsdf, ctx, wi, n, seed)
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    ok = np.asarray(bs.pdf) > 0
    np.testing.assert_allclose(np.asarray(pdf)[ok], np.asarray(bs.pdf)[ok], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(weight)[:, ok], np.asarray(value)[:, ok] / np.asarray(pdf)[ok],
                               rtol=1e-4, atol=1e-6)
    assert not np.asarray(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)).any()
    integral = np.asarray(bsdf.eval(ctx, interactions(wi, wo.shape[1]), mi.Vector3f(*wo))).sum(axis=1) * d_omega
    samples = np.asarray(weight)
    error = samples.std(axis=1) / np.sqrt(n)
    assert np.all(np.abs(samples.mean(axis=1) - integral) <= 5 * error + rel_bias * integral), \
        (samples.mean(1), integral)
