"""The "Localize & Splat" Blender extension: UI and bpy glue only.

It never imports torch or the engine: it runs the engine as a subprocess whose Python is set in the
add-on preferences (see ``engine.py``, plain Python and testable without bpy). Formats come from
``export/`` (packaged beside this folder in the extension).
"""


def _classes():
    from . import operators, panel, preferences

    return preferences.CLASSES + operators.CLASSES + panel.CLASSES


def register():
    import bpy

    from .operators import MACE_SceneProps

    for cls in _classes():
        bpy.utils.register_class(cls)
    bpy.types.Scene.mace = bpy.props.PointerProperty(type=MACE_SceneProps)


def unregister():
    import bpy

    from .operators import stop_map_info

    stop_map_info()  # no timer or engine process of a disabled add-on left running
    del bpy.types.Scene.mace
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
