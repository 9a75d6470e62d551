"""The only table of rendering algorithms, and algorithm pairs as configuration.

Each ``Algorithm`` names the renderer that runs it (``blender`` = Cycles through bpy, ``mitsuba`` =
this trainer's Mitsuba 3 integrators, ``luxcore`` = ``trainer.render.luxcore``), the path
information its EXR carries, what it is, its version, and how the trainer runs it:

- ``info``: ``classes`` = full Heckbert classes (``class.<C>`` channels, the tagged ``path`` and
  ``sppm``); ``groups`` = coarse first-hit groups (``group.<G>``, Cycles' light-path passes);
  ``none`` = LuxCore's bidirectional engines fill no AOVs (measured: BIDIRCPU leaves DIRECT_DIFFUSE
  and the other AOVs at zero), so their files carry the image only.
- ``version``: what the algorithm renders, versioned, so that resumed training sets re-render what
  a fix changed.  Bump it in the same commit as any change that alters its images in expectation
  (a bias fix, a new convention in the scene loader that it uses).  Renders record it as the EXR
  header attribute ``algorithm_version``; ``trainer.data.assemble.complete_render`` keeps an
  existing render only when it matches.  None for renders made outside the trainer (Cycles).
- ``implementation``: the Mitsuba integrator class (``module:Class``, imported on use);
  ``settings``: the LuxCore engine properties (docs/luxcore.md).

The features of a pair come from the members that give Heckbert classes (both when both do, their
contributions summed, ``addon/core/features.py``); only when neither does, from the coarse groups of
the members that give them.  A pair with no feature source is refused.  ``parse_pair("sppm+lux_bdpt")``
-> ``Pair(a="sppm", b="lux_bdpt")``: A is the first name (weight 1 = all A).  ``PAPER_PAIRS`` are the
paper's (SPPM + BDPT, SPPM + Metropolis BDPT), ``DEFAULT_PAIR`` the project's Cycles + SPPM.

No import of a renderer here: the LuxCore child process imports this module too, and must not
load Mitsuba.
"""

import dataclasses

RENDERERS = ("blender", "mitsuba", "luxcore")
INFO = ("classes", "groups", "none")


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    renderer: str
    info: str
    what: str
    version: int = None
    implementation: str = None
    settings: dict = dataclasses.field(default_factory=dict)


_SOBOL = {"sampler.type": "SOBOL"}
ALGORITHMS = {algorithm.name: algorithm for algorithm in (
    Algorithm("cycles_path", "blender", "groups", "Cycles path tracing"),
    Algorithm("cycles_guiding", "blender", "groups", "Cycles path tracing with path guiding"),
    # path 2: Cycles' dielectric convention (no 1/eta^2 per refraction)
    #      3: Cycles' rough Glossy / Glass (autoblend_microfacet), spot blend, thin lens
    Algorithm("path", "mitsuba", "classes", "Mitsuba 3 tagged path tracer", 3,
              "trainer.render.mitsuba.tagged_path:TaggedPath"),
    # sppm 2: envmap photon origins on the disk perpendicular to the world direction;
    #      3: Cycles' dielectric convention (eye paths and photons)
    #      4: initial radius at most 1.5 pixel footprints (binds above ~250x250 pixels)
    #      5: Cycles' rough Glossy / Glass (autoblend_microfacet), spot blend, thin lens
    Algorithm("sppm", "mitsuba", "classes", "stochastic progressive photon mapping on Mitsuba 3", 5,
              "trainer.render.mitsuba.sppm:SPPM"),
    Algorithm("lux_bdpt", "luxcore", "none", "LuxCore BIDIRCPU (BDPT)", 1,
              settings={"renderengine.type": "BIDIRCPU", **_SOBOL}),
    Algorithm("lux_mlt", "luxcore", "none", "LuxCore BIDIRCPU with the METROPOLIS sampler", 1,
              settings={"renderengine.type": "BIDIRCPU", "sampler.type": "METROPOLIS"}),
    # BIDIRVMCPU runs in passes of bidirvm.lightpath.count light paths and as many eye paths per
    # thread, one SOBOL sampler per path, and checks for a halt only between passes: LuxCore's
    # minimum, 1024, keeps a pass short.  Every sampler of a pass takes the same offset inside
    # its own bucket of sampler.sobol.bucketsize pixels, so with the default 16 a pass sees one
    # pixel in 16 and a short chunk leaves most pixels with no eye sample (black, not noisy):
    # buckets of one pixel spread every pass over the image.  The merge radius is LuxCore's
    # default, 0.003 of the scene's bounding-sphere radius (docs/luxcore.md: what larger ones do).
    Algorithm("lux_vcm", "luxcore", "none", "LuxCore BIDIRVMCPU (BDPT with vertex merging)", 1,
              settings={"renderengine.type": "BIDIRVMCPU", **_SOBOL, "sampler.sobol.bucketsize": 1,
                        "bidirvm.lightpath.count": 1024, "bidirvm.startradius.scale": 0.003,
                        "bidirvm.alpha": 0.95}),
)}
SEPARATOR = "+"


def names(renderer=None):
    """The algorithm names, in table order; only ``renderer``'s when given."""
    return tuple(name for name, algorithm in ALGORITHMS.items() if renderer in (None, algorithm.renderer))


def algorithm_version(name):
    """The version of ``name``, or None for algorithms rendered outside the trainer (Cycles)."""
    algorithm = ALGORITHMS.get(name)
    return None if algorithm is None else algorithm.version


class PairError(ValueError):
    """A pair string or pair that cannot be used; the message names it."""


@dataclasses.dataclass(frozen=True)
class Pair:
    a: str
    b: str

    @property
    def name(self):
        return f"{self.a}{SEPARATOR}{self.b}"

    def renderers(self):
        """(renderer of A, renderer of B)."""
        return ALGORITHMS[self.a].renderer, ALGORITHMS[self.b].renderer

    def feature_sources(self):
        """The members ("a", "b") whose contributions give the features, and their kind."""
        for kind in ("classes", "groups"):
            members = tuple(key for key in ("a", "b") if ALGORITHMS[getattr(self, key)].info == kind)
            if members:
                return members, kind
        raise PairError(f"pair {self.name!r}: neither {self.a!r} nor {self.b!r} gives path classes or "
                        f"groups, so there are no features to learn from")


def parse_pair(text):
    """``"a+b"`` -> Pair; unknown names, a repeated name or no feature source are errors."""
    parts = str(text).split(SEPARATOR)
    if len(parts) != 2 or not all(parts):
        raise PairError(f"pair {text!r}: expected two algorithm names joined by {SEPARATOR!r}, "
                        f"e.g. 'sppm+lux_bdpt'")
    unknown = [p for p in parts if p not in ALGORITHMS]
    if unknown:
        raise PairError(f"pair {text!r}: unknown algorithm(s) {', '.join(unknown)}; known: "
                        f"{', '.join(ALGORITHMS)}")
    if parts[0] == parts[1]:
        raise PairError(f"pair {text!r}: blending an algorithm with itself")
    pair = Pair(*parts)
    pair.feature_sources()
    return pair


PAPER_PAIRS = (parse_pair("sppm+lux_bdpt"), parse_pair("sppm+lux_mlt"))
DEFAULT_PAIR = parse_pair("cycles_path+sppm")
