"""Shade rasterized meshes (Lambert + Blinn-Phong, vertex colours or textures) and annotate images.

The annotation helpers (points, lines, visible-edge wireframes, contact sheets) are pure NumPy and
work on float images in [0, 1] or uint8 images; colours are always given as RGB floats in [0, 1].
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sphear_core._checks import as_float_array, as_index_array, check_shape
from sphear_core.errors import InputError, ShapeError
from sphear_core.render.camera import Camera
from sphear_core.render.raster import Fragments, interpolate_covered, rasterize, vertex_normals

__all__ = [
    "shade",
    "shade_fragments",
    "downsample",
    "default_lights",
    "render_wireframe_overlay",
    "draw_points",
    "draw_lines",
    "contact_sheet",
]


def default_lights(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """A camera-relative key (upper left) and fill (right) light, so every view is lit alike.

    Returns:
        light_dirs: (2, 3) float64 unit world directions pointing toward the lights.
        intensities: (2,) float64.
    """
    # camera frame: x right, y down, z forward; toward a light in front of the face is -z
    d_cam = np.array([[-0.45, -0.55, -1.0], [0.7, -0.1, -1.0]])
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    return d_cam @ camera.R, np.array([0.7, 0.3])


def shade(
    vertices,
    faces,
    camera: Camera,
    *,
    vertex_colors=None,
    uv=None,
    face_uv=None,
    texture=None,
    base_color=(0.8, 0.8, 0.8),
    light_dirs=None,
    light_intensities=None,
    ambient: float = 0.25,
    specular: float = 0.12,
    shininess: float = 40.0,
    background=(1.0, 1.0, 1.0),
    supersample: int = 1,
    cull_backfaces: bool = False,
) -> np.ndarray:
    """Render a shaded image of a mesh.

    Args:
        vertices: (V, 3) world coordinates; faces: (F, 3) int.
        camera: output is ``camera.height x camera.width``.
        vertex_colors: (V, 3) albedo in [0, 1]; or
        uv, face_uv, texture: (Vuv, 2) UVs (v up), (F, 3) int UV indices and (Ht, Wt, 3) albedo
            texture (uint8 or float in [0, 1], row 0 at the top); or neither: ``base_color`` (3,).
        light_dirs: (L, 3) world directions toward the lights; light_intensities: (L,).
            Default: :func:`default_lights` of the camera.
        ambient, specular, shininess: Lambert ambient term and white Blinn-Phong highlight.
        background: (3,) RGB for uncovered pixels.
        supersample: render at this many times the resolution and box-filter down (antialiasing).
        cull_backfaces: passed to :func:`rasterize`; otherwise back faces are lit two-sided.
    Returns:
        (H, W, 3) float32 image in [0, 1].
    """
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a Camera, got {type(camera).__name__}")
    if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) or supersample < 1:
        raise InputError(f"supersample must be a positive int, got {supersample!r}")
    hi_cam = camera.scaled(supersample) if supersample > 1 else camera
    frags = rasterize(vertices, faces, hi_cam, cull_backfaces=cull_backfaces)
    img = shade_fragments(
        frags,
        vertices,
        hi_cam,
        vertex_colors=vertex_colors,
        uv=uv,
        face_uv=face_uv,
        texture=texture,
        base_color=base_color,
        light_dirs=light_dirs,
        light_intensities=light_intensities,
        ambient=ambient,
        specular=specular,
        shininess=shininess,
        background=background,
    )
    return downsample(img, supersample)


def shade_fragments(
    fragments: Fragments,
    vertices,
    camera: Camera,
    *,
    vertex_colors=None,
    uv=None,
    face_uv=None,
    texture=None,
    base_color=(0.8, 0.8, 0.8),
    light_dirs=None,
    light_intensities=None,
    ambient: float = 0.25,
    specular: float = 0.12,
    shininess: float = 40.0,
    background=(1.0, 1.0, 1.0),
) -> np.ndarray:
    """Shade already rasterized ``fragments`` (same arguments as :func:`shade`); (H, W, 3) float32."""
    if not isinstance(fragments, Fragments):
        raise InputError(f"fragments must be Fragments, got {type(fragments).__name__}")
    if (camera.height, camera.width) != fragments.face_id.shape:
        raise ShapeError(
            f"camera is {camera.width}x{camera.height} but fragments are "
            f"{fragments.width}x{fragments.height}"
        )
    V = as_float_array(vertices, "vertices", (fragments.n_vertices, 3), np.float64)
    bg = as_float_array(background, "background", (3,))
    H, W = fragments.face_id.shape
    image = np.empty((H, W, 3), np.float32)
    image[:] = bg
    m = fragments.mask
    if not m.any():
        return image

    albedo = _albedo(fragments, vertex_colors, uv, face_uv, texture, base_color)
    if light_dirs is None:
        if light_intensities is not None:
            raise InputError("light_intensities given without light_dirs")
        L, I = default_lights(camera)
    else:
        L = as_float_array(light_dirs, "light_dirs", (None, 3), np.float64)
        L = L / np.maximum(np.linalg.norm(L, axis=1, keepdims=True), 1e-12)
        I = np.full(len(L), 1.0 / max(len(L), 1)) if light_intensities is None else as_float_array(
            light_intensities, "light_intensities", (len(L),), np.float64
        )

    n = _unit(interpolate_covered(fragments, vertex_normals(V, fragments.faces)))
    view = _unit(camera.center - interpolate_covered(fragments, V))
    # two-sided lighting: back faces seen through holes are lit as if they faced the viewer
    n *= np.where(_dot(n, view) < 0, -1.0, 1.0)[:, None]

    diffuse = np.full(len(n), float(ambient))
    spec = np.zeros(len(n))
    for l_dir, inten in zip(L, I, strict=True):
        ndl = n @ l_dir
        diffuse += inten * np.clip(ndl, 0.0, None)
        if specular:
            ndh = _dot(n, _unit(view + l_dir))
            spec += inten * np.where(ndl > 0, np.clip(ndh, 0.0, None) ** shininess, 0.0)
    rgb = albedo * diffuse[:, None] + float(specular) * spec[:, None]
    image[m] = np.clip(rgb, 0.0, 1.0)
    return image


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt(_dot(v, v)), 1e-12)[:, None]


def _albedo(fragments, vertex_colors, uv, face_uv, texture, base_color) -> np.ndarray:
    """(M, 3) float64 surface colour of the covered pixels: vertex colours, a texture or a constant."""
    textured = [x is not None for x in (uv, face_uv, texture)]
    if any(textured) and not all(textured):
        raise InputError("uv, face_uv and texture must be given together")
    if all(textured) and vertex_colors is not None:
        raise InputError("pass vertex_colors or a texture, not both")
    if vertex_colors is not None:
        vc = as_float_array(vertex_colors, "vertex_colors", (fragments.n_vertices, 3), np.float64)
        return np.clip(interpolate_covered(fragments, vc), 0.0, 1.0)
    if all(textured):
        uv_arr = as_float_array(uv, "uv", (None, 2), np.float64)
        fuv = as_index_array(face_uv, "face_uv", (len(fragments.faces), 3), upper=len(uv_arr))
        tex = np.asarray(texture)
        check_shape(tex, "texture", (None, None, 3))
        if tex.dtype == np.uint8:
            tex = tex.astype(np.float64) / 255.0
        else:
            tex = as_float_array(tex, "texture", tex.shape, np.float64)
        return _sample_bilinear(tex, interpolate_covered(fragments, uv_arr[fuv]))
    color = as_float_array(base_color, "base_color", (3,), np.float64)
    return np.broadcast_to(color, (int(fragments.mask.sum()), 3))


def _sample_bilinear(tex: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Sample (Ht, Wt, C) ``tex`` at UVs (M, 2) (v up, clamped to the border); (M, C)."""
    Ht, Wt = tex.shape[:2]
    x = np.clip(st[:, 0] * Wt - 0.5, 0.0, Wt - 1.0)
    y = np.clip((1.0 - st[:, 1]) * Ht - 0.5, 0.0, Ht - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), Wt - 2) if Wt > 1 else np.zeros(len(x), np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), Ht - 2) if Ht > 1 else np.zeros(len(y), np.int64)
    fx = (x - x0)[:, None] if Wt > 1 else np.zeros((len(x), 1))
    fy = (y - y0)[:, None] if Ht > 1 else np.zeros((len(y), 1))
    x1 = np.minimum(x0 + 1, Wt - 1)
    y1 = np.minimum(y0 + 1, Ht - 1)
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def downsample(image, factor: int) -> np.ndarray:
    """Box-filter (H * k, W * k, C) down to (H, W, C) float32."""
    img = np.asarray(image, np.float32)
    if factor == 1:
        return img
    H, W = img.shape[0] // factor, img.shape[1] // factor
    if img.ndim != 3 or img.shape[:2] != (H * factor, W * factor):
        raise ShapeError(f"image must be (H*{factor}, W*{factor}, C), got {img.shape}")
    # summing the k*k strided sub-images is much faster than a reduction over interleaved axes
    out = np.zeros((H, W, img.shape[2]), np.float32)
    for dy in range(factor):
        for dx in range(factor):
            out += img[dy::factor, dx::factor]
    return out / np.float32(factor * factor)


