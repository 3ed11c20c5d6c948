"""A learned correction of a scan's automatic landmarks: what FaceMesh gets wrong about a face's shape.

The template side of automatic registration (:mod:`.template_facemesh`) cancels FaceMesh's bias
on the template itself. What is left is identity-dependent: on a face unlike the template's,
FaceMesh reads the shape partly wrong, in ways that follow from the shape it reads. That part can
be learned from heads whose correspondence is known. Each training scan (a random ICT-FaceKit
identity, neutral or with a random expression, re-tessellated like the registration benchmark's
targets, clean, with noise or with holes; none of the benchmark's own seeds) gives its snapped
automatic landmarks and the ground truth of the template's FaceMesh points on it, both taken by
a similarity onto the template's points. A kernel ridge regression (linear kernel) maps the
detected deviation from the template's points, all of them at once, to the true one.

Faces and the detector's views and lights are nearly mirror-symmetric, so each training scan is used
twice: as it is and mirrored (x -> -x, each FaceMesh point swapped with its partner on the other
side, :func:`facemesh_mirror`), which doubles what the regression learns from.

Applied to a scan, the landmarks go into the template's frame by the same similarity, are
replaced by the prediction, go back, and are snapped onto the scan again. A point moved more than
:data:`MAX_SHIFT_M` keeps its detection (the prediction is trusted only as far as the training
heads reach), and landmarks with too few of the model's points found are left as detected.

How well each point is corrected differs (held out, 1.1 to 4.5 mm RMS; by group on average the nose 1.4 mm,
the lips 2.3, the face oval 3.5): the model keeps each point's held-out error (``spread``), and :meth:`LandmarkCorrection.point_weights`
turns it into a weight for the registration's ICP, which trusts a point the more, the better it is corrected.

The model is computed by the project (``sphear landmark-correction``, about 20 s of rendering and
detection per training scan) and committed as ``assets/registration/landmark_correction.npz``; a
file made for another template is refused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, TemplateMismatchError

log = logging.getLogger(__name__)

ASSET = Path(__file__).resolve().parents[1] / "assets" / "registration" / "landmark_correction.npz"
COMPONENT = "landmark_correction"
MAX_SHIFT_M = 0.008  # a prediction moving a landmark farther than this is not used for that landmark
MIN_FOUND = 0.9  # of the model's points, the fraction a scan's landmarks must have for the correction
MIRROR = np.array([-1.0, 1.0, 1.0])  # x -> -x (any plane would do: the similarity onto the template's points takes out the rest)
RIDGE = 1e-3  # fit_correction's default ridge (m^2, over all the model's coordinates): the committed model's, which build_correction chose by CV
POINT_WEIGHT_RANGE = (0.25, 4.0)  # point_weights' clip; points the model does not correct get the lowest


@dataclass(frozen=True)
class LandmarkCorrection:
    """``points`` (K,) the landmark indices (of 478) the model uses; ``T`` (K, 3) the template's
    FaceMesh points there (template frame, m); ``x_mean``, ``y_mean`` (3K,) the training scans'
    mean detected and true deviations from ``T``; ``A`` (n, 3K) the centred detected deviations and
    ``B`` (n, 3K) the dual ridge solution, so that a deviation ``x`` predicts
    ``y_mean + ((x - x_mean) A^T) B``; ``spread`` (K,) each point's held-out RMS error after the
    correction (m; :func:`held_out_errors`), None in a model file made before stop 36."""

    points: np.ndarray
    T: np.ndarray
    x_mean: np.ndarray
    y_mean: np.ndarray
    A: np.ndarray
    B: np.ndarray
    info: dict
    spread: np.ndarray | None = None

    def point_weights(self) -> np.ndarray | None:
        """(478,) a weight per landmark for the ICP's landmark term, from how well the model corrects it:
        ``(median spread / spread)^2`` (the inverse variance, 1 at the median point), clipped to
        :data:`POINT_WEIGHT_RANGE`; a landmark the model does not correct gets the lowest. None without
        ``spread``."""
        if self.spread is None:
            return None
        s = np.asarray(self.spread, np.float64)
        w = np.full(478, POINT_WEIGHT_RANGE[0])
        w[self.points] = np.clip((np.median(s) / s) ** 2, *POINT_WEIGHT_RANGE)
        return w

    def predict(self, deviation: np.ndarray) -> np.ndarray:
        """(K, 3) the true deviation from ``T`` the model expects for a detected one (K, 3; NaN
        rows are taken as the template's own points)."""
        x = np.nan_to_num(np.asarray(deviation, np.float64)).ravel()
        return (self.y_mean + ((x - self.x_mean) @ self.A.T) @ self.B).reshape(-1, 3)

    def apply(self, P: np.ndarray, V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, dict]:
        """Corrected landmarks (478, 3) of a scan (V, F) from its automatic ones ``P`` (478, 3,
        NaN where not found; scan frame), snapped onto the scan; and a summary for ``metrics.json``."""
        from sphear_core.ops.proximity import snap_to_surface
        from sphear_core.registration.baselines import landmark_procrustes

        P = np.asarray(P, np.float64)
        if P.shape != (478, 3):
            raise InputError(f"landmarks must be (478, 3), got {P.shape}")
        Q = P[self.points]
        ok = np.isfinite(Q).all(1)
        if ok.mean() < MIN_FOUND:
            return P, {"applied": False, "why": f"only {int(ok.sum())} of the model's {len(ok)} points found"}
        sim = landmark_procrustes(Q[ok], self.T[ok])  # scan -> template frame
        x = np.where(ok[:, None], sim.apply(Q) - self.T, np.nan)
        Qc = sim.invert(self.predict(x) + self.T)  # back in the scan's frame
        Qc = snap_to_surface(np.where(ok[:, None], Qc, np.nan), V, F)[0]
        shift = np.linalg.norm(Qc - Q, axis=1)
        use = ok & (shift <= MAX_SHIFT_M)
        out = P.copy()
        out[self.points[use]] = Qc[use]
        return out, {"applied": True, "points": int(use.sum()), "kept_as_detected": int((ok & ~use).sum()),
                     "shift_mm_mean": round(float(shift[use].mean() * 1e3), 3) if use.any() else 0.0,
                     "shift_mm_max": round(float(shift[use].max() * 1e3), 3) if use.any() else 0.0}


def facemesh_mirror(shared=None) -> np.ndarray:
    """(478,) the FaceMesh point each one becomes in a mirrored face (x -> -x): from MediaPipe's
    canonical face with iris, which is symmetric, so the map is its own inverse."""
    from scipy.spatial import cKDTree

    from sphear_core.template.sources import load_mediapipe_canonical

    V, _ = load_mediapipe_canonical(shared)
    d, j = cKDTree(V).query(V * MIRROR)
    if len(V) != 478 or d.max() > 1e-6 or not np.array_equal(j[j], np.arange(len(V))):
        raise InputError("MediaPipe's canonical face is not mirror-symmetric: no FaceMesh mirror map")
    return j


def mirror_landmarks(P: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Landmarks (..., 478, 3) of the mirrored face (any frame): each point's partner (``mirror``,
    :func:`facemesh_mirror`), with x -> -x."""
    return np.asarray(P, np.float64)[..., mirror, :] * MIRROR


def deviations(P: np.ndarray, G: np.ndarray, T: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A training scan's detected and true deviations (K, 3) from the template's points ``T`` (K, 3),
    both in the template's frame by the similarity of the detected landmarks ``P`` (478, 3) onto
    ``T``; ``G`` (478, 3) the ground truth. NaN where either is missing."""
    from sphear_core.registration.baselines import landmark_procrustes

    Q, H = np.asarray(P, np.float64)[points], np.asarray(G, np.float64)[points]
    ok = np.isfinite(Q).all(1) & np.isfinite(H).all(1)
    sim = landmark_procrustes(Q[ok], T[ok])
    nan = np.where(ok[:, None], 0.0, np.nan)
    return sim.apply(Q) - T + nan, sim.apply(H) - T + nan


def fit_correction(X: np.ndarray, Y: np.ndarray, points: np.ndarray, T: np.ndarray, *, ridge: float = RIDGE,
                   info: dict | None = None) -> LandmarkCorrection:
    """The model from training deviations ``X`` (detected) and ``Y`` (true), (n, K, 3) each
    (:func:`deviations`; NaN rows of X are the template's points, NaN rows of Y the mean's)."""
    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    if X.ndim != 3 or X.shape != Y.shape or X.shape[1:] != (len(points), 3) or len(X) < 2:
        raise InputError(f"training deviations must be two (n >= 2, {len(points)}, 3) arrays, got {X.shape} and {Y.shape}")
    Xf = np.nan_to_num(X).reshape(len(X), -1)
    Ym = np.nanmean(Y, 0)
    Yf = np.where(np.isfinite(Y), Y, Ym).reshape(len(Y), -1)
    x_mean, y_mean = Xf.mean(0), Yf.mean(0)
    A = Xf - x_mean
    B = np.linalg.solve(A @ A.T + ridge * np.eye(len(A)), Yf - y_mean)
    return LandmarkCorrection(np.asarray(points, np.int64), np.asarray(T, np.float64), x_mean, y_mean, A, B,
                              {"ridge": ridge, "n_train": len(X), **(info or {})})


def held_out_errors(X: np.ndarray, Y: np.ndarray, points, T, ridge: float, folds: int = 5, seed: int = 0,
                    mirrored: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(n, K) each training scan's landmark errors (m, in the template's frame; NaN where its truth is
    missing) under a model fitted at ``ridge`` without its fold. ``mirrored`` (Xm, Ym), the same scans
    mirrored, join the training folds only, each with its own scan, so a held-out scan's mirror image
    is never trained on."""
    n = len(X)
    fold = np.random.default_rng(seed).permutation(n) % folds
    err = np.full(np.shape(X)[:2], np.nan)
    for k in range(folds):
        tr = fold != k
        Xt, Yt = (X[tr], Y[tr]) if mirrored is None else (np.concatenate([X[tr], mirrored[0][tr]]),
                                                           np.concatenate([Y[tr], mirrored[1][tr]]))
        m = fit_correction(Xt, Yt, points, T, ridge=ridge)
        for i in np.where(~tr)[0]:
            err[i] = np.linalg.norm(m.predict(X[i]) - Y[i], axis=1)
    return err


def cross_validate(X: np.ndarray, Y: np.ndarray, points, T, ridges, folds: int = 5, seed: int = 0,
                   mirrored: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Mean landmark error (m, in the template's frame) of held-out training scans
    (:func:`held_out_errors`), per ridge, and as detected."""
    return cv_summary(X, Y, {float(r): held_out_errors(X, Y, points, T, r, folds, seed, mirrored) for r in ridges})


def cv_summary(X: np.ndarray, Y: np.ndarray, errors: dict) -> dict:
    """:func:`cross_validate`'s figures from the held-out errors ``errors`` ({ridge: (n, K)}) of the scans'
    deviations ``X`` (detected) and ``Y`` (true): each ridge's mean over the scans of their mean error, and the
    detections' own ("as detected")."""
    out = {"as detected": float(np.nanmean(np.linalg.norm(X - Y, axis=2)))}
    out.update({r: float(np.mean(np.nanmean(err, axis=1))) for r, err in errors.items()})
    return out


def spread_of(err: np.ndarray) -> np.ndarray:
    """(K,) each point's RMS over the scans of :func:`held_out_errors`' ``err`` (n, K)."""
    return np.sqrt(np.nanmean(np.asarray(err, np.float64) ** 2, axis=0))


def training_sample(template, ict, seed: int, *, variant: str, expression: bool, lm=None):
    """One training scan's (automatic landmarks (478, 3), ground truth of the template's FaceMesh
    points (478, 3)): a random ICT-FaceKit head (:func:`~sphear_core.registration.synthetic.make_target`)."""
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks
    from sphear_core.registration.pipeline import scan_landmarks_auto
    from sphear_core.registration.synthetic import make_target

    lm = lm if lm is not None else template_facemesh_landmarks(template).reliable(template)
    tgt = make_target(ict, template, np.random.default_rng(seed), name=f"train_{seed}", expression=expression,
                      variant=variant)
    P, _ = scan_landmarks_auto(tgt.vertices, tgt.faces, seed=seed, correction=None)
    return np.where(lm.valid[:, None], P, np.nan), lm.points(tgt.gt_vertices, template.faces)


TRAIN_VARIANTS = ("clean", "noise", "holes")
TRAIN_COUNTS = {"clean": 40, "noise": 20, "holes": 20}  # heads per kind (neutral, expression) in the committed model
TRAIN_FIRST_INDEX = 50  # the registration benchmark's seed scheme from this index on; the benchmark uses 0-49
RIDGES = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)


