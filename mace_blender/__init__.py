"""The "Localize & Splat" Blender extension: UI and bpy glue only.

It never imports torch or the engine: it runs the engine as a subprocess whose Python is set in the
add-on preferences (see ``engine.py``, which is plain Python and testable without bpy).
"""

def register():
    import bpy

    from . import panel, preferences

    for cls in preferences.CLASSES + panel.CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    import bpy

    from . import panel, preferences

    for cls in reversed(preferences.CLASSES + panel.CLASSES):
        bpy.utils.unregister_class(cls)
