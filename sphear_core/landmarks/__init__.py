"""FaceMesh landmarks on meshes: detection in rendered views, robust multi-view triangulation.

mediapipe is only imported when a detector is created (``pip install sphear[landmarks]``).
"""

from sphear_core.landmarks.facemesh import (
    N_FACEMESH_LANDMARKS,
    FaceMeshDetections,
    FaceMeshDetector,
    detect_facemesh,
)
from sphear_core.landmarks.multiview import (
    SKIN_RGB,
    MultiViewLandmarks,
    default_views,
    detect_landmarks_multiview,
    landmark_contact_sheet,
    occluded_views,
    render_views,
)
from sphear_core.landmarks.triangulate import Triangulation, reprojection_errors, triangulate
from sphear_core.landmarks.views import head_views, ring_sizes

__all__ = [
    "N_FACEMESH_LANDMARKS",
    "FaceMeshDetections",
    "FaceMeshDetector",
    "detect_facemesh",
    "Triangulation",
    "triangulate",
    "reprojection_errors",
    "head_views",
    "ring_sizes",
    "SKIN_RGB",
    "MultiViewLandmarks",
    "render_views",
    "default_views",
    "occluded_views",
    "detect_landmarks_multiview",
    "landmark_contact_sheet",
]
