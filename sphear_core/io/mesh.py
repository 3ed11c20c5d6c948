"""Triangle-mesh files: load and save OBJ, PLY, STL and glTF/GLB with no third-party parser.

``load_mesh(path)`` and ``save_mesh(path, ...)`` pick a reader or writer from the
``LOADERS`` / ``SAVERS`` registries by file extension. Every reader returns a
:class:`MeshData` in SPHEAR's conventions (float32 ``(V, 3)`` vertices, int32 ``(F, 3)``
triangles, polygons fan-triangulated) and every problem is a
:class:`~sphear_core.errors.MeshError` whose message starts with the file name: unknown
extension, no faces, NaN/inf vertices, indices out of range, truncated or malformed data.

UV coordinates follow the OBJ/OpenGL convention, origin at the bottom-left of the image
(the glTF reader and writer flip v, since glTF puts the origin top-left). ``uv`` is a
table of ``Vt`` texture vertices and ``face_uv`` (F, 3) indexes it per face corner, so
UV seams need no vertex splitting; formats with per-vertex UVs give ``face_uv == faces``.

Writes are atomic: a temporary file in the target folder, then ``os.replace``.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sphear_core.errors import MeshError

__all__ = ["MeshData", "load_mesh", "save_mesh", "LOADERS", "SAVERS", "atomic_write_bytes", "check_mesh_arrays"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh as read from a file.

    vertices: (V, 3) float32 positions.
    faces: (F, 3) int32 vertex indices, counter-clockwise seen from outside.
    uv: (Vt, 2) float32 texture coordinates (origin bottom-left), or None.
    face_uv: (F, 3) int32 indices into ``uv`` per face corner, or None (given iff uv is).
    normals: (V, 3) float32 unit per-vertex normals from the file, or None.
    vertex_colors: (V, 3) or (V, 4) float32 in [0, 1], or None.
    texture_path: the base-colour image the file refers to (not checked to exist), or None.
    texture_bytes: the encoded base-colour image (PNG, JPEG, ...) the file embeds (a GLB's buffer
        view, a data URI), or None.
    textures: the base-colour images of a mesh whose faces use several (each a Path, not checked
        to exist, the encoded bytes of an embedded image, or None for an embedded one the file
        breaks), or None; ``texture_path`` and ``texture_bytes`` are then None.
    face_texture: (F,) int32 index of each face's image in ``textures`` (-1: none), or None (given
        iff ``textures`` is).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    texture_path: Path | None = None
    texture_bytes: bytes | None = None
    textures: tuple | None = None
    face_texture: np.ndarray | None = None


# --------------------------------------------------------------------------------------------
# shared checks


def _fail(path, msg: str) -> MeshError:
    return MeshError(f"{path}: {msg}")


def check_mesh_arrays(path, vertices, faces, *, uv=None, face_uv=None, normals=None,
                      vertex_colors=None, texture_path=None, texture_bytes=None, textures=None,
                      face_texture=None) -> MeshData:
    """Validate and convert raw arrays into a MeshData; every error names ``path``.

    Used by the readers (on what they parsed) and the writers (on what they are given).
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise _fail(path, f"vertices must have shape (V, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number):
        raise _fail(path, f"vertices must be numeric, got dtype {v.dtype}")
    v = v.astype(np.float32)  # before the finiteness check: values beyond float32's range become inf
    if v.shape[0] == 0:
        raise _fail(path, "mesh has no vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise _fail(path, f"vertex {int(np.argmax(bad))} is NaN or inf ({int(bad.sum())} such vertices)")
    f = _indices(path, faces, "faces", v.shape[0])
    if f.shape[0] == 0:
        raise _fail(path, "mesh has no faces")
    t = ft = None
    if uv is not None:
        t = np.asarray(uv, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 2:
            raise _fail(path, f"uv must have shape (Vt, 2), got {t.shape}")
        if not np.isfinite(t).all():
            raise _fail(path, f"uv {int(np.argmax(~np.isfinite(t).all(axis=1)))} is NaN or inf")
        t = t.astype(np.float32)
        if face_uv is None:
            if t.shape[0] != v.shape[0]:
                raise _fail(path, f"per-vertex uv needs one row per vertex ({v.shape[0]}), got {t.shape[0]}; "
                                  "pass face_uv for a separate UV table")
            ft = f.copy()
        else:
            ft = _indices(path, face_uv, "face_uv", t.shape[0])
            if ft.shape != f.shape:
                raise _fail(path, f"face_uv must have shape {f.shape} like faces, got {ft.shape}")
    elif face_uv is not None:
        raise _fail(path, "face_uv given without uv")
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32)
        if n.shape != v.shape:
            raise _fail(path, f"normals must have shape {v.shape}, got {n.shape}")
        if not np.isfinite(n).all():
            raise _fail(path, "normals contain NaN or inf")
    c = None
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != v.shape[0] or c.shape[1] not in (3, 4):
            raise _fail(path, f"vertex_colors must have shape ({v.shape[0]}, 3|4), got {c.shape}")
        c = c.astype(np.float32) / 255.0 if c.dtype == np.uint8 else c.astype(np.float32)
        if not np.isfinite(c).all():
            raise _fail(path, "vertex_colors contain NaN or inf")
    tex = None if texture_path is None else Path(texture_path)
    texs = fx = None
    if textures is not None or face_texture is not None:
        if textures is None or face_texture is None or t is None:
            raise _fail(path, "textures, face_texture and uv go together")
        if tex is not None or texture_bytes is not None:
            raise _fail(path, "give texture_path / texture_bytes or textures, not both")
        texs = tuple(None if x is None else bytes(x) if isinstance(x, (bytes, bytearray, memoryview)) else Path(x)
                     for x in textures)
        fx = np.asarray(face_texture)
        if fx.shape != (f.shape[0],) or not np.issubdtype(fx.dtype, np.integer):
            raise _fail(path, f"face_texture must be ({f.shape[0]},) integers, got {fx.shape} {fx.dtype}")
        if fx.size and (fx.min() < -1 or fx.max() >= len(texs)):
            raise _fail(path, f"face_texture must be in [-1, {len(texs)})")
        fx = fx.astype(np.int32)
    return MeshData(v, f, t, ft, n, c, tex, None if texture_bytes is None else bytes(texture_bytes), texs, fx)


def _indices(path, x, name: str, upper: int) -> np.ndarray:
    arr = np.asarray(x)
    if arr.size == 0:
        arr = arr.reshape(0, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _fail(path, f"{name} must have shape (F, 3), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.mod(arr, 1) == 0):
            raise _fail(path, f"{name} must hold integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= upper):
        bad = int(np.argmax(((arr < 0) | (arr >= upper)).any(axis=1)))
        raise _fail(path, f"{name}[{bad}] = {arr[bad].tolist()} is out of range [0, {upper})")
    if upper > np.iinfo(np.int32).max:
        raise _fail(path, f"too many vertices for int32 indices ({upper})")
    return arr.astype(np.int32)


def _fan(polygons: list[list[int]]) -> list[tuple[int, int, int]]:
    return [(p[0], p[k], p[k + 1]) for p in polygons for k in range(1, len(p) - 1)]


def _umask() -> int:
    """The process's umask: read from /proc where there is one (setting it to read it, the only
    portable way, would race with other threads' file creation), else set and restored."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes | Callable[[object], None]) -> Path:
    """Write ``data`` (bytes, or a function writing to a binary file object) to ``path`` atomically.

    The file gets the permissions a plain ``open(path, "wb")`` would give it (the temporary file
    it is renamed from is private while it is written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, 0o666 & ~_umask())  # what open() would give a new file
        with os.fdopen(fd, "wb") as fh:
            if callable(data):
                data(fh)
            else:
                fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


# --------------------------------------------------------------------------------------------
# OBJ


def _obj_index(path, lineno: int, token: str, count: int) -> int:
    try:
        i = int(token)
    except ValueError:
        raise _fail(path, f"line {lineno}: bad index {token!r}") from None
    if i == 0:
        raise _fail(path, f"line {lineno}: OBJ indices start at 1, got 0")
    return i - 1 if i > 0 else count + i


def _parse_map_kd(args: list[str]) -> tuple[str | None, tuple[float, float], tuple[float, float]]:
    """(file name, uv offset, uv scale) of a map_Kd line's arguments: the name after the options
    (options take a fixed number of arguments; -o / -s / -t one to three numbers, u v w), and the
    -o / -s u and v (defaults 0 and 1)."""
    fixed = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
             "-mm": 2, "-texres": 1, "-type": 1}
    uvw = {"-o": [0.0, 0.0], "-s": [1.0, 1.0]}
    i = 0
    while i < len(args) and args[i].startswith("-"):
        opt = args[i]
        i += 1
        if opt in fixed:
            i += fixed[opt]
        else:  # -o / -s / -t take one to three numbers
            n = 0
            while i < len(args) and n < 3 and _is_number(args[i]):
                if opt in uvw and n < 2:
                    uvw[opt][n] = float(args[i])
                i += 1
                n += 1
    return " ".join(args[i:]) or None, tuple(uvw["-o"]), tuple(uvw["-s"])


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _read_mtl(path: Path) -> dict[str, tuple[Path, tuple[float, float], tuple[float, float]]]:
    """Material name -> (map_Kd path, resolved against the .mtl folder; its uv offset; its uv scale)."""
    out: dict[str, tuple[Path, tuple[float, float], tuple[float, float]]] = {}
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        log.warning("%s: cannot read material library (%s)", path, exc)
        return out
    current = None
    for line in text.splitlines():
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        if parts[0] == "newmtl":
            current = " ".join(parts[1:])
        elif parts[0].lower() == "map_kd" and current is not None and current not in out:
            name, offset, scale = _parse_map_kd(parts[1:])
            if name:
                out[current] = (path.parent / name.replace("\\", "/"), offset, scale)
    return out


@dataclass
class _ObjTables:
    """What an OBJ parser read: vertex rows, uv, normals and triangles (faces fanned), each face's
    corner indices into them (0-based), the material libraries, and each triangle's material
    (an index into ``materials``, whose names may include None: no usemtl in force)."""

    verts: np.ndarray  # (V, 3|4|6|7)
    uvs: np.ndarray  # (Vt, 2)
    normals: np.ndarray  # (Vn, 3)
    faces: np.ndarray  # (F, 3)
    faces_t: np.ndarray | None  # (F, 3) when every face has vt
    faces_n: np.ndarray | None
    any_t: bool
    any_n: bool
    mtllibs: list
    materials: list
    face_material: np.ndarray  # (F,) int


def _load_obj(path: Path) -> MeshData:
    data = path.read_bytes()
    tables = _parse_obj_bulk(path, data)
    if tables is None:  # anything unusual: the line-by-line parser, which also names bad lines
        tables = _parse_obj_lines(path, data)
    return _obj_mesh(path, tables)


_OBJ_LINE = re.compile(rb"^[ \t]*(v|vt|vn|f|usemtl|mtllib)[ \t]+([^\r\n#]*)", re.M)  # (key, rest) per line
_OBJ_USEMTL = re.compile(rb"^[ \t]*usemtl[ \t]+[^\r\n#]*", re.M)  # the same lines as _OBJ_LINE's, by key
_OBJ_FACE = re.compile(rb"^[ \t]*f[ \t]+[^\r\n#]*", re.M)


def _parse_obj_bulk(path: Path, data: bytes) -> _ObjTables | None:
    """The common OBJ, parsed with one whole-file regular expression and NumPy: every 'v' line of
    one width, 'vt' of 2 or 3 numbers, 'vn' of 3, triangles only, every corner in one format
    with positive indices. None when the file is anything else."""
    if b"\\\n" in data or b"\\\r\n" in data or b"\0" in data:  # line continuations; NUL would end the parse
        return None
    by_key: dict[bytes, list[bytes]] = {}
    for key, rest in _OBJ_LINE.findall(data):
        by_key.setdefault(key, []).append(rest)

    def of(key: bytes) -> list[bytes]:
        return by_key.get(key, [])

    def rows(key: bytes, widths: tuple[int, ...]) -> np.ndarray | None:
        lines = of(key)
        if not lines:
            return np.zeros((0, widths[0]))
        found = {len(line.split()) for line in lines}
        if len(found) != 1 or not found <= set(widths):
            return None
        (w,) = found
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # text mode is not deprecated, partial reads are
            arr = np.fromstring(b" ".join(lines), sep=" ")
        return arr.reshape(len(lines), w) if arr.size == len(lines) * w else None

    verts, uvs, normals = rows(b"v", (3, 4, 6, 7)), rows(b"vt", (2, 3)), rows(b"vn", (3,))
    if verts is None or uvs is None or normals is None:
        return None
    faces = of(b"f")
    if not faces:
        return None
    corner = faces[0].split()[0]
    slashes, double = corner.count(b"/"), b"//" in corner
    if slashes > 2 or any(line.count(b"/") != 3 * slashes or len(line.split()) != 3 for line in faces):
        return None
    if double and sum(line.count(b"//") for line in faces) != 3 * len(faces):
        return None
    fields = 1 + slashes - int(double)
    blob = b" ".join(faces).replace(b"/", b" ")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        idx = np.fromstring(blob, sep=" ", dtype=np.int64)
    if idx.size != 3 * fields * len(faces) or (idx.size and idx.min() < 1):
        return None  # a bad token, or relative / zero indices
    idx = idx.reshape(len(faces), 3, fields) - 1
    t = idx[:, :, 1] if slashes >= 1 and not double else None
    n = idx[:, :, fields - 1] if slashes == 2 else None
    uses = [b" ".join(m.split()).decode("utf-8", "replace") for m in of(b"usemtl")]
    if len(set(uses)) <= 1:  # one material (or none) for every face
        materials, face_material = [uses[0] if uses else None], np.zeros(len(faces), np.int64)
    else:  # the usemtl in force at each face: by the lines' positions in the file
        marks = np.fromiter((m.start() for m in _OBJ_USEMTL.finditer(data)), np.int64)
        starts = np.fromiter((m.start() for m in _OBJ_FACE.finditer(data)), np.int64)
        if len(marks) != len(uses) or len(starts) != len(faces):
            return None
        materials = [None, *dict.fromkeys(uses)]
        code = np.array([0] + [materials.index(u) for u in uses], np.int64)
        face_material = code[np.searchsorted(marks, starts)]  # 0 before the first usemtl
    libs = [m.decode("utf-8", "replace").strip() for m in of(b"mtllib")]
    return _ObjTables(verts, uvs[:, :2], normals, idx[:, :, 0], t, n, t is not None, n is not None,
                      [lib for rest in libs for lib in _mtllib_paths(path, rest)], materials, face_material)


def _mtllib_paths(path: Path, rest: str) -> list[Path]:
    """The libraries an 'mtllib' line names: its whole rest when that is a file (names with
    spaces), else each of its words."""
    whole = path.parent / rest
    return [whole] if whole.is_file() else [path.parent / p for p in rest.split()]


def _parse_obj_lines(path: Path, data: bytes) -> _ObjTables:
    """Any OBJ, line by line: polygons (fanned), relative indices, mixed corner formats, several
    materials; errors name the line."""
    text = data.decode("utf-8", errors="replace").replace("\\\r\n", " ").replace("\\\n", " ")
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    polys_v: list[list[int]] = []
    polys_t: list[list[int]] = []
    polys_n: list[list[int]] = []
    any_t = all_t = False
    any_n = all_n = False
    first = True
    mtllibs: list[Path] = []
    material = None  # the usemtl in force
    materials: dict = {None: 0}
    poly_material: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        key = parts[0]
        try:
            if key == "v":
                verts.append([float(x) for x in parts[1:]])
            elif key == "vt":
                uvs.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
            elif key == "vn":
                normals.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif key == "f":
                if len(parts) < 4:
                    raise _fail(path, f"line {lineno}: a face needs at least 3 vertices, got {len(parts) - 1}")
                pv, pt, pn = [], [], []
                for corner in parts[1:]:
                    fields = corner.split("/")
                    pv.append(_obj_index(path, lineno, fields[0], len(verts)))
                    if len(fields) > 1 and fields[1]:
                        pt.append(_obj_index(path, lineno, fields[1], len(uvs)))
                    if len(fields) > 2 and fields[2]:
                        pn.append(_obj_index(path, lineno, fields[2], len(normals)))
                has_t, has_n = len(pt) == len(pv), len(pn) == len(pv)
                if (pt and not has_t) or (pn and not has_n):
                    raise _fail(path, f"line {lineno}: face mixes corners with and without vt/vn indices")
                any_t, any_n = any_t or has_t, any_n or has_n
                all_t = has_t if first else (all_t and has_t)
                all_n = has_n if first else (all_n and has_n)
                first = False
                polys_v.append(pv)
                polys_t.append(pt)
                polys_n.append(pn)
                poly_material.append(materials.setdefault(material, len(materials)))
            elif key == "mtllib":
                mtllibs.extend(_mtllib_paths(path, line.split("#", 1)[0].strip()[len("mtllib"):].strip()))
            elif key == "usemtl":
                material = " ".join(parts[1:])
        except MeshError:
            raise
        except (ValueError, IndexError):
            raise _fail(path, f"line {lineno}: cannot parse {line.strip()[:80]!r}") from None

    if not polys_v:
        raise _fail(path, "mesh has no faces")
    widths = {len(v) for v in verts}
    if widths - {3, 4, 6, 7}:
        raise _fail(path, f"'v' lines must have 3, 4 (x y z w) or 6/7 (x y z r g b [a]) numbers, got {sorted(widths)}")
    if len(widths) > 1:  # mixed: positions only
        verts = [v[:3] for v in verts]

    def fan(polys):
        return np.asarray(_fan(polys), dtype=np.int64).reshape(-1, 3)

    return _ObjTables(np.asarray(verts, np.float64).reshape(len(verts), -1 if verts else 3),
                      np.asarray(uvs, np.float64).reshape(-1, 2), np.asarray(normals, np.float64).reshape(-1, 3),
                      fan(polys_v), fan(polys_t) if all_t else None, fan(polys_n) if all_n else None,
                      any_t, any_n, mtllibs, list(materials),
                      np.repeat(np.asarray(poly_material, np.int64), [len(p) - 2 for p in polys_v]))


def _obj_mesh(path: Path, t: _ObjTables) -> MeshData:
    colors = t.verts[:, 3:] if t.verts.shape[1] in (6, 7) else None
    vertices = t.verts[:, :3]
    uv = face_uv = None
    if t.faces_t is not None:
        uv, face_uv = t.uvs, t.faces_t
    elif t.any_t:
        log.warning("%s: only some faces have texture coordinates; ignoring uv", path)
    vn = None
    if t.faces_n is not None and len(t.normals):
        vn = _corner_normals_to_vertices(vertices.shape[0], t.faces, t.faces_n, t.normals, path)
    elif t.any_n:
        log.warning("%s: only some faces have normals; ignoring vn", path)

    maps: dict[str, tuple[Path, tuple[float, float], tuple[float, float]]] = {}
    for lib in t.mtllibs:
        for name, tex in _read_mtl(lib).items():
            maps.setdefault(name, tex)  # the first library to define a material wins
    used = np.unique(t.face_material)
    if any(t.materials[i] is not None for i in used):  # per material; faces under no usemtl have none
        key_of = [None if m is None else maps.get(m) for m in t.materials]
    else:  # no usemtl: the library's first texture
        key_of = [next(iter(maps.values()), None)] * len(t.materials)
    found = sorted({key_of[i] for i in used} - {None})
    texture = textures = face_texture = None
    if len(found) == 1:
        texture = found[0][0]
        if uv is not None and found[0][1:] != ((0.0, 0.0), (1.0, 1.0)):
            (ou, ov), (su, sv) = found[0][1:]
            uv = uv * (su, sv) + (ou, ov)  # map_Kd -s scales the texture coordinates, -o then offsets them
    elif found and uv is not None:  # several images, or one under several -o / -s: per face
        images = sorted({f[0] for f in found})
        code = np.array([-1 if k is None else images.index(k[0]) for k in key_of], np.int64)
        face_texture = code[t.face_material]
        offset = np.array([(0.0, 0.0) if k is None else k[1] for k in key_of])[t.face_material]
        scale = np.array([(1.0, 1.0) if k is None else k[2] for k in key_of])[t.face_material]
        if np.any(offset != 0.0) or np.any(scale != 1.0):  # the uv of each face corner, moved as its material says
            uv = (uv[face_uv] * scale[:, None] + offset[:, None]).reshape(-1, 2)
            face_uv = np.arange(len(uv)).reshape(-1, 3)
        textures = tuple(images)
        log.info("%s: its faces use %d texture images (%s)", path, len(images), ", ".join(i.name for i in images))
    return check_mesh_arrays(path, vertices, t.faces, uv=uv, face_uv=face_uv, normals=vn, vertex_colors=colors,
                             texture_path=texture, textures=textures, face_texture=face_texture)


def _corner_normals_to_vertices(num_vertices: int, faces, face_n, normals, path) -> np.ndarray | None:
    """Average per-corner normals onto vertices (identical where the file shares them)."""
    if face_n.size and (face_n.min() < 0 or face_n.max() >= len(normals)):
        raise _fail(path, f"normal index out of range [0, {len(normals)})")
    acc = np.zeros((num_vertices, 3))
    np.add.at(acc, faces.ravel(), normals[face_n.ravel()])
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), 0.0)


def _save_obj(path: Path, mesh: MeshData) -> None:
    def write(fh) -> None:
        fh.write(b"# written by sphear_core\n")
        rows = mesh.vertices if mesh.vertex_colors is None else np.hstack([mesh.vertices, mesh.vertex_colors[:, :3]])
        fmt = "v" + " %.9g" * rows.shape[1] + "\n"
        fh.write("".join(fmt % tuple(r) for r in rows.tolist()).encode())
        if mesh.uv is not None:
            fh.write("".join("vt %.9g %.9g\n" % tuple(r) for r in mesh.uv.tolist()).encode())
            corners = np.stack([mesh.faces + 1, mesh.face_uv + 1], axis=-1).reshape(-1, 6)
            fh.write("".join("f %d/%d %d/%d %d/%d\n" % tuple(r) for r in corners.tolist()).encode())
        else:
            fh.write("".join("f %d %d %d\n" % tuple(r) for r in (mesh.faces + 1).tolist()).encode())

    atomic_write_bytes(path, write)


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


@dataclass
class _PlyProperty:
    name: str
    dtype: str  # numpy kind+size, e.g. "f4"; for a list, the item type
    count_dtype: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProperty]


def _ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int, list[str]]:
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise _fail(path, "not a PLY file (no 'ply' magic line)")
    end = data.find(b"end_header")
    if end < 0:
        raise _fail(path, "PLY header has no end_header (truncated?)")
    body = data.find(b"\n", end)
    if body < 0:
        raise _fail(path, "PLY header is truncated after end_header")
    fmt = None
    elements: list[_PlyElement] = []
    comments: list[str] = []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        parts = raw.split()
        if not parts:
            continue
        try:
            if parts[0] == "format":
                fmt = parts[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise _fail(path, f"unknown PLY format {fmt!r}")
            elif parts[0] == "element":
                elements.append(_PlyElement(parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                if not elements:
                    raise _fail(path, "PLY property before any element")
                if parts[1] == "list":
                    elements[-1].props.append(_PlyProperty(parts[4], _PLY_TYPES[parts[3]], _PLY_TYPES[parts[2]]))
                else:
                    elements[-1].props.append(_PlyProperty(parts[2], _PLY_TYPES[parts[1]]))
            elif parts[0] in ("comment", "obj_info"):
                comments.append(raw.split(None, 1)[1] if len(parts) > 1 else "")
        except (IndexError, ValueError, KeyError):
            raise _fail(path, f"bad PLY header line {raw.strip()!r}") from None
    if fmt is None:
        raise _fail(path, "PLY header has no format line")
    for el in elements:
        if el.count < 0:
            raise _fail(path, f"PLY element {el.name!r} has negative count {el.count}")
    return fmt, elements, body + 1, comments


def _ply_binary_element(path, buf: bytes, off: int, el: _PlyElement, endian: str):
    """Read one element; returns ({property: array or list of arrays}, new offset)."""
    trunc = f"PLY data is truncated in element {el.name!r}"
    lists = [p for p in el.props if p.count_dtype is not None]
    if not lists:
        dt = np.dtype([(p.name, endian + p.dtype) for p in el.props])
        end = off + dt.itemsize * el.count
        if end > len(buf):
            raise _fail(path, f"{trunc} (needs {end} bytes, file has {len(buf)})")
        arr = np.frombuffer(buf, dt, el.count, off)
        return {p.name: arr[p.name] for p in el.props}, end
    if el.count == 0:
        return {p.name: np.zeros((0, 0)) if p.count_dtype else np.zeros(0) for p in el.props}, off
    # Fast path: every list has the length of the first record's (true of nearly all files).
    lengths, o = {}, off
    try:
        for p in el.props:
            if p.count_dtype is None:
                o += np.dtype(p.dtype).itemsize
            else:
                (n,) = struct.unpack_from(endian + _STRUCT[p.count_dtype], buf, o)
                lengths[p.name] = n
                o += np.dtype(p.count_dtype).itemsize + n * np.dtype(p.dtype).itemsize
    except struct.error:
        raise _fail(path, trunc) from None
    fields = []
    for p in el.props:
        if p.count_dtype is None:
            fields.append((p.name, endian + p.dtype))
        else:
            fields.append((p.name + "\0n", endian + p.count_dtype))
            fields.append((p.name, endian + p.dtype, (lengths[p.name],)))
    dt = np.dtype(fields)
    end = off + dt.itemsize * el.count
    if end <= len(buf):
        arr = np.frombuffer(buf, dt, el.count, off)
        if all(np.all(arr[p.name + "\0n"] == lengths[p.name]) for p in lists):
            return {p.name: arr[p.name] for p in el.props}, end
    # Slow path: variable-length lists (e.g. mixed triangles and quads).
    out: dict[str, list] = {p.name: [] for p in el.props}
    o = off
    try:
        for _ in range(el.count):
            for p in el.props:
                if p.count_dtype is None:
                    (val,) = struct.unpack_from(endian + _STRUCT[p.dtype], buf, o)
                    o += np.dtype(p.dtype).itemsize
                    out[p.name].append(val)
                else:
                    (n,) = struct.unpack_from(endian + _STRUCT[p.count_dtype], buf, o)
                    o += np.dtype(p.count_dtype).itemsize
                    out[p.name].append(list(struct.unpack_from(f"{endian}{n}{_STRUCT[p.dtype]}", buf, o)))
                    o += n * np.dtype(p.dtype).itemsize
    except struct.error:
        raise _fail(path, trunc) from None
    return {p.name: (out[p.name] if p.count_dtype else np.asarray(out[p.name])) for p in el.props}, o


def _ply_ascii_elements(path, text: str, elements: list[_PlyElement]) -> dict[str, dict]:
    tokens = text.split()
    pos = 0
    result: dict[str, dict] = {}
    for el in elements:
        trunc = f"PLY data is truncated in element {el.name!r}"
        lists = [p for p in el.props if p.count_dtype is not None]
        if not lists:
            n = el.count * len(el.props)
            if pos + n > len(tokens):
                raise _fail(path, trunc)
            arr = _ascii_numbers(path, tokens[pos:pos + n], el).reshape(el.count, len(el.props))
            pos += n
            result[el.name] = {p.name: arr[:, k] for k, p in enumerate(el.props)}
            continue
        if el.count == 0:
            result[el.name] = {p.name: [] for p in el.props}
            continue
        # Fast path as in binary: fixed list lengths taken from the first record.
        width, o, lengths = 0, pos, {}
        try:
            for p in el.props:
                if p.count_dtype is None:
                    width += 1
                    o += 1
                else:
                    lengths[p.name] = int(float(tokens[o]))
                    width += 1 + lengths[p.name]
                    o += 1 + lengths[p.name]
        except (IndexError, ValueError):
            raise _fail(path, trunc) from None
        n = el.count * width
        if pos + n <= len(tokens):
            arr = _ascii_numbers(path, tokens[pos:pos + n], el).reshape(el.count, width)
            cols, c, ok = {}, 0, True
            for p in el.props:
                if p.count_dtype is None:
                    cols[p.name] = arr[:, c]
                    c += 1
                else:
                    ok = ok and bool(np.all(arr[:, c] == lengths[p.name]))
                    cols[p.name] = arr[:, c + 1:c + 1 + lengths[p.name]]
                    c += 1 + lengths[p.name]
            if ok:
                result[el.name] = cols
                pos += n
                continue
        out: dict[str, list] = {p.name: [] for p in el.props}
        try:
            for _ in range(el.count):
                for p in el.props:
                    if p.count_dtype is None:
                        out[p.name].append(float(tokens[pos]))
                        pos += 1
                    else:
                        k = int(float(tokens[pos]))
                        out[p.name].append([float(t) for t in tokens[pos + 1:pos + 1 + k]])
                        if len(out[p.name][-1]) != k:
                            raise IndexError
                        pos += 1 + k
        except IndexError:
            raise _fail(path, trunc) from None
        except ValueError:
            raise _fail(path, f"non-numeric value in PLY element {el.name!r}") from None
        result[el.name] = {p.name: (out[p.name] if p.count_dtype else np.asarray(out[p.name])) for p in el.props}
    return result


def _ascii_numbers(path, tokens: list[str], el: _PlyElement) -> np.ndarray:
    try:
        return np.asarray(tokens, dtype=np.float64)
    except ValueError:
        raise _fail(path, f"non-numeric value in PLY element {el.name!r}") from None


def _ply_color(col: np.ndarray) -> np.ndarray:
    if np.issubdtype(col.dtype, np.integer):
        return col.astype(np.float64) / float(np.iinfo(col.dtype).max)
    # ascii data is parsed as float64; integer-typed channels hold 0..255
    return col.astype(np.float64)


def _load_ply(path: Path) -> MeshData:
    data = path.read_bytes()
    fmt, elements, start, comments = _ply_header(path, data)
    if fmt == "ascii":
        parsed = _ply_ascii_elements(path, data[start:].decode("ascii", errors="replace"), elements)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        parsed, off = {}, start
        for el in elements:
            parsed[el.name], off = _ply_binary_element(path, data, off, el, endian)
    els = {el.name: el for el in elements}
    if "vertex" not in parsed:
        raise _fail(path, "PLY file has no vertex element")
    vx = parsed["vertex"]
    if not {"x", "y", "z"} <= set(vx):
        raise _fail(path, f"PLY vertex element lacks x/y/z (has {sorted(vx)})")
    vertices = np.stack([np.asarray(vx[k], dtype=np.float64) for k in "xyz"], axis=1)
    vtypes = {p.name: p.dtype for p in els["vertex"].props}

    colors = None
    chans = [c for c in ("red", "green", "blue", "alpha") if c in vx]
    if chans[:3] == ["red", "green", "blue"]:
        cols = []
        for c in chans:
            col = np.asarray(vx[c])
            if fmt == "ascii" and vtypes[c][0] in "iu":
                col = col / float(np.iinfo(np.dtype(vtypes[c])).max)
            cols.append(_ply_color(col))
        colors = np.stack(cols, axis=1)
    normals = None
    if {"nx", "ny", "nz"} <= set(vx):
        normals = np.stack([np.asarray(vx[k], dtype=np.float64) for k in ("nx", "ny", "nz")], axis=1)

    uv = face_uv = None
    for a, b in (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t")):
        if a in vx and b in vx:
            uv = np.stack([np.asarray(vx[a], np.float64), np.asarray(vx[b], np.float64)], axis=1)
            break

    if "face" not in parsed or els["face"].count == 0:
        raise _fail(path, "mesh has no faces")
    fx = parsed["face"]
    key = next((k for k in ("vertex_indices", "vertex_index") if k in fx), None)
    if key is None:
        raise _fail(path, f"PLY face element has no vertex_indices list (has {sorted(fx)})")
    faces, corner_of = _ply_triangulate(path, fx[key])
    if "texcoord" in fx:  # MeshLab-style per-corner UVs: 2 floats per polygon corner
        table = _ply_corner_uvs(fx[key], fx["texcoord"])
        if table is None:
            log.warning("%s: PLY texcoord lengths do not match the faces; ignoring them", path)
        else:
            uv, inverse = np.unique(table, axis=0, return_inverse=True)
            face_uv = inverse.reshape(-1)[corner_of]
    texture = None
    for c in comments:
        parts = c.split(None, 1)
        if len(parts) == 2 and parts[0] == "TextureFile":
            texture = path.parent / parts[1].strip()
            break
    return check_mesh_arrays(path, vertices, faces, uv=uv, face_uv=face_uv, normals=normals,
                             vertex_colors=colors, texture_path=texture)


def _ply_corner_uvs(polys, texcoords) -> np.ndarray | None:
    """(corners, 2) UVs in polygon-corner order, or None if some polygon's list has the wrong length."""
    if isinstance(polys, np.ndarray) and isinstance(texcoords, np.ndarray) and polys.ndim == texcoords.ndim == 2:
        if texcoords.shape != (polys.shape[0], 2 * polys.shape[1]):
            return None
        return texcoords.reshape(-1, 2).astype(np.float64)
    rows = []
    for p, t in zip(polys, texcoords, strict=True):
        if len(t) != 2 * len(p):
            return None
        rows.append(np.asarray(t, np.float64).reshape(-1, 2))
    return np.concatenate(rows) if rows else None


def _ply_triangulate(path, polys) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate PLY polygons; returns faces (F, 3) and, per triangle corner, its flat corner number."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        n, k = polys.shape
        if k < 3:
            raise _fail(path, f"PLY faces have {k} vertices; at least 3 are needed")
        polys = polys.astype(np.int64) if np.issubdtype(polys.dtype, np.integer) else _int_faces(path, polys)
        fan = np.stack([np.zeros(k - 2, np.int64), np.arange(1, k - 1), np.arange(2, k)], axis=1)  # (k-2, 3)
        faces = polys[:, fan].reshape(-1, 3)
        corner = (np.arange(n)[:, None, None] * k + fan[None]).reshape(-1, 3)
        return faces, corner
    tris, corners, base = [], [], 0
    for i, p in enumerate(polys):
        if len(p) < 3:
            raise _fail(path, f"PLY face {i} has {len(p)} vertices; at least 3 are needed")
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
            corners.append((base, base + k, base + k + 1))
        base += len(p)
    return _int_faces(path, np.asarray(tris).reshape(-1, 3)), np.asarray(corners, np.int64).reshape(-1, 3)


def _int_faces(path, arr: np.ndarray) -> np.ndarray:
    if arr.size and not np.issubdtype(arr.dtype, np.integer) and not np.all(np.mod(arr, 1) == 0):
        raise _fail(path, "PLY face indices are not integers")
    return arr.astype(np.int64)


def _save_ply(path: Path, mesh: MeshData) -> None:
    v_count, f_count = len(mesh.vertices), len(mesh.faces)
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", "comment written by sphear_core",
              f"element vertex {v_count}", "property float x", "property float y", "property float z"]
    per_vertex_uv = per_corner_uv = None
    if mesh.uv is not None:
        candidate = np.zeros((v_count, 2), np.float32)
        candidate[mesh.faces.ravel()] = mesh.uv[mesh.face_uv.ravel()]
        if np.array_equal(candidate[mesh.faces], mesh.uv[mesh.face_uv]):
            per_vertex_uv = candidate
            vfields += [("s", "<f4"), ("t", "<f4")]
            header += ["property float s", "property float t"]
        else:  # seams: store UVs per face corner, as MeshLab does
            per_corner_uv = mesh.uv[mesh.face_uv].reshape(f_count, 6)
    if mesh.vertex_colors is not None:
        names = ["red", "green", "blue", "alpha"][: mesh.vertex_colors.shape[1]]
        vfields += [(n, "u1") for n in names]
        header += [f"property uchar {n}" for n in names]
    header += [f"element face {f_count}", "property list uchar int vertex_indices"]
    ffields = [("n", "u1"), ("idx", "<i4", (3,))]
    if per_corner_uv is not None:
        header.append("property list uchar float texcoord")
        ffields += [("tn", "u1"), ("tc", "<f4", (6,))]
    header.append("end_header")

    vrec = np.zeros(v_count, dtype=vfields)
    for k, axis in enumerate("xyz"):
        vrec[axis] = mesh.vertices[:, k]
    if per_vertex_uv is not None:
        vrec["s"], vrec["t"] = per_vertex_uv[:, 0], per_vertex_uv[:, 1]
    if mesh.vertex_colors is not None:
        c8 = np.round(np.clip(mesh.vertex_colors, 0.0, 1.0) * 255.0).astype(np.uint8)
        for k, n in enumerate(["red", "green", "blue", "alpha"][: c8.shape[1]]):
            vrec[n] = c8[:, k]
    frec = np.zeros(f_count, dtype=ffields)
    frec["n"] = 3
    frec["idx"] = mesh.faces
    if per_corner_uv is not None:
        frec["tn"] = 6
        frec["tc"] = per_corner_uv
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vrec.tobytes() + frec.tobytes())


# --------------------------------------------------------------------------------------------
# STL

_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("tri", "<f4", (3, 3)), ("attr", "<u2")])


