"""MediaPipe FaceMesh (478 landmarks with irises) on RGB images, returned in pixel coordinates.

mediapipe is an optional dependency (``pip install sphear[landmarks]``) imported on first use.
Pixel convention: the centre of pixel column ``i`` is at ``u = i + 0.5``, which is exactly
MediaPipe's normalised ``x`` times the image width (see :mod:`sphear_core.render.camera`).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sphear_core._quiet import muted_fd
from sphear_core.errors import InputError, MissingDependencyError, ShapeError

__all__ = ["N_FACEMESH_LANDMARKS", "FaceMeshDetections", "FaceMeshDetector", "detect_facemesh"]

log = logging.getLogger(__name__)

N_FACEMESH_LANDMARKS = 478


@dataclass(frozen=True, eq=False)
class FaceMeshDetections:
    """FaceMesh results for a batch of images.

    Attributes:
        points: (N, 478, 2) float64 pixel coordinates, NaN rows for images without a face.
        z: (N, 478) float64 MediaPipe's relative depth, in pixels of the image width (NaN likewise).
        detected: (N,) bool, True where a face was found.
    """

    points: np.ndarray
    z: np.ndarray
    detected: np.ndarray


def _import_face_mesh():
    try:
        from mediapipe.python.solutions import face_mesh
    except ImportError as exc:
        raise MissingDependencyError(
            "FaceMesh detection needs mediapipe: pip install sphear[landmarks] (mediapipe==0.10.21)"
        ) from exc
    with contextlib.suppress(ImportError):
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.ERROR)
    return face_mesh


def _quiet_stderr(enabled: bool):
    """Send fd 2 to /dev/null while mediapipe's C++ graph starts (its glog/absl lines bypass Python).

    GLOG_minloglevel / TF_CPP_MIN_LOG_LEVEL do not reach those lines in mediapipe 0.10.21, so the
    file descriptor is muted, only around graph start-up and inferences until the first face is
    found, which is where they are written. If the descriptors cannot be juggled, nothing is muted.
    """
    return muted_fd(2, sys.stderr, enabled)


def _check_image(image, index: int) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ShapeError(f"image {index} must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise ShapeError(f"image {index} is too small: {img.shape}")
    return np.ascontiguousarray(img)


class FaceMeshDetector:
    """One reusable FaceMesh graph (static images, refined irises, one face).

    Use as a context manager, or call :meth:`close` when done::

        with FaceMeshDetector() as det:
            points, z = det.detect(image)   # (478, 2), (478,) or (None, None)

    Args:
        min_detection_confidence: passed to MediaPipe.
        quiet: hide mediapipe's C++ start-up log lines on stderr.
    """

    def __init__(self, *, min_detection_confidence: float = 0.5, quiet: bool = True) -> None:
        if not 0.0 <= float(min_detection_confidence) <= 1.0:
            raise InputError(f"min_detection_confidence must be in [0, 1], got {min_detection_confidence}")
        face_mesh = _import_face_mesh()
        self._quiet = bool(quiet)
        with _quiet_stderr(self._quiet):
            self._mesh = face_mesh.FaceMesh(
                static_image_mode=True,
                max_num_faces=1,
                refine_landmarks=True,
                min_detection_confidence=float(min_detection_confidence),
            )
            # The graph's models load asynchronously after start-up and log as they do; one
            # inference waits for all of that to finish while stderr is still muted.
            self._mesh.process(np.zeros((64, 64, 3), np.uint8))
        self._seen_face = False

    def detect(self, image) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Landmarks of the most prominent face in ``image`` (H, W, 3) uint8 RGB.

        Returns:
            points: (478, 2) float64 pixel coordinates, or None when no face is found.
            z: (478,) float64 relative depth in pixels, or None.
        """
        if self._mesh is None:
            raise InputError("FaceMeshDetector is closed")
        img = _check_image(image, 0)
        # the landmark calculators log once, on the first face they see
        with _quiet_stderr(self._quiet and not self._seen_face):
            result = self._mesh.process(img)
        if not result.multi_face_landmarks:
            return None, None
        self._seen_face = True
        lm = result.multi_face_landmarks[0].landmark
        if len(lm) != N_FACEMESH_LANDMARKS:
            raise MissingDependencyError(
                f"FaceMesh returned {len(lm)} landmarks, expected {N_FACEMESH_LANDMARKS}: "
                "is mediapipe==0.10.21 installed (refine_landmarks needs the iris model)?"
            )
        xyz = np.array([(p.x, p.y, p.z) for p in lm], np.float64)
        h, w = img.shape[:2]
        return xyz[:, :2] * (w, h), xyz[:, 2] * w

    def close(self) -> None:
        if self._mesh is not None:
            self._mesh.close()
            self._mesh = None

    def __enter__(self) -> FaceMeshDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def detect_facemesh(
    images: Sequence[np.ndarray],
    *,
    detector: FaceMeshDetector | None = None,
    min_detection_confidence: float = 0.5,
) -> FaceMeshDetections:
    """Run FaceMesh on each image.

    Args:
        images: sequence of N (H, W, 3) uint8 RGB images (sizes may differ).
        detector: a :class:`FaceMeshDetector` to reuse; by default one is made for this call.
        min_detection_confidence: used when ``detector`` is None.
    Returns:
        :class:`FaceMeshDetections` with NaN rows where no face was found.
    """
    if isinstance(images, np.ndarray) and images.ndim == 3:
        raise ShapeError(f"images must be a sequence of (H, W, 3) images, got one array of shape {images.shape}")
    checked = [_check_image(im, i) for i, im in enumerate(images)]
    n = len(checked)
    points = np.full((n, N_FACEMESH_LANDMARKS, 2), np.nan)
    z = np.full((n, N_FACEMESH_LANDMARKS), np.nan)
    detected = np.zeros(n, bool)
    if n == 0:
        return FaceMeshDetections(points, z, detected)
    own = detector is None
    det = FaceMeshDetector(min_detection_confidence=min_detection_confidence) if own else detector
    try:
        for i, img in enumerate(checked):
            p, d = det.detect(img)
            if p is not None:
                points[i], z[i], detected[i] = p, d, True
    finally:
        if own:
            det.close()
    log.debug("FaceMesh found a face in %d of %d images", int(detected.sum()), n)
    return FaceMeshDetections(points, z, detected)