# ---------------------------------------------------------------------- annotation
def _image_and_colors(image, color, n: int) -> tuple[np.ndarray, np.ndarray]:
    img = np.array(image, copy=True)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ShapeError(f"image must be (H, W, 3) or (H, W, 4), got {img.shape}")
    col = np.asarray(color, np.float64)
    if col.shape == (3,):
        col = np.broadcast_to(col, (n, 3))
    check_shape(col, "color", (n, 3))
    if img.dtype == np.uint8:
        col = np.round(np.clip(col, 0.0, 1.0) * 255.0)
    return img, col.astype(img.dtype)


def draw_points(image, pixels, color=(1.0, 0.0, 0.0), radius: float = 2.0) -> np.ndarray:
    """Return a copy of ``image`` with discs drawn at ``pixels``.

    Args:
        image: (H, W, 3|4) float or uint8.
        pixels: (N, 2) pixel coordinates (centre of pixel i at i + 0.5); NaN rows are skipped.
        color: (3,) or (N, 3) RGB in [0, 1].
        radius: disc radius in pixels; the pixel containing the point is always drawn.
    """
    pts = np.asarray(pixels, np.float64)
    check_shape(pts, "pixels", (None, 2))
    img, col = _image_and_colors(image, color, len(pts))
    ok = np.all(np.isfinite(pts), axis=1)
    pts, col = pts[ok], col[ok]
    if not len(pts):
        return img
    r = max(float(radius), 0.0)
    R = int(np.ceil(r)) + 1
    off = np.arange(-R, R + 1)
    ox, oy = np.meshgrid(off, off)
    ox, oy = ox.ravel(), oy.ravel()
    base = np.floor(pts).astype(np.int64)
    ix = base[:, 0:1] + ox  # (N, K)
    iy = base[:, 1:2] + oy
    d2 = (ix + 0.5 - pts[:, 0:1]) ** 2 + (iy + 0.5 - pts[:, 1:2]) ** 2
    H, W = img.shape[:2]
    on = ((d2 <= r * r) | ((ox == 0) & (oy == 0))) & (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    which = np.nonzero(on)
    img[iy[which], ix[which], :3] = col[which[0]]
    return img


def draw_lines(image, start, end, color=(0.0, 0.0, 0.0), thickness: float = 1.0) -> np.ndarray:
    """Return a copy of ``image`` with segments ``start[i] -> end[i]`` ((N, 2) pixels) drawn.

    ``color`` is (3,) or (N, 3) RGB in [0, 1]; segments with NaN endpoints are skipped.
    """
    p0 = np.asarray(start, np.float64)
    p1 = np.asarray(end, np.float64)
    check_shape(p0, "start", (None, 2))
    check_shape(p1, "end", (len(p0), 2))
    col = np.asarray(color, np.float64)
    col = np.broadcast_to(col, (len(p0), 3)) if col.shape == (3,) else col
    check_shape(col, "color", (len(p0), 3))
    ok = np.all(np.isfinite(p0) & np.isfinite(p1), axis=1)
    p0, p1, col = p0[ok], p1[ok], col[ok]
    H, W = np.shape(image)[:2]
    # keep far off-screen segments from producing huge sample counts
    lim = 4.0 * max(H, W)
    p0, p1 = np.clip(p0, -lim, lim), np.clip(p1, -lim, lim)
    n = np.ceil(np.linalg.norm(p1 - p0, axis=1) / 0.5).astype(np.int64) + 1
    seg = np.repeat(np.arange(len(p0)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.maximum(np.repeat(n - 1, n), 1)
    pts = p0[seg] + t[:, None] * (p1 - p0)[seg]
    return draw_points(image, pts, col[seg], radius=0.5 * float(thickness))


def render_wireframe_overlay(
    image,
    vertices,
    faces,
    camera: Camera,
    *,
    fragments: Fragments | None = None,
    color=(0.0, 0.0, 0.0),
    thickness: float = 1.0,
    rel_tol: float = 0.01,
) -> np.ndarray:
    """Draw the mesh edges visible from ``camera`` onto a copy of ``image`` (H, W, 3|4).

    An edge is visible when its midpoint is no more than ``rel_tol`` (relative depth) behind the
    z-buffer at the midpoint's pixel. ``fragments`` may pass a rasterization of the same mesh and
    camera to avoid redoing it.
    """
    if np.shape(image)[:2] != (camera.height, camera.width):
        raise ShapeError(f"image is {np.shape(image)[:2]} but camera is {camera.height}x{camera.width}")
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    F = as_index_array(faces, "faces", (None, 3), upper=len(V))
    if fragments is None:
        fragments = rasterize(V, F, camera)
    elif fragments.face_id.shape != (camera.height, camera.width):
        raise ShapeError("fragments do not match the camera's image size")
    edges = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    pix, depth = camera.project(V)
    mid_pix, mid_depth = camera.project(0.5 * (V[edges[:, 0]] + V[edges[:, 1]]))
    ix = np.floor(mid_pix[:, 0]).astype(np.int64, copy=False) if len(edges) else np.zeros(0, np.int64)
    iy = np.floor(mid_pix[:, 1]).astype(np.int64, copy=False) if len(edges) else np.zeros(0, np.int64)
    inside = (mid_depth > 0) & (ix >= 0) & (ix < camera.width) & (iy >= 0) & (iy < camera.height)
    inside &= np.all(depth[edges] > 0, axis=1)
    zb = np.full(len(edges), np.inf)
    zb[inside] = fragments.depth[iy[inside], ix[inside]]
    visible = inside & (mid_depth <= zb * (1.0 + rel_tol))
    e = edges[visible]
    return draw_lines(image, pix[e[:, 0]], pix[e[:, 1]], color, thickness)


def contact_sheet(images: Sequence[np.ndarray], n_cols: int = 4, pad: int = 4, pad_value=1.0) -> np.ndarray:
    """Tile equally sized (H, W, C) images row-major into one image with ``pad`` pixel gaps.

    ``pad_value`` is a float in [0, 1] (scaled to 255 for uint8 images). Returns the tiled image
    with the images' dtype.
    """
    if not len(images):
        raise InputError("contact_sheet needs at least one image")
    first = np.asarray(images[0])
    for i, im in enumerate(images):
        if np.shape(im) != first.shape:
            raise ShapeError(f"image {i} has shape {np.shape(im)}, expected {first.shape}")
    if first.ndim != 3:
        raise ShapeError(f"images must be (H, W, C), got {first.shape}")
    H, W, C = first.shape
    n_rows = -(-len(images) // n_cols)
    fill = pad_value * 255.0 if first.dtype == np.uint8 else pad_value
    sheet = np.full((n_rows * H + (n_rows + 1) * pad, n_cols * W + (n_cols + 1) * pad, C), fill, first.dtype)
    for i, im in enumerate(images):
        r, c = divmod(i, n_cols)
        y, x = pad + r * (H + pad), pad + c * (W + pad)
        sheet[y:y + H, x:x + W] = im
    return sheet


# A 5-row bitmap font for labels (numbers and units on plots and colour bars): each glyph is its rows, top first
_GLYPHS = {
    "0": ("111", "101", "101", "101", "111"), "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"), "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"), "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"), "7": ("111", "001", "001", "001", "001"),
    "8": ("111", "101", "111", "101", "111"), "9": ("111", "101", "111", "001", "111"),
    ".": ("0", "0", "0", "0", "1"), "-": ("000", "000", "111", "000", "000"), " ": ("00", "00", "00", "00", "00"),
    ">": ("100", "010", "001", "010", "100"), "=": ("000", "111", "000", "111", "000"),
    "m": ("00000", "00000", "11110", "10101", "10101"),
}


def _text_mask(text: str, scale: int) -> np.ndarray:
    """(5 scale, W) bool: ``text`` in the bitmap font, one font column between glyphs, each font pixel
    ``scale`` x ``scale``."""
    bad = sorted(set(text) - set(_GLYPHS))
    if bad:
        raise ValueError(f"draw_text has no glyph for {bad}; it draws {''.join(sorted(_GLYPHS))!r}")
    glyphs = [np.array([[b == "1" for b in row] for row in _GLYPHS[c]], bool) for c in text]
    gap = np.zeros((5, 1), bool)
    mask = np.concatenate([m for g in glyphs for m in (g, gap)][:-1], 1) if glyphs else np.zeros((5, 0), bool)
    s = max(int(scale), 1)
    return mask.repeat(s, 0).repeat(s, 1)


def text_width(text: str, scale: int = 2) -> int:
    """Width in pixels of ``text`` drawn by :func:`draw_text` at ``scale``."""
    return _text_mask(text, scale).shape[1]


def draw_text(image, text: str, x: int, y: int, color=(0.0, 0.0, 0.0), scale: int = 2) -> np.ndarray:
    """Return a copy of ``image`` with ``text`` (digits, ``. - = > m`` and space) drawn in a 5-row bitmap font,
    its top-left corner at pixel (``x``, ``y``), each font pixel ``scale`` x ``scale`` image pixels; clipped at
    the image's edges."""
    mask = _text_mask(text, scale)
    img, col = _image_and_colors(image, color, 1)
    H, W = img.shape[:2]
    x, y = int(x), int(y)
    y0, y1, x0, x1 = max(y, 0), min(y + mask.shape[0], H), max(x, 0), min(x + mask.shape[1], W)
    if y0 < y1 and x0 < x1:
        img[y0:y1, x0:x1, :3][mask[y0 - y:y1 - y, x0 - x:x1 - x]] = col[0]
    return img
