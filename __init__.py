"""Blender's extension tool wants an ``__init__.py`` beside the manifest: hand on to ``mace_blender``.

Outside Blender (the engine, the tests) this file is not imported as a package: the repository root is
not a Python package on ``sys.path``.
"""

if __package__:  # imported by Blender as the extension's top-level module
    from .mace_blender import register, unregister  # noqa: F401
