"""Loaders for the open source data in ``../shared/data`` (build time only).

Each loader converts to SPHEAR conventions at the boundary: metres, +Y up, face toward +Z,
triangles. ICT-FaceKit is stored in centimetres and MakeHuman in decimetres.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError

ICT_FILE = "ict_facekit/ict_facekit_light.npz"
MH_FILE = "makehuman/makehuman_hm08_head.npz"
MP_CANONICAL = "mediapipe_face_geometry/face_model_with_iris.obj"


def default_shared_dir() -> Path:
    """``$SPHEAR_SHARED_DATA``, else ``../shared/data`` relative to the repository root."""
    env = os.environ.get("SPHEAR_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _resolve(shared: Path | str | None, rel: str) -> Path:
    base = Path(shared) if shared is not None else default_shared_dir()
    path = base / rel
    if not path.is_file():
        raise InputError(f"source data file {path} not found (pass --shared pointing at ../shared/data)")
    return path


def quads_to_triangles(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (F, 4) polygons (-1 in slot 4 marks a triangle) into triangles.

    Returns ``(tris (T, 3) int64, source_face (T,) int64)``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    is_tri = faces[:, 3] < 0
    tri_a = faces[:, [0, 1, 2]]
    tri_b = faces[~is_tri][:, [0, 2, 3]]
    src_a = np.arange(len(faces))
    src_b = np.nonzero(~is_tri)[0]
    tris = np.concatenate([tri_a, tri_b])
    src = np.concatenate([src_a, src_b])
    order = np.argsort(src, kind="stable")
    return tris[order], src[order]


@dataclass(frozen=True)
class IctFaceKit:
    """ICT-FaceKit Light, converted to metres and triangles."""

    vertices: np.ndarray  # (V, 3) metres
    triangles: np.ndarray  # (T, 3)
    triangle_source_face: np.ndarray  # (T,) index into the original polygon list
    triangle_part: np.ndarray  # (T,) index into part_names
    vertex_part: np.ndarray  # (V,)
    part_names: tuple[str, ...]
    uv: np.ndarray  # (Vt, 2)
    triangle_uv: np.ndarray  # (T, 3) indices into uv
    identity_delta: np.ndarray  # (100, V, 3) metres, each scaled by its std
    expression_delta: np.ndarray  # (57, V, 3) metres
    expression_names: tuple[str, ...]
    landmarks68_vertex: np.ndarray  # (68,)

    def part_triangles(self, *names: str) -> np.ndarray:
        ids = [self.part_names.index(n) for n in names]
        return np.nonzero(np.isin(self.triangle_part, ids))[0]

    def part_vertices(self, *names: str) -> np.ndarray:
        ids = [self.part_names.index(n) for n in names]
        return np.nonzero(np.isin(self.vertex_part, ids))[0]


def load_ict(shared: Path | str | None = None) -> IctFaceKit:
    """Load ICT-FaceKit Light from ``shared`` (default ``../shared/data``)."""
    d = np.load(_resolve(shared, ICT_FILE), allow_pickle=False)
    tris, src = quads_to_triangles(d["faces"])
    fuv = np.asarray(d["face_uv"], dtype=np.int64)
    fuv_tri, _ = quads_to_triangles(np.where(d["faces"] < 0, -1, fuv))
    part_names = tuple(str(n) for n in d["part_names"])
    face_part = np.zeros(len(d["faces"]), np.int64)
    for i, (a, b) in enumerate(d["part_face_range"]):
        face_part[a:b] = i
    vertex_part = np.zeros(len(d["neutral_cm"]), np.int64)
    for i, (a, b) in enumerate(d["part_vertex_range"]):
        vertex_part[a:b] = i
    return IctFaceKit(
        vertices=d["neutral_cm"].astype(np.float64) * 0.01,
        triangles=tris,
        triangle_source_face=src,
        triangle_part=face_part[src],
        vertex_part=vertex_part,
        part_names=part_names,
        uv=d["uv"].astype(np.float64),
        triangle_uv=fuv_tri,
        identity_delta=d["identity_delta_cm"].astype(np.float32) * 0.01,
        expression_delta=d["expression_delta_cm"].astype(np.float32) * 0.01,
        expression_names=tuple(str(n) for n in d["expression_names"]),
        landmarks68_vertex=d["landmarks68_vertex"].astype(np.int64),
    )


@dataclass(frozen=True)
class MakeHumanHead:
    """MakeHuman hm08 head region, converted to metres and triangles (sparse targets kept)."""

    vertices: np.ndarray  # (V, 3) metres
    triangles: np.ndarray  # (T, 3)
    triangle_group: np.ndarray  # (T,)
    group_names: tuple[str, ...]
    target_names: tuple[str, ...]
    target_offsets: np.ndarray  # (NT + 1,)
    target_vertex: np.ndarray  # (K,)
    target_delta: np.ndarray  # (K, 3) metres

    def target(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Sparse target ``name`` as (vertex ids, deltas in metres)."""
        try:
            i = self.target_names.index(name)
        except ValueError:
            raise InputError(f"MakeHuman has no target {name!r}") from None
        a, b = self.target_offsets[i], self.target_offsets[i + 1]
        return self.target_vertex[a:b], self.target_delta[a:b]


def load_makehuman(shared: Path | str | None = None) -> MakeHumanHead:
    """Load the MakeHuman hm08 head from ``shared`` (default ``../shared/data``)."""
    d = np.load(_resolve(shared, MH_FILE), allow_pickle=False)
    tris, src = quads_to_triangles(d["faces"])
    return MakeHumanHead(
        vertices=d["base_vertices_dm"].astype(np.float64) * 0.1,
        triangles=tris,
        triangle_group=np.asarray(d["face_group"], np.int64)[src],
        group_names=tuple(str(n) for n in d["group_names"]),
        target_names=tuple(str(n) for n in d["target_names"]),
        target_offsets=np.asarray(d["target_offsets"], np.int64),
        target_vertex=np.asarray(d["target_vertex"], np.int64),
        target_delta=d["target_delta_dm"].astype(np.float64) * 0.1,
    )


def load_mediapipe_canonical(shared: Path | str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe's canonical face with iris: (478, 3) metres and its (898, 3) triangles."""
    path = _resolve(shared, MP_CANONICAL)
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            faces.append([int(p.split("/")[0]) - 1 for p in parts[1:4]])
    return np.asarray(verts) * 0.01, np.asarray(faces, np.int64)