def training_seed(variant: str, expression: bool, i: int) -> int:
    """The seed of training head ``i``: the registration benchmark's seed of target
    ``TRAIN_FIRST_INDEX + i`` (``benchmarks/registration.py``), so that no training head is a
    benchmark target."""
    return 1000 * (1 + TRAIN_VARIANTS.index(variant)) + 100 * int(expression) + TRAIN_FIRST_INDEX + i


def build_correction(template, work, *, counts=None, ridges=RIDGES, mirror: bool = True,
                     progress=None) -> LandmarkCorrection:
    """Render and detect the training heads (``counts`` per variant and kind, default
    :data:`TRAIN_COUNTS`; each kept in ``work`` as it is done, so a stopped build resumes), then
    :func:`fit_training_scans` (with their mirror images unless ``mirror`` is False)."""
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks
    from sphear_core.template.sources import load_ict

    counts = dict(TRAIN_COUNTS if counts is None else counts)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    lm = template_facemesh_landmarks(template).reliable(template)
    ict = None
    P_all, G_all = [], []
    for variant in TRAIN_VARIANTS:
        for expression in (False, True):
            for i in range(counts.get(variant, 0)):
                seed = training_seed(variant, expression, i)
                f = work / f"{variant}_{'expr' if expression else 'neutral'}_{seed}.npz"
                if not f.is_file():
                    ict = ict if ict is not None else load_ict()
                    P, G = training_sample(template, ict, seed, variant=variant, expression=expression, lm=lm)
                    tmp = f.with_name(f".{f.stem}.tmp.npz")
                    np.savez(tmp, P=P, G=G)
                    tmp.replace(f)
                    if progress is not None:
                        progress(f"  {f.name}")
                z = np.load(f)
                P_all.append(z["P"])
                G_all.append(z["G"])
    info = {"heads": counts, "first_index": TRAIN_FIRST_INDEX, "source": "ICT-FaceKit random identities"}
    return fit_training_scans(template, np.stack(P_all), np.stack(G_all), ridges=ridges, mirror=mirror, lm=lm,
                              info=info)


