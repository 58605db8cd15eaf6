"""Differentiable 3D Gaussian splatting on the CPU: PyTorch, and the same in C++ where that builds.

``projection`` (EWA splatting of 3D covariances), ``sh`` (view-dependent colour), ``rasterize`` (tiled,
depth-sorted front-to-back alpha compositing, the fast path), ``composite`` (the compositing maths: plain
autograd, and the same with a hand-written backward), ``native`` (projection, binning and compositing in C++,
built on first use: what the fast path runs wherever it is built; the torch code is its reference),
``reference`` (the same maths over every pixel x every Gaussian, for tests), ``gaussians`` (the one-call
``render``).
"""
from mace_engine.render.gaussians import Gaussians, RenderOutput, render

__all__ = ["Gaussians", "RenderOutput", "render"]
