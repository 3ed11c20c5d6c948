"""A template prior for the joint embedding: warm starts that make CPU registration practical.

Training a pair embedding from random weights spends most of its steps learning to unfold a
head onto the sphere at all. That part is the same for every scan, so SPHEAR learns it once:
the *prior* is a pair embedding trained with the template in both slots (codes c_t and c_s
both reproduce the template, landmarks aligned). A registration then starts from the prior,
with the scan similarity-aligned to the template by landmarks, so at step 0
g(f(V_t, c_t), c_s) is already the template and training only has to learn how the scan
differs. The regulariser schedule starts lower for the same reason (``WARM_W_REG_START``).
From-scratch training stays available (``prior=None``), as in the paper.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError

log = logging.getLogger(__name__)

PRIOR_FILE = Path(__file__).resolve().parents[1] / "assets" / "registration" / "template_prior.npz"
WARM_W_REG_START = 1e-3


def close_openings(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Close every boundary loop of (V, F) with a fan around the loop's centroid.

    Returns the extended vertices (V + L, 3) and faces; the new faces follow each loop's
    orientation, so a consistently oriented surface stays consistently oriented.
    """
    from sphear_core.ops.topology import boundary_loops

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    extra_v, extra_f = [], []
    for loop in boundary_loops(F):
        c = len(V) + len(extra_v)
        extra_v.append(V[loop].mean(0))
        extra_f.append(np.stack([np.roll(loop, -1), loop, np.full(len(loop), c)], 1))
    if not extra_v:
        return V, F
    return np.vstack([V, np.asarray(extra_v)]), np.vstack([F] + extra_f)


def outer_skin(template) -> tuple[np.ndarray, np.ndarray]:
    """(vertex ids (N,), faces (M, 3) in template ids) of the skin a scanner sees: no sockets, no cap."""
    from sphear_core.template.parts import OUTER_SKIN_PARTS

    F = template.faces[template.part_faces(*OUTER_SKIN_PARTS)]
    return np.unique(F), F


def template_surface(template, vertices=None):
    """The surface the registration embeds for the template, and its landmarks (``vertices``: the
    template's vertex positions to build it on, (V_template, 3); default its own).

    The outer skin (face, lips, ears, scalp, neck), with its openings closed by fans: the neck,
    both eyes and the mouth. Real scans see closed eyes and lips, not the mouth bag or the eye
    pockets, and those deep pockets are what a sphere embedding represents worst. The sockets
    follow the outer skin afterwards (:func:`extend_into_sockets`).

    Returns ``(V (N, 3) float64, F (M, 3), landmarks (468, 3), vertex_ids (n_outer,))``: the first
    ``n_outer`` rows of V are template vertices ``vertex_ids``; the rest are the fan centres.
    """
    X = np.asarray(template.vertices if vertices is None else vertices, np.float64)
    ids, Ft = outer_skin(template)
    remap = -np.ones(template.n_vertices, np.int64)
    remap[ids] = np.arange(len(ids))
    V, F = close_openings(X[ids], remap[Ft])
    P = template.landmark_points(X, "478")[:468]
    return V, F, P, ids


def extend_into_sockets(template, outer_ids: np.ndarray, outer_positions: np.ndarray) -> np.ndarray:
    """All skin vertices (V_skin, 3): the outer skin as given, the sockets and neck cap by a harmonic
    extension of the outer skin's displacement (cotangent Laplacian on the template skin)."""
    from sphear_core.template.rig import cotangent_laplacian, harmonic_fill

    skin_F = template.faces[template.skin_faces]
    n = int(skin_F.max()) + 1
    V0 = template.vertices[:n].astype(np.float64)
    L = cotangent_laplacian(V0, skin_F)
    fixed = np.zeros(n, bool)
    fixed[outer_ids] = True
    D = np.zeros((n, 3))
    D[outer_ids] = np.asarray(outer_positions, np.float64) - V0[outer_ids]
    free = np.nonzero(~fixed)[0]
    if len(free):
        D[free] = harmonic_fill(L, np.nonzero(fixed)[0], free, D[fixed])
    return V0 + D


def train_template_prior(template, *, steps: int = 10000, seed: int = 0, device="cpu", progress_callback=None,
                         **options):
    """Train the prior (a PairEmbedding with the template in both slots)."""
    from sphear_core.registration.train import fit_pair

    V, F, P, _ = template_surface(template)
    emb = fit_pair(V, F, V, F, P, P, steps=steps, seed=seed, device=device, progress_callback=progress_callback,
                   **options)
    emb.info["prior"] = {"template_hash": template.hash, "steps": steps, "seed": seed}
    return emb


def load_prior(path=None, *, template=None, device="cpu"):
    """The template prior (default: the committed one), or None when there is none."""
    from sphear_core.registration.embedding import PairEmbedding

    p = Path(path) if path is not None else PRIOR_FILE
    if not p.is_file():
        if path is not None:
            raise InputError(f"{p}: registration prior not found")
        return None
    prior = PairEmbedding.load(p, device=device)
    want = template.hash if template is not None else None
    got = prior.info.get("prior", {}).get("template_hash")
    if want is not None and got != want:
        from sphear_core.errors import TemplateMismatchError

        raise TemplateMismatchError(f"{p}: registration prior was trained for template {str(got)[:12]}..., "
                                    f"not {want[:12]}...")
    return prior


def warm_start(trainer, prior) -> None:
    """Load the prior's weights and codes into a freshly built :class:`PairTrainer`."""
    import torch

    trainer.module.load_state_dict(prior.module.state_dict())
    codes = np.stack([prior.code_template, prior.code_scan]).astype(np.float32)
    trainer.codes = torch.as_tensor(codes, device=trainer.codes.device)
    # the template's normalisation must be the prior's, so its unit coordinates mean the same
    trainer.norm_t = prior.norm_template
    log.info("warm start from the template prior (%s steps)", prior.info.get("prior", {}).get("steps"))
