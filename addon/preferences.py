"""Add-on preferences: which Python runs the service, where the trainer lives, where work goes.

Defaults suit a checkout of the repository: the interpreter of its ``.venv`` when there is one (it
has Mitsuba, scikit-learn, ...), the repository itself as the folder that holds ``trainer/``, and a
``autoblend-work`` folder in the system's temporary directory.  An installed extension lives outside
the repository, so there the user points both paths at a checkout.
"""

import pathlib
import sys
import tempfile

import bpy

ADDON_DIR = pathlib.Path(__file__).resolve().parent
# The bundled model of each algorithm pair of the panel (properties.ALGORITHM_PAIRS), in addon/models/.
BUNDLED_MODELS = {"PATH_SPPM": "default.npz", "PATH_PATH": "cycles_path_path.npz",
                  "GUIDING_SPPM": "cycles_guiding_sppm.npz"}
BUNDLED_MODEL = ADDON_DIR / "models" / BUNDLED_MODELS["PATH_SPPM"]


def default_model(preferred, pair):
    """The model file of the "Default model" choice for the algorithm pair ``pair``: the
    preferences' Default model when one is set, else the pair's bundled model (a preference left
    at the bundled Cycles + SPPM model, the old default, counts as unset)."""
    if preferred and pathlib.Path(preferred).resolve() != BUNDLED_MODEL:
        return str(preferred)
    return str(ADDON_DIR / "models" / BUNDLED_MODELS[pair])


def default_project_root():
    """The repository when the add-on runs from a checkout (``<repo>/addon``), else empty."""
    root = ADDON_DIR.parent
    return str(root) if (root / "trainer" / "__init__.py").is_file() else ""


def default_interpreter():
    """The repository's ``.venv`` Python if it exists, else the Python running Blender."""
    root = default_project_root()
    for relative in ("bin/python", "Scripts/python.exe"):
        candidate = pathlib.Path(root) / ".venv" / relative
        if root and candidate.is_file():
            return str(candidate)
    return sys.executable


def default_workdir():
    return str(pathlib.Path(tempfile.gettempdir()) / "autoblend-work")


class AutoblendPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    interpreter: bpy.props.StringProperty(
        name="Service interpreter", subtype="FILE_PATH", default=default_interpreter(),
        description="Python that runs the training service (needs the trainer's requirements)")
    project_root: bpy.props.StringProperty(
        name="Service project folder", subtype="DIR_PATH", default=default_project_root(),
        description="Folder that contains the trainer package (a checkout of the Auto-blend repository)")
    workdir: bpy.props.StringProperty(
        name="Working directory", subtype="DIR_PATH", default=default_workdir(),
        description="Renders, datasets, models and the service's job table go here")
    default_model: bpy.props.StringProperty(
        name="Default model", subtype="FILE_PATH", default="",
        description="Model used when a scene asks for the default one (empty: the bundled model of "
                    "the scene's algorithm pair)")

    def draw(self, context):
        layout = self.layout
        for name in ("interpreter", "project_root", "workdir", "default_model"):
            layout.prop(self, name)


class Settings:
    """The preference values as plain attributes: the add-on's own when enabled, else defaults.

    Registering the module without enabling it as an add-on (tests, ``batch.py``) has no
    preferences entry; the defaults then apply, which keeps every caller on one code path.
    """

    def __init__(self, interpreter, project_root, workdir, default_model):
        self.interpreter = interpreter
        self.project_root = project_root
        self.workdir = workdir
        self.default_model = default_model


def settings(context):
    addon = context.preferences.addons.get(__package__)
    if addon is not None and addon.preferences is not None:
        prefs = addon.preferences
        return Settings(bpy.path.abspath(prefs.interpreter), bpy.path.abspath(prefs.project_root),
                        bpy.path.abspath(prefs.workdir), bpy.path.abspath(prefs.default_model))
    return Settings(default_interpreter(), default_project_root(), default_workdir(), "")


classes = (AutoblendPreferences,)

register, unregister = bpy.utils.register_classes_factory(classes)