def _load_stl(path: Path) -> MeshData:
    data = path.read_bytes()
    binary = False
    if len(data) >= 84:
        (n,) = struct.unpack_from("<I", data, 80)
        binary = len(data) == 84 + 50 * n or not data[:5].lower() == b"solid"
    if binary:
        (n,) = struct.unpack_from("<I", data, 80)
        if len(data) < 84 + 50 * n:
            raise _fail(path, f"binary STL is truncated: {n} triangles need {84 + 50 * n} bytes, file has {len(data)}")
        tris = np.frombuffer(data, _STL_RECORD, n, 84)["tri"].astype(np.float64)
    elif data[:5].lower() == b"solid":
        coords = []
        for lineno, line in enumerate(data.decode("ascii", errors="replace").splitlines(), 1):
            parts = line.split()
            if parts and parts[0] == "vertex":
                try:
                    coords.append([float(x) for x in parts[1:4]])
                except (ValueError, IndexError):
                    raise _fail(path, f"line {lineno}: bad vertex {line.strip()!r}") from None
        if len(coords) % 3:
            raise _fail(path, f"ASCII STL has {len(coords)} vertices, not a multiple of 3 (truncated?)")
        tris = np.asarray(coords, dtype=np.float64).reshape(-1, 3, 3)
    else:
        raise _fail(path, "not an STL file (too short for binary and no 'solid' header)")
    if len(tris) == 0:
        raise _fail(path, "mesh has no faces")
    flat = tris.reshape(-1, 3)
    if not np.isfinite(flat).all():
        bad = int(np.argmax(~np.isfinite(flat).all(axis=1)))
        raise _fail(path, f"vertex {bad} is NaN or inf")
    # STL stores each triangle's corners separately; weld corners with identical coordinates.
    vertices, inverse = np.unique(flat, axis=0, return_inverse=True)
    return check_mesh_arrays(path, vertices, inverse.reshape(-1, 3))


