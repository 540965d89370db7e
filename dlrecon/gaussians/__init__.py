"""3D Gaussians: camera, projection and differentiable rasterization (C++ on CPU, gsplat on CUDA)."""

from .camera import Camera
from .rasterize import RasterOutput, rasterize

__all__ = ["Camera", "RasterOutput", "rasterize"]
