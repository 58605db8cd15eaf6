"""MACE: Mixture-of-Experts Accelerated Coordinate Encoding — headless engine (never imports bpy)."""

__version__ = "0.1.0"
