"""View3D > Sidebar > "Localize & Splat". Today: the engine status; map, query import, splats and
export join as the engine's commands land (issue "Blender extension")."""
import bpy


class MACE_PT_localize_splat(bpy.types.Panel):
    bl_label = "Localize & Splat"
    bl_idname = "MACE_PT_localize_splat"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Localize & Splat"

    def draw(self, context):
        col = self.layout.column()
        col.label(text="MACE engine")
        col.operator("mace.check_engine", icon="CHECKMARK")


CLASSES = [MACE_PT_localize_splat]
