"""What a fresh process pays before its work starts, and training's data preparation.

Two measurements, each in fresh child processes (one core each, one at a time):

1. ``sim_process``: a simulating process (a campaign worker, an evaluation worker) from its
   first import to the end of its first logged campaign trial: the imports, the simulator
   kernels' load from the on-disk cache, one trial; then ``exit_s``, from the end of its work
   to the end of the process (what a pool waits for when it closes), with what pourfeel's
   workers do at their start where the tree has it (:func:`pourfeel.fastexit.register`). Also
   says whether PyTorch was imported.
2. ``prepare``: :func:`pourfeel.estimators.training.prepare` per estimator on campaign-sized
   data (250 synthetic pour-shaped trials of 2600 rows, given as one row mapping with trial ids,
   the way a dataset loads them): gathering the trials, the split, fitting and applying the
   normalisation.

``--compare REV`` times git revision REV of this repository (``git archive``, unpacked to a
temporary folder) side by side, rounds alternating old / new; each tree first runs once untimed
so that its kernels are in the cache (a fresh folder compiles them).

Usage::

    python benchmarks/bench_startup.py --compare 9e3ff7c --repeat 3
    python benchmarks/bench_startup.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from revisions import export_revision, tree_env

ROOT = Path(__file__).resolve().parents[1]

_SIM_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
import pourfeel
# what pourfeel's worker processes do first, in trees that have it (looked up in this tree only:
# an editable install of another tree would otherwise supply the module)
if os.path.exists(os.path.join(os.path.dirname(pourfeel.__file__), "fastexit.py")):
    from pourfeel import fastexit
    fastexit.register()
from pourfeel.data.campaign import sample_trial
from pourfeel.data.collect import run_logged_trial
from pourfeel.sim.world import WorldConfig
t1 = time.perf_counter()
run_logged_trial(sample_trial(0, 0), WorldConfig())
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_trial_s": t2 - t1, "total_s": t2 - t0,
                  "torch_imported": "torch" in sys.modules, "end_wall": time.time()}), flush=True)
"""

_PREP_CHILD = r"""
import json, sys, time
import numpy as np
from pourfeel.data import schema
from pourfeel.estimators.features import feature_names, synthetic_trials
from pourfeel.estimators.training import TrainConfig, prepare
kinds = sys.argv[1].split(",")
trials = synthetic_trials(250, 2600, seed=0)
out = {}
for kind in kinds:
    cols = (*feature_names(kind), schema.TARGET)
    rows = {c: np.concatenate([t[c] for t in trials]).astype(np.float32) for c in cols}
    tid = np.repeat(np.arange(len(trials), dtype=np.int32), [len(t[schema.TARGET]) for t in trials])
    t0 = time.perf_counter()
    p = prepare(kind, rows, TrainConfig(), 0, trial_ids=tid)
    out[kind] = time.perf_counter() - t0
    out[kind + "_rows"] = int(p.train[0].shape[0])
print(json.dumps(out))
"""


def _child(root: Path, code: str, *args: str) -> dict:
    res = subprocess.run([sys.executable, "-c", code, *args], cwd=root, env=tree_env(root), capture_output=True,
                         text=True)
    ended = time.time()
    if res.returncode != 0:
        raise SystemExit(f"child in {root} failed: {res.stderr.strip()[-2000:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    if "end_wall" in out:
        out["exit_s"] = ended - out.pop("end_wall")
    return out


def measure(trees: dict[str, Path], rounds: int, kinds: list[str]) -> dict:
    for root in trees.values():  # untimed: each tree's kernels into the cache
        _child(root, _SIM_CHILD)
    runs: dict[str, dict[str, list]] = {name: {"sim": [], "prep": []} for name in trees}
    for _ in range(rounds):
        for name, root in trees.items():
            runs[name]["sim"].append(_child(root, _SIM_CHILD))
            runs[name]["prep"].append(_child(root, _PREP_CHILD, ",".join(kinds)))
    out = {}
    for name, r in runs.items():
        sim = {k: [x[k] for x in r["sim"]] for k in ("import_s", "first_trial_s", "total_s", "exit_s")}
        out[name] = {
            "sim_process": {k: {"best": min(v), "median": statistics.median(v)} for k, v in sim.items()},
            "torch_imported": r["sim"][0]["torch_imported"],
            "prepare_s": {k: {"best": min(x[k] for x in r["prep"]), "median": statistics.median(x[k] for x in r["prep"])}
                          for k in kinds},
            "prepare_train_rows": {k: r["prep"][0][k + "_rows"] for k in kinds},
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--compare", metavar="REV", help="also time git revision REV side by side")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (best and median)")
    ap.add_argument("--kinds", default="proprioceptive,tactile,multimodal")
    ap.add_argument("--json", metavar="FILE", help="write the results here too")
    args = ap.parse_args()
    kinds = args.kinds.split(",")
    with tempfile.TemporaryDirectory(prefix="bench_startup_old_") as tmp:
        trees = {"new": ROOT}
        if args.compare:
            trees = {"old": export_revision(args.compare, Path(tmp)), "new": ROOT}
        res = measure(trees, args.repeat, kinds)
    print(f"pourfeel startup and data preparation, {args.repeat} rounds, load avg {os.getloadavg()[0]:.2f}")
    print(f"{'':8}{'tree':6}{'best s':>9}{'median s':>10}")
    for name, r in res.items():
        label = name if name == "new" else f"{name} ({args.compare})"
        print(f"simulating process, first import to end of first trial: {label}"
              f" (torch imported: {r['torch_imported']})")
        for k, v in r["sim_process"].items():
            print(f"  {k:<16}{v['best']:9.2f}{v['median']:10.2f}")
        print(f"prepare per estimator ({', '.join(f'{k} {n} rows' for k, n in r['prepare_train_rows'].items())}): {label}")
        for k, v in r["prepare_s"].items():
            print(f"  {k:<16}{v['best']:9.2f}{v['median']:10.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"compare": args.compare, "rounds": args.repeat, **res}, indent=1))


if __name__ == "__main__":
    main()
