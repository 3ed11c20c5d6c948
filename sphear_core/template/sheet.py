"""Template contact sheet: shaded views with parts coloured, wireframe, landmarks, joints, UV layout."""

from __future__ import annotations

import numpy as np

from sphear_core.render import (
    contact_sheet,
    downsample,
    draw_lines,
    draw_points,
    look_at,
    render_wireframe_overlay,
    shade,
)

PART_COLORS = {
    "face": (0.86, 0.68, 0.58), "lips": (0.78, 0.38, 0.40), "ear_left": (0.80, 0.60, 0.45),
    "ear_right": (0.80, 0.60, 0.45), "scalp": (0.55, 0.62, 0.80), "neck": (0.72, 0.72, 0.55),
    "mouth_socket": (0.60, 0.25, 0.28), "eye_socket_left": (0.5, 0.3, 0.3), "eye_socket_right": (0.5, 0.3, 0.3),
    "neck_cap": (0.4, 0.4, 0.4), "sclera_left": (0.97, 0.97, 0.95), "sclera_right": (0.97, 0.97, 0.95),
    "iris_left": (0.25, 0.45, 0.75), "iris_right": (0.25, 0.45, 0.75), "cornea_left": (0.9, 0.95, 1.0),
    "cornea_right": (0.9, 0.95, 1.0), "teeth_upper": (1.0, 0.98, 0.88), "teeth_lower": (1.0, 0.98, 0.88),
    "gums_upper": (0.85, 0.45, 0.48), "gums_lower": (0.85, 0.45, 0.48), "tongue": (0.80, 0.35, 0.38),
    "eyelashes_left": (0.15, 0.1, 0.08), "eyelashes_right": (0.15, 0.1, 0.08),
}


def part_vertex_colors(template, vertex_part=None) -> np.ndarray:
    vp = template.vertex_part if vertex_part is None else vertex_part
    lut = np.array([PART_COLORS.get(n, (0.7, 0.7, 0.7)) for n in template.part_names])
    return lut[vp]


def template_views(template, vertices=None, size: int = 512, hide=("cornea_left", "cornea_right")):
    """Front, three-quarter, side and back renders with parts coloured, wireframe, landmarks, joints."""
    V = template.vertices if vertices is None else vertices
    keep = ~np.isin(template.face_part, [template.part_id(h) for h in hide])
    F = template.faces[keep]
    col = part_vertex_colors(template)
    centre = np.array([0.0, 0.0, 0.0])
    lm478 = template.landmark_points(V, "478")
    lm68 = template.landmark_points(V, "68")
    joints = template.joint_positions
    ims = []
    for yaw in (0.0, 35.0, 90.0, 180.0):
        a = np.radians(yaw)
        eye = centre + 0.75 * np.array([np.sin(a), 0.05, np.cos(a)])
        cam = look_at(eye, centre + [0, -0.005, 0], fov_deg=26, width=size, height=size)
        # wireframe drawn at 3x and box-filtered, so 12k-vertex edges read as fine lines
        big = cam.scaled(3)
        img = shade(V, F, big, vertex_colors=col)
        img = downsample(render_wireframe_overlay(img, V, F, big, color=(0.2, 0.2, 0.3), rel_tol=0.004), 3)
        if yaw < 100:
            px, _ = cam.project(lm478)
            img = draw_points(img, px, (0.0, 0.8, 0.2), radius=1)
            px68, _ = cam.project(lm68)
            img = draw_points(img, px68, (1.0, 0.1, 0.1), radius=2)
        jp, _ = cam.project(joints)
        parents = template.joint_parents
        for j, p in enumerate(parents):
            if p >= 0:
                img = draw_lines(img, jp[p][None], jp[j][None], (1.0, 0.8, 0.0), thickness=2)
        img = draw_points(img, jp, (1.0, 0.5, 0.0), radius=4)
        ims.append(img)
    return ims


def uv_layout_image(template, size: int = 1024) -> np.ndarray:
    """The UV tiles side by side (tile k at x in [k, k+1]), triangles filled by part colour and outlined."""
    from sphear_core.template.uvraster import rasterize_uv

    uv = template.uv
    n_tiles = int(np.floor(uv[:, 0].max())) + 1
    tile_px = size // 2
    out = np.ones((tile_px, tile_px * n_tiles, 3))
    lut = np.array([PART_COLORS.get(n, (0.7, 0.7, 0.7)) for n in template.part_names])
    for k in range(n_tiles):
        fsel = np.nonzero(np.floor(uv[template.face_uv].mean(1)[:, 0]) == k)[0]
        local = uv.copy()
        local[:, 0] -= k
        tri, _ = rasterize_uv(local, template.face_uv[fsel], tile_px)
        img = np.ones((tile_px, tile_px, 3))
        hit = tri >= 0
        img[hit] = lut[template.face_part[fsel[tri[hit]]]]
        # outline edges
        t = local[template.face_uv[fsel]] * tile_px
        a = t.reshape(-1, 2)
        b = np.roll(t, -1, axis=1).reshape(-1, 2)
        img = draw_lines(img, a, b, (0.1, 0.1, 0.1), thickness=1)
        out[:, k * tile_px:(k + 1) * tile_px] = img[::-1]  # v up
    out[:, ::tile_px] = 0.0
    return out


def template_contact_sheet(template, size: int = 512) -> np.ndarray:
    """One image: four views on top, the UV layout below."""
    views = contact_sheet(template_views(template, size=size), n_cols=4, pad=4)
    uvimg = uv_layout_image(template, size=size * 4 // 5 * 2)
    w = views.shape[1]
    scale = w / uvimg.shape[1]
    h = int(uvimg.shape[0] * scale)
    yi = np.clip((np.arange(h) / scale).astype(int), 0, uvimg.shape[0] - 1)
    xi = np.clip((np.arange(w) / scale).astype(int), 0, uvimg.shape[1] - 1)
    uv_resized = uvimg[yi][:, xi]
    return np.concatenate([views, np.ones((8, w, 3)), uv_resized], axis=0)
