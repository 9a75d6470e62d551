"""Operators of the Auto-blend panel: Render and blend, Add to training set, Train model, Show
weights, Cancel.

The three long jobs run as modal operators driven by a window timer: each timer event advances the
job by one step (``pipeline.StepRunner.tick``), so the UI stays live while the service renders or
trains; only the Cycles render blocks, for its time budget.  Without a window (``blender -b``) the
same job runs to the end in ``execute``.  Each invocation owns its ``JobSession``: the service it
started and the step generator live on the operator instance, never in module globals; the scene's
``autoblend.status`` / ``progress`` / ``cancel_requested`` are what the panel and Cancel see.
"""

import os
import pathlib
import time

import bpy

from . import pipeline, preferences, service_client
from .core.eta import RemainingTime, format_remaining
from .preferences import settings
from .properties import is_running

_TIMER_S = 0.25


class JobSession:
    """One job: start the service, run the steps, stop the service, report on ``scene.autoblend``.

    ``make_steps(client)`` builds the job's step generator once the service is up.  ``tick`` is
    what a timer event calls; ``run`` drives it to the end.  ``state`` is RUNNING, FINISHED,
    CANCELLED or FAILED and ``message`` says why.
    """

    def __init__(self, scene, prefs, make_steps, label):
        self.scene = scene
        self.prefs = prefs
        self.make_steps = make_steps
        self.label = label
        self.state, self.message, self.result = "RUNNING", "", None
        props = scene.autoblend
        props.cancel_requested = False
        props.running_in = os.getpid()
        self.remaining = RemainingTime(start_s=time.monotonic())
        self.runner = pipeline.StepRunner(self._steps(), self._progress, lambda: props.cancel_requested)

    def _steps(self):
        process = service_client.launch(self.prefs.interpreter, self.prefs.project_root, self.prefs.workdir)
        try:
            yield pipeline.Step(0.0, "starting the service", False)
            for _ in process.ready_steps():
                yield pipeline.Step(0.0, "waiting for the service", True)
            return (yield from self.make_steps(process.client))
        finally:
            process.stop()

    def _progress(self, fraction, message):
        props = self.scene.autoblend
        left = format_remaining(self.remaining.update(time.monotonic(), fraction))
        props.progress, props.status = fraction, f"{self.label}: {message} ({left})"
        wm = bpy.context.window_manager
        if wm is not None and bpy.context.window is not None:
            wm.progress_update(int(fraction * 100))

    def tick(self):
        """Advance one step; return the state."""
        try:
            if self.runner.tick():
                self._end("FINISHED", f"{self.label}: done")
        except pipeline.Cancelled as err:
            self._end("CANCELLED", f"{self.label}: {err}")
        except (pipeline.PipelineError, service_client.ServiceError) as err:
            self._end("FAILED", f"{self.label} failed: {err}")
        except Exception as err:  # noqa: BLE001 - a modal operator must end and say why, whatever broke
            self._end("FAILED", f"{self.label} failed: {type(err).__name__}: {err}")
        return self.state

    def run(self, poll_s=_TIMER_S):
        while self.tick() == "RUNNING":
            if self.runner.step.waiting:
                time.sleep(poll_s)
        return self.state

    def _end(self, state, message):
        self.state, self.message, self.result = state, message, self.runner.result
        props = self.scene.autoblend
        props.running_in, props.cancel_requested, props.status = 0, False, message
        if state == "FINISHED":
            props.progress = 1.0


