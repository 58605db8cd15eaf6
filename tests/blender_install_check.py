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
# every property and operator the panel draws exists (a misspelt one would break the sidebar, which has no
# window to draw in here)
import importlib, inspect, re

src = inspect.getsource(importlib.import_module(mod + ".mace_blender.panel").MACE_PT_localize_splat.draw)
drawn_props = re.findall(r'prop\(props, "(\w+)"', src)
drawn_ops = re.findall(r'operator\("(\w+)\.(\w+)"', src)
known = set(bpy.context.scene.mace.bl_rna.properties.keys())


def op_exists(cat: str, name: str) -> bool:
    try:
        getattr(getattr(bpy.ops, cat), name).get_rna_type()
        return True
    except KeyError:
        return False


out["panel_props"] = [drawn_props, [p for p in drawn_props if p not in known]]
out["panel_ops"] = [len(drawn_ops), [".".join(o) for o in drawn_ops if not op_exists(*o)], op_exists("mace", "no_such_op")]
bpy.ops.preferences.addon_disable(module=mod)
out["panel_after_disable"] = hasattr(bpy.types, "MACE_PT_localize_splat")
print("@@RESULT " + json.dumps(out))
