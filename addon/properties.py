"""``scene.autoblend``: the per-scene settings and the status of the running job.

Every enum item has an explicit integer index so that .blend files keep their choice when an item
is renamed or reordered.
"""

import os

import bpy

# key -> (label, description, index, Cycles path guiding, integrator of the service render, the pair's
# name in trainer/algorithms.py)
ALGORITHM_PAIRS = {
    "PATH_SPPM": ("Cycles path + Mitsuba SPPM", "Cycles path tracing blended with Mitsuba SPPM", 0,
                  False, "sppm", "cycles_path+sppm"),
    "PATH_PATH": ("Cycles path + Mitsuba path", "Cycles path tracing blended with Mitsuba path tracing",
                  1, False, "path", "cycles_path+path"),
    "GUIDING_SPPM": ("Cycles guiding + SPPM", "Cycles with path guiding blended with Mitsuba SPPM", 2,
                     True, "sppm", "cycles_guiding+sppm"),
}
DEFAULT_PAIR = "PATH_SPPM"
MODEL_SOURCES = (
    ("DEFAULT", "Default model", "The model set in the add-on preferences, else the bundled model of the "
                                 "algorithm pair", 0),
    ("FILE", "Model file", "A model file trained with Train model", 1),
)
# The name a training set, and so a model's metadata["algorithms"], gives an algorithm when it is not
# the algorithm's own (trainer/data/trainset.py FILE_NAMES; tests/test_model_pair.py keeps them equal).
_RECORDED_NAMES = {"cycles_path": "cycles"}


def pair_settings(key):
    """(Cycles guiding, service integrator) of an algorithm pair key."""
    _check_pair(key)
    return ALGORITHM_PAIRS[key][3:5]


def trainer_pair(key):
    """The pair's name in trainer/algorithms.py (``python -m trainer trainset --pair``)."""
    _check_pair(key)
    return ALGORITHM_PAIRS[key][5]


def pair_label(key):
    _check_pair(key)
    return ALGORITHM_PAIRS[key][0]


def recorded_algorithms(key):
    """``{"a": name, "b": name}`` as a model trained for the pair records it in ``metadata["algorithms"]``."""
    a, b = trainer_pair(key).split("+")
    return {"a": _RECORDED_NAMES.get(a, a), "b": _RECORDED_NAMES.get(b, b)}


def _check_pair(key):
    if key not in ALGORITHM_PAIRS:
        raise ValueError(f"unknown algorithm pair {key!r}; known: {', '.join(ALGORITHM_PAIRS)}")


WORK_MODES = [
    ("TIME", "Equal time", "Each algorithm renders for the time budget (the comparison the blend is for)", 0),
    ("SAMPLES", "Fixed samples", "Each algorithm renders a fixed amount of work: the same images on any "
                                 "machine, however busy (to reproduce a result); Render and blend only", 1),
]


class AutoblendSceneProperties(bpy.types.PropertyGroup):
    work_mode: bpy.props.EnumProperty(name="Work", items=WORK_MODES, default="TIME")
    samples: bpy.props.IntProperty(
        name="Samples", description="Samples per pixel for Cycles and the Mitsuba path tracer, iterations "
                                    "for SPPM (Fixed samples)", default=64, min=2, soft_max=4096)
    time_budget: bpy.props.FloatProperty(
        name="Time budget", description="Seconds of rendering for each of the two algorithms",
        default=10.0, min=0.1, soft_max=600.0, unit="TIME_ABSOLUTE")
    algorithms: bpy.props.EnumProperty(
        name="Algorithms", description="Algorithm A (Cycles) and algorithm B (Mitsuba) to blend",
        items=[(key, label, desc, index) for key, (label, desc, index, *_) in ALGORITHM_PAIRS.items()],
        default=DEFAULT_PAIR)
    model_source: bpy.props.EnumProperty(name="Model", items=MODEL_SOURCES, default="DEFAULT")
    model_path: bpy.props.StringProperty(name="Model file", subtype="FILE_PATH")
    dataset_dir: bpy.props.StringProperty(
        name="Training set", subtype="DIR_PATH",
        description="Dataset folder (empty: 'dataset' in the working directory)")
    status: bpy.props.StringProperty(name="Status", default="Idle")
    progress: bpy.props.FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    # The process id of the Blender running the job: a flag saved in a .blend by a Blender that
    # then quit is not "running" for the next one.
    running_in: bpy.props.IntProperty(name="Running in process", default=0)
    cancel_requested: bpy.props.BoolProperty(name="Cancel requested", default=False)
    last_weights: bpy.props.StringProperty(name="Last weight map", subtype="FILE_PATH")
    check_agreement: bpy.props.BoolProperty(
        name="Check agreement", default=True,
        description="After rendering, test that Cycles and Mitsuba agree within their noise, region by "
                    "region, and warn where they do not (README, Agreement check)")
    # The last blend's warnings (disagreement, missed budgets) and its budget figures, one per line,
    # copied from its summary.json for the panel.
    last_warnings: bpy.props.StringProperty(name="Last warnings")
    last_budgets: bpy.props.StringProperty(name="Last budgets")


def is_running(props):
    return props.running_in == os.getpid()


classes = (AutoblendSceneProperties,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.autoblend = bpy.props.PointerProperty(type=AutoblendSceneProperties)


def unregister():
    del bpy.types.Scene.autoblend
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
