"""The albedo tables of Cycles' GGX energy compensation and Principled layering, by quadrature.

``python -m trainer.render.mitsuba.principled_tables`` writes ``principled_tables.npz`` next to
this file (committed: 37 kB).  The tables have the layout and grid of Cycles' own
(``src/app/cycles_precompute.cpp`` defines them, ``lookup_table_read_2D/3D`` read them:
multilinear on a grid of ``n`` points spanning [0, 1] per axis), and the same definitions, but are
computed here from those definitions by deterministic quadrature over the visible-normal
sampling domain (midpoint rule, ``QUADRATURE`` x ``QUADRATURE`` points) instead of Cycles'
Monte Carlo.  Axes: ``rough`` = roughness (alpha = rough^2), ``mu`` = cosine of the view
direction, ``z`` = the Fresnel parameter; each axis' coordinate ``i / (n - 1)`` is clamped as
Cycles clamps it (rough and mu to [1e-4, 1], z to [1e-4, 0.99]).

- ``ggx_E[mu, rough]`` (32 x 32): directional albedo of single-scattering GGX with Fresnel 1.
- ``ggx_Eavg[rough]`` (32): its cosine-weighted mean over mu, 2 int E mu dmu.
- ``ggx_gen_schlick_ior_s[z, mu, rough]`` (16^3): the mean, over visible normals, of the factor
  ``s`` that blends F0 into 1 in the Principled dielectric Fresnel (``s`` = the real Fresnel
  remapped from [F0, 1] to [0, 1]) at IOR ``ior_from_F0(z^4)``; reflections below the horizon
  count 0.
- ``ggx_gen_schlick_s[z, mu, rough]`` (16^3): the same for Schlick's ``(1 - cos)^e`` with
  ``e = 5 (1 - z) / z`` (z = 0.5 is e = 5, which Cycles reads for the F82 metal).
- ``ggx_glass_E[z, mu, rough]`` (16^3): directional albedo of GGX glass (reflection with the real
  Fresnel F, refraction with 1 - F, colour 1) at IOR ``ior_from_F0(z^4)``, seen from outside;
  ``ggx_glass_inv_E`` the same at 1 / IOR (seen from inside, total reflection included).
- ``ggx_glass_Eavg[z, rough]``, ``ggx_glass_inv_Eavg`` (16 x 16): their cosine-weighted means over mu.
"""

import pathlib

import numpy as np

TABLE_FILE = pathlib.Path(__file__).with_name("principled_tables.npz")
QUADRATURE = 192
EAVG_NODES = 64


def ior_from_f0(f0):
    """Cycles' ``ior_from_F0``: the IOR whose normal-incidence reflectance is f0 (f0 <= 0.99)."""
    root = np.sqrt(np.clip(f0, 0.0, 0.99))
    return (1.0 + root) / (1.0 - root)


def f0_from_ior(ior):
    return ((ior - 1.0) / (ior + 1.0)) ** 2


def fresnel_dielectric(cos_i, eta):
    """Unpolarised Fresnel reflectance of a dielectric interface (1 under total reflection)."""
    g2 = eta * eta - 1.0 + cos_i * cos_i
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - cos_i) / (g + cos_i)
    b = (cos_i * (g + cos_i) - 1.0) / (cos_i * (g - cos_i) + 1.0)
    return np.where(g2 > 0.0, 0.5 * a * a * (1.0 + b * b), 1.0)


def smith_lambda(alpha, cos_v):
    tan2 = np.maximum(1.0 / (cos_v * cos_v) - 1.0, 0.0)
    return 0.5 * (np.sqrt(1.0 + alpha * alpha * tan2) - 1.0)


def _grid(n, lo, hi):
    return np.clip(np.arange(n) / (n - 1), lo, hi)


def _disk_points():
    """Midpoint-rule points of the unit square mapped to the unit disk (area-preserving)."""
    u = (np.arange(QUADRATURE) + 0.5) / QUADRATURE
    u1, u2 = (a.ravel() for a in np.meshgrid(u, u, indexing="ij"))
    r, phi = np.sqrt(u1), 2.0 * np.pi * u2
    return r * np.cos(phi), r * np.sin(phi)


