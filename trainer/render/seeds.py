"""Seeds derived from a render's seed: one per pass (Mitsuba) or chunk (LuxCore).

Without numpy or a renderer, so that both backends import it without loading the other.
"""


def derived_seed(seed, index, bits=32):
    """A well-mixed ``bits``-bit seed for pass or chunk ``index`` of a render seeded ``seed``
    (LuxCore takes 31-bit seeds, Mitsuba's samplers 32-bit)."""
    return (int(seed) * 0x9E3779B1 + int(index) * 0x85EBCA77 + 1) & ((1 << bits) - 1)
