"""SPHEAR model files: a zip of ``.npy`` arrays plus a ``header.json``, never pickle.

Layout of a model file (extension ``.npz`` so NumPy can also open it read-only)::

    header.json      {"format": "sphear-model", "format_version": 1, "component": ..., "dims": {...},
                      "template_hash": ..., "attribution": [...], "arrays": {name: {shape, dtype, sha256}}}
    <name>.npy       one member per array, written by numpy.lib.format

Loading checks, in order, and raises a specific error that names the file:
missing/truncated/corrupted zip, missing header, wrong format or version, wrong component,
template hash mismatch, pickled (object) arrays, and per-array checksum or shape mismatches.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from sphear_core.errors import ModelFileError, TemplateMismatchError

FORMAT_NAME = "sphear-model"
FORMAT_VERSION = 1
HEADER_MEMBER = "header.json"


@dataclass(frozen=True)
class ModelFile:
    """A loaded model file: its JSON ``header`` and read-only ``arrays``."""

    path: Path
    header: dict
    arrays: Mapping[str, np.ndarray] = field(repr=False)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise ModelFileError(f"{self.path}: model file has no array {name!r} "
                                 f"(has {sorted(self.arrays)})") from None


def _digest(arr: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(arr, order="C").tobytes()).hexdigest()


def save_model_file(path, arrays: Mapping[str, np.ndarray], *, component: str, dims: Mapping | None = None,
                    template_hash: str | None = None, attribution: list[str] | None = None,
                    extra: Mapping | None = None) -> Path:
    """Write ``arrays`` and a header to ``path`` atomically (temp file, then rename).

    ``component`` names what the file holds (``"template"``, ``"geometry"``, ...); ``dims``
    records its sizes; ``template_hash`` ties it to a template topology (see
    :func:`sphear_core.template.template_hash`); ``extra`` is merged into the header.
    """
    path = Path(path)
    meta = {}
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.dtype == object:
            raise ModelFileError(f"{path}: array {name!r} has dtype object; model files never hold pickles")
        meta[name] = {"shape": list(arr.shape), "dtype": arr.dtype.str, "sha256": _digest(arr)}
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "component": component,
        "dims": dict(dims or {}),
        "template_hash": template_hash,
        "attribution": list(attribution or []),
        "arrays": meta,
    }
    header.update(dict(extra or {}))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    def member(name):  # fixed timestamps keep the file byte-identical for identical content
        info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
        info.compress_type = zipfile.ZIP_DEFLATED
        return info

    with zipfile.ZipFile(tmp, "w") as zf:
        zf.writestr(member(HEADER_MEMBER), json.dumps(header, indent=1, sort_keys=True))
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr, order="C"), allow_pickle=False)  # keeps 0-d arrays 0-d
            zf.writestr(member(f"{name}.npy"), buf.getvalue())
    os.replace(tmp, path)
    return path


def read_header(path) -> dict:
    """Read and check only the JSON header of a model file."""
    path = Path(path)
    with _open_zip(path) as zf:
        return _read_header(path, zf)


def _open_zip(path: Path) -> zipfile.ZipFile:
    if not path.is_file():
        raise ModelFileError(f"{path}: model file does not exist")
    try:
        return zipfile.ZipFile(path, "r")
    except zipfile.BadZipFile as exc:
        raise ModelFileError(f"{path}: not a SPHEAR model file, or truncated/corrupted ({exc})") from None


def _read_header(path: Path, zf: zipfile.ZipFile) -> dict:
    try:
        raw = zf.read(HEADER_MEMBER)
    except KeyError:
        raise ModelFileError(f"{path}: model file has no {HEADER_MEMBER} (not written by SPHEAR?)") from None
    except (zipfile.BadZipFile, zlib.error, EOFError) as exc:
        raise ModelFileError(f"{path}: header is corrupted ({exc})") from None
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{path}: header.json is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{path}: header format is {header.get('format') if isinstance(header, dict) else header!r}, "
                             f"expected {FORMAT_NAME!r}")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{path}: model file format version {version!r} is not supported "
                             f"(this SPHEAR reads version {FORMAT_VERSION})")
    return header


def load_model_file(path, *, component: str | None = None, template_hash: str | None = None) -> ModelFile:
    """Load a model file without pickle and check it.

    Raises ModelFileError (missing, truncated, corrupted, wrong version, wrong component,
    pickled array) or TemplateMismatchError (made for another template), naming ``path``.
    """
    path = Path(path)
    with _open_zip(path) as zf:
        header = _read_header(path, zf)
        if component is not None and header.get("component") != component:
            raise ModelFileError(f"{path}: holds component {header.get('component')!r}, expected {component!r}")
        if template_hash is not None and header.get("template_hash") != template_hash:
            raise TemplateMismatchError(
                f"{path}: made for template {str(header.get('template_hash'))[:12]}..., but the loaded template is "
                f"{template_hash[:12]}...; a model file only works with the template it was trained on")
        arrays = {}
        meta = header.get("arrays", {})
        for name, info in meta.items():
            member = f"{name}.npy"
            try:
                raw = zf.read(member)
            except KeyError:
                raise ModelFileError(f"{path}: array {name!r} listed in the header is missing") from None
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise ModelFileError(f"{path}: array {name!r} is truncated or corrupted ({exc})") from None
            try:
                arr = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
            except ValueError as exc:
                if "pickle" in str(exc).lower() or "object" in str(exc).lower():
                    raise ModelFileError(f"{path}: array {name!r} is a pickled object array; "
                                         "SPHEAR refuses to load pickles") from None
                raise ModelFileError(f"{path}: array {name!r} is corrupted ({exc})") from None
            if list(arr.shape) != list(info.get("shape", [])) or arr.dtype.str != info.get("dtype"):
                raise ModelFileError(f"{path}: array {name!r} has shape {arr.shape} {arr.dtype.str}, header says "
                                     f"{tuple(info.get('shape', []))} {info.get('dtype')}")
            if _digest(arr) != info.get("sha256"):
                raise ModelFileError(f"{path}: array {name!r} fails its checksum (file corrupted)")
            arr.setflags(write=False)
            arrays[name] = arr
        stray = {n[:-4] for n in zf.namelist() if n.endswith(".npy")} - set(meta)
        if stray:
            raise ModelFileError(f"{path}: arrays {sorted(stray)} are not listed in the header")
    return ModelFile(path=path, header=header, arrays=arrays)
