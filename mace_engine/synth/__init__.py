"""Procedural synthetic scenes with exact ground truth.

``spec`` builds a deterministic scene description (numpy only); ``render_blender.py`` is a standalone
bpy script the engine runs in a child process (``python`` with the bpy module, or ``blender -b -P``),
so the engine process itself never imports bpy; ``generate`` ties both together and writes the ACE layout.
"""
