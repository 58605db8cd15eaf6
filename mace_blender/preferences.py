"""Add-on preferences: which Python runs the engine, and a button that checks it."""
import bpy

from .engine import check_engine

ADDON_ID = __package__.rsplit(".", 1)[0] if __package__ and "." in __package__ else (__package__ or "mace_blender")


class MACE_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    engine_python: bpy.props.StringProperty(
        name="Engine Python", subtype="FILE_PATH",
        description="Python interpreter with the MACE engine installed (e.g. the project's .venv/bin/python)")
    status: bpy.props.StringProperty(name="Status", default="not checked")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "engine_python")
        row = col.row()
        row.operator("mace.check_engine", icon="CHECKMARK")
        row.label(text=self.status)


class MACE_OT_check_engine(bpy.types.Operator):
    """Run the engine once and report its version"""

    bl_idname = "mace.check_engine"
    bl_label = "Check Engine"

    def execute(self, context):
        prefs = context.preferences.addons[ADDON_ID].preferences
        ok, msg = check_engine(bpy.path.abspath(prefs.engine_python))
        prefs.status = msg
        self.report({"INFO"} if ok else {"ERROR"}, msg)
        return {"FINISHED"} if ok else {"CANCELLED"}


CLASSES = [MACE_AddonPreferences, MACE_OT_check_engine]
