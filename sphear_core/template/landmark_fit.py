"""Placing the 478 FaceMesh and 68 iBUG landmarks on the template skin (build time).

68 iBUG: ICT-FaceKit marks them as vertices of its own mesh; each is projected onto the
template skin (closest point), giving (triangle, barycentric).

478 FaceMesh: MediaPipe's canonical face (468 points + 10 iris points) defines what each
index means. It is aligned to the template by a similarity transform on 23 points whose
meaning is unambiguous in both conventions (eye corners, nose tip, mouth corners, lip
midpoints, chin), then deformed non-rigidly onto the skin (Laplacian-regularised ICP with
those points as soft constraints), and finally projected onto the skin. The iris points go
on the template's eyeballs: the centre on the pupil, the four others on the limbus.
"""

from __future__ import annotations

import numpy as np

from sphear_core.ops.proximity import SurfaceProjector

# (MediaPipe canonical index, iBUG-68 index) pairs with the same meaning
MP_TO_IBUG = [
    (1, 30),  # nose tip
    (33, 36), (133, 39), (362, 42), (263, 45),  # eye corners
    (61, 48), (291, 54),  # mouth corners
    (0, 51), (17, 57), (13, 62), (14, 66),  # lip midpoints
    (152, 8),  # chin
    (168, 27),  # nasal bridge between the eyes
    (70, 17), (63, 18), (105, 19), (66, 20), (107, 21),  # right brow, upper contour, outer to inner
    (336, 22), (296, 23), (334, 24), (293, 25), (300, 26),  # left brow, upper contour, inner to outer
]
IRIS = {"right": (468, (469, 470, 471, 472)), "left": (473, (474, 475, 476, 477))}


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama) with dst ~ s R src + t. Returns (s, R, t)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum()
    return float(s), R, md - s * R @ ms


def _uniform_laplacian(F: np.ndarray, n: int):
    from scipy.sparse import coo_matrix, diags

    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.unique(np.sort(np.concatenate([e, e[:, ::-1]]), axis=1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    A = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(1)).ravel()
    return diags(1.0 / np.maximum(deg, 1)) @ A - diags(np.ones(n))


def fit_canonical(canon: np.ndarray, canon_faces: np.ndarray, skin: SurfaceProjector,
                  targets: dict[int, np.ndarray], iterations: int = 30) -> np.ndarray:
    """Deform the 468 canonical points onto the skin. ``targets`` maps canonical index -> 3-D point."""
    from scipy.sparse import diags, vstack
    from scipy.sparse.linalg import lsqr

    n = 468
    P = canon[:n].astype(np.float64)
    F = canon_faces[(canon_faces < n).all(1)]
    idx = np.array(sorted(targets))
    tgt = np.array([targets[i] for i in idx])
    s, R, t = similarity(P[idx], tgt)
    X = (s * (R @ P.T)).T + t
    L = _uniform_laplacian(F, n)
    delta0 = L @ X
    from scipy.sparse import coo_matrix

    C = coo_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), n))
    for it in range(iterations):
        # stiffness relaxes over the iterations: first rigid-ish, then hugging the surface
        lam = 10.0 * (0.85 ** it) + 0.5
        cp, _, _, _ = skin.project(X)
        A = vstack([diags(np.ones(n)), lam * L, 5.0 * C]).tocsr()
        rhs = np.vstack([cp, lam * delta0, 5.0 * tgt])
        X = np.stack([lsqr(A, rhs[:, k], atol=1e-12, btol=1e-12, x0=X[:, k])[0] for k in range(3)], 1)
    return X


def iris_points(center: np.ndarray, limbus_radius: float) -> np.ndarray:
    """Pupil centre plus the limbus points toward +x, +y, -x, -y (MediaPipe's iris order), (5, 3)."""
    c = np.asarray(center, np.float64)
    r = float(limbus_radius)
    return np.stack([c, c + [r, 0, 0], c + [0, r, 0], c - [r, 0, 0], c - [0, r, 0]])
