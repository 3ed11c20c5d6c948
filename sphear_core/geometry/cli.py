"""Command-line tools of the geometry model: make training data, train G, sample heads.

Hooked into ``sphear`` as ``sphear data geometry`` (:func:`make_data_main`), ``sphear train geometry``
(:func:`train_geometry_main`) and ``sphear sample`` (:func:`sample_main`); also runnable as
``python -m sphear_core.geometry.cli {data,train,sample} ...``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# the template -> MakeHuman hm08 map from the spherical registration
# (python -m sphear_core.registration.source_maps --out sphear_core/assets/geometry/maps)
DEFAULT_MH_MAP = Path(__file__).resolve().parents[1] / "assets" / "geometry" / "maps" / "makehuman_map.npz"


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


# --------------------------------------------------------------------------------------------
# sphear data geometry


def make_data_main(argv=None) -> int:
    """Generate a geometry training set from ICT-FaceKit and MakeHuman (resumable)."""
    from tqdm import tqdm

    from sphear_core.geometry.data import GenerationConfig, SourceMap, generate_dataset
    from sphear_core.template.sources import load_ict, load_makehuman
    from sphear_core.template.template import load_template

    p = argparse.ArgumentParser(prog="sphear data geometry", description=make_data_main.__doc__)
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed if unfinished)")
    p.add_argument("--shared", default=None, help="open source data folder (default ../shared/data)")
    p.add_argument("--template", default=None)
    p.add_argument("--ict-map", default=None, help="template->ICT SourceMap file (default: the template's own skin map)")
    p.add_argument("--mh-map", default=None,
                   help="template->MakeHuman SourceMap file, or 'nricp' for the landmark + NR-ICP stand-in "
                        "(geometry.makehuman.crude_template_map); default: the committed spherical-registration map "
                        "(sphear_core/assets/geometry/maps/makehuman_map.npz). The map used is saved beside the "
                        "dataset, and a resumed run keeps using that copy")
    p.add_argument("--n-ict", type=int, default=1000)
    p.add_argument("--n-makehuman", type=int, default=700)
    p.add_argument("--n-mixed", type=int, default=300)
    p.add_argument("--expressions", type=int, default=10, help="expressions per identity")
    p.add_argument("--test-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shard", default="0/1", help="K/N: write identities i %% N == K (run N of these in parallel)")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    _setup_logging(a.verbose)
    try:
        shard = tuple(int(x) for x in a.shard.split("/"))
    except ValueError:
        p.error(f"--shard must be K/N, got {a.shard!r}")
    t = load_template(a.template)
    ict = load_ict(a.shared)
    ict_map = SourceMap.load(a.ict_map, t.hash) if a.ict_map else SourceMap.from_template_ict(t)
    mh = mh_map = None
    if a.n_makehuman or a.n_mixed:
        from sphear_core.geometry.makehuman import crude_template_map

        mh = load_makehuman(a.shared)
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        saved = out / "makehuman_map.npz"
        if saved.is_file():
            if a.mh_map:
                log.warning("%s exists (the map this dataset was started with); --mh-map %s is ignored", saved, a.mh_map)
            mh_map = SourceMap.load(saved, t.hash)
        else:
            if a.mh_map == "nricp":
                mh_map = crude_template_map(t, mh)
            else:
                mh_map = SourceMap.load(a.mh_map or DEFAULT_MH_MAP, t.hash)
            mh_map.save(saved, t.hash)
    cfg = GenerationConfig(n_ict=a.n_ict, n_makehuman=a.n_makehuman, n_mixed=a.n_mixed,
                           expressions_per_identity=a.expressions, test_fraction=a.test_fraction, seed=a.seed)
    bar = tqdm(total=cfg.n_ict + cfg.n_makehuman + cfg.n_mixed, desc="identities", unit="id")

    def progress(done, total):
        bar.n = done
        bar.refresh()

    t0 = time.time()
    generate_dataset(a.out, t, ict, ict_map, mh, mh_map, cfg, progress=progress, shard=shard)
    bar.close()
    print(f"wrote {a.out} in {time.time() - t0:.0f} s")  # noqa: T201
    return 0


# --------------------------------------------------------------------------------------------
# sphear train geometry


def train_geometry_main(argv=None) -> int:
    """Train the geometry model G (PCA bases, shape and expression VAEs, joint regressor, controls) from a dataset folder."""
    from tqdm import tqdm

    from sphear_core.geometry.vae import TrainConfig, train_geometry

    p = argparse.ArgumentParser(prog="sphear train geometry", description=train_geometry_main.__doc__)
    p.add_argument("--data", required=True, help="dataset folder (see sphear_core.geometry.dataset), or a folder of "
                                                 "registered meshes (<identity>/neutral.obj, <identity>/<expr>.obj)")
    p.add_argument("--out", required=True, help="output folder: geometry.npz, checkpoints, pca_*.npz, train_log.json")
    p.add_argument("--template", default=None)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:0, ...")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--shape-dim", type=int, default=64)
    p.add_argument("--expression-dim", type=int, default=64)
    p.add_argument("--shape-basis", type=int, default=160, help="size of the shape decoder's output basis")
    p.add_argument("--expression-basis", type=int, default=160)
    p.add_argument("--hidden", type=int, default=512)
    p.add_argument("--epochs-shape", type=int, default=None)
    p.add_argument("--epochs-expression", type=int, default=None)
    p.add_argument("--steps-shape", type=int, default=8000)
    p.add_argument("--steps-expression", type=int, default=12000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--noise-mm", type=float, default=0.1, help="reconstruction noise scale of both VAEs (mm)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--pca-dims", default="8,16,32,64", help="PCA baselines to write (comma list, empty for none)")
    p.add_argument("--float16", action=argparse.BooleanOptionalAction, default=True,
                   help="store the decoder bases in float16 (checked to stay under 0.05 mm)")
    p.add_argument("--unconditioned-expression", action="store_true",
                   help="expression decoder ignores the shape code (additive model)")
    p.add_argument("--no-resume", action="store_true", help="ignore checkpoints in --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    _setup_logging(a.verbose)
    from sphear_core.template.template import load_template

    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    t = load_template(a.template)
    data = Path(a.data)
    if not (data / "dataset.json").is_file():
        from sphear_core.geometry.dataset import import_mesh_folder

        imported = Path(a.out) / "imported_dataset"
        if not (imported / "dataset.json").is_file():
            print(f"{data} is not a dataset folder: importing its meshes into {imported}")  # noqa: T201
            import_mesh_folder(data, imported, t, seed=a.seed)
        data = imported
    cfg = TrainConfig(shape_dim=a.shape_dim, expression_dim=a.expression_dim, shape_basis=a.shape_basis,
                      expression_basis=a.expression_basis, hidden=a.hidden, steps_shape=a.steps_shape,
                      steps_expression=a.steps_expression, epochs_shape=a.epochs_shape,
                      epochs_expression=a.epochs_expression, batch=a.batch, lr=a.lr, seed=a.seed,
                      noise_mm_shape=a.noise_mm, noise_mm_expression=a.noise_mm, weight_decay=a.weight_decay,
                      conditioned=not a.unconditioned_expression, float16=a.float16,
                      pca_dims=tuple(int(x) for x in a.pca_dims.split(",") if x.strip()))
    bars: dict = {}

    def progress(stage: str, done: int, total: int, info: dict | None = None):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="step", dynamic_ncols=True)
        bar.n = done
        if info:
            bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in info.items()}, refresh=False)
        bar.refresh()
        if done >= total:
            bar.close()

    t0 = time.time()
    result = train_geometry(data, a.out, t, cfg, device=a.device, resume=not a.no_resume, progress=progress)
    for bar in bars.values():
        bar.close()
    print(json.dumps({"model": str(result["model_path"]), "seconds": round(time.time() - t0, 1),  # noqa: T201
                      **result.get("summary", {})}, indent=1))
    return 0


# --------------------------------------------------------------------------------------------
# sphear sample


def sample_main(argv=None) -> int:
    """Sample random heads from G: meshes (OBJ/PLY/GLB), a contact sheet PNG and the codes as JSON."""
    from sphear_core.geometry.controls import sample_head
    from sphear_core.geometry.model import HeadModel
    from sphear_core.io.mesh import save_mesh
    from sphear_core.io.png import write_png

    p = argparse.ArgumentParser(prog="sphear sample", description=sample_main.__doc__)
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--model", default=None, help="geometry model file (default: the embedded one)")
    p.add_argument("--formats", default="obj,ply,glb")
    p.add_argument("--expression", default="random", help="neutral, random, or a preset name / JSON {name: weight}")
    p.add_argument("--shape-scale", type=float, default=1.0, help="scale of the prior (temperature)")
    p.add_argument("--attributes", default=None, help='JSON constraints, e.g. {"age": 30, "gender": 1.0}')
    p.add_argument("--sheet-size", type=int, default=256)
    p.add_argument("--no-sheet", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    _setup_logging(a.verbose)
    if a.n < 1:
        p.error("--n must be at least 1")
    model = HeadModel(a.model)
    expr = a.expression
    if expr not in ("neutral", "random"):
        expr = json.loads(expr) if expr.strip().startswith("{") else {expr: 1.0}
    spec = {"version": 1, "n": a.n, "shape_scale": a.shape_scale, "expression": expr}
    if a.attributes:
        spec["attributes"] = json.loads(a.attributes)
    rng = np.random.default_rng(a.seed)
    params = sample_head(rng, spec, model=model)
    out = model.forward(params)
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    t = model.template
    fmts = [f.strip().lower() for f in a.formats.split(",") if f.strip()]
    for i in range(a.n):
        for f in fmts:
            save_mesh(outdir / f"head_{i:03d}.{f}", out.vertices[i], t.faces, uv=t.uv, face_uv=t.face_uv)
    record = {"seed": a.seed, "spec": spec, "model": str(model.path), "model_hash": model.header.get("model_id"),
              "shape": params.shape.tolist(), "expression": params.expression.tolist(),
              "pose": params.pose.tolist(), "translation": params.translation.tolist()}
    (outdir / "params.json").write_text(json.dumps(record))
    if not a.no_sheet:
        from sphear_core.geometry.controls import render_heads

        write_png(outdir / "contact_sheet.png", render_heads(model, out.vertices, size=a.sheet_size))
    print(f"wrote {a.n} heads ({', '.join(fmts)}) to {outdir}")  # noqa: T201
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmds = {"data": make_data_main, "train": train_geometry_main, "sample": sample_main}
    if not argv or argv[0] not in cmds:
        print("usage: python -m sphear_core.geometry.cli {data,train,sample} ...", file=sys.stderr)  # noqa: T201
        return 2
    return cmds[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
