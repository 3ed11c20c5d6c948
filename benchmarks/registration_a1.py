"""Single-surface sphere embedding (Supp. A.1, Tab. 5): reconstruction and normal error over all vertices.

Surfaces: the ICT-FaceKit neutral head as a scanner sees it (outer skin, openings closed) in
ICT's own tessellation (dense on the face, so the vertex mean weights the face's creases most),
the same surface re-tessellated isotropically at 2 mm like a scan (``ict_scan_remeshed``; the
registration benchmark's targets are made the same way), and — the hard case — the same head with
its mouth and eye sockets (the template's source).
Architectures: Siren (ours), ReLU MLP, ReLU MLP with random Fourier features.

    python benchmarks/registration_a1.py --steps 10000 --archs siren relu relu_rff --out benchmarks/results/registration_a1.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


REMESH_EDGE = 2.0e-3  # as the registration benchmark's targets


def surfaces(ict, names=("ict_scan_like", "ict_with_sockets")):
    from sphear_core.registration.source_maps import ict_scan
    from sphear_core.template.skin import source_skin

    scan_like = ict_scan(ict)
    src = source_skin(ict)
    out = {"ict_scan_like": scan_like, "ict_with_sockets": (src.vertices, src.faces)}
    if "ict_scan_remeshed" in names:
        from sphear_core.registration.synthetic import retessellate

        out["ict_scan_remeshed"] = retessellate(*scan_like, REMESH_EDGE)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--archs", nargs="+", default=["siren", "relu", "relu_rff"])
    ap.add_argument("--surfaces", nargs="+", default=["ict_scan_like", "ict_with_sockets"],
                    choices=["ict_scan_like", "ict_scan_remeshed", "ict_with_sockets"])
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--w-reg-start", type=float, default=1e-3)
    ap.add_argument("--n-surface", type=int, default=512, help="surface samples per step (the paper: 512)")
    ap.add_argument("--hessian-every", type=int, default=1, help="evaluate L_reg every k-th step (scaled by k)")
    ap.add_argument("--adaptive", type=float, default=0.0,
                    help="fraction of the samples drawn where the error is (TrainConfig.adaptive_sampling; not in the paper)")
    ap.add_argument("--lr-warmup", type=int, default=0, help="linear learning-rate warm-up steps (not in the paper)")
    ap.add_argument("--rff-sigma", type=float, default=None,
                    help="relu_rff's Fourier-feature scale (default: siren.RFF_SIGMA); relu_rff runs are keyed /sigmaS")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "registration_a1.json"))
    args = ap.parse_args(argv)
    import torch

    from sphear_core.registration import fit_single
    from sphear_core.registration.sampling import sample_surface
    from sphear_core.registration.siren import RFF_SIGMA
    from sphear_core.template.sources import load_ict

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    done = json.loads(out.read_text()) if out.is_file() else {"runs": {}}
    surf = surfaces(load_ict(), args.surfaces)
    for sname in args.surfaces:
        V, F = surf[sname]
        for arch in args.archs:
            key = f"{sname}/{arch}/{args.steps}"
            if (args.n_surface, args.hessian_every) != (512, 1):
                key += f"/n{args.n_surface}/h{args.hessian_every}"
            if args.lr_warmup:
                key += f"/warmup{args.lr_warmup}"
            if args.adaptive:
                key += f"/adaptive{args.adaptive:g}"
            sigma = {}
            if arch == "relu_rff":  # keyed by its scale (runs before stop 16 used 8, now /sigma8)
                sigma = {"rff_sigma": RFF_SIGMA if args.rff_sigma is None else args.rff_sigma}
                key += f"/sigma{sigma['rff_sigma']:g}"
            if key in done["runs"]:
                continue
            t0 = time.time()
            emb = fit_single(V, F, steps=args.steps, arch=arch, lr=args.lr, w_reg_start=args.w_reg_start, seed=0,
                             n_surface=args.n_surface, hessian_every=args.hessian_every, lr_warmup=args.lr_warmup,
                             adaptive_sampling=args.adaptive, **sigma)
            R = emb.reconstruct(V.astype(np.float32)).astype(np.float64)
            err = np.linalg.norm(R - V, axis=1) * 1e3
            # and at area-uniform points the training never saw (the vertex mean weights ICT's
            # dense face more than a scanner's even tessellation would)
            S = sample_surface(V, F, 20000, np.random.default_rng(12345)).points.astype(np.float64)
            err_s = np.linalg.norm(emb.reconstruct(S.astype(np.float32)) - S, axis=1) * 1e3
            row = {"surface": sname, "arch": arch, "steps": args.steps, "vertices": len(V),
                   "n_surface": args.n_surface, "hessian_every": args.hessian_every, "lr_warmup": args.lr_warmup,
                   "adaptive_sampling": args.adaptive, **({"rff_sigma": emb.info["config"]["rff_sigma"]}
                                                          if arch == "relu_rff" else {}),
                   "reconstruction_mm_mean": float(err.mean()), "reconstruction_mm_median": float(np.median(err)),
                   "reconstruction_mm_p99": float(np.percentile(err, 99)),
                   "reconstruction_mm_surface_mean": float(err_s.mean()),
                   "normal_deg_mean": emb.normal_error_deg(V, F), "seconds": round(time.time() - t0, 1),
                   "restarts": emb.info.get("restarts", []),  # the divergence guard's (train.py)
                   "load_average": os.getloadavg()[0]}
            done["runs"][key] = row
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(done, indent=1))
            print(json.dumps(row), flush=True)
    print(f"\n{'surface':18s} {'arch':9s} {'steps':>6s} {'N_s':>5s} {'H every':>7s} {'rec mean':>9s} {'median':>7s} "
          f"{'p99':>7s} {'surface':>7s} {'normal':>7s} {'warmup':>6s} {'adapt':>5s} {'sigma':>5s} {'sec':>6s}")
    for row in done["runs"].values():
        print(f"{row['surface']:18s} {row['arch']:9s} {row['steps']:6d} {row.get('n_surface', 512):5d} "
              f"{row.get('hessian_every', 1):7d} {row['reconstruction_mm_mean']:9.3f} "
              f"{row['reconstruction_mm_median']:7.3f} {row['reconstruction_mm_p99']:7.2f} "
              f"{row.get('reconstruction_mm_surface_mean', float('nan')):7.3f} {row['normal_deg_mean']:7.2f} "
              f"{row.get('lr_warmup', 0):6d} {row.get('adaptive_sampling', 0.0):5.2f} "
              f"{row['rff_sigma'] if 'rff_sigma' in row else '-':>5} {row['seconds']:6.0f}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
