"""Decode speed of G: median CPU time for one head in NumPy (both VAEs + joint regressor + rigid parts + LBS),
and batched torch (B=256) on CPU and, when present, CUDA.

    python benchmarks/decode.py [--model sphear_core/assets/geometry/geometry.npz] [--repeats 200] [--blas-threads 1]

``--blas-threads`` sets OPENBLAS/OMP/MKL threads before NumPy loads (B=1 matrix-vector products
gain nothing from threads, and on a busy machine spinning BLAS threads cost 10x); the load
average before and after is recorded. Prints a table and writes benchmarks/results/decode.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

if "--blas-threads" in sys.argv:  # must happen before NumPy (and its BLAS) loads
    _n = sys.argv[sys.argv.index("--blas-threads") + 1]
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = _n

import numpy as np  # noqa: E402


def _median_ms(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--blas-threads", type=int, default=None, help="BLAS threads for NumPy (default: BLAS's choice)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "decode.json"))
    a = p.parse_args(argv)

    from sphear_core.geometry.model import HeadModel, HeadParams, skin_vertices

    m = HeadModel(a.model)
    load_before = os.getloadavg()
    rng = np.random.default_rng(0)

    def params(B):
        return HeadParams(rng.standard_normal((B, m.shape_dim)).astype(np.float32),
                          rng.standard_normal((B, m.expression_dim)).astype(np.float32),
                          (rng.standard_normal((B, m.n_joints, 3)) * 0.1).astype(np.float32),
                          np.zeros((B, 3), np.float32))

    p1 = params(1)
    chk = m.check_params(p1)
    neutral = m.rest_deformable + m.decode_shape(chk.shape)
    rest, joints = m.rest(chk, checked=True)
    rows = {
        "numpy forward, B=1 (total)": _median_ms(lambda: m.forward(p1), a.repeats),
        "  shape decoder": _median_ms(lambda: m.decode_shape(chk.shape), a.repeats),
        "  expression decoder": _median_ms(lambda: m.decode_expression(chk.expression, chk.shape), a.repeats),
        "  joints (regressor + mouth placement)": _median_ms(lambda: m.joints(neutral), a.repeats),
        "  rigid parts (fit + assemble)": _median_ms(
            lambda: m.placement.assemble(neutral, m.placement.fit(neutral[:, : m.n_skin]), joints),
            a.repeats),
        "  LBS": _median_ms(lambda: skin_vertices(rest, joints, m.parents, chk.pose, m.weights, chk.translation),
                           a.repeats),
    }
    result = {"model": str(m.path), "model_bytes": m.path.stat().st_size, "cpu": platform.processor() or platform.machine(),
              "numpy_ms": rows, "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
              "cores": os.cpu_count()}
    try:
        import torch

        from sphear_core.geometry.model_torch import TorchHeadModel

        tm = TorchHeadModel(numpy_model=m)
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
        result["torch_threads"] = torch.get_num_threads()
        for dev in devices:
            tm_d = tm.to(dev)
            pb = params(a.batch)
            pt = HeadParams(*[torch.as_tensor(x, device=dev) for x in (pb.shape, pb.expression, pb.pose, pb.translation)])

            def run(tm_d=tm_d, pt=pt, dev=dev):
                with torch.no_grad():
                    out = tm_d(pt)
                if dev == "cuda":
                    torch.cuda.synchronize()
                return out

            ms = _median_ms(run, max(5, a.repeats // 20), warmup=2)
            rows[f"torch {dev}, B={a.batch} (per batch)"] = ms
            rows[f"torch {dev}, B={a.batch} (per head)"] = ms / a.batch
    except ImportError:
        pass
    result["load_average_before_after"] = [load_before[0], os.getloadavg()[0]]
    w = max(len(k) for k in rows)
    print(f"{'what':<{w}}  median ms")
    for k, v in rows.items():
        print(f"{k:<{w}}  {v:9.3f}")
    print(f"model file: {result['model_bytes'] / 2 ** 20:.1f} MiB ({m.path}); BLAS threads "
          f"{result['blas_threads']}, load average {result['load_average_before_after']}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
