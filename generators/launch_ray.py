"""Fan ``make_dataset.py`` out over Ray: one worker process per shard, with progress and retries.

    python generators/launch_ray.py --workers 8 [--address auto] [--cpus-per-worker 4] \\
        [--blender /path/to/blender] [--retries 3] -- --count 100000 --out /shared/data [make_dataset options]

Each Ray task runs one worker subprocess over ``--shard k/W`` of the index range: ``python
generators/make_dataset.py ...`` (with the bpy module) or, with ``--blender``, ``blender -b
--factory-startup -P generators/make_dataset.py -- ...``. Workers write straight into the
output folder, which must be visible to every node (a shared filesystem); because finished
samples are skipped, a failed or lost worker is simply run again (``--retries``) and continues
where it stopped. Progress comes from the workers' ``--progress-jsonl`` lines. Without
``--address`` Ray starts locally (``ray.init()``); ``--address auto`` or ``ray://host:10001``
joins a cluster.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
MAKE_DATASET = _REPO / "generators" / "make_dataset.py"


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """(launcher arguments, make_dataset arguments): the part after ``--`` goes to the workers."""
    if "--" in argv:
        k = argv.index("--")
        return argv[:k], argv[k + 1:]
    return argv, []


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="launch_ray.py",
        description="Run generators/make_dataset.py as W sharded worker processes on Ray (local or a cluster), "
                    "with progress and retry of failed workers. Arguments after '--' go to make_dataset.py "
                    "(--count and --out are required there; --shard is set by the launcher).")
    ap.add_argument("--workers", type=int, required=True, help="number of worker processes (= shards)")
    ap.add_argument("--address", default=None,
                    help="Ray cluster address (auto, host:6379 or ray://host:10001); default: start Ray locally")
    ap.add_argument("--cpus-per-worker", type=float, default=1.0,
                    help="CPUs Ray reserves per worker; also the worker's render threads (default 1)")
    ap.add_argument("--gpus-per-worker", type=float, default=0.0, help="GPUs Ray reserves per worker (default 0)")
    ap.add_argument("--retries", type=int, default=3, help="times a failed worker is started again (default 3)")
    ap.add_argument("--blender", default=None,
                    help="run workers as 'BLENDER -b --factory-startup -P make_dataset.py -- ...' instead of python")
    ap.add_argument("--python", default=sys.executable, help="python for workers (default: this one)")
    ap.add_argument("--log-dir", type=Path, default=None, help="worker stderr logs (default: OUT/logs)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _option(args: list[str], name: str) -> str | None:
    for k, a in enumerate(args):
        if a == name and k + 1 < len(args):
            return args[k + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def _with_option(args: list[str], name: str, value: str) -> list[str]:
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
            continue
        if a == name:
            skip = True
            continue
        if a.startswith(name + "="):
            continue
        out.append(a)
    return out + [name, value]


def worker_command(shard: int, workers: int, dataset_args: list[str], *, python: str, blender: str | None,
                   threads: int) -> list[str]:
    args = list(dataset_args) + ["--shard", f"{shard}/{workers}", "--progress-jsonl", "--no-progress"]
    if threads and _option(dataset_args, "--threads") is None:
        args += ["--threads", str(threads)]
    if blender:
        return [blender, "-b", "--factory-startup", "-P", str(MAKE_DATASET), "--", *args]
    return [python, str(MAKE_DATASET), *args]


def _run_worker(cmd: list[str], shard: int, log_path: str, progress, env: dict) -> dict:
    """Run one worker subprocess to completion, forwarding its progress lines; raise on failure."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env={**os.environ, **env})
        last = {}
        for line in proc.stdout:
            line = line.strip()
            if not line.startswith("{"):
                continue
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("event") == "sample":
                progress.report.remote(shard, ev["index"], bool(ev.get("ok")))
            elif ev.get("event") == "start":
                progress.start.remote(shard, ev.get("skipped", 0))
            last = ev
        rc = proc.wait()
    if rc != 0:
        raise RuntimeError(f"shard {shard} exited with status {rc} (log: {log_path})")
    return {"shard": shard, "rc": rc, "last": last}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    own, dataset_args = split_argv(argv)
    ap = build_parser()
    args = ap.parse_args(own)
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    if _option(dataset_args, "--shard") is not None:
        ap.error("do not pass --shard to make_dataset.py: the launcher shards the run itself")
    count, out = _option(dataset_args, "--count"), _option(dataset_args, "--out")
    if count is None or out is None:
        ap.error("make_dataset.py needs --count and --out (after '--')")
    start = int(_option(dataset_args, "--start") or 0)
    total = int(count)
    out = Path(out).resolve()
    dataset_args = _with_option(dataset_args, "--out", str(out))  # workers may run in another cwd
    log_dir = (args.log_dir or out / "logs").resolve()

    import ray

    ray.init(address=args.address, include_dashboard=False, log_to_driver=False,
             **({} if args.address else {"num_cpus": max(1, int(round(args.workers * args.cpus_per_worker)))}))

    @ray.remote
    class Progress:
        def __init__(self):
            self.done, self.failed, self.skipped = set(), set(), {}

        def start(self, shard, skipped):
            self.skipped[shard] = int(skipped)

        def report(self, shard, index, ok):
            (self.done if ok else self.failed).add(int(index))
            if ok:
                self.failed.discard(int(index))

        def state(self):
            return len(self.done), len(self.failed), sum(self.skipped.values())

    progress = Progress.remote()
    task = ray.remote(_run_worker).options(num_cpus=args.cpus_per_worker, num_gpus=args.gpus_per_worker,
                                          max_retries=args.retries, retry_exceptions=True)
    threads = max(1, int(args.cpus_per_worker))
    refs = {}
    t0 = time.perf_counter()
    for k in range(args.workers):
        cmd = worker_command(k, args.workers, dataset_args, python=args.python, blender=args.blender, threads=threads)
        env = {key: v for key, v in os.environ.items() if key.startswith("SPHEAR_")}  # forwarded to every node
        refs[task.remote(cmd, k, str(log_dir / f"shard-{k}-of-{args.workers}.log"), progress, env)] = k
    bar = None
    if not args.no_progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="img", desc="sphear-ray", dynamic_ncols=True)
        except ImportError:
            bar = None
    pending = list(refs)
    results, errors = [], []
    shown = 0
    while pending:
        ready, pending = ray.wait(pending, timeout=1.0, num_returns=len(pending))
        for r in ready:
            try:
                results.append(ray.get(r))
            except Exception as exc:  # the task failed after all its retries
                errors.append((refs[r], f"{type(exc).__name__}: {exc}"))
        done, failed, skipped = ray.get(progress.state.remote())
        now = min(total, done + skipped)
        if bar is not None and now > shown:
            bar.update(now - shown)
            shown = now
    if bar is not None:
        bar.close()
    done, failed, skipped = ray.get(progress.state.remote())
    wall = time.perf_counter() - t0
    ray.shutdown()
    sys.path.insert(0, str(_REPO))
    from generators import outputs as O

    complete = [i for i in range(start, start + total) if O.is_complete(out, i)]
    if _option(dataset_args, "--format") == "coco":
        O.write_coco(out)
    summary = {"workers": args.workers, "indices": total, "complete": len(complete), "rendered_this_run": done,
               "skipped": skipped, "failed_samples": failed, "failed_workers": errors, "wall_s": wall,
               "images_per_hour": 3600.0 * done / wall if wall > 0 else 0.0}
    (out / "shards").mkdir(parents=True, exist_ok=True)
    O.atomic_write_json(out / "shards" / "ray_summary.json", summary)
    print(f"SPHEAR ray: {len(complete)}/{total} samples complete ({done} rendered now, {skipped} already done), "
          f"{len(errors)} workers failed, {wall:.1f} s, {summary['images_per_hour']:.0f} images/hour")
    for shard, err in errors:
        print(f"  shard {shard}: {err}")
    return 0 if len(complete) == total and not errors else 1


if __name__ == "__main__":
    sys.exit(main())
