"""A small pure-NumPy renderer: pinhole cameras, a z-buffer rasterizer, shading and image annotation.

It exists so that landmark detection (FaceMesh on rendered views) and contact sheets need no GPU,
OpenGL or Blender.
"""

from sphear_core.render.camera import Camera, look_at
from sphear_core.render.raster import (
    Fragments,
    face_normals,
    interpolate,
    pixel_normals,
    pixel_positions,
    rasterize,
    vertex_normals,
)
from sphear_core.render.shade import (
    contact_sheet,
    default_lights,
    downsample,
    draw_lines,
    draw_points,
    draw_text,
    render_wireframe_overlay,
    shade,
    shade_fragments,
    text_width,
)

__all__ = [
    "Camera",
    "look_at",
    "Fragments",
    "rasterize",
    "interpolate",
    "pixel_positions",
    "pixel_normals",
    "face_normals",
    "vertex_normals",
    "shade",
    "shade_fragments",
    "downsample",
    "default_lights",
    "render_wireframe_overlay",
    "draw_points",
    "draw_lines",
    "draw_text",
    "text_width",
    "contact_sheet",
]
