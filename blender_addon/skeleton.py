"""Bone layout for the template rig: where each bone's tail goes and which way its roll faces.

NumPy only. Heads are the template joint positions exactly (LBS rotates about them); tails
only give bones a readable direction in the viewport and a track axis for gaze (a bone's Y
axis runs head -> tail, so the eye bones point along the gaze). Posing never depends on the
tails: the bridge converts our world-aligned rotations through each bone's rest matrix.
"""

from __future__ import annotations

import numpy as np

from sphear_core.errors import InputError

# bone -> the joint its tail points at
TAIL_TO_JOINT = {"neck_base": "neck", "neck": "head", "jaw": "teeth_lower", "tongue_0": "tongue_1",
                 "tongue_1": "tongue_2"}
UP_LENGTH = {"head": 0.12}  # the head bone points up to about the crown
FORWARD_BONES = ("eye_left", "eye_right", "lid_upper_left", "lid_lower_left", "lid_upper_right",
                 "lid_lower_right", "teeth_upper", "teeth_lower")
FORWARD_LENGTH = 0.012  # about an eyeball radius
MIN_LENGTH = 0.004  # Blender deletes zero-length bones; keep every bone clearly longer than that


def bone_tails(joint_names, joint_positions, joint_parents, eye_radius: float = FORWARD_LENGTH) -> np.ndarray:
    """(J, 3) tail positions (SPHEAR axes) for bones whose heads are ``joint_positions (J, 3)``."""
    names = list(joint_names)
    pos = np.asarray(joint_positions, np.float64)
    par = np.asarray(joint_parents)
    if pos.shape != (len(names), 3):
        raise InputError(f"joint_positions must have shape ({len(names)}, 3), got {pos.shape}")
    tails = np.empty_like(pos)
    forward, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    for j, name in enumerate(names):
        target = TAIL_TO_JOINT.get(name)
        if target in names and np.linalg.norm(pos[names.index(target)] - pos[j]) > MIN_LENGTH:
            tails[j] = pos[names.index(target)]
        elif name in UP_LENGTH:
            tails[j] = pos[j] + up * UP_LENGTH[name]
        elif name in FORWARD_BONES:
            tails[j] = pos[j] + forward * eye_radius
        elif par[j] >= 0 and np.linalg.norm(pos[j] - pos[par[j]]) > MIN_LENGTH:
            # chain ends (tongue tip, unknown leaves) continue their parent's direction
            d = pos[j] - pos[par[j]]
            tails[j] = pos[j] + d / np.linalg.norm(d) * max(np.linalg.norm(d), 2 * MIN_LENGTH)
        else:
            tails[j] = pos[j] + forward * eye_radius
    return tails.astype(np.float32)


def roll_references(joint_positions, tails) -> np.ndarray:
    """(J, 3) directions each bone's local Z axis should face (SPHEAR axes).

    Mostly vertical bones (neck, head) face their Z forward; all others face it up, so a
    bone's local X is the left-right axis wherever that makes sense and rotating about X nods.
    """
    d = np.asarray(tails, np.float64) - np.asarray(joint_positions, np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    vertical = np.abs(d[:, 1]) > 0.7
    ref = np.where(vertical[:, None], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    return ref.astype(np.float32)
