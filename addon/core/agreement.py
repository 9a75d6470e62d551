"""Do two renders of one scene estimate the same image?  A region-by-region test against their noise.

Both renders of a blend must converge to the same picture; a convention one translation gets wrong
(a dielectric's radiance scaling, a light's visibility) makes them converge to different ones, and
the blend then mixes two pictures.  ``compare`` tests that on the job's own data.

The test.  The image is cut into square regions (``block_size``: 8 px below 128 px, 16 below 512,
else 32; edge regions are smaller).  For each region and channel the means of A and B over the
pixels valid in both differ by ``d``; ``S_A``, ``S_B`` are the variances of those means from each
render's own per-pixel variance of its estimate (``sum(var) / n**2``: pixels are independent).  The
statistic is ``z = d / sqrt(S_A + S_B + floor**2)`` with ``floor = rel_floor x`` the larger mean
(``REL_FLOOR``, or ``SPPM_REL_FLOOR`` for a biased renderer).
A per-pixel variance estimated with ``k`` degrees of freedom (Cycles' two halves: 1; a Mitsuba
render: samples or SPPM iterations - 1) makes ``S_A`` a weighted sum of scaled chi-square
variables; Satterthwaite's approximation gives it ``(sum v)**2 / sum(v**2 / k)`` degrees of freedom,
and the Welch-Satterthwaite combination of both sides gives ``nu``.  Under agreement ``z`` follows
Student's t with ``nu`` degrees of freedom (the region mean is a sum of many independent pixels).
A region disagrees when the two-sided t p-value of a channel is below ``false_alarm / m``, with ``m``
the number of region-channel tests: by Bonferroni's inequality **the probability that a job whose
renders agree reports any disagreement is at most ``false_alarm`` (default 1e-3 per job)**.

Defined results:
- a pixel is *invalid* where a value or variance of either render is NaN, +-Inf or negative; it is
  left out of its region (and counted); a region without any valid pixel is not tested;
- huge finite values (1e30) are computed in float64 and compared like any other;
- a region black in both renders with no variance has ``z = 0`` (agrees); two equal noise-free
  values agree; noise-free values that differ by more than a few ``REL_FLOOR`` disagree;
- the ratio A/B of a region whose B is black is ``None`` (no finite ratio).
"""

import math
from dataclasses import dataclass, field

import numpy as np

FALSE_ALARM = 1e-3
# Noise-free pixels (a light or the world seen directly) still differ by float32 rounding and by
# conventions that agree to 0.05% (docs/conventions.md): this relative spread stands in for noise.
REL_FLOOR = 1e-3
# SPPM is consistent, not unbiased: at a few iterations its radius blurs a caustic's edge, 9% in one
# 8 px region of caustic_sphere at 64x64 and 4 s (12 iterations), z = 4.9.  Against SPPM the floor
# is this bias allowance, so a pair with SPPM detects conventions off by about 10% or more.
SPPM_REL_FLOOR = 0.02
# Rec. 709 luminance, the working space of both renderers: the ratio reported per region.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
# Beyond this many degrees of freedom Student's t tail is the normal one to 1% for |t| < 5 (the
# Bonferroni limits of images up to 1080p); the continued fraction would need thousands of steps.
_NORMAL_DOF = 1e4
_BETA_ITERATIONS = 600


@dataclass
class Region:
    """One disagreeing region: its pixels, luminance ratio A/B and the largest |z| of its channels."""
    x: int
    y: int
    w: int
    h: int
    ratio: float | None
    z: float

    def to_json(self):
        return {"x": self.x, "y": self.y, "w": self.w, "h": self.h, "ratio": self.ratio,
                "z": _finite_or_none(self.z)}


@dataclass
class Agreement:
    """The result of ``compare``: ``agrees`` is False when any region is beyond noise."""
    agrees: bool
    block: int
    false_alarm: float
    p_limit: float
    tests: int
    fraction: float
    ratio: float | None
    invalid_pixels: int
    untested_regions: int
    regions: list = field(default_factory=list)
    region_z: np.ndarray = None  # (rows, cols) largest |z| of each region (0 where untested)

    def to_json(self):
        """The fields ``summary.json`` records (README, "Agreement check")."""
        return {"agrees": self.agrees, "block": self.block, "false_alarm": self.false_alarm,
                "p_limit": self.p_limit, "tests": self.tests, "fraction": self.fraction,
                "ratio": self.ratio, "invalid_pixels": self.invalid_pixels,
                "untested_regions": self.untested_regions,
                "regions": [region.to_json() for region in self.regions]}

    def message(self, a_name="A", b_name="B", bias=None):
        """The warning of a disagreement (None when the renders agree).  ``bias``: what may explain
        it besides a convention, for a consistent but biased renderer (SPPM at few iterations)."""
        if self.agrees:
            return None
        by = f"by {self.ratio:.3g}x" if self.ratio is not None else f"({b_name} is black where {a_name} is not)"
        cause = "an unsupported convention, please report it"
        if bias:
            cause = f"{bias}, or {cause} if it persists with more time"
        return f"{a_name} and {b_name} disagree {by} in {self.fraction:.0%} of the image: {cause}"

    def map(self, shape):
        """(H, W, 3) float map: R = region ratio A/B (1 where it agrees or has none), G = region
        |z|, B = 1 inside disagreeing regions."""
        height, width = shape[:2]
        out = np.zeros((height, width, 3), dtype=np.float32)
        out[..., 0] = 1.0
        rows, cols = _starts(height, self.block), _starts(width, self.block)
        out[..., 1] = np.repeat(np.repeat(self.region_z, np.diff(rows), 0), np.diff(cols), 1)
        for region in self.regions:
            window = np.s_[region.y:region.y + region.h, region.x:region.x + region.w]
            out[window + (0,)] = region.ratio if region.ratio is not None else np.inf
            out[window + (2,)] = 1.0
        return out


