"""Classical registration baselines on the same inputs and landmarks as the spherical method.

* Landmark Procrustes: a similarity transform (scale, rotation, translation) from template
  landmarks to scan landmarks.
* NR-ICP (Amberg et al. 2007) and a deformation-transfer-style optimisation (Sumner &
  Popović 2004) through trimesh's ``registration.nricp_amberg`` / ``nricp_sumner``, both
  started from the Procrustes alignment, as the paper does for its baselines.

trimesh's step schedules assume meshes of about unit size, so both run on coordinates scaled
by ``1 / UNIT`` (10 cm) and come back in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core._checks import as_float_array, as_index_array
from sphear_core.errors import InputError
from sphear_core.template.landmark_fit import similarity

UNIT = 0.1  # metres per working unit for trimesh's schedules

# (smoothness ws, landmark weight wl, normal weight wn, iterations): stiff to loose
AMBERG_STEPS = [[0.02, 10.0, 0.5, 10], [0.007, 5.0, 0.5, 10], [0.002, 2.5, 0.5, 10], [0.0005, 0.0, 0.0, 10]]
# (correspondence wc, identity wi, smoothness ws, landmark wl, normal wn): trimesh's defaults
SUMNER_STEPS = [[1, 0.001, 1.0, 1000, 0], [1, 0.001, 1.0, 1000, 0], [10, 0.001, 1.0, 1000, 0],
                [100, 0.001, 1.0, 1000, 0]]


@dataclass(frozen=True)
class Similarity:
    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def invert(self, points: np.ndarray) -> np.ndarray:
        """The inverse map: apply(invert(x)) == x."""
        return (np.asarray(points, np.float64) - self.translation) @ self.rotation / self.scale

    def to_dict(self) -> dict:
        return {"scale": self.scale, "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix of the map."""
        M = np.eye(4)
        M[:3, :3] = self.scale * np.asarray(self.rotation, np.float64)
        M[:3, 3] = np.asarray(self.translation, np.float64)
        return M


def landmark_procrustes(template_lmks: np.ndarray, scan_lmks: np.ndarray) -> Similarity:
    """Similarity taking template landmarks (L, 3) onto scan landmarks (L, 3); NaN rows are ignored."""
    a = as_float_array(template_lmks, "template_lmks", (None, 3), np.float64)
    b = np.asarray(scan_lmks, np.float64)
    if b.shape != a.shape:
        raise InputError(f"scan_lmks has shape {b.shape}, template_lmks {a.shape}")
    ok = np.isfinite(b).all(1)
    if ok.sum() < 4:
        raise InputError(f"Procrustes needs at least 4 usable landmark pairs, got {int(ok.sum())}")
    s, R, t = similarity(a[ok], b[ok])
    return Similarity(s, R, t)


def _landmark_arg(template_F, lm_face, lm_bary):
    return (as_index_array(lm_face, "landmark faces", (None,), upper=len(template_F)),
            np.asarray(lm_bary, np.float64))


def nricp(method: str, template_V, template_F, scan_V, scan_F, lm_face, lm_bary, scan_lmks,
          steps=None) -> np.ndarray:
    """Run trimesh's ``nricp_amberg`` or ``nricp_sumner`` after landmark Procrustes.

    Args: template (V, 3) / (F, 3); scan (Vs, 3) / (Fs, 3); template landmarks as
    (face (L,), bary (L, 3)); scan landmarks (L, 3) with NaN rows for missing ones.
    Returns the registered template vertices (V, 3) in metres.
    """
    import trimesh
    from trimesh import registration

    V = as_float_array(template_V, "template_V", (None, 3), np.float64)
    F = as_index_array(template_F, "template_F", (None, 3), upper=len(V))
    Vs = as_float_array(scan_V, "scan_V", (None, 3), np.float64)
    Fs = as_index_array(scan_F, "scan_F", (None, 3), upper=len(Vs))
    face, bary = _landmark_arg(F, lm_face, lm_bary)
    t_lm = np.einsum("lk,lkd->ld", bary, V[F[face]])
    sim = landmark_procrustes(t_lm, scan_lmks)
    ok = np.isfinite(np.asarray(scan_lmks)).all(1)
    V0 = sim.apply(V)
    src = trimesh.Trimesh(V0 / UNIT, F, process=False)
    tgt = trimesh.Trimesh(Vs / UNIT, Fs, process=False)
    kw = dict(source_landmarks=(face[ok], bary[ok]), target_positions=np.asarray(scan_lmks)[ok] / UNIT,
              distance_threshold=0.05 / UNIT)
    if method == "amberg":
        out = registration.nricp_amberg(src, tgt, steps=steps or AMBERG_STEPS, **kw)
    elif method == "sumner":
        out = registration.nricp_sumner(src, tgt, steps=steps or SUMNER_STEPS, **kw)
    else:
        raise InputError(f"unknown NR-ICP method {method!r} (amberg or sumner)")
    return np.asarray(out, np.float64) * UNIT


def procrustes_only(template_V, template_F, lm_face, lm_bary, scan_lmks) -> np.ndarray:
    """The template moved by landmark Procrustes alone (the weakest baseline), (V, 3)."""
    V = as_float_array(template_V, "template_V", (None, 3), np.float64)
    F = as_index_array(template_F, "template_F", (None, 3), upper=len(V))
    face, bary = _landmark_arg(F, lm_face, lm_bary)
    t_lm = np.einsum("lk,lkd->ld", bary, V[F[face]])
    return landmark_procrustes(t_lm, scan_lmks).apply(V)
