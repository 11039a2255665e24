"""Time ``pourfeel collect`` (the paper's campaign) end to end, optionally beside another revision.

Each run is a fresh ``python -m pourfeel.cli collect`` process on a fresh folder, timed from its
start to its exit, as a user sees it: the parent's imports, the workers' start, the trials, the
files, the workers' and the command's exit. Target (issue 13): the 250 trials in 30 s or less on
2 cores.

``--compare REV`` times git revision REV of this repository (``git archive``, unpacked to a
temporary folder) in rounds alternating old / new, since this machine's speed drifts over minutes;
each tree first collects two trials untimed, so that its kernels are in the cache (a fresh
folder compiles them). It then checks that both trees wrote the same trial files, byte for byte.

Usage::

    python benchmarks/bench_campaign.py                          # 250 trials, 3 rounds
    python benchmarks/bench_campaign.py --compare 652d5ee --repeat 2
    python benchmarks/bench_campaign.py --trials 40 --workers 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from revisions import export_revision, tree_env

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 30.0


def _collect(root: Path, out: Path, trials: int, workers: int | None) -> float:
    """Wall time [s] of one ``pourfeel collect`` of ``trials`` into the fresh folder ``out``."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "pourfeel.cli", "collect", "--trials", str(trials), "--out", str(out), "--json"]
    if workers:
        cmd += ["--workers", str(workers)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=root, env=tree_env(root), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"collect in {root} failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
    return wall


def _files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "data").glob("trial_*.parquet"))}


def measure(trees: dict[str, Path], work: Path, trials: int, workers: int | None, rounds: int) -> dict:
    for name, root in trees.items():  # untimed: each tree's kernels into the cache
        _collect(root, work / f"warm_{name}", 2, workers)
    walls: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(rounds):
        for name, root in trees.items():
            walls[name].append(_collect(root, work / name, trials, workers))
    out: dict = {name: {"runs_s": w, "best_s": min(w), "median_s": statistics.median(w)} for name, w in walls.items()}
    if len(trees) > 1:
        a, b = (_files(work / name) for name in trees)
        out["same_files"] = a == b and len(a) == trials
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=250, help="trials per campaign (paper: 250)")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: collect's, one per core)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (best and median)")
    ap.add_argument("--compare", metavar="REV", help="also time git revision REV, rounds alternating")
    ap.add_argument("--json", metavar="FILE", help="write the results here too")
    args = ap.parse_args()
    if args.trials < 1 or args.repeat < 1:
        raise SystemExit("--trials and --repeat must be >= 1")
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        work = Path(tmp)
        trees = {"new": ROOT}
        if args.compare:
            old = work / "old_tree"
            old.mkdir()
            trees = {"old": export_revision(args.compare, old), "new": ROOT}
        res = measure(trees, work, args.trials, args.workers, args.repeat)
    print(f"pourfeel collect, {args.trials} trials, workers {args.workers or 'default'}, {args.repeat} rounds, "
          f"{os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.2f} (target for 250 trials: {TARGET_S:.0f} s)")
    print(f"{'tree':<22}{'best s':>8}{'median s':>10}  runs")
    for name in trees:
        r = res[name]
        label = name if name == "new" else f"{name} ({args.compare})"
        print(f"{label:<22}{r['best_s']:8.1f}{r['median_s']:10.1f}  {' '.join(f'{x:.1f}' for x in r['runs_s'])}")
    if "same_files" in res:
        print(f"same trial files in both trees, byte for byte: {res['same_files']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"compare": args.compare, "trials": args.trials, **res}, indent=1))


if __name__ == "__main__":
    main()
