"""The template head at run time: loading, its hash, and landmark/scalp queries (NumPy only)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError
from sphear_core.io.modelfile import load_model_file

TEMPLATE_FILE = "template.npz"
DEFAULT_TEMPLATE_DIR = Path(__file__).resolve().parents[1] / "assets" / "template"


def template_hash(faces: np.ndarray, vertex_part: np.ndarray, n_vertices: int) -> str:
    """Identity of a template topology: SHA-256 over its faces, vertex count and part labels."""
    h = hashlib.sha256()
    h.update(np.asarray(n_vertices, np.int64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int32).tobytes())
    h.update(np.ascontiguousarray(vertex_part, np.int16).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Template:
    """The rigged template head (immutable arrays; see ``sphear_core/template/build.py``).

    Attributes: vertices (V, 3) metres, faces (F, 3), vertex_part (V,), face_part (F,),
    uv (Vt, 2) with UDIM tile offsets, face_uv (F, 3), joint_names (J,), joint_parents (J,),
    joint_positions (J, 3), weights (V, J), landmark (face, bary) pairs, scalp chart.
    """

    arrays: dict = field(repr=False)
    meta: dict = field(repr=False)
    hash: str
    path: Path | None = None

    # ------------------------------------------------------------------ basic arrays
    @property
    def vertices(self) -> np.ndarray:
        return self.arrays["vertices"]

    @property
    def faces(self) -> np.ndarray:
        return self.arrays["faces"]

    @property
    def vertex_part(self) -> np.ndarray:
        return self.arrays["vertex_part"]

    @property
    def face_part(self) -> np.ndarray:
        return self.arrays["face_part"]

    @property
    def uv(self) -> np.ndarray:
        return self.arrays["uv"]

    @property
    def face_uv(self) -> np.ndarray:
        return self.arrays["face_uv"]

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(self.meta["part_names"])

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.meta["joint_names"])

    @property
    def joint_parents(self) -> np.ndarray:
        return self.arrays["joint_parents"]

    @property
    def joint_positions(self) -> np.ndarray:
        return self.arrays["joint_positions"]

    @property
    def weights(self) -> np.ndarray:
        return self.arrays["weights"]

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_joints(self) -> int:
        return len(self.joint_parents)

    # ------------------------------------------------------------------ parts
    def part_id(self, name: str) -> int:
        try:
            return self.part_names.index(name)
        except ValueError:
            raise InputError(f"template has no part {name!r}; parts are {self.part_names}") from None

    def part_faces(self, *names: str) -> np.ndarray:
        """Indices of the faces of the named parts."""
        return np.nonzero(np.isin(self.face_part, [self.part_id(n) for n in names]))[0]

    def part_vertices(self, *names: str) -> np.ndarray:
        return np.nonzero(np.isin(self.vertex_part, [self.part_id(n) for n in names]))[0]

    @cached_property
    def skin_parts(self) -> tuple[str, ...]:
        from sphear_core.template.parts import SKIN_PARTS

        return SKIN_PARTS

    @cached_property
    def skin_faces(self) -> np.ndarray:
        return self.part_faces(*self.skin_parts)

    @cached_property
    def n_skin_vertices(self) -> int:
        return int(self.faces[self.skin_faces].max()) + 1

    # ------------------------------------------------------------------ landmarks
    @property
    def landmarks478(self) -> tuple[np.ndarray, np.ndarray]:
        """(face (478,), bary (478, 3)) of the FaceMesh-semantic landmarks."""
        return self.arrays["landmarks478_face"], self.arrays["landmarks478_bary"]

    @property
    def landmarks68(self) -> tuple[np.ndarray, np.ndarray]:
        """(face (68,), bary (68, 3)) of the iBUG-68 landmarks."""
        return self.arrays["landmarks68_face"], self.arrays["landmarks68_bary"]

    def landmark_points(self, vertices: np.ndarray, which: str = "478") -> np.ndarray:
        """Landmark positions (B, L, 3) on ``vertices`` (B, V, 3) or (V, 3) -> (L, 3)."""
        face, bary = self.landmarks478 if which == "478" else self.landmarks68
        v = np.asarray(vertices)
        tri = v[..., self.faces[face], :]  # (..., L, 3, 3)
        return np.einsum("lk,...lkd->...ld", bary, tri)

    @property
    def landmark_groups(self) -> dict[str, list[int]]:
        return dict(self.meta["landmarks478_groups"])

    # ------------------------------------------------------------------ scalp
    @property
    def scalp_vertices(self) -> np.ndarray:
        return self.arrays["scalp_vertices"]

    @property
    def scalp_uv(self) -> np.ndarray:
        return self.arrays["scalp_uv"]

    @property
    def scalp_faces(self) -> np.ndarray:
        return self.arrays["scalp_faces"]

    def scalp_texels(self, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map the centres of a (R, R) scalp texture to the surface.

        Returns ``(face (R, R) template face id, -1 outside the scalp), bary (R, R, 3), valid (R, R))``.
        Texel (i, j) has centre uv ((j + 0.5) / R, (i + 0.5) / R).
        """
        from sphear_core.template.uvraster import rasterize_uv

        remap = -np.ones(self.n_vertices, np.int64)
        remap[self.scalp_vertices] = np.arange(len(self.scalp_vertices))
        local = remap[self.faces[self.scalp_faces]]
        tri, bary = rasterize_uv(self.scalp_uv, local, resolution)
        face = np.where(tri >= 0, self.scalp_faces[np.maximum(tri, 0)], -1)
        return face, bary, tri >= 0

    def surface_frames(self, vertices: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """TBN frames (..., 3, 3) (rows: tangent, bitangent, normal) at surface points.

        The tangent follows the scalp chart's +u direction where the face is on the scalp,
        else the triangle's first edge; normals are interpolated vertex normals.
        """
        from sphear_core.ops.topology import vertex_normals

        v = np.asarray(vertices, np.float64)
        vn = vertex_normals(v, self.faces)
        fv = self.faces[face]
        n = np.einsum("...k,...kd->...d", bary, vn[fv])
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        p = v[fv]
        uvmap = np.full((self.n_vertices, 2), np.nan)
        uvmap[self.scalp_vertices] = self.scalp_uv
        q = uvmap[fv]
        e1, e2 = p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]
        d1, d2 = q[..., 1, :] - q[..., 0, :], q[..., 2, :] - q[..., 0, :]
        det = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (e1 * d2[..., 1:2] - e2 * d1[..., 1:2]) / det[..., None]
        bad = ~np.isfinite(t).all(-1)
        t = np.where(bad[..., None], e1, t)
        t = t - (t * n).sum(-1, keepdims=True) * n
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        b = np.cross(n, t)
        return np.stack([t, b, n], axis=-2)


def load_template(path: str | Path | None = None) -> Template:
    """Load a template (default: the embedded one). Raises ModelFileError naming the file."""
    path = Path(path) if path is not None else DEFAULT_TEMPLATE_DIR / TEMPLATE_FILE
    if path.is_dir():
        path = path / TEMPLATE_FILE
    mf = load_model_file(path, component="template")
    arrays = dict(mf.arrays)
    h = template_hash(arrays["faces"], arrays["vertex_part"], len(arrays["vertices"]))
    if h != mf.header.get("template_hash"):
        from sphear_core.errors import ModelFileError

        raise ModelFileError(f"{path}: template hash in the header does not match its arrays (corrupted file)")
    return Template(arrays=arrays, meta=mf.header.get("meta", {}), hash=h, path=path)


_DEFAULT: Template | None = None


def default_template() -> Template:
    """The embedded template, loaded once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_template()
    return _DEFAULT