def fit_training_scans(template, P_all: np.ndarray, G_all: np.ndarray, *, ridges=RIDGES, mirror: bool = True,
                       lm=None, info: dict | None = None) -> LandmarkCorrection:
    """The model from training scans' automatic landmarks ``P_all`` and ground truth ``G_all``
    (n, 478, 3 each; any frame, NaN where missing): the points (:func:`points_of`), the ridge chosen
    by 5-fold cross-validation, then the fit on all of them. With ``mirror`` each scan is also used
    mirrored (:func:`mirror_landmarks`)."""
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks

    P_all, G_all = np.asarray(P_all, np.float64), np.asarray(G_all, np.float64)
    if P_all.ndim != 3 or P_all.shape != G_all.shape or P_all.shape[1:] != (478, 3):
        raise InputError(f"training landmarks must be two (n, 478, 3) arrays, got {P_all.shape} and {G_all.shape}")
    lm = lm if lm is not None else template_facemesh_landmarks(template).reliable(template)
    points = points_of(template, MIN_FOUND, P_all, lm)
    T = lm.points(template.vertices, template.faces)[points]

    def pairs(Ps, Gs):
        d = [deviations(P, G, T, points) for P, G in zip(Ps, Gs, strict=True)]
        return np.stack([x for x, _ in d]), np.stack([y for _, y in d])

    X, Y = pairs(P_all, G_all)
    mirror_map = facemesh_mirror() if mirror else None
    both = pairs(mirror_landmarks(P_all, mirror_map), mirror_landmarks(G_all, mirror_map)) if mirror else None
    errors = {float(r): held_out_errors(X, Y, points, T, r, mirrored=both) for r in ridges}
    cv = cv_summary(X, Y, errors)
    ridge = min(ridges, key=lambda r: cv[float(r)])
    spread = spread_of(errors[float(ridge)])
    info = {**(info or {}), "scans": len(X), "mirrored": bool(mirror),
            "cross_validation_mm": {str(k): round(v * 1e3, 4) for k, v in cv.items()}}
    if mirror:
        X, Y = np.concatenate([X, both[0]]), np.concatenate([Y, both[1]])
    return replace(fit_correction(X, Y, points, T, ridge=ridge, info=info), spread=spread)


