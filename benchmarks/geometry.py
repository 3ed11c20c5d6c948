"""Evaluation of G (paper Fig. 13): VAE vs PCA at 8/16/32/64 dims on held-out identities and their expressions.

    python benchmarks/geometry.py --data DATASET_DIR --model-dir TRAIN_OUT_DIR [--dims 8,16,32,64]

``TRAIN_OUT_DIR`` is what ``sphear train geometry`` wrote (geometry.npz, pca_basis.npz,
coefficients.npz, checkpoints). The 64-d VAEs are the trained model's own (resumed from its
checkpoints); the smaller ones are trained here with the same settings in coefficient space and
cached under ``TRAIN_OUT_DIR/ablation``.

Reported, for shape (neutral heads) and expression (disarticulated offsets of held-out
identities, the identity given):
- per-vertex error (mean, median, mm) over the skin and eyelashes: PCA = projection; VAE =
  encoder ("enc") and encoder + latent fit (Adam on the code, the vertex loss);
- scan-to-mesh error (mean, median, mm): ground-truth face-region vertices to the reconstructed
  face-region surface, on a subset;
- compactness (explained variance vs components) and generalisation (held-out error vs
  components) curves; sample diversity (mean pairwise per-vertex distance of prior samples vs
  held-out data, and the nearest-training-shape distance of samples);
- plots (geometry_fig13.png, geometry_curves.png) and a contact sheet of 16 random heads and 16
  expression presets (geometry_sheet.png).

Prints a table and writes benchmarks/results/geometry.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def per_vertex(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, D) flat offsets -> (N, V) per-vertex distances in mm."""
    return np.linalg.norm((a - b).reshape(len(a), -1, 3), axis=2) * 1e3


