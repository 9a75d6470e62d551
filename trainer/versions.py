"""What each algorithm renders, versioned: resumed training sets re-render what a fix changed.

Bump an algorithm's number in the same commit as any change that alters its images in
expectation (a bias fix, a new convention in the scene loader that it uses).  Renders record it
as the EXR header attribute ``algorithm_version``; ``trainer.jobs.complete_render`` keeps an
existing render only when it matches.  No import of a renderer here: the LuxCore child process
imports this module too, and must not load Mitsuba.
"""

ALGORITHM_VERSIONS = {
    "path": 2,      # 2: Cycles' dielectric convention (no 1/eta^2 per refraction)
    "sppm": 3,      # 2: envmap photon origins on the disk perpendicular to the world direction
                    # 3: Cycles' dielectric convention (eye paths and photons)
    "lux_bdpt": 1,
    "lux_mlt": 1,
    "lux_vcm": 1,
}


def algorithm_version(name):
    """The version of ``name``, or None for algorithms rendered outside the trainer (Cycles)."""
    return ALGORITHM_VERSIONS.get(name)