def _visible_normals(alpha, mu, disk):
    """Visible normals of GGX (Heitz 2018) for view cosines ``mu``: (view, normals, Lambda(view)).

    ``alpha`` and ``mu`` broadcast as columns against the disk points (the view in the x-z plane).
    """
    alpha = np.asarray(alpha, np.float64)[..., None]
    mu = np.asarray(mu, np.float64)[..., None]
    wi = np.stack(np.broadcast_arrays(np.sqrt(1.0 - mu * mu), 0.0 * mu, mu))
    stretched = np.stack((alpha * wi[0], alpha * wi[1], wi[2]))
    stretched /= np.linalg.norm(stretched, axis=0)
    # View in the x-z plane (wi.y = 0): T1 = (0, 1, 0) unless the view is normal, T2 = wi_ x T1.
    t1 = np.stack(np.broadcast_arrays(0.0 * mu, 1.0 + 0.0 * mu, 0.0 * mu))
    t2 = np.cross(stretched, t1, axis=0)
    p1, p2 = disk
    s = 0.5 * (1.0 + stretched[2])
    p2 = (1.0 - s) * np.sqrt(1.0 - p1 * p1) + s * p2
    p3 = np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))
    h = p1 * t1 + p2 * t2 + p3 * stretched
    h = np.stack((alpha * h[0], alpha * h[1], np.maximum(0.0, h[2])))
    h /= np.linalg.norm(h, axis=0)
    return wi, h, smith_lambda(alpha, mu)


def _shadowing(alpha, lambda_i, cos_o, valid):
    """G2 / G1 of the height-correlated Smith term, the albedo estimator's weight (0 where not valid)."""
    cos_o = np.where(valid, cos_o, 1.0)
    alpha = np.asarray(alpha, np.float64)[..., None]
    return np.where(valid, (1.0 + lambda_i) / (1.0 + lambda_i + smith_lambda(alpha, cos_o)), 0.0)


def _reflections(alpha, mu, disk):
    """(cos_HI, reflection above the horizon, weight G2 / G1) per visible normal."""
    wi, h, lambda_i = _visible_normals(alpha, mu, disk)
    cos_hi = np.sum(h * wi, axis=0)
    cos_o = 2.0 * cos_hi * h[2] - wi[2]
    above = cos_o > 0.0
    return cos_hi, above, _shadowing(alpha, lambda_i, cos_o, above)


def glass_e(rough, mu, eta, disk):
    """Directional albedo of Cycles' GGX glass (real Fresnel, colour 1) at relative IOR ``eta``.

    Each visible normal reflects with probability F and refracts with 1 - F (``cos_HI`` picks F;
    total reflection is F = 1); a reflection must end above the surface, a refraction below.  Cycles
    treats an IOR within 1e-4 of 1 as a delta refraction of weight 1.
    """
    alpha = rough * rough
    wi, h, lambda_i = _visible_normals(alpha, mu, disk)
    cos_hi = np.sum(h * wi, axis=0)
    f = fresnel_dielectric(np.clip(cos_hi, 0.0, 1.0), eta)
    reflected = 2.0 * cos_hi * h[2] - wi[2]
    sin2_t = (1.0 - cos_hi * cos_hi) / (eta * eta)
    cos_t = np.sqrt(np.maximum(1.0 - sin2_t, 0.0))
    refracted = (cos_hi / eta - cos_t) * h[2] - wi[2] / eta
    reflection = f * _shadowing(alpha, lambda_i, reflected, reflected > 0.0)
    if abs(eta - 1.0) < 1e-4:
        return (reflection + (1.0 - f)).mean(axis=-1)
    return (reflection + (1.0 - f) * _shadowing(alpha, lambda_i, refracted, refracted < 0.0)).mean(axis=-1)


def ggx_e(rough, mu, disk):
    _, _, weight = _reflections(rough * rough, mu, disk)
    return weight.mean(axis=-1)


def table_ggx_e(disk):
    rough, mu = _grid(32, 1e-4, 1.0), _grid(32, 1e-4, 1.0)
    return np.stack([ggx_e(rough, np.full(32, m), disk) for m in mu])


