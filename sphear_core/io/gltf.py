"""glTF 2.0: a small reader (GLB and .gltf, json + struct only) and a GLB writer.

Reading (:func:`load_gltf`) merges every triangle primitive of every mesh node in the
default scene into one :class:`~sphear_core.io.mesh.MeshData`, with node transforms
applied (POSITION, NORMAL, TEXCOORD_0, COLOR_0, indices; strips and fans are
triangulated; sparse and normalized accessors are supported). Skins and morph targets
are not applied: you get the bind-pose mesh.

Writing goes through :class:`GltfBuilder`, which accumulates one binary buffer plus the
JSON that indexes it (buffer views, accessors, meshes, nodes, skins, materials) and
packs a GLB. :func:`save_glb` builds one mesh from SPHEAR arrays: POSITION with min/max,
NORMAL (area-weighted, computed before seam splitting so seams stay smooth), TEXCOORD_0
(vertices split on UV seams; v flipped to glTF's top-left origin), COLOR_0, uint32
indices, and optionally a skin (joint nodes, JOINTS_0/WEIGHTS_0, inverse bind matrices),
POSITION morph targets and a base-colour PNG material.
"""

from __future__ import annotations

import base64
import json
import logging
import struct
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sphear_core.errors import MeshError
from sphear_core.io.mesh import MeshData, atomic_write_bytes, check_mesh_arrays

__all__ = ["load_gltf", "save_glb", "GltfBuilder", "GltfReader", "GltfSkin", "vertex_normals",
           "split_uv_seams"]

log = logging.getLogger(__name__)

GLB_MAGIC = 0x46546C67  # b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963