def block_size(height, width):
    """Region edge in pixels: small images need small regions to have regions at all."""
    side = min(height, width)
    return 8 if side < 128 else 16 if side < 512 else 32


def compare(a, var_a, dof_a, b, var_b, dof_b, false_alarm=FALSE_ALARM, block=None, rel_floor=REL_FLOOR):
    """Test two (H, W, 3) renders with their (H, W, 3) per-pixel variances of the estimate.

    ``dof_a`` / ``dof_b``: degrees of freedom of each per-pixel variance estimate (``math.inf``
    for a known variance).  Returns an ``Agreement``.
    """
    a, var_a, b, var_b = (_real(x) for x in (a, var_a, b, var_b))
    if not (a.shape == var_a.shape == b.shape == var_b.shape and a.ndim == 3 and a.shape[-1] == 3):
        raise ValueError(f"compare needs four (H, W, 3) arrays of one shape, got {a.shape}, {var_a.shape}, "
                         f"{b.shape}, {var_b.shape}")
    if not (dof_a > 0 and dof_b > 0):
        raise ValueError(f"degrees of freedom must be positive, got {dof_a} and {dof_b}")
    if not 0 < false_alarm < 1:
        raise ValueError(f"false_alarm must be a probability in (0, 1), got {false_alarm}")
    if not rel_floor >= 0:
        raise ValueError(f"rel_floor must be a non-negative fraction of the region mean, got {rel_floor}")
    height, width = a.shape[:2]
    block = block or block_size(height, width)
    with np.errstate(invalid="ignore", over="ignore"):
        valid = np.all([np.isfinite(x).all(-1) & (x >= 0).all(-1) for x in (a, var_a, b, var_b)], axis=0)
    a, var_a, b, var_b = (np.where(valid[..., None], x, x.dtype.type(0)) for x in (a, var_a, b, var_b))
    sums = {name: _region_sums(x, block) for name, x in
            (("a", a), ("b", b), ("va", var_a), ("vb", var_b),
             ("va2", np.square(var_a, dtype=np.float64)), ("vb2", np.square(var_b, dtype=np.float64)))}
    count = _region_sums(valid[..., None].astype(np.float64), block)[..., 0]
    tested = count > 0
    n = np.maximum(count, 1.0)[..., None]
    z, p = _region_test(sums, n, dof_a, dof_b, rel_floor)
    tests = int(tested.sum()) * 3
    p_limit = false_alarm / max(tests, 1)
    alarm = tested & (p < p_limit).any(-1)
    region_z = np.where(tested, np.abs(z).max(-1), 0.0)
    return _result(sums, count, alarm, region_z, block, (height, width), false_alarm, p_limit, tests,
                   int((~valid).sum()), int((~tested).sum()))


def _starts(length, block):
    return np.append(np.arange(0, length, block), length)


def _real(x):
    """float32 stays float32 (its sums and squares are taken in float64: at 1920x1080 converting the
    four arrays first took 1.3 s of the job's 1.8 s check), anything else becomes float64."""
    x = np.asarray(x)
    return x if x.dtype == np.float32 else x.astype(np.float64)


def _region_sums(image, block):
    """(rows, cols, C) float64 sums over regions of an (H, W, C) array; edge regions are partial."""
    rows, cols = _starts(image.shape[0], block)[:-1], _starts(image.shape[1], block)[:-1]
    return np.add.reduceat(np.add.reduceat(image, rows, axis=0, dtype=np.float64), cols, axis=1)


