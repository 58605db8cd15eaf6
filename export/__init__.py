"""Asset writers/readers and the camera/rotation conventions shared by the engine and the add-on.

Depends on numpy (plus usd-core for USD) only: never torch, never bpy. glTF/GLB is plain JSON + numpy.
"""
