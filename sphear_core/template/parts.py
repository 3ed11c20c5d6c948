"""Part names of the template, in label order, and which of them form the skin."""

from __future__ import annotations

SKIN_PARTS = (
    "face", "lips", "ear_left", "ear_right", "scalp", "neck",
    "mouth_socket", "eye_socket_left", "eye_socket_right", "neck_cap",
)
EYE_PARTS = ("sclera_left", "iris_left", "cornea_left", "sclera_right", "iris_right", "cornea_right")
MOUTH_PARTS = ("teeth_upper", "teeth_lower", "gums_upper", "gums_lower", "tongue")
LASH_PARTS = ("eyelashes_left", "eyelashes_right")
PART_NAMES = SKIN_PARTS + EYE_PARTS + MOUTH_PARTS + LASH_PARTS
PART = {n: i for i, n in enumerate(PART_NAMES)}

# the outer skin a scan sees (everything of the skin but the sockets and the cap)
OUTER_SKIN_PARTS = ("face", "lips", "ear_left", "ear_right", "scalp", "neck")

# UV tiles (u in [tile, tile + 1]), UDIM 1001 + tile
UV_TILES = {
    "face_chart": 0,
    "skin_rest": 1,
    "eyes": 2,
    "mouth": 3,
    "eyelashes": 4,
}