def _save_stl(path: Path, mesh: MeshData) -> None:
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    rec = np.zeros(len(tri), _STL_RECORD)
    rec["normal"] = np.where(length > 0, normal / np.where(length > 0, length, 1.0), 0.0)
    rec["tri"] = tri
    head = b"binary STL written by sphear_core".ljust(80, b" ") + struct.pack("<I", len(tri))
    atomic_write_bytes(path, head + rec.tobytes())


# --------------------------------------------------------------------------------------------
# glTF (the format lives in gltf.py; imported lazily because gltf.py imports this module)


def _load_gltf(path: Path) -> MeshData:
    from sphear_core.io.gltf import load_gltf

    return load_gltf(path)


def _save_glb(path: Path, mesh: MeshData) -> None:
    from sphear_core.io.gltf import save_glb

    save_glb(path, mesh.vertices, mesh.faces, uv=mesh.uv, face_uv=mesh.face_uv, vertex_colors=mesh.vertex_colors)


# --------------------------------------------------------------------------------------------
# registry and public entry points

#: Extension (lower case, with dot) -> reader taking a Path and returning MeshData.
LOADERS: dict[str, Callable[[Path], MeshData]] = {
    ".obj": _load_obj,
    ".ply": _load_ply,
    ".stl": _load_stl,
    ".glb": _load_gltf,
    ".gltf": _load_gltf,
}

