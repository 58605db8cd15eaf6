"""Run in a fresh Python with bpy (see test_blender_extension.py): install the built extension zip,
enable it, drive its operator, unregister. Prints one JSON line with what it saw."""
import json
import sys

import bpy

zip_path, engine_python = sys.argv[1], sys.argv[2]
out = {}
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
mod = "bl_ext.user_default.mace_localize_splat"
out["enabled"] = mod in bpy.context.preferences.addons
out["panel"] = hasattr(bpy.types, "MACE_PT_localize_splat")
prefs = bpy.context.preferences.addons[mod].preferences
prefs.engine_python = engine_python
out["check_ok"] = bpy.ops.mace.check_engine() == {"FINISHED"}
out["status_ok"] = prefs.status
prefs.engine_python = "/no/such/python"
try:  # an operator that reports an ERROR raises when called from Python
    out["check_bad"] = bpy.ops.mace.check_engine() == {"FINISHED"}
except RuntimeError as e:
    out["check_bad"] = False
    out["error_reported"] = str(e)
out["status_bad"] = prefs.status
# what the query photos' file browser shows: the installed operator's filter
out["photo_glob"] = bpy.ops.mace.import_queries.get_rna_type().properties["filter_glob"].default
bpy.ops.preferences.addon_disable(module=mod)
out["panel_after_disable"] = hasattr(bpy.types, "MACE_PT_localize_splat")
print("@@RESULT " + json.dumps(out))
