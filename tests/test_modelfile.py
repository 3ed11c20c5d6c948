"""Model files load without pickle and every kind of damage gets its own error naming the file."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from sphear_core.errors import ModelFileError, TemplateMismatchError
from sphear_core.io.modelfile import FORMAT_VERSION, load_model_file, read_header, save_model_file


@pytest.fixture()
def good(tmp_path):
    arrays = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.array([1, 2, 3], np.int16)}
    path = save_model_file(tmp_path / "m.npz", arrays, component="geometry", dims={"shape": 4},
                           template_hash="abc123", attribution=["test"])
    return path, arrays


def test_round_trip_is_exact_and_read_only(good):
    path, arrays = good
    mf = load_model_file(path, component="geometry", template_hash="abc123")
    for k, v in arrays.items():
        assert mf[k].dtype == v.dtype and np.array_equal(mf[k], v)
        assert not mf[k].flags.writeable
    assert mf.header["dims"] == {"shape": 4} and mf.header["format_version"] == FORMAT_VERSION
    assert read_header(path)["component"] == "geometry"
    with pytest.raises(ModelFileError, match="no array 'c'"):
        mf["c"]


def test_identical_content_gives_identical_bytes(tmp_path, good):
    path, arrays = good
    again = save_model_file(tmp_path / "again.npz", arrays, component="geometry", dims={"shape": 4},
                            template_hash="abc123", attribution=["test"])
    assert path.read_bytes() == again.read_bytes()


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist") as e:
        load_model_file(tmp_path / "nope.npz")
    assert "nope.npz" in str(e.value)


def test_truncated_file(good):
    path, _ = good
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated|corrupted") as e:
        load_model_file(path)
    assert str(path) in str(e.value)


def test_not_a_zip(tmp_path):
    p = tmp_path / "text.npz"
    p.write_text("hello")
    with pytest.raises(ModelFileError, match="not a SPHEAR model file"):
        load_model_file(p)


def _rewrite(path, header=None, members=None):
    with zipfile.ZipFile(path) as zf:
        content = {n: zf.read(n) for n in zf.namelist()}
    if header is not None:
        content["header.json"] = json.dumps(header).encode()
    content.update(members or {})
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in content.items():
            zf.writestr(n, b)


def test_wrong_version(good):
    path, _ = good
    h = read_header(path)
    h["format_version"] = 99
    _rewrite(path, header=h)
    with pytest.raises(ModelFileError, match="version 99 is not supported"):
        load_model_file(path)


def test_wrong_component(good):
    path, _ = good
    with pytest.raises(ModelFileError, match="holds component 'geometry', expected 'hair'"):
        load_model_file(path, component="hair")


def test_template_mismatch(good):
    path, _ = good
    with pytest.raises(TemplateMismatchError, match="made for template abc123") as e:
        load_model_file(path, template_hash="ffffffffffffffff")
    assert str(path) in str(e.value)


def test_pickled_array_is_refused(good):
    path, _ = good
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    h = read_header(path)
    h["arrays"]["a"]["dtype"] = "|O"
    _rewrite(path, header=h, members={"a.npy": buf.getvalue()})
    with pytest.raises(ModelFileError, match="pickled object array"):
        load_model_file(path)
    with pytest.raises(ModelFileError, match="never hold pickles"):
        save_model_file(path.with_name("x.npz"), {"o": np.array([None], dtype=object)}, component="x")


def test_corrupted_array_fails_checksum(good):
    path, arrays = good
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arrays["a"] + 1)
    _rewrite(path, members={"a.npy": buf.getvalue()})
    with pytest.raises(ModelFileError, match="fails its checksum"):
        load_model_file(path)


def test_missing_header_and_stray_arrays(good, tmp_path):
    path, _ = good
    p = tmp_path / "noheader.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("a.npy", b"")
    with pytest.raises(ModelFileError, match="no header.json"):
        load_model_file(p)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.zeros(2))
    _rewrite(path, members={"extra.npy": buf.getvalue()})
    with pytest.raises(ModelFileError, match="not listed in the header"):
        load_model_file(path)


def test_template_file_is_checked_against_its_hash(tmp_path):
    from sphear_core.template.template import DEFAULT_TEMPLATE_DIR, TEMPLATE_FILE, load_template

    t = load_template()
    arrays = dict(t.arrays)
    arrays["faces"] = arrays["faces"][:, [0, 2, 1]].copy()  # different topology, stale header hash
    from sphear_core.io.modelfile import save_model_file as save

    p = save(tmp_path / TEMPLATE_FILE, arrays, component="template", template_hash=t.hash, extra={"meta": t.meta})
    with pytest.raises(ModelFileError, match="does not match its arrays"):
        load_template(p)
    assert (DEFAULT_TEMPLATE_DIR / TEMPLATE_FILE).is_file()


def test_zero_dimensional_arrays_round_trip(tmp_path):
    p = save_model_file(tmp_path / "s.npz", {"s": np.array(3.5), "v": np.arange(3)}, component="x")
    mf = load_model_file(p)
    assert mf["s"].shape == () and float(mf["s"]) == 3.5
