"""Ray against the local process pool on the same simulated campaign: wall time and equal data.

Collects the same campaign (the paper's trial sampling, the default world) twice in temporary
folders: with the process pool (``--workers`` processes) and as Ray tasks on a local Ray instance
with as many CPUs. Reports each wall time (for Ray also the instance's start-up, timed apart),
and whether the two datasets are equal: every trial file byte for byte, and every index record
but its wall time. Needs the ray extra (``pip install -e ".[ray]"``).

    python benchmarks/bench_ray.py                      # 30 trials, 2 workers / 2 CPUs
    python benchmarks/bench_ray.py --trials 50 --json
    python benchmarks/bench_ray.py --repeat 2           # pool, Ray, pool, Ray (a shared machine is noisy)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

try:
    import pourfeel  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pourfeel.data.campaign import CampaignParams  # noqa: E402
from pourfeel.data.cluster import RayTarget, load_ray  # noqa: E402
from pourfeel.data.collect import collect  # noqa: E402

RUN_SPECIFIC = {"wall_s"}
"""Index-record fields that differ between runs by nature (compared: everything else)."""


def dataset_view(root: Path) -> tuple[dict[str, bytes], dict[int, dict]]:
    files = {p.name: p.read_bytes() for p in sorted((root / "data").glob("trial_*.parquet"))}
    recs = {}
    for line in (root / "meta" / "index.jsonl").read_text().splitlines():
        r = json.loads(line)
        recs[r["index"]] = {k: v for k, v in r.items() if k not in RUN_SPECIFIC}
    return files, dict(sorted(recs.items()))


def run_pool(out: Path, params: CampaignParams, workers: int) -> dict:
    t0 = time.perf_counter()
    rep = collect(out, params, workers=workers, progress=False)
    return {"wall_s": time.perf_counter() - t0, "written": rep.written, "failed": len(rep.failed)}


def run_ray(out: Path, params: CampaignParams, cpus: int) -> dict:
    ray = load_ray()
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    startup = time.perf_counter() - t0
    try:
        t1 = time.perf_counter()
        rep = collect(out, params, progress=False, ray=RayTarget("local"))
        run = time.perf_counter() - t1
    finally:
        t2 = time.perf_counter()
        ray.shutdown()
        shutdown = time.perf_counter() - t2
    return {"wall_s": startup + run + shutdown, "startup_s": startup, "run_s": run, "shutdown_s": shutdown,
            "written": rep.written, "failed": len(rep.failed)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=30, help="trials in the campaign (default 30)")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed")
    ap.add_argument("--workers", type=int, default=2, help="pool processes and local Ray CPUs (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="alternate pool and Ray this many times")
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args()
    load_ray()  # the missing extra is one line before anything runs
    params = CampaignParams(trials=args.trials, seed=args.seed)
    runs: dict[str, list[dict]] = {"pool": [], "ray": []}
    equal = True
    with tempfile.TemporaryDirectory(prefix="pourfeel-bench-ray-") as tmp:
        for k in range(args.repeat):
            pool_dir, ray_dir = Path(tmp) / f"pool{k}", Path(tmp) / f"ray{k}"
            runs["pool"].append(run_pool(pool_dir, params, args.workers))
            runs["ray"].append(run_ray(ray_dir, params, args.workers))
            fp, rp = dataset_view(pool_dir)
            fr, rr = dataset_view(ray_dir)
            same = fp == fr and rp == rr and len(fp) == args.trials
            runs["ray"][-1]["same_files_as_pool"] = fp == fr
            runs["ray"][-1]["same_index_as_pool"] = rp == rr
            equal = equal and same
    best = {name: min(r["wall_s"] for r in rs) for name, rs in runs.items()}
    out = {
        "trials": args.trials, "seed": args.seed, "workers": args.workers, "repeat": args.repeat,
        "load_avg": os.getloadavg(), "cpu_count": os.cpu_count(),
        "runs": runs, "best_wall_s": best,
        "ray_over_pool": best["ray"] / best["pool"] if best["pool"] > 0 else None,
        "equal_data": equal,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"{args.trials} trials, {args.workers} workers / CPUs, load {out['load_avg'][0]:.2f} "
          f"on {out['cpu_count']} cores")
    for k in range(args.repeat):
        p, r = runs["pool"][k], runs["ray"][k]
        print(f"  pool {p['wall_s']:7.2f} s   ray {r['wall_s']:7.2f} s (start-up {r['startup_s']:.2f} s, "
              f"trials {r['run_s']:.2f} s, shutdown {r['shutdown_s']:.2f} s)   files equal {r['same_files_as_pool']}, "
              f"index equal {r['same_index_as_pool']}")
    print(f"ray / pool (best of {args.repeat}): {out['ray_over_pool']:.2f}; data equal: {equal}")


if __name__ == "__main__":
    main()