def s2m(gt_vertices: np.ndarray, rec_vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distances (mm) from ground-truth surface points to the reconstructed surface."""
    from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector

    proj = SurfaceProjector(rec_vertices, faces)
    _, _, _, d = proj.project(gt_vertices[points])
    return d * 1e3


def latent_fit(torch, module, coeffs, z0, cond=None, steps=200, lr=0.01):
    """Optimise codes (raw latent of a coefficient-space VAE) for the squared coefficient (= vertex) error.

    Starts from the encoder's codes and keeps, per sample, the best code seen (Adam is not
    monotone), so the fit is never worse than the encoder. No prior term: this measures how well
    the decoder can represent held-out shapes.
    """
    z = torch.tensor(z0, dtype=torch.float32, requires_grad=True)
    c = torch.as_tensor(coeffs, dtype=torch.float32)
    k = None if cond is None else torch.as_tensor(cond, dtype=torch.float32)
    opt = torch.optim.Adam([z], lr=lr)
    scale = float((c ** 2).sum(1).mean()) + 1e-12
    best = z.detach().clone()
    with torch.no_grad():
        best_err = ((module.decode(z, k) - c) ** 2).sum(1)
    for _ in range(steps):
        opt.zero_grad()
        err = ((module.decode(z, k) - c) ** 2).sum(1)
        with torch.no_grad():
            better = err < best_err
            best[better], best_err[better] = z.detach()[better], err.detach()[better]
        (err.mean() / scale).backward()
        opt.step()
    with torch.no_grad():
        err = ((module.decode(z, k) - c) ** 2).sum(1)
        better = err < best_err
        best[better] = z.detach()[better]
        return module.decode(best, k).numpy()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--model-dir", required=True)
    p.add_argument("--dims", default="8,16,32,64")
    p.add_argument("--steps-shape", type=int, default=None, help="ablation VAEs (default: the main model's)")
    p.add_argument("--steps-expression", type=int, default=None)
    p.add_argument("--n-s2m", type=int, default=30, help="held-out samples for the scan-to-mesh error")
    p.add_argument("--n-expr", type=int, default=1500, help="held-out expressions evaluated")
    p.add_argument("--fit-steps", type=int, default=200)
    p.add_argument("--out", default=str(RESULTS / "geometry.json"))
    p.add_argument("--no-sheet", action="store_true")
    a = p.parse_args(argv)

    import torch

    from sphear_core.geometry.dataset import open_dataset
    from sphear_core.geometry.model import HeadModel
    from sphear_core.geometry.pca import load_pca_models
    from sphear_core.geometry.vae import VAEConfig, encode_mu, split_identities, train_vae, whitening
    from sphear_core.template.template import load_template

    t0 = time.time()
    tpl = load_template()
    mdir = Path(a.model_dir)
    model = HeadModel(mdir / "geometry.npz", template=tpl, out_of_range="ignore")
    tc = model.header["train_config"]
    ds = open_dataset(a.data, tpl.hash)
    pca_s, pca_e, dverts = load_pca_models(mdir / "pca_basis.npz", tpl.hash)
    z = np.load(mdir / "coefficients.npz")
    cs, ce = z["shape"].astype(np.float64), z["expression"].astype(np.float64)
    # the expression VAEs work on uncentred coefficients, as in training (their anchored decoder
    # gives zero offsets at a zero code); see sphear_core.geometry.vae.train_geometry
    ce = ce + pca_e.mean.astype(np.float64) @ pca_e.components.T.astype(np.float64)
    train_ids, test_ids = ds.identities(False), ds.identities(True)
    sp = split_identities(ds, tc["seed"], tc["val_fraction"])
    rng = np.random.default_rng(0)
    test_rows = ds.expression_rows(test_ids)
    test_rows = np.sort(rng.choice(test_rows, size=min(a.n_expr, len(test_rows)), replace=False))
    N, D = ds.n_identities, ds.n_vertices * 3
    neutral = np.asarray(ds.neutral, np.float32).reshape(N, D)
    expr_test = np.asarray(ds.expr_offsets[test_rows], np.float32).reshape(len(test_rows), D)
    ident = np.asarray(ds.expr_identity)
    std_s = np.asarray(model.arrays["shape/pca_std"], np.float32)  # as in training (floored)
    std_e = np.asarray(model.arrays["expression/pca_std"], np.float32)
    dims = [int(x) for x in a.dims.split(",")]

    face_parts = tpl.part_faces("face", "lips")
    face_faces = tpl.faces[face_parts]
    face_pts = np.unique(face_faces)  # all < n_skin, i.e. deformable indices equal template indices
    rest_d = tpl.vertices[dverts].astype(np.float64)
    s2m_ids = test_ids[: a.n_s2m]
    s2m_rows = np.arange(min(a.n_s2m, len(test_rows)))

    def s2m_stats(gt_off, rec_off, base):
        ds_ = []
        for g, r, b in zip(gt_off, rec_off, base, strict=True):
            gv = rest_d + b + g.reshape(-1, 3)
            rv = rest_d + b + r.reshape(-1, 3)
            ds_.append(s2m(gv, rv, face_faces, face_pts))
        d = np.concatenate(ds_)
        return float(d.mean()), float(np.median(d))

    results = {"dims": dims, "n_test_identities": int(len(test_ids)), "n_test_expressions": int(len(test_rows)),
               "shape": {}, "expression": {}}
    gt_s = neutral[test_ids]
    zero_base_s = np.zeros((len(s2m_ids), len(dverts), 3))
    base_e = neutral[ident[test_rows[s2m_rows]]].reshape(len(s2m_rows), -1, 3)
    gt_e = expr_test
    abl = mdir / "ablation"
    abl.mkdir(exist_ok=True)
    for k in dims:
        # ---- PCA baseline
        ps, pe = pca_s.truncate(k), pca_e.truncate(k)
        rec_s = ps.reconstruct(gt_s)
        rec_e = pe.reconstruct(gt_e)
        es, ee = per_vertex(rec_s, gt_s), per_vertex(rec_e, gt_e)
        results["shape"][f"pca{k}"] = {"mean_mm": float(es.mean()), "median_mm": float(np.median(es)),
                                       "s2m": s2m_stats(gt_s[: len(s2m_ids)], rec_s[: len(s2m_ids)], zero_base_s)}
        results["expression"][f"pca{k}"] = {"mean_mm": float(ee.mean()), "median_mm": float(np.median(ee)),
                                            "s2m": s2m_stats(gt_e[s2m_rows], rec_e[s2m_rows], base_e)}
        # ---- VAEs (k = the model's own dims resume from its checkpoints)
        main = k == model.shape_dim
        ck_s = mdir / "ckpt_shape.npz" if main else abl / f"ckpt_shape_{k}.npz"
        ck_e = mdir / "ckpt_expression.npz" if main else abl / f"ckpt_expression_{k}.npz"
        steps_s = tc["steps_shape"] if (main or a.steps_shape is None) else a.steps_shape
        steps_e = tc["steps_expression"] if (main or a.steps_expression is None) else a.steps_expression
        vs = train_vae(cs[sp["fit_ids"]], VAEConfig(in_dim=pca_s.dim, latent=k, hidden=tc["hidden"]), std_s,
                       steps=steps_s, batch=tc["batch"], lr=tc["lr"], noise_m=tc["noise_mm_shape"] * 1e-3,
                       weight_decay=tc["weight_decay"], seed=tc["seed"], stage="shape", checkpoint=ck_s,
                       val_coeffs=cs[sp["val_ids"]] if len(sp["val_ids"]) else None, n_vertices=len(dverts))
        mu, var = encode_mu(vs, cs, std_s)
        m, A = whitening(mu[train_ids], var[train_ids])
        beta = (mu - m) @ np.linalg.inv(A).T
        cond_dim = k if tc["conditioned"] else 0
        fr, vr = sp["fit_rows"], sp["val_rows"]
        ve = train_vae(ce[fr], VAEConfig(in_dim=pca_e.dim, latent=k, cond_dim=cond_dim, hidden=tc["hidden"],
                                         anchored=True), std_e,
                       cond=beta[ident[fr]].astype(np.float32) if cond_dim else None, steps=steps_e,
                       batch=tc["batch"], lr=tc["lr"], noise_m=tc["noise_mm_expression"] * 1e-3,
                       weight_decay=tc["weight_decay"], seed=tc["seed"], stage="expression", checkpoint=ck_e,
                       val_coeffs=ce[vr] if len(vr) else None,
                       val_cond=beta[ident[vr]].astype(np.float32) if cond_dim and len(vr) else None,
                       n_vertices=len(dverts))
        with torch.no_grad():
            dec_s = vs.decode(torch.as_tensor(mu[test_ids], dtype=torch.float32)).numpy()
        fit_s = latent_fit(torch, vs, cs[test_ids], mu[test_ids], steps=a.fit_steps)
        cond_t = beta[ident[test_rows]].astype(np.float32) if cond_dim else None
        mu_e, _ = encode_mu(ve, ce[test_rows], std_e, cond_t)
        with torch.no_grad():
            dec_e = ve.decode(torch.as_tensor(mu_e, dtype=torch.float32),
                              None if cond_t is None else torch.as_tensor(cond_t)).numpy()
        fit_e = latent_fit(torch, ve, ce[test_rows], mu_e, cond_t, steps=a.fit_steps)
        for key, dec, gt, base, pca, rows in (("shape", (dec_s, fit_s), gt_s, zero_base_s, pca_s, np.arange(len(s2m_ids))),
                                              ("expression", (dec_e, fit_e), gt_e, base_e, pca_e, s2m_rows)):
            for tag, c in zip(("enc", "fit"), dec, strict=True):
                rec = (pca.mean if key == "shape" else 0.0) + c.astype(np.float32) @ pca.components
                err = per_vertex(rec, gt)
                results[key][f"vae{k}_{tag}"] = {"mean_mm": float(err.mean()), "median_mm": float(np.median(err)),
                                                 "s2m": s2m_stats(gt[rows], rec[rows], base)}
        print(f"dims {k}: done ({time.time() - t0:.0f} s)", flush=True)

    # ---- compactness and generalisation (PCA curves, up to the basis size)
    ks = sorted({1, 2, 4, 8, 12, 16, 24, 32, 48, 64, 96, 128, pca_s.dim} & set(range(1, pca_s.dim + 1)))
    comp_s = np.cumsum(pca_s.variances) / pca_s.total_variance
    comp_e = np.cumsum(pca_e.variances) / pca_e.total_variance
    gen = {"k": ks, "shape_mm": [], "expression_mm": []}
    for kk in ks:
        gen["shape_mm"].append(float(per_vertex(pca_s.truncate(kk).reconstruct(gt_s), gt_s).mean()))
        ke = min(kk, pca_e.dim)
        gen["expression_mm"].append(float(per_vertex(pca_e.truncate(ke).reconstruct(gt_e), gt_e).mean()))
    results["compactness"] = {"shape": comp_s.tolist(), "expression": comp_e.tolist()}
    results["generalisation_pca"] = gen

    # ---- sample diversity vs data (the committed model's prior)
    g = np.random.default_rng(1)
    n = min(300, len(test_ids) * 3)
    samples = model.decode_shape(g.standard_normal((n, model.shape_dim)).astype(np.float32)).reshape(n, -1)

    def pairwise(x, m_=400):
        i, j = g.integers(0, len(x), m_), g.integers(0, len(x), m_)
        keep = i != j
        return float(per_vertex(x[i[keep]], x[j[keep]]).mean())

    train_s = neutral[train_ids]
    nn = []
    for s in samples[:60]:
        nn.append(float(per_vertex(train_s, s[None]).mean(1).min()))
    es_ = model.decode_expression(g.standard_normal((n, model.expression_dim)).astype(np.float32),
                                  np.zeros((n, model.shape_dim), np.float32)).reshape(n, -1)
    results["diversity"] = {
        "shape_pairwise_mm": {"samples": pairwise(samples), "held_out_data": pairwise(gt_s),
                              "train_data": pairwise(train_s)},
        "shape_nearest_train_mm": {"mean": float(np.mean(nn)), "min": float(np.min(nn))},
        "expression_pairwise_mm": {"samples": pairwise(es_), "held_out_data": pairwise(gt_e)},
        "shape_rms_from_mean_mm": {"samples": float(per_vertex(samples, samples.mean(0)[None]).mean()),
                                   "held_out_data": float(per_vertex(gt_s, neutral[train_ids].mean(0)[None]).mean())},
    }

    # ---- plots
    RESULTS.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in zip(axes, ("shape", "expression"), strict=True):
        r = results[key]
        for tag, style, label in (("pca{}", "o--", "PCA"), ("vae{}_enc", "s-", "VAE (encoder)"),
                                  ("vae{}_fit", "^-", "VAE (fitted)")):
            ax.plot(dims, [r[tag.format(k)]["s2m"][0] for k in dims], style, label=f"{label}, S2M")
            ax.plot(dims, [r[tag.format(k)]["mean_mm"] for k in dims], style, alpha=0.4, label=f"{label}, per-vertex")
        ax.set_xscale("log", base=2)
        ax.set_xticks(dims, [str(k) for k in dims])
        ax.set_xlabel("latent dimensions")
        ax.set_ylabel("held-out error (mm)")
        ax.set_title(f"{key}: linear vs non-linear")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "geometry_fig13.png", dpi=120)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].plot(np.arange(1, len(comp_s) + 1), comp_s, label="shape")
    axes[0].plot(np.arange(1, len(comp_e) + 1), comp_e, label="expression")
    axes[0].set_xlabel("components")
    axes[0].set_ylabel("explained variance (train)")
    axes[0].set_title("compactness")
    axes[0].legend()
    axes[0].grid(alpha=0.3)
    axes[1].plot(ks, gen["shape_mm"], "o-", label="shape PCA")
    axes[1].plot(ks, gen["expression_mm"], "o-", label="expression PCA")
    axes[1].plot(dims, [results["shape"][f"vae{k}_fit"]["mean_mm"] for k in dims], "s-", label="shape VAE")
    axes[1].plot(dims, [results["expression"][f"vae{k}_fit"]["mean_mm"] for k in dims], "s-", label="expression VAE")
    axes[1].set_xscale("log", base=2)
    axes[1].set_yscale("log")
    axes[1].set_xlabel("components / latent dims")
    axes[1].set_ylabel("held-out per-vertex error (mm)")
    axes[1].set_title("generalisation")
    axes[1].legend()
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(RESULTS / "geometry_curves.png", dpi=120)

    if not a.no_sheet:
        from sphear_core.geometry.controls import (
            expression_presets,
            mix_expressions,
            render_heads,
            sample_head,
        )
        from sphear_core.geometry.model import HeadParams
        from sphear_core.io.png import write_png

        viewer = HeadModel(mdir / "geometry.npz", template=tpl)
        heads = viewer.forward(sample_head(np.random.default_rng(0), {"n": 16}, model=viewer)).vertices
        names = ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "mouthSmileRight", "mouthFunnel", "mouthPucker",
                 "browInnerUp", "browDownLeft", "cheekPuff", "noseSneerLeft", "mouthFrownLeft", "eyeWideLeft",
                 "jawLeft", "mouthStretchLeft", "mouthRollLower", "eyeLookUpLeft"]
        names = [n for n in names if n in expression_presets(viewer)]
        ps = []
        for n_ in names:
            ps.append(mix_expressions(viewer, {n_: 1.0}).apply(HeadParams.zeros(viewer, 1)))
        if ps:
            pp = HeadParams(*(np.concatenate([getattr(q, f) for q in ps]) for f in ("shape", "expression", "pose",
                                                                                    "translation")))
            heads = np.concatenate([heads, viewer.forward(pp).vertices])
        write_png(RESULTS / "geometry_sheet.png", render_heads(viewer, heads, size=200))
        results["sheet_presets"] = names

    results["seconds"] = round(time.time() - t0, 1)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=1))
    print(f"\n{'model':<14} {'shape mean':>10} {'median':>7} {'S2M':>6} | {'expr mean':>9} {'median':>7} {'S2M':>6}  (mm)")
    for k in dims:
        for tag in (f"pca{k}", f"vae{k}_enc", f"vae{k}_fit"):
            s, e = results["shape"][tag], results["expression"][tag]
            print(f"{tag:<14} {s['mean_mm']:10.3f} {s['median_mm']:7.3f} {s['s2m'][0]:6.3f} | "
                  f"{e['mean_mm']:9.3f} {e['median_mm']:7.3f} {e['s2m'][0]:6.3f}")
    d = results["diversity"]
    print(f"diversity (mean pairwise per-vertex mm): shape samples {d['shape_pairwise_mm']['samples']:.2f} vs held-out "
          f"{d['shape_pairwise_mm']['held_out_data']:.2f}; expression samples {d['expression_pairwise_mm']['samples']:.2f}"
          f" vs held-out {d['expression_pairwise_mm']['held_out_data']:.2f}")
    print(f"wrote {a.out} and {RESULTS}/geometry_*.png ({results['seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