def _region_test(sums, n, dof_a, dof_b, rel_floor):
    """(z, two-sided p) of every region and channel."""
    mean_a, mean_b = sums["a"] / n, sums["b"] / n
    s_a, s_b = sums["va"] / n ** 2, sums["vb"] / n ** 2
    floor2 = (rel_floor * np.maximum(mean_a, mean_b)) ** 2
    spread2 = s_a + s_b + floor2
    with np.errstate(divide="ignore", invalid="ignore"):
        # Satterthwaite: each side's region variance has (sum v)^2 / sum(v^2 / k) degrees of freedom;
        # its square over those dof is its contribution to the combined estimate's variance.
        shares = sum(np.where(v2 > 0, s * s / (v ** 2 / v2 * dof), 0.0)
                     for s, v, v2, dof in ((s_a, sums["va"], sums["va2"], dof_a),
                                           (s_b, sums["vb"], sums["vb2"], dof_b)))
        nu = np.where(shares > 0, spread2 ** 2 / shares, np.inf)
        difference = mean_a - mean_b
        z = np.where(spread2 > 0, difference / np.sqrt(spread2), np.where(difference == 0, 0.0, np.inf))
    return z, t_two_sided(z, nu)


def _result(sums, count, alarm, region_z, block, shape, false_alarm, p_limit, tests, invalid, untested):
    height, width = shape
    lum_a, lum_b = sums["a"] @ LUMINANCE, sums["b"] @ LUMINANCE
    regions = []
    for row, col in zip(*np.nonzero(alarm)):
        y, x = int(row) * block, int(col) * block
        regions.append(Region(x, y, min(block, width - x), min(block, height - y),
                              _ratio(lum_a[row, col], lum_b[row, col]), float(region_z[row, col])))
    pixels = sum(r.w * r.h for r in regions)
    return Agreement(
        agrees=not regions, block=block, false_alarm=false_alarm, p_limit=p_limit, tests=tests,
        fraction=pixels / (height * width), ratio=_ratio(lum_a[alarm].sum(), lum_b[alarm].sum()) if regions else None,
        invalid_pixels=invalid, untested_regions=untested, regions=regions, region_z=region_z)


def _ratio(a, b):
    return float(a / b) if b > 0 and np.isfinite(a / b) else None


def _finite_or_none(value):
    return float(value) if np.isfinite(value) else None


# ---- Student's t tail ----------------------------------------------------------------------------

def t_two_sided(t, nu):
    """P(|T| >= |t|) for Student's t with ``nu`` degrees of freedom (arrays broadcast; nu may be inf).

    ``I_x(nu/2, 1/2)`` at ``x = nu / (nu + t^2)``, the regularized incomplete beta function, by its
    continued fraction; the normal tail beyond ``_NORMAL_DOF``.  Infinite |t| gives 0, t = 0 gives 1.
    """
    t, nu = np.broadcast_arrays(np.abs(np.asarray(t, dtype=np.float64)), np.asarray(nu, dtype=np.float64))
    p = np.ones(t.shape)
    normal = nu >= _NORMAL_DOF
    p[normal] = np.vectorize(math.erfc, otypes=[float])(t[normal] / math.sqrt(2)) if normal.any() else p[normal]
    student = ~normal & (t > 0)
    if student.any():
        n, tt = nu[student], t[student]
        with np.errstate(over="ignore", invalid="ignore"):
            x = np.where(np.isinf(tt), 0.0, n / (n + tt * tt))
        p[student] = incomplete_beta(x, n / 2, 0.5)
    p[np.isinf(t)] = 0.0
    return p


def incomplete_beta(x, a, b):
    """The regularized incomplete beta function I_x(a, b) of arrays, 0 <= x <= 1, a, b > 0."""
    x, a, b = (np.asarray(v, dtype=np.float64) for v in np.broadcast_arrays(x, a, b))
    # The continued fraction converges fast below the mean (a+1)/(a+b+2); above it, use
    # I_x(a, b) = 1 - I_{1-x}(b, a).
    flip = x > (a + 1) / (a + b + 2)
    xs, as_, bs = np.where(flip, 1 - x, x), np.where(flip, b, a), np.where(flip, a, b)
    lgamma = np.vectorize(math.lgamma, otypes=[float])
    with np.errstate(divide="ignore"):
        log_front = lgamma(as_ + bs) - lgamma(as_) - lgamma(bs) + as_ * np.log(xs) + bs * np.log1p(-xs)
    value = np.exp(log_front) * _beta_fraction(xs, as_, bs) / as_
    return np.clip(np.where(flip, 1 - value, value), 0.0, 1.0)


def _beta_fraction(x, a, b):
    """The continued fraction of I_x(a, b) by the modified Lentz method, elementwise."""
    tiny = 1e-300
    c = np.ones_like(x)
    d = 1 - (a + b) * x / (a + 1)
    d = 1 / np.where(np.abs(d) < tiny, tiny, d)
    h = d.copy()
    for m in range(1, _BETA_ITERATIONS + 1):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1 + numerator * d
            d = 1 / np.where(np.abs(d) < tiny, tiny, d)
            c = 1 + numerator / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            step = c * d
            h = h * step
        if np.all(np.abs(step - 1) < 1e-14):
            break
    return h
