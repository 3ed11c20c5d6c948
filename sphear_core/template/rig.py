"""The template's 15-joint rig and its skinning weights (build time).

Joints (parent first; the rest pose is the template itself, all rotations zero):

    neck_base (root) -> neck -> head -> jaw -> teeth_lower, tongue_0 -> tongue_1 -> tongue_2
                                     -> eye_left, eye_right, lid_upper_left, lid_lower_left,
                                        lid_upper_right, lid_lower_right, teeth_upper

The jaw pivot is recovered from ICT-FaceKit's own jawOpen shape (the rigid motion of the lower
teeth), the eyes and lids pivot at the eyeball centres, the neck joints sit on the cervical
spine line. Skin weights are harmonic (cotangent Laplacian, Dirichlet constraints on regions
that must follow one joint), so they are smooth and sum to one by construction; eyeballs,
corneas and teeth are rigid to one joint.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES = (
    "neck_base", "neck", "head", "jaw", "tongue_0", "tongue_1", "tongue_2",
    "eye_left", "eye_right", "lid_upper_left", "lid_lower_left", "lid_upper_right", "lid_lower_right",
    "teeth_upper", "teeth_lower",
)
JOINT_PARENTS = (-1, 0, 1, 2, 3, 4, 5, 2, 2, 2, 2, 2, 2, 2, 3)
J = {n: i for i, n in enumerate(JOINT_NAMES)}


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with b ~ R a + t."""
    ma, mb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return R, mb - R @ ma


def hinge_pivot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Point on the rotation axis of the rigid motion a -> b, in the symmetry plane x = 0."""
    R, t = rigid_fit(a, b)
    # points p on the axis satisfy (R - I) p = -t; solve with x = 0 in least squares
    A = (R - np.eye(3))[:, 1:]
    yz, *_ = np.linalg.lstsq(A, -t, rcond=None)
    return np.array([0.0, yz[0], yz[1]])


def cotangent_laplacian(V: np.ndarray, F: np.ndarray):
    """Symmetric positive semi-definite cotangent Laplacian (scipy CSR), clamped cotangents."""
    from scipy.sparse import coo_matrix

    n = len(V)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = F[:, k], F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        u, v = V[i] - V[o], V[j] - V[o]
        cot = (u * v).sum(1) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-20)
        w = 0.5 * np.clip(cot, 1e-3, 1e3)
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-w, -w, w, w]
    return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()


def harmonic_fill(L, fixed: np.ndarray, free: np.ndarray, values: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """Values (len(free), D) at the ``free`` vertices that make ``L x = 0`` there, given ``values``
    (len(fixed), D) at the ``fixed`` ones (index arrays; ``L`` a sparse Laplacian). ``damping`` > 0
    adds ``damping * I`` to the free block, so a free region that touches no fixed vertex relaxes
    to zero instead of leaving the system singular."""
    from scipy.sparse import identity
    from scipy.sparse.linalg import spsolve

    A = L[free][:, free]
    if damping:
        A = A + damping * identity(len(free), format="csr")
    A = A.tocsc()
    rhs = -(L[free][:, fixed] @ values)
    return np.stack([spsolve(A, rhs[:, k]) for k in range(rhs.shape[1])], 1)


def harmonic_weights(V: np.ndarray, F: np.ndarray, constraint: np.ndarray, n_joints: int,
                     order: int = 2) -> np.ndarray:
    """Weights (V, n_joints): one-hot where ``constraint >= 0`` (a joint id), (bi)harmonic elsewhere.

    ``order=2`` minimises the squared Laplacian (L^T M^-1 L), which is smooth across the
    constraint boundaries too, so LBS does not crease the skin where a region starts to move.
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    L = cotangent_laplacian(V, F)
    if order == 2:
        area = np.zeros(len(V))
        fa = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        for k in range(3):
            np.add.at(area, F[:, k], fa / 3)
        L = (L.T @ diags(1.0 / np.maximum(area, 1e-20)) @ L).tocsr()
    fixed = constraint >= 0
    free = ~fixed
    W = np.zeros((len(V), n_joints))
    W[fixed, constraint[fixed]] = 1.0
    Lff = L[free][:, free].tocsc()
    rhs = -(L[free][:, fixed] @ W[fixed])
    used = np.unique(constraint[fixed])
    for j in used:
        W[free, j] = spsolve(Lff, rhs[:, j])
    W = np.clip(W, 0.0, 1.0)
    return W / W.sum(1, keepdims=True)