class _JobOperator:
    """Shared modal/execute machinery; subclasses say how to build their steps."""

    bl_options = {"REGISTER"}
    label = ""

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not is_running(context.scene.autoblend)

    def session(self, context):
        prefs = settings(context)
        make_steps = self.make_steps(context, prefs)  # fail fast, before any service starts
        return JobSession(context.scene, prefs, make_steps, self.label)

    def execute(self, context):
        try:
            session = self.session(context)
        except (pipeline.PipelineError, ValueError) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        session.run()
        return self._finish(context, session)

    def invoke(self, context, event):
        if context.window is None or bpy.app.background:
            return self.execute(context)
        try:
            self._session = self.session(context)
        except (pipeline.PipelineError, ValueError) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(_TIMER_S, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            context.scene.autoblend.cancel_requested = True
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._session.tick() == "RUNNING":
            _redraw_properties(context)
            return {"RUNNING_MODAL"}
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        _redraw_properties(context)
        return self._finish(context, self._session)

    def _finish(self, context, session):
        if session.state == "FINISHED":
            self.on_result(context, session.result)
            self.report({"INFO"}, session.message)
            return {"FINISHED"}
        self.report({"WARNING"} if session.state == "CANCELLED" else {"ERROR"}, session.message)
        return {"CANCELLED"}

    def on_result(self, context, result):
        pass


def _redraw_properties(context):
    screen = context.screen
    for area in screen.areas if screen is not None else ():
        if area.type == "PROPERTIES":
            area.tag_redraw()


def _scene_folder(prefs, scene, kind):
    return pathlib.Path(prefs.workdir) / kind / pipeline.scene_key(scene)


def _dataset_dir(prefs, props):
    return pathlib.Path(bpy.path.abspath(props.dataset_dir)) if props.dataset_dir else \
        pathlib.Path(prefs.workdir) / "dataset"


def model_path(prefs, props):
    """The model file the scene asks for; an unset or missing file is an error naming it."""
    path = (preferences.default_model(prefs.default_model, props.algorithms) if props.model_source == "DEFAULT"
            else bpy.path.abspath(props.model_path))
    if not path:
        raise pipeline.PipelineError("no model file chosen (set Model file, or use the default model)")
    if not os.path.isfile(path):
        raise pipeline.PipelineError(f"model file not found: {path} (train one, or choose another file)")
    return path


class AUTOBLEND_OT_render_and_blend(_JobOperator, bpy.types.Operator):
    """Render with Cycles and with the second algorithm, then blend them per pixel by learned weights"""

    bl_idname = "autoblend.render_and_blend"
    bl_label = "Render and blend"
    label = "Render and blend"

    def make_steps(self, context, prefs):
        scene, props = context.scene, context.scene.autoblend
        model, out = model_path(prefs, props), _scene_folder(prefs, scene, "results")
        # Before any work, not when the first step runs: a scene without a camera, a model of another pair.
        pipeline.check_camera(scene)
        pipeline.load_model_for(model, props.algorithms)
        fixed = props.work_mode == "SAMPLES"
        return lambda client: pipeline.render_and_blend_steps(
            scene, out, None if fixed else props.time_budget, model, client, props.algorithms,
            check_agreement=props.check_agreement, samples=props.samples if fixed else None)

    def on_result(self, context, result):
        """Keep the weight map, the budgets and the warnings for the panel; report each warning."""
        props = context.scene.autoblend
        summary = pipeline.read_summary(result["summary"])
        props.last_weights = result["weights"]
        props.last_budgets = "\n".join(pipeline.budget_lines(summary))
        props.last_warnings = "\n".join(summary["warnings"])
        for warning in summary["warnings"]:
            self.report({"WARNING"}, warning)


class AUTOBLEND_OT_add_to_training(_JobOperator, bpy.types.Operator):
    """Render this scene with both algorithms and a reference, and add it to the training set"""

    bl_idname = "autoblend.add_to_training"
    bl_label = "Add this scene to training set"
    label = "Add to training set"

    def make_steps(self, context, prefs):
        scene, props = context.scene, context.scene.autoblend
        out, dataset = _scene_folder(prefs, scene, "captures"), _dataset_dir(prefs, props)
        pipeline.check_camera(scene)  # before any work, not when the first step runs
        return lambda client: pipeline.add_to_training_set_steps(
            scene, out, dataset, props.time_budget, client, props.algorithms)


class AUTOBLEND_OT_train_model(_JobOperator, bpy.types.Operator):
    """Train a model on the training set; the scene then uses it"""

    bl_idname = "autoblend.train_model"
    bl_label = "Train model"
    label = "Train model"

    def make_steps(self, context, prefs):
        dataset = _dataset_dir(prefs, context.scene.autoblend)
        if not dataset.is_dir():
            raise pipeline.PipelineError(f"no training set at {dataset}: add scenes to it first")
        self._model_out = pathlib.Path(prefs.workdir) / "models" / time.strftime("model-%Y%m%d-%H%M%S.npz")
        return lambda client: pipeline.train_model_steps(dataset, self._model_out, client)

    def on_result(self, context, result):
        props = context.scene.autoblend
        props.model_source, props.model_path = "FILE", str(self._model_out)


class AUTOBLEND_OT_show_weights(bpy.types.Operator):
    """Show the weight map of the last blend (white: all Cycles, black: all of the second algorithm)"""

    bl_idname = "autoblend.show_weights"
    bl_label = "Show weights"

    @classmethod
    def poll(cls, context):
        return context.scene is not None and bool(context.scene.autoblend.last_weights)

    def execute(self, context):
        path = bpy.path.abspath(context.scene.autoblend.last_weights)
        if not os.path.isfile(path):
            self.report({"ERROR"}, f"weight map not found: {path}")
            return {"CANCELLED"}
        image = bpy.data.images.load(path, check_existing=True)
        image.reload()
        image.colorspace_settings.name = "Non-Color"
        shown = _show_in_image_editor(context, image)
        self.report({"INFO"}, f"weights loaded as image {image.name!r}" +
                    ("" if shown else " (open an Image Editor to see it)"))
        return {"FINISHED"}


def _show_in_image_editor(context, image):
    screen = context.screen
    for area in screen.areas if screen is not None else ():
        if area.type == "IMAGE_EDITOR":
            area.spaces.active.image = image
            return True
    return False


class AUTOBLEND_OT_cancel(bpy.types.Operator):
    """Cancel the running Auto-blend job (the service job is cancelled too)"""

    bl_idname = "autoblend.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return context.scene is not None and is_running(context.scene.autoblend)

    def execute(self, context):
        context.scene.autoblend.cancel_requested = True
        return {"FINISHED"}


classes = (AUTOBLEND_OT_render_and_blend, AUTOBLEND_OT_add_to_training, AUTOBLEND_OT_train_model,
           AUTOBLEND_OT_show_weights, AUTOBLEND_OT_cancel)

register, unregister = bpy.utils.register_classes_factory(classes)
