"""Scene data layer: one in-memory model of a capture, readers for the formats people have.

Conventions (see ``export.conventions``): camera-to-world poses in OpenCV camera axes, K in OpenCV
pixel convention at the image file's resolution, world unit per capture (``Capture.unit``).
"""
from mace_engine.data.capture import Capture, Distortion, Frame
from mace_engine.data.detect import load_capture, detect_format
from mace_engine.data.options import ReadOptions

__all__ = ["Capture", "Distortion", "Frame", "ReadOptions", "load_capture", "detect_format"]
