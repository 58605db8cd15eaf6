"""View3D > Sidebar > "Localize & Splat": map, query photos, splats, export."""
import bpy


class MACE_PT_localize_splat(bpy.types.Panel):
    bl_label = "Localize & Splat"
    bl_idname = "MACE_PT_localize_splat"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Localize & Splat"

    def draw(self, context):
        props = context.scene.mace
        col = self.layout.column()
        col.label(text="Map")
        col.prop(props, "map_path", text="")
        for i, line in enumerate(props.map_summary.splitlines()):
            col.label(text=line, icon=("ERROR" if props.map_summary_error else "INFO") if i == 0 else "BLANK1")
        col.operator("mace.show_mapping_cameras", icon="OUTLINER_OB_CAMERA")
        col.prop(props, "upright")
        col.separator()
        col.label(text="Query photos")
        col.prop(props, "focal")
        col.prop(props, "intrinsics_path")
        col.prop(props, "fallback")
        col.prop(props, "splat_head")
        if props.splat_head:
            col.prop(props, "photo_splats")
            if props.photo_splats == "MERGED":
                col.prop(props, "polish_minutes")
        if props.running:
            col.progress(factor=props.progress, text=props.status or "localizing")
            col.operator("mace.cancel", icon="CANCEL")
        else:
            col.operator("mace.import_queries", icon="IMAGE_DATA")
            if props.status:
                col.label(text=props.status)
            if props.rejected:
                col.label(text=f"rejected: {props.rejected}", icon="ERROR")
        col.separator()
        col.label(text="Gaussian splats")
        col.operator("mace.import_splats", icon="POINTCLOUD_DATA")
        col.operator("mace.export", icon="EXPORT")
        col.separator()
        col.operator("mace.check_engine", icon="CHECKMARK")


CLASSES = [MACE_PT_localize_splat]
