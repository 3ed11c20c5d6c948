"""Generator throughput: images per hour per core, time outside the render engine, and the speed-up of
updating the scene per sample over rebuilding it.

    python benchmarks/generator.py [--n 4] [--res 512] [--quick]   # table + benchmarks/results/generator.json

Each configuration is one ``generators/make_dataset.py`` process; its per-sample stage timings come
from the run summary (``DIR/shards/shard-0-of-1.json``). The first sample of a process is a warm-up
(Cycles loads its kernels and textures, EEVEE compiles its shaders) and is reported separately; the
steady state is the median over the others. "Outside the render engine" is sampling + scene update +
label computation + writing, as a fraction of the steady-state time per image (the render call itself
includes Blender's scene sync and BVH build). Cores: every render uses all of ``os.cpu_count()``.
The machine may be shared: the load average is recorded before and after each run, and each rebuild
baseline runs in the same invocation right after the update run it is compared with.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "generators" / "make_dataset.py"
OUTSIDE = ("sampling", "scene_update", "labels", "writing")


def run_config(name: str, extra: list[str], n: int, work: Path, config: str | None = None) -> dict:
    out = work / name
    cmd = [sys.executable, str(SCRIPT), "--count", str(n), "--out", str(out), "--seed", "0", "--device", "cpu",
           "--no-progress", *extra]
    if config:
        cfg = work / f"{name}.toml"
        cfg.write_text(config)
        cmd += ["--config", str(cfg)]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    if r.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{r.stderr[-3000:]}")
    s = json.loads((out / "shards" / "shard-0-of-1.json").read_text())
    per = s["samples"]
    totals = [sum(v for k, v in x.items() if k != "index") for x in per]
    steady = per[1:] or per
    st = [sum(v for k, v in x.items() if k != "index") for x in steady]
    outside = [sum(x.get(k, 0.0) for k in OUTSIDE) for x in steady]
    med = statistics.median(st)
    cores = os.cpu_count() or 1
    res = {
        "config": name, "args": extra, "config_toml": config, "n": n, "process_wall_s": wall, "load_before": load0, "load_after": load1,
        "first_sample_s": totals[0], "steady_s_per_image": med,
        "images_per_hour": 3600.0 / med, "images_per_hour_per_core": 3600.0 / med / cores,
        "outside_render_fraction": statistics.median(o / t for o, t in zip(outside, st, strict=True)),
        "stages_median_s": {k: statistics.median(x.get(k, 0.0) for x in steady)
                            for k in ("sampling", "scene_update", "scene_build", "render", "labels", "writing")},
        "one_time_scene_build_s": s["seconds"]["scene_build"] if "--rebuild-scene" not in extra else None,
        "render_info": s.get("render"),
    }
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4, help="images per configuration (the first is a warm-up)")
    ap.add_argument("--res", type=int, default=512, help="throughput resolution")
    ap.add_argument("--rebuild-res", type=int, default=256, help="resolution of the update-vs-rebuild runs")
    ap.add_argument("--eevee-samples", type=int, default=16, help="EEVEE TAA samples without shadows")
    ap.add_argument("--eevee-shadow-samples", type=int, default=4,
                    help="EEVEE TAA samples with shadows (software GL makes its shadow maps the dominant cost)")
    ap.add_argument("--eevee-shadow-n", type=int, default=3, help="images of the EEVEE-with-shadows run")
    ap.add_argument("--quick", action="store_true", help="tiny settings (smoke test)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "generator.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.res, args.rebuild_res, args.eevee_samples, args.eevee_shadow_samples = 2, 64, 64, 1, 1
    R, RR = str(args.res), str(args.rebuild_res)
    no_shadows = "[render]\neevee_shadows = false\n"
    plan = [
        ("cycles_32spp_denoise", ["--engine", "cycles", "--samples", "32", "--denoise", "--resolution", R], None),
        (f"eevee_{args.eevee_samples}spp_noshadow", ["--engine", "eevee", "--samples", str(args.eevee_samples),
                                                    "--resolution", R], no_shadows),
        (f"eevee_{args.eevee_shadow_samples}spp_shadows", ["--engine", "eevee", "--samples",
                                                          str(args.eevee_shadow_samples), "--resolution", R], None),
        ("cycles_update", ["--engine", "cycles", "--samples", "8", "--no-denoise", "--resolution", RR], None),
        ("cycles_rebuild", ["--engine", "cycles", "--samples", "8", "--no-denoise", "--resolution", RR,
                            "--rebuild-scene"], None),
        ("eevee_update", ["--engine", "eevee", "--samples", "1", "--resolution", RR], no_shadows),
        ("eevee_rebuild", ["--engine", "eevee", "--samples", "1", "--resolution", RR, "--rebuild-scene"], no_shadows),
    ]
    results = []
    with tempfile.TemporaryDirectory(prefix="sphear-bench-gen-") as tmp:
        for name, extra, config in plan:
            print(f"running {name} ...", file=sys.stderr, flush=True)
            n = max(2, args.eevee_shadow_n) if name.endswith("_shadows") else args.n
            results.append(run_config(name, extra, n, Path(tmp), config))
    by = {r["config"]: r for r in results}
    speedup = {eng: by[f"{eng}_rebuild"]["steady_s_per_image"] / by[f"{eng}_update"]["steady_s_per_image"]
               for eng in ("cycles", "eevee")}
    non_render = {eng: {k: sum(by[f"{eng}_{k}"]["stages_median_s"][s] for s in ("scene_update", "scene_build"))
                        for k in ("update", "rebuild")} for eng in ("cycles", "eevee")}
    report = {
        "benchmark": "generator", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "cpu_count": os.cpu_count(), "python": platform.python_version(), "resolution": args.res,
        "rebuild_resolution": args.rebuild_res, "results": results,
        "speedup_update_over_rebuild": speedup, "scene_update_vs_rebuild_s": non_render,
        "target_outside_render_fraction": 0.15,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    cores = os.cpu_count()
    print(f"\nGenerator benchmark ({cores} cores; steady state = median of images 2..{args.n}; load average before/after)")
    print(f"{'config':<22}{'res':>5}{'s/image':>10}{'img/h/core':>12}{'outside':>9}{'first':>8}  {'load':>15}")
    for r in results:
        res = r["args"][r["args"].index("--resolution") + 1]
        print(f"{r['config']:<22}{res:>5}{r['steady_s_per_image']:>10.2f}{r['images_per_hour_per_core']:>12.1f}"
              f"{100 * r['outside_render_fraction']:>8.1f}%{r['first_sample_s']:>8.1f}  "
              f"{r['load_before'][0]:>6.2f} / {r['load_after'][0]:<6.2f}")
    for eng in ("cycles", "eevee"):
        nr = non_render[eng]
        print(f"{eng}: update vs rebuild per image {speedup[eng]:.2f}x faster "
              f"(scene work {nr['update']:.3f} s vs {nr['rebuild']:.3f} s per image)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