def training_scans(model: LandmarkCorrection) -> tuple[np.ndarray, np.ndarray]:
    """The training scans a model was fitted on, from the model itself: (P, G) (n, 478, 3), detected
    and true, in the template's frame, NaN off the model's points and where the scan's landmark was
    not found. ``A`` holds the centred detected deviations and ``B`` the dual solution, so the true
    ones are ``(A A^T + ridge I) B``; a missing landmark was fitted as the template's point (a
    deviation of exactly 0: real ones are at least micrometres), which marks it. A model fitted with
    mirror images gives them back too. :func:`fit_training_scans` refits from these without rendering."""
    if "ridge" not in model.info:
        raise InputError("the landmark correction does not say its ridge: its training scans cannot be recovered")
    A, B = np.asarray(model.A, np.float64), np.asarray(model.B, np.float64)
    K = len(model.points)
    X = (A + model.x_mean).reshape(len(A), K, 3)
    Y = ((A @ A.T + model.info["ridge"] * np.eye(len(A))) @ B + model.y_mean).reshape(len(A), K, 3)
    missing = (np.abs(X) < 1e-8).all(2)
    P, G = np.full((len(A), 478, 3), np.nan), np.full((len(A), 478, 3), np.nan)
    P[:, model.points] = np.where(missing[..., None], np.nan, X + model.T)
    G[:, model.points] = np.where(missing[..., None], np.nan, Y + model.T)
    return P, G


