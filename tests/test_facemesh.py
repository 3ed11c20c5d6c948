"""Tests for FaceMesh detection and the multi-view landmark pipeline on a real head (ICT-FaceKit)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from sphear_core.errors import MissingDependencyError, ShapeError
from sphear_core.landmarks import N_FACEMESH_LANDMARKS, FaceMeshDetector, detect_facemesh

HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None
needs_mediapipe = pytest.mark.skipif(not HAS_MEDIAPIPE, reason="mediapipe is not installed")
ICT = Path(__file__).resolve().parents[2] / "shared" / "data" / "ict_facekit" / "ict_facekit_light.npz"


@pytest.fixture(scope="module")
def detector():
    if not HAS_MEDIAPIPE:
        pytest.skip("mediapipe is not installed")
    with FaceMeshDetector() as det:
        yield det


def test_bad_images_are_rejected_before_mediapipe_loads():
    with pytest.raises(ShapeError):
        detect_facemesh([np.zeros((32, 32), np.uint8)])
    with pytest.raises(ShapeError):
        detect_facemesh([np.zeros((32, 32, 3), np.float32)])
    with pytest.raises(ShapeError):
        detect_facemesh(np.zeros((32, 32, 3), np.uint8))  # one image, not a sequence
    empty = detect_facemesh([])
    assert empty.points.shape == (0, N_FACEMESH_LANDMARKS, 2) and empty.detected.shape == (0,)


def test_missing_mediapipe_raises_with_install_hint(monkeypatch):
    # None entries make imports fail, even of submodules that an earlier test already loaded
    names = {"mediapipe", "mediapipe.python", "mediapipe.python.solutions"}
    names |= {k for k in sys.modules if k.startswith("mediapipe.")}
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(MissingDependencyError, match=r"pip install sphear\[landmarks\]"):
        FaceMeshDetector()


@pytest.mark.mediapipe
@needs_mediapipe
def test_astronaut_and_blank_image(detector):
    skimage_data = pytest.importorskip("skimage.data")
    face = skimage_data.astronaut()
    blank = np.full((256, 256, 3), 127, np.uint8)
    det = detect_facemesh([face, blank], detector=detector)
    assert det.points.shape == (2, 478, 2) and det.points.dtype == np.float64
    assert det.detected.tolist() == [True, False]
    pts = det.points[0]
    h, w = face.shape[:2]
    assert np.all((pts >= 0) & (pts <= [w, h]))
    # the astronaut's face is in the upper middle of the photo
    centre = pts.mean(axis=0)
    assert 150 < centre[0] < 300 and 50 < centre[1] < 200
    assert np.all(np.isnan(det.points[1])) and np.all(np.isnan(det.z[1]))
    # the detector can be reused and is deterministic on static images
    again = detect_facemesh([face], detector=detector)
    assert np.allclose(again.points[0], pts)


def load_ict_skin():
    """ICT-FaceKit neutral skin (parts 'face' + 'head_and_neck') as metres and triangles."""
    d = np.load(ICT, allow_pickle=False)
    names = [str(n) for n in d["part_names"]]
    ranges = d["part_face_range"]
    quads = np.concatenate([d["faces"][slice(*ranges[names.index(p)])] for p in ("face", "head_and_neck")])
    tris = quads[quads[:, 3] < 0, :3]
    q = quads[quads[:, 3] >= 0]
    faces = np.concatenate([tris, q[:, [0, 1, 2]], q[:, [0, 2, 3]]]).astype(np.int64)
    return d["neutral_cm"].astype(np.float32) / 100.0, faces


@pytest.mark.mediapipe
@pytest.mark.slow
@needs_mediapipe
@pytest.mark.skipif(not ICT.exists(), reason=f"ICT-FaceKit data not found at {ICT}")
def test_multiview_landmarks_on_the_ict_head(detector):
    from sphear_core.landmarks import detect_landmarks_multiview

    V, F = load_ict_skin()
    res = detect_landmarks_multiview(V, F, detector=detector, supersample=1)
    assert res.points2d.shape == (16, 478, 2) and res.points3d.shape == (478, 3)
    assert res.detected.sum() >= 12, f"only {res.detected.sum()} of 16 views found the face"
    assert res.valid.mean() > 0.95
    assert np.nanmedian(res.triangulation.reproj_error_px) < 6.0
    # the landmarks lie on the skin: distance to the nearest vertex (ICT is ~mm dense)
    from scipy.spatial import cKDTree

    dist_mm = 1000 * cKDTree(V).query(res.points3d[res.valid])[0]
    assert np.median(dist_mm) < 4.0, f"median distance to the skin {np.median(dist_mm):.1f} mm"
    # nose tip (FaceMesh 1) is the front-most landmark region, the face looks toward +Z
    assert res.points3d[1, 2] > np.nanpercentile(res.points3d[:, 2], 90)
