"""Algorithm pairs as configuration: which two renderers are blended, and which gives the features.

``ALGORITHMS`` is the table of every algorithm a pair may name: the renderer that runs it
(``blender`` = Cycles through bpy, ``mitsuba`` = this trainer's Mitsuba 3 integrators, ``luxcore`` =
``trainer.luxcore``) and the path information its EXR carries:

- ``classes``: full Heckbert classes (``class.<C>`` channels): Mitsuba's tagged ``path`` and ``sppm``;
- ``groups``: coarse first-hit groups (``group.<G>``): Cycles' light-path passes;
- ``none``: LuxCore's bidirectional engines fill no AOVs (measured: BIDIRCPU leaves DIRECT_DIFFUSE
  and the other AOVs at zero), so their files carry the image only.

The features of a pair come from the members that give Heckbert classes (both when both do, their
contributions summed, ``addon/core/features.py``); only when neither does, from the coarse groups of
the members that give them.  A pair with no feature source is refused.

``parse_pair("sppm+lux_bdpt")`` -> ``Pair(a="sppm", b="lux_bdpt")``: A is the first name (weight 1 =
all A).  ``PAPER_PAIRS`` are the paper's (SPPM + BDPT, SPPM + Metropolis BDPT), ``DEFAULT_PAIR`` the
project's Cycles + SPPM.
"""

import dataclasses

RENDERERS = ("blender", "mitsuba", "luxcore")
INFO = ("classes", "groups", "none")

ALGORITHMS = {
    "cycles_path": {"renderer": "blender", "info": "groups", "what": "Cycles path tracing"},
    "cycles_guiding": {"renderer": "blender", "info": "groups",
                       "what": "Cycles path tracing with path guiding"},
    "path": {"renderer": "mitsuba", "info": "classes", "what": "Mitsuba 3 tagged path tracer"},
    "sppm": {"renderer": "mitsuba", "info": "classes",
             "what": "stochastic progressive photon mapping on Mitsuba 3"},
    "lux_bdpt": {"renderer": "luxcore", "info": "none", "what": "LuxCore BIDIRCPU (BDPT)"},
    "lux_mlt": {"renderer": "luxcore", "info": "none",
                "what": "LuxCore BIDIRCPU with the METROPOLIS sampler"},
    "lux_vcm": {"renderer": "luxcore", "info": "none",
                "what": "LuxCore BIDIRVMCPU (BDPT with vertex merging)"},
}
SEPARATOR = "+"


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
        return ALGORITHMS[self.a]["renderer"], ALGORITHMS[self.b]["renderer"]

    def feature_sources(self):
        """The members ("a", "b") whose contributions give the features, and their kind."""
        for kind in ("classes", "groups"):
            members = tuple(key for key in ("a", "b") if ALGORITHMS[getattr(self, key)]["info"] == kind)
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