def original_scans(model: LandmarkCorrection) -> tuple[np.ndarray, np.ndarray]:
    """The training scans as they were rendered (:func:`training_scans` without the mirror images a
    model fitted with them also holds: :func:`fit_training_scans` puts those after the scans), for
    :func:`fit_training_scans` to refit with or without them."""
    P, G = training_scans(model)
    if not model.info.get("mirrored"):
        return P, G
    n = int(model.info.get("scans", -1))
    if 2 * n != len(P):
        raise InputError(f"the landmark correction says it holds {n} scans and their mirror images, "
                         f"but it has {len(P)} rows")
    return P[:n], G[:n]


def points_of(template, min_found: float, P_all: np.ndarray, lm=None) -> np.ndarray:
    """The landmark indices (of the 468 face points) the model uses: reliable on the template and
    found on at least ``min_found`` of the training scans ``P_all`` (n, 478, 3)."""
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks

    lm = lm if lm is not None else template_facemesh_landmarks(template).reliable(template)
    found = np.isfinite(np.asarray(P_all)).all(2).mean(0) >= min_found
    return np.where(lm.valid[:468] & found[:468])[0]


def save_correction(path, template, model: LandmarkCorrection) -> Path:
    from sphear_core.io.modelfile import save_model_file

    arrays = {"points": model.points, "T": model.T, "x_mean": model.x_mean, "y_mean": model.y_mean,
              "A": model.A.astype(np.float32), "B": model.B.astype(np.float32)}
    if model.spread is not None:
        arrays["spread"] = np.asarray(model.spread, np.float64)
    return save_model_file(path, arrays, component=COMPONENT, template_hash=template.hash,
                           dims={"points": len(model.points), "n_train": len(model.A)},
                           extra={"training": model.info})


def load_correction(template, path=None) -> LandmarkCorrection | None:
    """The committed model when it was made for ``template`` (else None, logged); a given ``path``
    must exist and match the template."""
    from sphear_core.io.modelfile import load_model_file

    p = Path(path) if path is not None else ASSET
    if path is None and not p.is_file():
        log.warning("%s is missing; the automatic landmarks are not corrected", p)
        return None
    try:
        mf = load_model_file(p, component=COMPONENT, template_hash=template.hash)
    except TemplateMismatchError:
        if path is not None:
            raise
        log.warning("%s was made for another template; the automatic landmarks are not corrected", p)
        return None
    a = {k: np.asarray(mf[k], np.float64) for k in ("T", "x_mean", "y_mean", "A", "B")}
    spread = np.asarray(mf["spread"], np.float64) if "spread" in mf.arrays else None  # files before stop 36 have none
    K = len(np.asarray(mf["points"]))
    if a["T"].shape != (K, 3) or a["A"].shape != a["B"].shape or a["A"].shape[1:] != (3 * K,) \
            or a["x_mean"].shape != (3 * K,) or a["y_mean"].shape != (3 * K,) or not all(np.isfinite(v).all() for v in a.values()) \
            or (spread is not None and (spread.shape != (K,) or not np.all(spread > 0))):
        from sphear_core.errors import ModelFileError

        raise ModelFileError(f"{p}: the landmark correction's arrays do not fit together or are not finite")
    return LandmarkCorrection(np.asarray(mf["points"], np.int64), a["T"], a["x_mean"], a["y_mean"], a["A"], a["B"],
                              dict(mf.header.get("training", {})), spread)
