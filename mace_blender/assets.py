"""The asset core (``export/``: formats, splat model, conventions) as the add-on sees it: packaged beside
``mace_blender`` in the extension, a top-level package in a repository checkout."""
try:  # installed extension: bl_ext.<repo>.mace_localize_splat.export
    from ..export import cameras, conventions, io, splats  # noqa: F401
except ImportError:  # repository checkout (tests, export_scene.py): export is top-level
    from export import cameras, conventions, io, splats  # noqa: F401
