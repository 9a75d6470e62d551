"""Blender's Add Shader as a Mitsuba 3 BSDF plugin (``autoblend_add``): the sum of two BSDFs.

Cycles' SVM compiler gives both inputs of an Add Shader the weight of the node itself
(``generate_multi_closure``): the closures are summed, nothing is normalised, so the sum may
reflect more than it receives (two diffuse BSDFs of albedo 0.6 make one of 1.2).  Mitsuba has
no additive BSDF (``blendbsdf`` weights its two children by 1 - w and w), hence this plugin:

- ``eval`` = ``eval_0 + eval_1`` (cosine included, as Mitsuba's ``eval``); the transport mode of
  the context reaches the children unchanged (camera paths and photons, ``scene.py``);
- sampling picks a child with the fixed probability ``P_FIRST`` = 1/2 (no albedo estimate of an
  arbitrary child is at hand, and the package's layers are of comparable weight), then
  - a non-delta sampled lobe: ``pdf`` is the one-sample mixture
    ``P_FIRST pdf_0 + (1 - P_FIRST) pdf_1`` of the direction, the same as ``pdf()``, and the weight
    ``(eval_0 + eval_1) / pdf`` (``eval`` / ``pdf``, what the tagged path tracer's MIS assumes);
  - a delta lobe (whose ``eval`` and ``pdf`` are 0 away from the sampled direction): the child's
    weight divided by the probability of picking that child, ``pdf`` the child's times it; in
    expectation this is the sum of the two children's weights.
- flags: the union of the children's; components: the first child's, then the second's.

Heckbert letters: the sampled lobe decides (``sampled_type`` is the child's), and next-event
estimation and SPPM's gathering use ``eval``.  The scene package lets an ``add`` (like a ``mix``)
hold two all-delta or two non-delta layers only: SPPM gathers at the first vertex with a
non-delta lobe and would lose the delta lobes of a mixed one (``trainer/render/mitsuba/sppm.py``).
Limitations: ``ctx.component`` and ``ctx.type_mask`` are passed to both children as they are.
"""

import drjit as dr
import mitsuba as mi

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)

P_FIRST = 0.5  # probability of sampling ``bsdf_0``


class AddBSDF(mi.BSDF):
    """Plugin ``autoblend_add``: ``bsdf_0 + bsdf_1`` (Blender's Add Shader).

    | parameter | type | meaning | default |
    |---|---|---|---|
    | ``bsdf_0`` | BSDF | the Add Shader's first input | required |
    | ``bsdf_1`` | BSDF | its second input | required |
    """

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        children = [props.get(name, None) for name in ("bsdf_0", "bsdf_1")]
        if not all(isinstance(child, mi.BSDF) for child in children):
            raise ValueError(f"autoblend_add {self.id()!r}: needs two BSDFs, bsdf_0 and bsdf_1")
        self.bsdf_0, self.bsdf_1 = children
        self.m_components = [child.flags(i) for child in children for i in range(child.component_count())]
        self.m_flags = self.bsdf_0.flags() | self.bsdf_1.flags()

    def eval(self, ctx, si, wo, active=True):
        return self.bsdf_0.eval(ctx, si, wo, active) + self.bsdf_1.eval(ctx, si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        return P_FIRST * self.bsdf_0.pdf(ctx, si, wo, active) + (1.0 - P_FIRST) * self.bsdf_1.pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        value_0, pdf_0 = self.bsdf_0.eval_pdf(ctx, si, wo, active)
        value_1, pdf_1 = self.bsdf_1.eval_pdf(ctx, si, wo, active)
        return value_0 + value_1, P_FIRST * pdf_0 + (1.0 - P_FIRST) * pdf_1

    def sample(self, ctx, si, sample1, sample2, active=True):
        # ---- pick a child, reusing sample1 rescaled to [0, 1) ----
        second = sample1 >= P_FIRST
        rescaled = dr.select(second, (sample1 - P_FIRST) / (1.0 - P_FIRST), sample1 / P_FIRST)
        bs_0, weight_0 = self.bsdf_0.sample(ctx, si, rescaled, sample2, active & ~second)
        bs_1, weight_1 = self.bsdf_1.sample(ctx, si, rescaled, sample2, active & second)
        bs = dr.select(second, bs_1, bs_0)
        bs.sampled_component += dr.select(second, mi.UInt32(self.bsdf_0.component_count()), 0)
        picked = dr.select(second, 1.0 - P_FIRST, P_FIRST)
        sampled = active & (bs.pdf > 0.0)
        # ---- delta lobe: the child's estimate over the chance of picking it ----
        delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        child = dr.select(second, weight_1, weight_0) / picked
        # ---- non-delta lobe: the sum over the mixture density ----
        value, pdf = self.eval_pdf(ctx, si, bs.wo, sampled & ~delta)
        smooth = sampled & ~delta & (pdf > 0.0)
        bs.pdf = dr.select(delta, bs.pdf * picked, dr.select(smooth, pdf, 0.0))
        weight = dr.select(delta, child, value / dr.select(smooth, pdf, 1.0))
        return bs, dr.select(sampled & (delta | smooth), weight, 0.0)

    def traverse(self, callback):
        callback.put("bsdf_0", self.bsdf_0, mi.ParamFlags.NonDifferentiable)
        callback.put("bsdf_1", self.bsdf_1, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return f"AddBSDF[bsdf_0={self.bsdf_0}, bsdf_1={self.bsdf_1}]"


mi.register_bsdf("autoblend_add", lambda props: AddBSDF(props))