_COMPONENT_DTYPES = {5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2", 5125: "u4", 5126: "f4"}
_DTYPE_COMPONENTS = {np.dtype(v): k for k, v in _COMPONENT_DTYPES.items()}
_TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Extensions that change how geometry is stored; without them the file cannot be read.
_UNSUPPORTED_REQUIRED = {"KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression"}


def _fail(path, msg: str) -> MeshError:
    return MeshError(f"{path}: {msg}")


# --------------------------------------------------------------------------------------------
# reading


class GltfReader:
    """A parsed glTF document: ``doc`` (the JSON) and :meth:`accessor` to read its data."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        data = self.path.read_bytes()
        self._bin: bytes | None = None
        if data[:4] == b"glTF":
            self.doc = self._parse_glb(data)
        else:
            try:
                self.doc = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise _fail(self.path, f"not a glTF file (neither GLB nor JSON: {exc})") from None
        if not isinstance(self.doc, dict) or str(self.doc.get("asset", {}).get("version", "")).split(".")[0] != "2":
            raise _fail(self.path, "not a glTF 2.0 document (asset.version is missing or not 2.x)")
        bad = _UNSUPPORTED_REQUIRED & set(self.doc.get("extensionsRequired", []))
        if bad:
            raise _fail(self.path, f"uses compressed geometry ({', '.join(sorted(bad))}), which is not supported")
        self._buffers: dict[int, bytes] = {}

    def _parse_glb(self, data: bytes) -> dict:
        if len(data) < 20:
            raise _fail(self.path, f"GLB is truncated: {len(data)} bytes, the header alone needs 20")
        magic, version, length = struct.unpack_from("<III", data, 0)
        if version != 2:
            raise _fail(self.path, f"GLB container version {version}; only 2 is supported")
        if length > len(data):
            raise _fail(self.path, f"GLB is truncated: header says {length} bytes, file has {len(data)}")
        off, doc = 12, None
        while off + 8 <= length:
            size, kind = struct.unpack_from("<II", data, off)
            if off + 8 + size > length:
                raise _fail(self.path, f"GLB chunk at byte {off} is truncated ({size} bytes announced)")
            chunk = data[off + 8: off + 8 + size]
            if kind == CHUNK_JSON and doc is None:
                try:
                    doc = json.loads(chunk.decode("utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise _fail(self.path, f"GLB JSON chunk is not valid JSON ({exc})") from None
            elif kind == CHUNK_BIN and self._bin is None:
                self._bin = chunk
            off += 8 + size + (-size % 4 if off + 8 + size < length else 0)
        if doc is None:
            raise _fail(self.path, "GLB has no JSON chunk")
        return doc

    def _list(self, name: str) -> list:
        return self.doc.get(name, [])

    def _item(self, name: str, index) -> dict:
        items = self._list(name)
        if not isinstance(index, int) or not 0 <= index < len(items):
            raise _fail(self.path, f"{name}[{index}] does not exist ({len(items)} {name})")
        return items[index]

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buf = self._item("buffers", index)
            uri = buf.get("uri")
            if uri is None:
                if self._bin is None or index != 0:
                    raise _fail(self.path, f"buffers[{index}] has no uri and there is no GLB binary chunk")
                raw = self._bin
            elif uri.startswith("data:"):
                try:
                    raw = base64.b64decode(uri.split(",", 1)[1])
                except (IndexError, ValueError):
                    raise _fail(self.path, f"buffers[{index}] has a malformed data URI") from None
            else:
                file = self.path.parent / urllib.parse.unquote(uri)
                try:
                    raw = file.read_bytes()
                except OSError as exc:
                    raise _fail(self.path, f"cannot read buffer file {file} ({exc})") from None
            if len(raw) < buf.get("byteLength", 0):
                raise _fail(self.path, f"buffers[{index}] is truncated: {len(raw)} bytes, "
                                       f"byteLength says {buf['byteLength']}")
            self._buffers[index] = raw
        return self._buffers[index]

    def _view(self, index: int) -> tuple[bytes, int, int, int | None]:
        view = self._item("bufferViews", index)
        raw = self.buffer(view.get("buffer", -1))
        start, length = view.get("byteOffset", 0), view.get("byteLength", 0)
        if start + length > len(raw):
            raise _fail(self.path, f"bufferViews[{index}] runs past the end of its buffer (truncated data)")
        return raw, start, length, view.get("byteStride")

    def view_bytes(self, index: int) -> bytes:
        """The bytes of buffer view ``index`` (e.g. an embedded image)."""
        raw, start, length, _ = self._view(index)
        return raw[start:start + length]

    def _dense(self, view_index, offset: int, count: int, dtype: np.dtype, ncomp: int, what: str) -> np.ndarray:
        raw, start, length, stride = self._view(view_index)
        elem = dtype.itemsize * ncomp
        stride = stride or elem
        need = offset + (stride * (count - 1) + elem if count else 0)
        if need > length:
            raise _fail(self.path, f"{what} needs {need} bytes but its buffer view has {length} (truncated data)")
        arr = np.ndarray((count, ncomp), dtype=dtype, buffer=raw, offset=start + offset,
                         strides=(stride, dtype.itemsize))
        return arr.copy()

    def accessor(self, index: int) -> np.ndarray:
        """Accessor ``index`` as a (count, components) array; normalized integers become floats."""
        acc = self._item("accessors", index)
        what = f"accessors[{index}]"
        try:
            dtype = np.dtype("<" + _COMPONENT_DTYPES[acc["componentType"]])
            ncomp = _TYPE_SIZES[acc["type"]]
            count = int(acc["count"])
        except KeyError as exc:
            raise _fail(self.path, f"{what} has a missing or unknown field {exc}") from None
        if "bufferView" in acc:
            arr = self._dense(acc["bufferView"], acc.get("byteOffset", 0), count, dtype, ncomp, what)
        else:
            arr = np.zeros((count, ncomp), dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse["count"])
            idx_dtype = np.dtype("<" + _COMPONENT_DTYPES[sparse["indices"]["componentType"]])
            idx = self._dense(sparse["indices"]["bufferView"], sparse["indices"].get("byteOffset", 0), n,
                              idx_dtype, 1, what + ".sparse.indices")[:, 0].astype(np.int64)
            vals = self._dense(sparse["values"]["bufferView"], sparse["values"].get("byteOffset", 0), n,
                               dtype, ncomp, what + ".sparse.values")
            if idx.size and (idx.min() < 0 or idx.max() >= count):
                raise _fail(self.path, f"{what} has sparse indices outside [0, {count})")
            arr[idx] = vals
        if acc.get("normalized") and dtype.kind in "iu":
            top = float(np.iinfo(dtype).max)
            return np.maximum(arr.astype(np.float64) / top, -1.0)
        return arr

    def scene_meshes(self) -> list[tuple[int, np.ndarray]]:
        """(mesh index, 4x4 world matrix) for every mesh node in the default scene."""
        nodes = self._list("nodes")
        scenes = self._list("scenes")
        if scenes:
            roots = self._item("scenes", self.doc.get("scene", 0)).get("nodes", [])
        elif nodes:
            children = {c for n in nodes for c in n.get("children", [])}
            roots = [i for i in range(len(nodes)) if i not in children]
        else:
            return [(i, np.eye(4)) for i in range(len(self._list("meshes")))]
        out: list[tuple[int, np.ndarray]] = []
        stack = [(r, np.eye(4), 0) for r in reversed(roots)]
        while stack:
            i, parent, depth = stack.pop()
            if depth > len(nodes):
                raise _fail(self.path, "node hierarchy has a cycle")
            node = self._item("nodes", i)
            world = parent @ _node_matrix(node)
            if "mesh" in node:
                out.append((node["mesh"], world))
            stack.extend((c, world, depth + 1) for c in reversed(node.get("children", [])))
        return out

    def _base_color_texture(self, material_index) -> dict:
        """The material's ``baseColorTexture`` textureInfo ({} when it has none or there is no material)."""
        if material_index is None:
            return {}
        return self._item("materials", material_index).get("pbrMetallicRoughness", {}).get("baseColorTexture") or {}

    def _base_color_image(self, material_index) -> tuple[int, dict] | tuple[None, None]:
        """(index, entry) of the material's base-colour image in ``images``, or (None, None)."""
        tex = self._base_color_texture(material_index)
        if not tex:
            return None, None
        source = self._item("textures", tex.get("index")).get("source")
        return (None, None) if source is None else (source, self._item("images", source))

    def texture_path(self, material_index) -> Path | None:
        """Path of the material's base-colour image when it is an external file, else None."""
        uri = (self._base_color_image(material_index)[1] or {}).get("uri")
        if not uri or uri.startswith("data:"):
            return None
        return self.path.parent / urllib.parse.unquote(uri)

    def texture_bytes(self, material_index) -> bytes | None:
        """The encoded bytes (PNG, JPEG, ...) of the material's base-colour image when the file
        embeds it, in a buffer view or a data URI; None when it has none or names an external file."""
        index, image = self._base_color_image(material_index)
        if image is None:
            return None
        if "bufferView" in image:
            return self.view_bytes(image["bufferView"])
        uri = image.get("uri") or ""
        if not uri.startswith("data:"):
            return None
        try:
            return base64.b64decode(uri.split(",", 1)[1], validate=True)
        except (IndexError, ValueError):
            raise _fail(self.path, f"images[{index}] has a malformed data URI") from None


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # stored column-major
    t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
    x, y, z, w = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
    s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = rot * s[None, :]
    m[:3, 3] = t
    return m


def _triangles(path, indices: np.ndarray, mode: int, where: str) -> np.ndarray:
    n = len(indices)
    if mode == 4:
        if n % 3:
            raise _fail(path, f"{where}: {n} indices is not a multiple of 3")
        return indices.reshape(-1, 3)
    if n < 3:
        return np.zeros((0, 3), np.int64)
    i = np.arange(n - 2)
    if mode == 5:  # strip: every other triangle flips to keep the winding
        odd = i % 2
        return np.stack([indices[i], indices[i + 1 + odd], indices[i + 2 - odd]], axis=1)
    return np.stack([indices[i + 1], indices[i + 2], np.full(n - 2, indices[0])], axis=1)  # fan


def load_gltf(path) -> MeshData:
    """Read a .glb or .gltf file into one MeshData (all triangle primitives of the scene, merged).

    Texture coordinates come back with origin bottom-left (v flipped from glTF).
    uv / normals are dropped (with a log warning) unless every primitive has them; colours
    default to white where a primitive has none.
    """
    path = Path(path)
    reader = GltfReader(path)
    verts, faces, uvs, normals, colors, face_image = [], [], [], [], [], []
    images: dict[int, object] = {}  # base-colour image index -> a material showing it
    base = 0
    for mesh_index, world in reader.scene_meshes():
        mesh = reader._item("meshes", mesh_index)
        for p, prim in enumerate(mesh.get("primitives", [])):
            where = f"meshes[{mesh_index}].primitives[{p}]"
            mode = prim.get("mode", 4)
            if mode not in (4, 5, 6):
                log.debug("%s: skipping %s with non-triangle mode %s", path, where, mode)
                continue
            attrs = prim.get("attributes", {})
            if "POSITION" not in attrs:
                raise _fail(path, f"{where} has no POSITION attribute")
            pos = reader.accessor(attrs["POSITION"]).astype(np.float64)
            if pos.shape[1] != 3:
                raise _fail(path, f"{where}: POSITION must be VEC3")
            n = len(pos)
            idx = reader.accessor(prim["indices"])[:, 0].astype(np.int64) if "indices" in prim else np.arange(n)
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise _fail(path, f"{where}: index {int(idx.max())} is out of range [0, {n})")
            tri = _triangles(path, idx, mode, where)
            lin = world[:3, :3]
            if np.linalg.det(lin) < 0:  # a mirroring transform turns the winding inside out
                tri = tri[:, [0, 2, 1]]
            verts.append(pos @ lin.T + world[:3, 3])
            faces.append(tri + base)
            base += n
            uv_set, uv_map = _base_color_uv(reader, prim.get("material"))
            if f"TEXCOORD_{uv_set}" in attrs:
                t = uv_map(reader.accessor(attrs[f"TEXCOORD_{uv_set}"]).astype(np.float64))
                uvs.append(np.stack([t[:, 0], 1.0 - t[:, 1]], axis=1))
            else:
                uvs.append(None)
            if "NORMAL" in attrs:
                nrm = reader.accessor(attrs["NORMAL"]).astype(np.float64) @ np.linalg.inv(lin)
                length = np.linalg.norm(nrm, axis=1, keepdims=True)
                normals.append(nrm / np.where(length > 0, length, 1.0))
            else:
                normals.append(None)
            if "COLOR_0" in attrs:
                c = reader.accessor(attrs["COLOR_0"]).astype(np.float64)
                colors.append(c if c.shape[1] == 4 else np.hstack([c, np.ones((n, 1))]))
            else:
                colors.append(None)
            image = reader._base_color_image(prim.get("material"))[0]
            if image is not None:
                images.setdefault(image, prim.get("material"))
            face_image.append(np.full(len(tri), -1 if image is None else image, np.int64))
    if not faces or base == 0:
        raise _fail(path, "mesh has no faces (no triangle primitives in the scene)")
    vertices = np.concatenate(verts)
    all_faces = np.concatenate(faces)
    uv = face_uv = None
    if all(u is not None for u in uvs):
        uv, face_uv = np.concatenate(uvs), all_faces
    elif any(u is not None for u in uvs):
        log.warning("%s: only some primitives have the texture coordinates their base colour uses; ignoring uv", path)
    nrm = np.concatenate(normals) if all(n is not None for n in normals) else None
    col = None
    if any(c is not None for c in colors):
        col = np.concatenate([c if c is not None else np.ones((len(v), 4)) for c, v in zip(colors, verts, strict=True)])
        if all(c is None or np.all(c[:, 3] == 1.0) for c in colors):
            col = col[:, :3]
    texture = texture_bytes = textures = face_texture = None
    if len(images) == 1:
        (material,) = images.values()
        texture = reader.texture_path(material)
        texture_bytes = _embedded_texture(reader, material, f"materials[{material}]")
    elif images and uv is not None:  # the primitives show several images: each face its own
        order = sorted(images)
        textures = []
        for i in order:
            m = images[i]
            found = reader.texture_path(m)
            found = _embedded_texture(reader, m, f"materials[{m}]") if found is None else found
            textures.append(found)  # None: an embedded image the file breaks (logged)
        code = np.full(max(order) + 2, -1, np.int64)
        code[order] = np.arange(len(order))
        face_texture = code[np.concatenate(face_image)]  # -1 (no image) stays -1
    return check_mesh_arrays(path, vertices, all_faces, uv=uv, face_uv=face_uv, normals=nrm, vertex_colors=col,
                             texture_path=texture, texture_bytes=texture_bytes, textures=textures,
                             face_texture=face_texture)


def _base_color_uv(reader: GltfReader, material_index):
    """(the TEXCOORD set a material's base-colour texture reads, a function applying its
    ``KHR_texture_transform`` to those (N, 2) glTF uv: scale, then rotation, then offset, as the
    extension defines it; the identity without one)."""
    tex = reader._base_color_texture(material_index)
    ext = tex.get("extensions", {}).get("KHR_texture_transform")
    uv_set = int(tex.get("texCoord", 0))
    if not ext:
        return uv_set, lambda t: t
    uv_set = int(ext.get("texCoord", uv_set))
    sx, sy = (float(v) for v in ext.get("scale", (1.0, 1.0)))
    ox, oy = (float(v) for v in ext.get("offset", (0.0, 0.0)))
    r = float(ext.get("rotation", 0.0))
    # rotation as the extension's example reads it (offset (0, 1), rotation 90 degrees, scale 0.5: the
    # image's lower-left quadrant) and three.js and Blender apply it; its GLSL listing reads as the transpose
    M = np.array([[np.cos(r), np.sin(r)], [-np.sin(r), np.cos(r)]]) @ np.diag([sx, sy])
    return uv_set, lambda t: t @ M.T + (ox, oy)


def _embedded_texture(reader: GltfReader, material_index, where: str) -> bytes | None:
    """An embedded base-colour image's bytes; one the file breaks is logged and left out, as the
    geometry is still good."""
    try:
        return reader.texture_bytes(material_index)
    except MeshError as e:
        log.warning("%s: the embedded texture of %s is left out: %s", reader.path, where, e)
        return None


# --------------------------------------------------------------------------------------------
# writing


class GltfBuilder:
    """Accumulates a glTF 2.0 document and its single binary buffer; :meth:`to_glb` packs them.

    Each ``add_*`` method appends one object and returns its index, so exporters compose
    meshes, skins, materials and nodes without touching byte offsets or JSON layout.
    """

    def __init__(self, generator: str = "sphear_core") -> None:
        self.doc: dict = {"asset": {"version": "2.0", "generator": generator}}
        self._bin = bytearray()

    def _append(self, kind: str, item: dict) -> int:
        items = self.doc.setdefault(kind, [])
        items.append(item)
        return len(items) - 1

    def add_buffer_view(self, data: bytes, *, target: int | None = None, byte_stride: int | None = None) -> int:
        """Append raw bytes (4-byte aligned) as a buffer view."""
        self._bin.extend(b"\0" * (-len(self._bin) % 4))
        view = {"buffer": 0, "byteOffset": len(self._bin), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        if byte_stride is not None:
            view["byteStride"] = byte_stride
        self._bin.extend(data)
        return self._append("bufferViews", view)

    def add_accessor(self, array, *, target: int | None = None, normalized: bool = False,
                     bounds: bool = False, name: str | None = None) -> int:
        """Append ``array`` in its own buffer view and an accessor describing it.

        array: (N,) -> SCALAR, (N, k) -> VECk, (N, 4, 4) -> MAT4 (row-major matrices, stored
        column-major as glTF requires). dtype must be float32, uint32, (u)int16 or (u)int8.
        bounds: write min/max (required for POSITION, including morph targets).
        """
        arr = np.asarray(array)
        if arr.dtype not in _DTYPE_COMPONENTS:
            raise MeshError(f"glTF accessor dtype must be one of {sorted(map(str, _DTYPE_COMPONENTS))}, got {arr.dtype}")
        if arr.ndim == 3 and arr.shape[1:] == (4, 4):
            kind, flat = "MAT4", np.swapaxes(arr, 1, 2).reshape(len(arr), 16)
        elif arr.ndim == 1:
            kind, flat = "SCALAR", arr[:, None]
        elif arr.ndim == 2 and 2 <= arr.shape[1] <= 4:
            kind, flat = f"VEC{arr.shape[1]}", arr
        else:
            raise MeshError(f"glTF accessor array must be (N,), (N, 2..4) or (N, 4, 4), got {arr.shape}")
        if len(arr) == 0:
            raise MeshError("glTF accessors cannot be empty")
        flat = np.ascontiguousarray(flat, dtype=arr.dtype.newbyteorder("<"))
        acc = {"bufferView": self.add_buffer_view(flat.tobytes(), target=target),
               "componentType": _DTYPE_COMPONENTS[arr.dtype], "count": int(len(arr)), "type": kind}
        if normalized:
            acc["normalized"] = True
        if bounds:
            acc["min"] = [_json_number(x) for x in flat.min(axis=0)]
            acc["max"] = [_json_number(x) for x in flat.max(axis=0)]
        if name:
            acc["name"] = name
        return self._append("accessors", acc)

    def add_mesh(self, primitives: list[dict], *, name: str | None = None, weights=None,
                 target_names: list[str] | None = None) -> int:
        """Append a mesh; ``primitives`` are glTF primitive dicts referring to accessor indices."""
        mesh: dict = {"primitives": primitives}
        if name:
            mesh["name"] = name
        if weights is not None:
            mesh["weights"] = [float(w) for w in weights]
        if target_names:
            mesh["extras"] = {"targetNames": list(target_names)}
        return self._append("meshes", mesh)

    def add_node(self, *, name: str | None = None, mesh: int | None = None, skin: int | None = None,
                 children: list[int] | None = None, translation=None, rotation=None, scale=None) -> int:
        """Append a node; ``rotation`` is a quaternion (x, y, z, w)."""
        node: dict = {}
        for key, value in (("name", name), ("mesh", mesh), ("skin", skin)):
            if value is not None:
                node[key] = value
        if children:
            node["children"] = list(children)
        for key, value in (("translation", translation), ("rotation", rotation), ("scale", scale)):
            if value is not None:
                node[key] = [_json_number(x) for x in np.asarray(value, np.float32)]
        return self._append("nodes", node)

    def add_child(self, parent: int, child: int) -> None:
        self.doc["nodes"][parent].setdefault("children", []).append(child)

    def add_skin(self, joints: list[int], inverse_bind_matrices, *, skeleton: int | None = None,
                 name: str | None = None) -> int:
        """Append a skin over node indices ``joints``; inverse_bind_matrices: (J, 4, 4) row-major."""
        ibm = np.asarray(inverse_bind_matrices, np.float32)
        if ibm.shape != (len(joints), 4, 4):
            raise MeshError(f"inverse_bind_matrices must have shape ({len(joints)}, 4, 4), got {ibm.shape}")
        skin: dict = {"joints": list(joints), "inverseBindMatrices": self.add_accessor(ibm)}
        if skeleton is not None:
            skin["skeleton"] = skeleton
        if name:
            skin["name"] = name
        return self._append("skins", skin)

    def add_image_png(self, png: bytes, *, name: str | None = None) -> int:
        """Embed PNG bytes as an image."""
        image = {"bufferView": self.add_buffer_view(bytes(png)), "mimeType": "image/png"}
        if name:
            image["name"] = name
        return self._append("images", image)

    def add_material(self, *, name: str | None = None, base_color_factor=(1.0, 1.0, 1.0, 1.0),
                     base_color_image: int | None = None, metallic: float = 0.0, roughness: float = 1.0,
                     double_sided: bool = False) -> int:
        """Append a metallic-roughness PBR material, optionally textured with image ``base_color_image``."""
        pbr: dict = {"baseColorFactor": [float(c) for c in base_color_factor],
                     "metallicFactor": float(metallic), "roughnessFactor": float(roughness)}
        if base_color_image is not None:
            sampler = self._append("samplers", {"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
            pbr["baseColorTexture"] = {"index": self._append("textures", {"sampler": sampler,
                                                                          "source": base_color_image})}
        material: dict = {"pbrMetallicRoughness": pbr}
        if name:
            material["name"] = name
        if double_sided:
            material["doubleSided"] = True
        return self._append("materials", material)

    def add_scene(self, nodes: list[int], *, name: str | None = None) -> int:
        """Append a scene of root ``nodes``; the first scene added becomes the default."""
        scene: dict = {"nodes": list(nodes)}
        if name:
            scene["name"] = name
        index = self._append("scenes", scene)
        self.doc.setdefault("scene", index)
        return index

    def to_glb(self) -> bytes:
        """Pack the document and buffer into GLB bytes (chunks padded to 4 bytes)."""
        doc = dict(self.doc)
        binary = bytes(self._bin) + b"\0" * (-len(self._bin) % 4)
        if binary:
            doc["buffers"] = [{"byteLength": len(binary)}]
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
        text += b" " * (-len(text) % 4)
        chunks = struct.pack("<II", len(text), CHUNK_JSON) + text
        if binary:
            chunks += struct.pack("<II", len(binary), CHUNK_BIN) + binary
        return struct.pack("<III", GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def _json_number(x) -> float:
    """A float32 value as the JSON double that reads back to exactly that float32."""
    return float(np.float32(x))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) float32 unit area-weighted normals; +Z where a vertex has no area."""
    v = np.asarray(vertices, np.float64)
    tri = v[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, faces[:, k], face_n)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(length > 1e-30, acc / np.where(length > 1e-30, length, 1.0), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def split_uv_seams(num_vertices: int, faces: np.ndarray, face_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                         np.ndarray]:
    """Give every distinct (vertex, uv) corner pair its own vertex.

    Returns ``source`` (N,) original vertex of each output vertex, ``uv_index`` (N,) its uv
    row (-1 for vertices no face uses) and ``new_faces`` (F, 3). The first ``num_vertices``
    outputs are the original vertices in order; seam copies are appended after them.
    """
    f = np.asarray(faces, np.int64)
    ft = np.asarray(face_uv, np.int64)
    nt = int(ft.max()) + 1 if ft.size else 1
    keys, inverse = np.unique(f.ravel() * nt + ft.ravel(), return_inverse=True)
    vert, tex = keys // nt, keys % nt
    first = np.ones(len(keys), bool)
    first[1:] = vert[1:] != vert[:-1]
    new_index = np.empty(len(keys), np.int64)
    new_index[first] = vert[first]
    extra = np.count_nonzero(~first)
    new_index[~first] = num_vertices + np.arange(extra)
    source = np.concatenate([np.arange(num_vertices), vert[~first]])
    uv_index = np.full(num_vertices + extra, -1, np.int64)
    uv_index[new_index] = tex
    return source, uv_index, new_index[inverse.reshape(-1)].reshape(f.shape)


@dataclass(frozen=True)
class GltfSkin:
    """A rig to export with :func:`save_glb`.

    joints: (J, 3) rest joint positions (the mesh is in this bind pose).
    parents: (J,) int, -1 for a root, parents[j] < j.
    weights: (V, J) skinning weights, rows summing to 1; the 4 largest per vertex are kept
        and renormalised (glTF's JOINTS_0 / WEIGHTS_0).
    joint_names: J names, or None for "joint_<j>".
    """

    joints: np.ndarray
    parents: np.ndarray
    weights: np.ndarray
    joint_names: tuple[str, ...] | None = None


def _top4(path, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(weights, np.float64)
    v, j = w.shape
    k = min(4, j)
    order = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, order, axis=1)
    dropped = 1.0 - top.sum(axis=1) / np.maximum(w.sum(axis=1), 1e-30)
    if dropped.max(initial=0.0) > 1e-3:
        log.info("%s: keeping 4 influences per vertex dropped up to %.3g of a vertex's weight", path, dropped.max())
    top = top / top.sum(axis=1, keepdims=True)
    order = np.where(top > 0, order, 0)  # unused slots point at joint 0 with weight 0, as the spec asks
    joints = np.zeros((v, 4), np.int64)
    wts = np.zeros((v, 4), np.float64)
    joints[:, :k], wts[:, :k] = order, top
    w32 = wts.astype(np.float32)
    # Put float32 rounding on the largest weight so each row sums to 1 as closely as float32 allows.
    w32[:, 0] = (1.0 - w32[:, 1:].astype(np.float64).sum(axis=1)).astype(np.float32)
    return joints, w32


def save_glb(path, vertices, faces, *, uv=None, face_uv=None, vertex_colors=None, skin: GltfSkin | None = None,
             morph_targets=None, morph_target_names=None, base_color_png: bytes | None = None,
             name: str = "mesh") -> Path:
    """Write one mesh as a binary glTF 2.0 file, atomically.

    vertices: (V, 3). faces: (F, 3) int. uv: (Vt, 2) with origin bottom-left, or None.
    face_uv: (F, 3) into uv, or None for per-vertex uv. vertex_colors: (V, 3|4) in [0, 1].
    skin: a GltfSkin to add joint nodes, JOINTS_0/WEIGHTS_0 and inverse bind matrices.
    morph_targets: (M, V, 3) POSITION offsets, exported as morph targets with zero weights
        and names in ``extras.targetNames``.
    base_color_png: PNG bytes embedded as the base-colour texture (needs uv). Without it the
        mesh still gets a plain white dielectric material (glTF's default is metallic).
    Returns the path. Vertices on UV seams are duplicated, so a reader gets V or more vertices.
    """
    path = Path(path)
    mesh = check_mesh_arrays(path, vertices, faces, uv=uv, face_uv=face_uv, vertex_colors=vertex_colors)
    nv = len(mesh.vertices)
    if mesh.uv is not None:
        source, uv_index, new_faces = split_uv_seams(nv, mesh.faces, mesh.face_uv)
        vuv = np.where(uv_index[:, None] >= 0, mesh.uv[np.maximum(uv_index, 0)], 0.0)
    else:
        source, new_faces, vuv = np.arange(nv), mesh.faces, None

    b = GltfBuilder()
    attrs = {
        "POSITION": b.add_accessor(mesh.vertices[source], target=ARRAY_BUFFER, bounds=True),
        "NORMAL": b.add_accessor(vertex_normals(mesh.vertices, mesh.faces)[source], target=ARRAY_BUFFER),
    }
    if vuv is not None:
        gl_uv = np.stack([vuv[:, 0], 1.0 - vuv[:, 1]], axis=1).astype(np.float32)
        attrs["TEXCOORD_0"] = b.add_accessor(gl_uv, target=ARRAY_BUFFER)
    if mesh.vertex_colors is not None:
        attrs["COLOR_0"] = b.add_accessor(np.clip(mesh.vertex_colors[source], 0.0, 1.0), target=ARRAY_BUFFER)

    primitive: dict = {"attributes": attrs, "mode": 4,
                       "indices": b.add_accessor(new_faces.reshape(-1).astype(np.uint32),
                                                 target=ELEMENT_ARRAY_BUFFER)}
    targets = None
    if morph_targets is not None:
        mt = np.asarray(morph_targets, np.float32)
        if mt.ndim != 3 or mt.shape[1:] != (nv, 3):
            raise _fail(path, f"morph_targets must have shape (M, {nv}, 3), got {mt.shape}")
        if not np.isfinite(mt).all():
            raise _fail(path, "morph_targets contain NaN or inf")
        names = list(morph_target_names) if morph_target_names is not None else [f"target_{i}" for i in range(len(mt))]
        if len(names) != len(mt):
            raise _fail(path, f"morph_target_names has {len(names)} names for {len(mt)} targets")
        primitive["targets"] = [{"POSITION": b.add_accessor(d[source], target=ARRAY_BUFFER, bounds=True)}
                                for d in mt]
        targets = names
    if base_color_png is not None and vuv is None:
        raise _fail(path, "base_color_png needs uv")
    # Always a material: glTF's default one is fully metallic, which is wrong for skin.
    image = None if base_color_png is None else b.add_image_png(base_color_png)
    primitive["material"] = b.add_material(name=f"{name}_material", base_color_image=image, roughness=0.5)
    mesh_index = b.add_mesh([primitive], name=name, weights=None if targets is None else [0.0] * len(targets),
                            target_names=targets)

    if skin is None:
        b.add_scene([b.add_node(name=name, mesh=mesh_index)])
    else:
        skin_index, roots = _add_skin(b, path, skin, nv, source, primitive)
        # Skinned meshes ignore their node's transform; keep the node at the root and untransformed.
        b.add_scene([b.add_node(name=name, mesh=mesh_index, skin=skin_index), *roots])
    atomic_write_bytes(path, b.to_glb())
    return path


def _add_skin(b: GltfBuilder, path, skin: GltfSkin, num_vertices: int, source,
              primitive: dict) -> tuple[int, list[int]]:
    """Add joint nodes, the skin and JOINTS_0/WEIGHTS_0; returns the skin and the skeleton's root nodes."""
    from sphear_core.geometry.lbs import check_parents, check_weights

    rest = np.asarray(skin.joints, np.float64)
    if rest.ndim != 2 or rest.shape[1] != 3 or len(rest) == 0:
        raise _fail(path, f"skin.joints must have shape (J, 3) with J >= 1, got {rest.shape}")
    if not np.isfinite(rest).all():
        raise _fail(path, "skin.joints contain NaN or inf")
    nj = len(rest)
    try:
        parents = check_parents(skin.parents, nj)
        w = np.asarray(skin.weights, np.float64)
        if w.shape != (num_vertices, nj):
            raise _fail(path, f"skin.weights must have shape ({num_vertices}, {nj}), got {w.shape}")
        check_weights(w)
    except MeshError:
        raise
    except ValueError as exc:  # InputError / ShapeError from the rig checks
        raise _fail(path, f"bad skin: {exc}") from None
    if nj > 65535:
        raise _fail(path, f"glTF skins index joints with uint16; {nj} joints is too many")
    names = list(skin.joint_names) if skin.joint_names is not None else [f"joint_{j}" for j in range(nj)]
    if len(names) != nj:
        raise _fail(path, f"skin.joint_names has {len(names)} names for {nj} joints")

    nodes = []
    for j in range(nj):
        p = parents[j]
        offset = rest[j] - (rest[p] if p >= 0 else 0.0)
        nodes.append(b.add_node(name=names[j], translation=offset))
        if p >= 0:
            b.add_child(nodes[p], nodes[j])
    roots = [nodes[j] for j in range(nj) if parents[j] < 0]
    # Joints must share one root; a forest gets a plain (non-joint) parent node.
    if len(roots) > 1:
        top = b.add_node(name="skeleton", children=roots)
        roots = [top]
    ibm = np.tile(np.eye(4, dtype=np.float32), (nj, 1, 1))
    # Bind pose = joint world transforms (pure translations); translation offsets are summed in
    # float32 by readers, so invert the sum they will see.
    world = np.zeros((nj, 3), np.float32)
    for j in range(nj):
        t = np.asarray(b.doc["nodes"][nodes[j]]["translation"], np.float32)
        world[j] = t if parents[j] < 0 else world[parents[j]] + t
    ibm[:, :3, 3] = -world
    skin_index = b.add_skin(nodes, ibm, skeleton=roots[0], name="skeleton")
    joints, weights = _top4(path, w)
    dtype = np.uint8 if nj <= 256 else np.uint16
    primitive["attributes"]["JOINTS_0"] = b.add_accessor(joints[source].astype(dtype), target=ARRAY_BUFFER)
    primitive["attributes"]["WEIGHTS_0"] = b.add_accessor(weights[source], target=ARRAY_BUFFER)
    return skin_index, roots
