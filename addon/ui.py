"""The "Auto-blend renders" panel in the Render properties."""

import bpy

from .properties import is_running


class AUTOBLEND_PT_render(bpy.types.Panel):
    bl_idname = "AUTOBLEND_PT_render"
    bl_label = "Auto-blend renders"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"

    def draw(self, context):
        layout = self.layout
        props = context.scene.autoblend
        layout.use_property_split = True
        layout.prop(props, "work_mode")
        if props.work_mode == "SAMPLES":
            layout.prop(props, "samples")
        layout.prop(props, "time_budget")   # the training set is rendered at equal time either way
        layout.prop(props, "algorithms")
        layout.prop(props, "model_source")
        if props.model_source == "FILE":
            layout.prop(props, "model_path")
        layout.prop(props, "dataset_dir")
        layout.prop(props, "check_agreement")
        col = layout.column(align=True)
        col.enabled = not is_running(props)
        col.operator("autoblend.render_and_blend", icon="RENDER_STILL")
        col.operator("autoblend.add_to_training", icon="ADD")
        col.operator("autoblend.train_model", icon="EXPERIMENTAL")
        layout.operator("autoblend.show_weights", icon="IMAGE_DATA")
        if is_running(props):
            row = layout.row()
            row.progress(factor=props.progress, type="BAR", text=props.status)
            row.operator("autoblend.cancel", icon="CANCEL", text="")
        else:
            layout.label(text=props.status, icon="INFO")
            _last_blend(layout, props)


def _last_blend(layout, props):
    """The last blend's budget figures and its warnings (a disagreement, a missed budget)."""
    for line in filter(None, props.last_budgets.split("\n")):
        layout.label(text=line, icon="TIME")
    for line in filter(None, props.last_warnings.split("\n")):
        layout.label(text=line, icon="ERROR")


classes = (AUTOBLEND_PT_render,)

register, unregister = bpy.utils.register_classes_factory(classes)
