"""The on-disk format of a geometry training set: a folder of registered meshes on the template's topology.

``sphear train geometry --data DIR`` reads this. Everything is plain ``.npy`` (memory-mapped on
read, never pickled) plus one JSON header::

    DIR/dataset.json        {"format": "sphear-geometry-dataset", "format_version": 1, "template_hash",
                             "n_identities" N, "n_expressions" M, "n_vertices" Vd, "joint_names",
                             "attribute_names", "expression_names", "complete", "meta"}
    DIR/neutral.npy         (N, Vd, 3) float32  neutral shape of each identity, as offsets from the
                                                template's deformable vertices (skin, then eyelashes)
    DIR/joints.npy          (N, J, 3) float32   joint targets; NaN where not given (derived in training)
    DIR/attributes.npy      (N, A) float32      labels (age in years, gender 0..1, ...), NaN where unknown
    DIR/source.npy          (N,) int8           0 ICT, 1 MakeHuman, 2 mixed, 3 user data
    DIR/split.npy           (N,) uint8          0 train, 1 held out (the split is by identity)
    DIR/intersections.npy   (N, 2) int32        skin-in-eyeball and teeth-through-lips vertex counts
    DIR/done.npy            (N,) uint8          which identities are written (resumable generation)
    DIR/expr_offsets.npy    (M, Vd, 3) float16  expression offsets in the neutral pose (disarticulated)
    DIR/expr_identity.npy   (M,) int32          the identity of each expression
    DIR/expr_pose.npy       (M, J, 3) float32   the articulation taken out (jaw, eyes): the expression
                                                mesh is lbs(neutral + offset, joints, pose)
    DIR/expr_weights.npy    (M, K) float32      the expression weights when known (NaN otherwise)

float16 holds offsets of up to 6 cm to 0.03 mm. ``Vd`` is the number of deformable vertices
(:func:`sphear_core.geometry.data.deformable_vertices`); rigid parts are not stored, they follow from the skin.

Users' own registered meshes go through :func:`import_mesh_folder`.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, ModelFileError, ShapeError, TemplateMismatchError

__all__ = ["DATASET_FORMAT", "DatasetWriter", "GeometryDataset", "open_dataset", "import_mesh_folder"]

log = logging.getLogger(__name__)

DATASET_FORMAT = "sphear-geometry-dataset"
DATASET_VERSION = 1
HEADER = "dataset.json"
SOURCE_CODES = {"ict": 0, "makehuman": 1, "mixed": 2, "user": 3}


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_json_default))
    tmp.replace(path)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (tuple, np.ndarray)):
        return list(o)
    return str(o)


class DatasetWriter:
    """Preallocated, resumable writer of a dataset folder (identity ``i`` owns expression rows ``i*E .. i*E+E-1``)."""

    ARRAYS = {
        "neutral": ("N", "V", 3, np.float32), "joints": ("N", "J", 3, np.float32), "attributes": ("N", "A", np.float32),
        "source": ("N", np.int8), "split": ("N", np.uint8), "intersections": ("N", 2, np.int32),
        "done": ("N", np.uint8), "expr_offsets": ("M", "V", 3, np.float16), "expr_identity": ("M", np.int32),
        "expr_pose": ("M", "J", 3, np.float32), "expr_weights": ("M", "K", np.float32),
    }

    def __init__(self, root: Path, header: dict, arrays: dict):
        self.root = root
        self.header = header
        self.a = arrays
        N = header["n_identities"]
        self.E = header["n_expressions"] // N if N else 0

    @classmethod
    def create_or_resume(cls, root, *, template_hash: str, n_identities: int, n_expressions: int, n_vertices: int,
                         n_joints: int, attribute_names, expression_names, joint_names, meta: dict | None = None
                         ) -> "DatasetWriter":
        """Open ``root`` for writing; an existing, unfinished folder with the same sizes is resumed."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        header = {
            "format": DATASET_FORMAT, "format_version": DATASET_VERSION, "template_hash": template_hash,
            "n_identities": int(n_identities), "n_expressions": int(n_expressions), "n_vertices": int(n_vertices),
            "joint_names": list(joint_names), "attribute_names": list(attribute_names),
            "expression_names": list(expression_names), "complete": False, "meta": meta or {},
        }
        sizes = {"N": n_identities, "M": n_expressions, "V": n_vertices, "J": n_joints, "A": len(attribute_names),
                 "K": len(expression_names)}
        hp = root / HEADER
        resume = hp.is_file()
        if resume:
            old = json.loads(hp.read_text())
            keys = ("template_hash", "n_identities", "n_expressions", "n_vertices", "joint_names", "attribute_names",
                    "expression_names")
            if any(old.get(k) != header[k] for k in keys):
                raise InputError(f"{root}: holds a different dataset; use another folder or delete it")
            header = old  # a complete folder reopens too: there is then nothing left to write
        arrays = {}
        for name, spec in cls.ARRAYS.items():
            shape = tuple(sizes[s] if isinstance(s, str) else s for s in spec[:-1])
            path = root / f"{name}.npy"
            if resume and path.is_file():
                arrays[name] = np.load(path, mmap_mode="r+")
                if arrays[name].shape != shape:
                    raise ModelFileError(f"{path}: shape {arrays[name].shape}, expected {shape}")
            else:
                arrays[name] = np.lib.format.open_memmap(path, mode="w+", dtype=spec[-1], shape=shape)
                if name in ("joints", "attributes", "expr_weights"):
                    arrays[name][:] = np.nan
        _atomic_json(hp, header)
        return cls(root, header, arrays)

    def identity_done(self, i: int) -> bool:
        return bool(self.a["done"][i])

    def n_done(self) -> int:
        return int(np.asarray(self.a["done"]).sum())

    def write_split(self, split: np.ndarray) -> None:
        self.a["split"][:] = split

    def write_identity(self, i: int, *, offsets, joints, attributes, source: int, expr_offsets, expr_pose,
                       expr_weights, intersections: dict | None = None) -> None:
        E = self.E
        if len(expr_offsets) != E:
            raise ShapeError(f"identity {i}: expected {E} expressions, got {len(expr_offsets)}")
        self.a["neutral"][i] = offsets
        self.a["joints"][i] = joints
        self.a["attributes"][i] = attributes
        self.a["source"][i] = source
        if intersections:
            self.a["intersections"][i] = [intersections.get("skin_in_eyeball", 0),
                                          intersections.get("teeth_through_skin", 0)]
        r = slice(i * E, (i + 1) * E)
        big = np.abs(expr_offsets).max() if E else 0.0
        if big > 6e4:
            raise InputError(f"identity {i}: expression offset {big} does not fit float16")
        self.a["expr_offsets"][r] = np.asarray(expr_offsets, np.float16)
        self.a["expr_identity"][r] = i
        self.a["expr_pose"][r] = expr_pose
        self.a["expr_weights"][r] = expr_weights
        self.a["done"][i] = 1

    def flush(self) -> None:
        for arr in self.a.values():
            arr.flush()

    def finish(self) -> None:
        self.flush()
        if self.n_done() == self.header["n_identities"]:
            self.header["complete"] = True
            _atomic_json(self.root / HEADER, self.header)