def table_ggx_eavg(disk):
    nodes, weights = np.polynomial.legendre.leggauss(EAVG_NODES)
    mu, weights = 0.5 * (nodes + 1.0), 0.5 * weights
    rough = _grid(32, 1e-4, 1.0)
    return np.array([np.sum(weights * 2.0 * mu * ggx_e(np.full(EAVG_NODES, r), mu, disk)) for r in rough])


def table_gen_schlick(disk, blend):
    """``[z, mu, rough]`` mean of ``blend(cos_HI, z)`` over visible normals (0 below the horizon)."""
    z_axis, mu_axis, rough = _grid(16, 1e-4, 0.99), _grid(16, 1e-4, 1.0), _grid(16, 1e-4, 1.0)
    out = np.empty((16, 16, 16))
    for k, z in enumerate(z_axis):
        for j, mu in enumerate(mu_axis):
            cos_hi, above, _ = _reflections(rough * rough, np.full(16, mu), disk)
            out[k, j] = np.where(above, blend(np.clip(cos_hi, 0.0, 1.0), z), 0.0).mean(axis=-1)
    return np.clip(out, 0.0, 1.0)


def dielectric_blend(cos_hi, z):
    """Cycles' Principled specular Fresnel factor: the real Fresnel remapped from [F0, 1] to [0, 1]."""
    ior = ior_from_f0(z ** 4)
    f0 = f0_from_ior(ior)
    return np.clip((fresnel_dielectric(cos_hi, ior) - f0) / (1.0 - f0), 0.0, 1.0)


def schlick_blend(cos_hi, z):
    return (1.0 - cos_hi) ** (5.0 * (1.0 - z) / z)


def table_glass_e(disk, inverse):
    """``[z, mu, rough]`` glass albedo at IOR ``ior_from_F0(z^4)``, or its inverse (leaving the glass)."""
    z_axis, mu_axis, rough = _grid(16, 1e-4, 0.99), _grid(16, 1e-4, 1.0), _grid(16, 1e-4, 1.0)
    out = np.empty((16, 16, 16))
    for k, z in enumerate(z_axis):
        eta = _glass_eta(z, inverse)
        for j, mu in enumerate(mu_axis):
            out[k, j] = glass_e(rough, np.full(16, mu), eta, disk)
    return out


def table_glass_eavg(disk, inverse):
    """``[z, rough]`` cosine-weighted mean over mu of the glass albedo, 2 int E mu dmu."""
    nodes, weights = np.polynomial.legendre.leggauss(EAVG_NODES)
    mu, weights = 0.5 * (nodes + 1.0), 0.5 * weights
    rough = _grid(16, 1e-4, 1.0)
    out = np.empty((16, 16))
    for k, z in enumerate(_grid(16, 1e-4, 0.99)):
        eta = _glass_eta(z, inverse)
        out[k] = [np.sum(weights * 2.0 * mu * glass_e(np.full(EAVG_NODES, r), mu, eta, disk)) for r in rough]
    return out


def _glass_eta(z, inverse):
    # Cycles computes the IOR in float32: at z = 1e-4 it is exactly 1 (the delta-refraction case).
    ior = float(np.float32(ior_from_f0(np.float32(z) ** 4)))
    return 1.0 / ior if inverse else ior


def compute_tables():
    disk = _disk_points()
    return {"ggx_E": table_ggx_e(disk), "ggx_Eavg": table_ggx_eavg(disk),
            "ggx_gen_schlick_ior_s": table_gen_schlick(disk, dielectric_blend),
            "ggx_gen_schlick_s": table_gen_schlick(disk, schlick_blend),
            "ggx_glass_E": table_glass_e(disk, False), "ggx_glass_Eavg": table_glass_eavg(disk, False),
            "ggx_glass_inv_E": table_glass_e(disk, True), "ggx_glass_inv_Eavg": table_glass_eavg(disk, True)}


def main():
    tables = {name: np.clip(t, 0.0, 1.0).astype(np.float32) for name, t in compute_tables().items()}
    np.savez_compressed(TABLE_FILE, **tables)
    print(f"wrote {TABLE_FILE}: " + ", ".join(f"{k} {v.shape}" for k, v in tables.items()))


if __name__ == "__main__":
    main()