#: Extension (lower case, with dot) -> writer taking a Path and a validated MeshData.
SAVERS: dict[str, Callable[[Path, MeshData], None]] = {
    ".obj": _save_obj,
    ".ply": _save_ply,
    ".stl": _save_stl,
    ".glb": _save_glb,
}


def load_mesh(path) -> MeshData:
    """Read a triangle mesh (OBJ, PLY, STL, glTF or GLB, chosen by extension) into a MeshData.

    Raises MeshError naming the file for an unknown extension and for unusable content,
    and FileNotFoundError when there is no such file.
    """
    path = Path(path)
    loader = LOADERS.get(path.suffix.lower())
    if loader is None:
        raise _fail(path, f"unknown mesh extension {path.suffix!r}; supported: {sorted(LOADERS)}")
    return loader(path)


def save_mesh(path, vertices, faces, *, uv=None, face_uv=None, vertex_colors=None) -> Path:
    """Write a triangle mesh to ``path`` (OBJ, binary little-endian PLY, STL or GLB, by extension).

    vertices: (V, 3). faces: (F, 3) int. uv: (Vt, 2) with origin bottom-left, or None.
    face_uv: (F, 3) indices into uv per face corner; None means uv is per vertex (Vt == V).
    vertex_colors: (V, 3|4) float in [0, 1] or uint8 (OBJ writes RGB only; STL none).
    The write is atomic. Returns the path. Raises MeshError naming the file for bad arrays.
    """
    path = Path(path)
    saver = SAVERS.get(path.suffix.lower())
    if saver is None:
        raise _fail(path, f"unknown mesh extension {path.suffix!r} for writing; supported: {sorted(SAVERS)}")
    mesh = check_mesh_arrays(path, vertices, faces, uv=uv, face_uv=face_uv, vertex_colors=vertex_colors)
    if path.suffix.lower() == ".stl" and (mesh.uv is not None or mesh.vertex_colors is not None):
        log.warning("%s: STL stores neither uv nor colours; writing geometry only", path)
    saver(path, mesh)
    return path
