"""Benchmark: milliseconds per training step of the pair sphere embedding, by Hessian strategy.

Variants, all in one process on the same data and network sizes (paper A.2: 5x128 Siren +
modulators, 512+512 surface samples, 2x256 sphere samples):

    none        no L_reg term
    autograd    L_reg via torch.func.vmap(hessian(g)) (the straightforward version)
    closed      L_reg via the closed-form forward-mode Siren derivatives
    closed_k4   closed form, evaluated every 4th step (scaled by 4)
    closed_half closed form on half the sphere points (2x128)
    closed_wmin1e-5  (derived from closed and none) L_reg skipped once w_reg < 1e-5

Prints a table and writes JSON (``--out``). Usage::

    python benchmarks/registration_step.py [--steps 30] [--warmup 5] [--device cpu] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from sphear_core.registration.train import PairTrainer, TrainConfig  # noqa: E402

VARIANTS = {
    "none": dict(hessian="none"),
    "autograd": dict(hessian="autograd"),
    "closed": dict(hessian="closed"),
    "closed_k4": dict(hessian="closed", hessian_every=4),
    "closed_half": dict(hessian="closed", n_sphere=128),
}


def icosphere(level: int):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def make_pair():
    """Template: 0.1 m sphere; scan: an ellipsoid with another tessellation; 40 landmarks."""
    tV, tF = icosphere(4)
    sV, sF = icosphere(3)
    abc = np.array([1.15, 0.9, 1.05], np.float32)
    rng = np.random.default_rng(0)
    p = rng.standard_normal((40, 3)).astype(np.float32)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return 0.1 * tV, tF, 0.1 * sV * abc, sF, 0.1 * p, 0.1 * p * abc


def time_variants(data, variants: dict, steps: int, warmup: int, device: str) -> dict[str, list[float]]:
    """ms per step for each variant; the variants take turns step by step, so background load on
    a shared machine hits them alike."""
    trainers = {name: PairTrainer(*data, TrainConfig(steps=warmup + steps, seed=0, **opts), device=device)
                for name, opts in variants.items()}
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for tr in trainers.values():
        for _ in range(warmup):
            tr.step()
    times: dict[str, list[float]] = {name: [] for name in trainers}
    for _ in range(steps):
        for name, tr in trainers.items():
            sync()
            t0 = time.perf_counter()
            tr.step()
            sync()
            times[name].append((time.perf_counter() - t0) * 1000.0)
    return times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=30, help="timed steps per variant (median reported)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--registration-steps", type=int, default=10000, help="for the projected seconds")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "registration_step.json"))
    args = ap.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    data = make_pair()
    chosen = {name: VARIANTS[name] for name in args.variants.split(",")}
    all_times = time_variants(data, chosen, args.steps, args.warmup, args.device)
    rows = {}
    for name, times in all_times.items():
        # closed_k4: a step is either with or without the Hessian; the mean over a k-cycle is the
        # cost that matters, so report the mean as well as the median
        rows[name] = {"median_ms": statistics.median(times), "mean_ms": statistics.fmean(times),
                      "min_ms": min(times), "options": VARIANTS[name]}
    ref = rows.get("autograd", {}).get("median_ms")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"registration step, device={args.device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"load average {load:.2f} (other processes skew timings; the variants take turns)")
    print(f"{'variant':<12} {'median ms':>10} {'mean ms':>9} {'vs autograd':>12} {'s / %d steps' % args.registration_steps:>16}")
    for name, r in rows.items():
        cost = r["mean_ms"] if name == "closed_k4" else r["median_ms"]
        r["projected_s"] = cost * args.registration_steps / 1000.0
        r["speedup_vs_autograd"] = (ref / cost) if ref else None
        ratio = f"{r['speedup_vs_autograd']:.2f}x" if ref else "-"
        print(f"{name:<12} {r['median_ms']:>10.1f} {r['mean_ms']:>9.1f} {ratio:>12} {r['projected_s']:>16.0f}")
    # a schedule option, not a separate kernel: with w_reg_min, L_reg is skipped once the
    # log-linear w_reg has fallen below it (for 1e-5: the last third of the steps)
    if "closed" in rows and "none" in rows:
        from sphear_core.registration.losses import w_reg_schedule

        T = args.registration_steps
        frac = sum(w_reg_schedule(s, T) >= 1e-5 for s in range(T)) / T
        cost = frac * rows["closed"]["median_ms"] + (1 - frac) * rows["none"]["median_ms"]
        rows["closed_wmin1e-5"] = {"median_ms": cost, "mean_ms": cost, "derived": True,
                                   "options": {"hessian": "closed", "w_reg_min": 1e-5},
                                   "projected_s": cost * T / 1000.0,
                                   "speedup_vs_autograd": (ref / cost) if ref else None}
        ratio = f"{ref / cost:.2f}x" if ref else "-"
        print(f"{'closed_wmin1e-5':<12} {cost:>10.1f} {cost:>9.1f} {ratio:>12} {cost * T / 1000.0:>16.0f}"
              f"   (derived: L_reg on the first {frac:.0%} of steps)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"device": args.device, "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "load_average_1min": load, "platform": platform.platform(), "python": platform.python_version(),
            "timed_steps": args.steps, "warmup": args.warmup, "registration_steps": args.registration_steps,
            "sizes": {"n_surface": 512, "n_sphere": 256, "hidden": 128, "n_hidden": 5, "landmarks": 40}}
    out.write_text(json.dumps({"meta": meta, "variants": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
