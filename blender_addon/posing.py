"""Artist pose controls -> per-joint axis-angle rotations of the template rig (NumPy only).

Rotations are what :func:`sphear_core.geometry.lbs.lbs` takes: one (3,) axis-angle per
joint, each a local rotation about the joint's rest position in world-aligned rest axes
(SPHEAR axes: +X the subject's left, +Y up, +Z the face direction).

Sign conventions of the controls (all angles in radians):
- pitch > 0 looks up, yaw > 0 turns toward the subject's left, roll > 0 tilts the top of the
  head toward the subject's left shoulder;
- jaw_open in [0, 1] opens up to JAW_OPEN_MAX; jaw_side in [-1, 1] shifts the chin left (+);
- gaze yaw/pitch as above; lids in [0, 1] close the upper / lower lids, and the lids also
  follow vertical gaze, as real lids do;
- tongue_curl in [-1, 1] curls the tip up (+); tongue_side in [-1, 1] points it left (+).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from sphear_core.errors import InputError
from sphear_core.geometry.rotations import euler_to_matrix, matrix_to_axis_angle

JAW_OPEN_MAX = 0.35  # rad (20 deg): a wide-open mouth on the template's jaw weights
JAW_SIDE_MAX = 0.12
LID_UPPER_MAX = 0.55  # rad of lid rotation about the eye centre that closes the upper lid
LID_LOWER_MAX = 0.22
LID_UPPER_FOLLOW = 0.6  # fraction of vertical gaze the upper lid follows
LID_LOWER_FOLLOW = 0.3
TONGUE_CURL_MAX = 0.35  # per tongue joint
TONGUE_SIDE_MAX = 0.25


@dataclass(frozen=True)
class PoseControls:
    """The Pose panel's values; see the module docstring for units and signs."""

    neck_pitch: float = 0.0
    neck_yaw: float = 0.0
    neck_roll: float = 0.0
    head_pitch: float = 0.0
    head_yaw: float = 0.0
    head_roll: float = 0.0
    jaw_open: float = 0.0
    jaw_side: float = 0.0
    gaze_yaw: float = 0.0
    gaze_pitch: float = 0.0
    lid_upper: float = 0.0
    lid_lower: float = 0.0
    tongue_curl: float = 0.0
    tongue_side: float = 0.0

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def check(self) -> None:
        """Raise InputError naming every control that is NaN or inf."""
        bad = [n for n in self.names() if not np.isfinite(getattr(self, n))]
        if bad:
            raise InputError(f"pose controls must be finite; {', '.join(bad)} are not")


def _pyr(pitch: float, yaw: float, roll: float) -> np.ndarray:
    """Axis-angle of yaw about +Y, then pitch (up = +) about +X, then roll about +Z."""
    m = euler_to_matrix(np.array([yaw, -pitch, -roll], np.float64), "YXZ")
    return matrix_to_axis_angle(m)


def _x(angle: float) -> np.ndarray:
    return np.array([angle, 0.0, 0.0])


def pose_rotations(controls: PoseControls, joint_names) -> np.ndarray:
    """(J, 3) float32 axis-angle rotations for ``joint_names`` (the template's 15 joints).

    Joints the controls do not drive stay at zero. Raises InputError for non-finite controls.
    """
    controls.check()
    c = controls
    names = list(joint_names)
    rot = np.zeros((len(names), 3), np.float64)

    def put(name: str, aa) -> None:
        if name in names:
            rot[names.index(name)] = aa

    put("neck", _pyr(c.neck_pitch, c.neck_yaw, c.neck_roll))
    put("head", _pyr(c.head_pitch, c.head_yaw, c.head_roll))
    # +X rotation moves points in front of the joint down: the chin drops
    jaw = euler_to_matrix(np.array([c.jaw_side * JAW_SIDE_MAX, c.jaw_open * JAW_OPEN_MAX, 0.0]), "YXZ")
    put("jaw", matrix_to_axis_angle(jaw))
    eye = _pyr(c.gaze_pitch, c.gaze_yaw, 0.0)
    upper = c.lid_upper * LID_UPPER_MAX - LID_UPPER_FOLLOW * c.gaze_pitch
    lower = -c.lid_lower * LID_LOWER_MAX - LID_LOWER_FOLLOW * c.gaze_pitch
    for side in ("left", "right"):
        put(f"eye_{side}", eye)
        put(f"lid_upper_{side}", _x(upper))
        put(f"lid_lower_{side}", _x(lower))
    tongue = _pyr(c.tongue_curl * TONGUE_CURL_MAX, c.tongue_side * TONGUE_SIDE_MAX, 0.0)
    for k in range(3):
        put(f"tongue_{k}", tongue)
    return rot.astype(np.float32)
