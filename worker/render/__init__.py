"""The renderer: one functional API, `rasterize(...)`, tensors in, tensors out."""

from .rasterize import RenderOutput, quat_to_rotmat, rasterize, select_backend

__all__ = ["RenderOutput", "rasterize", "quat_to_rotmat", "select_backend"]
