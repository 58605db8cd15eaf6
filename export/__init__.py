"""Asset writers/readers and the camera/rotation conventions shared by the engine and the add-on.

Depends on numpy (plus pygltflib / usd-core for those formats) only: never torch, never bpy.
"""