@dataclass
class GeometryDataset:
    """A dataset folder opened for reading (arrays are read-only memory maps)."""

    root: Path
    header: dict
    neutral: np.ndarray
    joints: np.ndarray
    attributes: np.ndarray
    source: np.ndarray
    split: np.ndarray
    expr_offsets: np.ndarray
    expr_identity: np.ndarray
    expr_pose: np.ndarray
    expr_weights: np.ndarray
    intersections: np.ndarray | None = None

    @property
    def n_identities(self) -> int:
        return len(self.neutral)

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[1]

    @property
    def attribute_names(self) -> tuple[str, ...]:
        return tuple(self.header["attribute_names"])

    @property
    def expression_names(self) -> tuple[str, ...]:
        return tuple(self.header["expression_names"])

    def identities(self, held_out: bool) -> np.ndarray:
        """Indices of the training (False) or held-out (True) identities."""
        return np.nonzero((np.asarray(self.split) == 1) == held_out)[0]

    def expression_rows(self, identities: np.ndarray) -> np.ndarray:
        """Expression rows belonging to the given identities."""
        return np.nonzero(np.isin(np.asarray(self.expr_identity), identities))[0]


def open_dataset(root, template_hash: str | None = None, *, allow_incomplete: bool = False) -> GeometryDataset:
    """Open a dataset folder. Raises ModelFileError (missing/corrupt/inconsistent), TemplateMismatchError."""
    root = Path(root)
    hp = root / HEADER
    if not hp.is_file():
        raise ModelFileError(f"{root}: not a geometry dataset (no {HEADER}); see sphear_core.geometry.dataset")
    try:
        header = json.loads(hp.read_text())
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{hp}: not valid JSON ({exc})") from None
    if header.get("format") != DATASET_FORMAT or header.get("format_version") != DATASET_VERSION:
        raise ModelFileError(f"{hp}: format {header.get('format')!r} v{header.get('format_version')!r}, expected "
                             f"{DATASET_FORMAT!r} v{DATASET_VERSION}")
    if template_hash is not None and header.get("template_hash") != template_hash:
        raise TemplateMismatchError(f"{root}: dataset was made for template {str(header.get('template_hash'))[:12]}..., "
                                    f"not {template_hash[:12]}...")
    if not header.get("complete") and not allow_incomplete:
        raise ModelFileError(f"{root}: dataset generation has not finished (resume it first)")
    arrs = {}
    for name in ("neutral", "joints", "attributes", "source", "split", "expr_offsets", "expr_identity", "expr_pose",
                 "expr_weights", "intersections"):
        p = root / f"{name}.npy"
        if not p.is_file():
            if name == "intersections":
                arrs[name] = None
                continue
            raise ModelFileError(f"{p}: missing")
        try:
            arrs[name] = np.load(p, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ModelFileError(f"{p}: unreadable ({exc})") from None
    N, M, Vd = header["n_identities"], header["n_expressions"], header["n_vertices"]
    J = len(header["joint_names"])
    want = {"neutral": (N, Vd, 3), "joints": (N, J, 3), "source": (N,), "split": (N,), "expr_offsets": (M, Vd, 3),
            "expr_identity": (M,), "expr_pose": (M, J, 3)}
    for name, shape in want.items():
        if arrs[name].shape != shape:
            raise ModelFileError(f"{root / (name + '.npy')}: shape {arrs[name].shape}, header says {shape}")
    return GeometryDataset(root=root, header=header, **arrs)


def import_mesh_folder(src, out, template, *, test_fraction: float = 0.1, seed: int = 0) -> Path:
    """Build a dataset folder from a user's registered meshes (template topology, neutral pose, metres).

    Layout of ``src``: one sub-folder per identity holding ``neutral.<ext>`` and any number of
    expression meshes ``<name>.<ext>`` (OBJ, PLY, STL, GLB), plus an optional ``attributes.json``
    ({"age": 34, "gender": 1.0, ...}). Each mesh has the template's vertex count (whole head) or
    only its deformable vertices (skin + eyelashes), in template order. Expressions are stored as
    offsets from the neutral with a zero pose; joints are left to be derived in training.
    """
    from sphear_core.geometry.data import ATTRIBUTE_NAMES, deformable_vertices
    from sphear_core.io.mesh import LOADERS, load_mesh

    src = Path(src)
    if not src.is_dir():
        raise InputError(f"{src}: not a folder")
    dverts = deformable_vertices(template)
    rest = template.vertices[dverts].astype(np.float64)
    folders = sorted(p for p in src.iterdir() if p.is_dir())
    ids = []
    for f in folders:
        meshes = sorted(p for p in f.iterdir() if p.suffix.lower() in LOADERS)
        neutral = [p for p in meshes if p.stem == "neutral"]
        if not neutral:
            log.warning("%s: no neutral mesh, skipped", f)
            continue
        ids.append((f, neutral[0], [p for p in meshes if p.stem != "neutral"]))
    if not ids:
        raise InputError(f"{src}: no identity folders with a neutral mesh")

    def read(p):
        v = load_mesh(p).vertices.astype(np.float64)
        if len(v) == template.n_vertices:
            return v[dverts]
        if len(v) == len(dverts):
            return v
        raise ShapeError(f"{p}: {len(v)} vertices; expected {template.n_vertices} (template) or {len(dverts)} (deformable)")

    counts = [len(e) for _, _, e in ids]
    E = max(counts) if counts else 0
    if E == 0:
        E = 1
    N = len(ids)
    writer = DatasetWriter.create_or_resume(out, template_hash=template.hash, n_identities=N, n_expressions=N * E,
                                            n_vertices=len(dverts), n_joints=template.n_joints,
                                            attribute_names=ATTRIBUTE_NAMES, expression_names=("unknown",),
                                            joint_names=template.joint_names,
                                            meta={"imported_from": str(src), "padding": "expressions repeated"})
    rng = np.random.default_rng([seed, 11])
    writer.write_split((rng.random(N) < test_fraction).astype(np.uint8))
    for i, (f, neutral_p, exprs) in enumerate(ids):
        nv = read(neutral_p)
        attrs = np.full(len(ATTRIBUTE_NAMES), np.nan)
        ap = f / "attributes.json"
        if ap.is_file():
            for k, v in json.loads(ap.read_text()).items():
                if k in ATTRIBUTE_NAMES:
                    attrs[ATTRIBUTE_NAMES.index(k)] = float(v)
        offs = [read(p) - nv for p in exprs] or [np.zeros_like(nv)]
        while len(offs) < E:  # pad by repeating: every identity owns E rows
            offs.append(offs[len(offs) % max(len(exprs), 1)])
        writer.write_identity(i, offsets=nv - rest, joints=np.full((template.n_joints, 3), np.nan), attributes=attrs,
                              source=SOURCE_CODES["user"], expr_offsets=np.stack(offs),
                              expr_pose=np.zeros((E, template.n_joints, 3)), expr_weights=np.full((E, 1), np.nan))
    writer.finish()
    return Path(out)
