"""Training speed and equivalence: the fast engine against the plain PyTorch loop.

On synthetic pour-shaped data the size of the paper's (250 trials; ~504 K training rows):

0. the compiled step's warm-up, per estimator, each in a fresh process: compiling it into an
   empty cache (a machine's first run) and loading it from that cache (every later run);
1. equivalence, per estimator: both engines from the same seed on the same batches, (a) the
   parameters after each of the first few optimiser steps, (b) a reduced run of a few epochs
   over all rows: final validation losses and parameters, and seconds per epoch of each
   (engines: ``reference`` = plain loop, ``torch`` = pure-PyTorch fast path, ``fast`` = the
   numba-compiled step);
2. the full paper regime (2000 epochs, batch 5000) with the fast engine (or ``--full-engine``),
   seconds per estimator (wall clock, and CPU time of the process), of which the compiled
   step's warm-up; ``--baseline REV``: right before it, the same run with the pourfeel package
   of git revision ``REV`` (its ``pourfeel/`` unpacked to a temporary folder and run in a child
   process), old and new side by side;
3. the single-sample prediction latency of the controller path (numpy) against torch with
   ``inference_mode``.

Usage::

    python benchmarks/bench_training.py                     # everything (~4 min on 2 cores)
    python benchmarks/bench_training.py --skip-full         # equivalence + latency only
    python benchmarks/bench_training.py --kinds multimodal --epochs 200 --json out.json
    python benchmarks/bench_training.py --skip-reference --baseline main   # full regime, main's engine vs this one

Timings depend on what else runs on the machine; the script prints the load average and the
idle CPU fraction measured just before each timed part.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np
import torch
from revisions import export_revision, tree_env

from pourfeel.estimators.features import KINDS, synthetic_trials
from pourfeel.estimators.networks import Estimator, init_state
from pourfeel.estimators.training import (
    FastTrainer,
    ReferenceTrainer,
    TrainConfig,
    _sub_seed,
    fit,
    prepare,
    train_estimator,
)


def idle_fraction(dt: float = 0.5) -> float:
    """Share of CPU time idle over ``dt`` seconds (Linux), to judge timing noise; NaN elsewhere."""
    def read() -> tuple[int, int]:
        with open("/proc/stat") as fh:
            v = [int(x) for x in fh.readline().split()[1:]]
        return v[3] + v[4], sum(v)

    try:
        i0, t0 = read()
        time.sleep(dt)
        i1, t1 = read()
    except OSError:
        return math.nan
    return (i1 - i0) / max(1, t1 - t0)


def max_abs_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def step_equivalence(prep: Any, cfg: TrainConfig, seed: int, steps: int) -> list[float]:
    z, y = (a.astype(np.float32) for a in prep.train)
    state = init_state(prep.arch, _sub_seed(seed, 1))
    ref = ReferenceTrainer(prep.arch, torch.from_numpy(z), torch.from_numpy(y), cfg, state)
    fast = FastTrainer(prep.arch, z, y, cfg, state)
    perm = torch.randperm(len(y), generator=torch.Generator().manual_seed(_sub_seed(seed, 2)))
    diffs = []
    for idx in perm.split(cfg.batch_size)[:steps]:
        ref.step(idx)
        fast.step(idx)
        diffs.append(max_abs_diff(ref.state(), fast.state()))
    return diffs


_WARMUP_CHILD = """
import sys, time
t0 = time.perf_counter()
from pourfeel.estimators import jit
from pourfeel.estimators.engines import kernel_key
from pourfeel.estimators.networks import arch_for
t1 = time.perf_counter()
jit.step_kernel(kernel_key(arch_for(sys.argv[1])))
print(t1 - t0, time.perf_counter() - t1, jit.kernel_note(kernel_key(arch_for(sys.argv[1]))))
"""


def jit_warmup(kind: str) -> dict[str, float]:
    """Seconds to get the compiled step ready in a fresh process: into an empty cache, then from it."""
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="pourfeel-bench-cache-") as tmp:
        env = {**os.environ, "POURFEEL_CACHE_DIR": tmp}
        for name in ("compile_s", "cache_load_s"):
            res = subprocess.run([sys.executable, "-c", _WARMUP_CHILD, kind], env=env, capture_output=True,
                                 text=True, check=True)
            imp, ready, _ = res.stdout.split(maxsplit=2)
            out[name] = float(ready)
            out["import_s"] = float(imp)
    return out


_BASELINE_CHILD = """
import json, sys, time
from pourfeel.estimators.features import synthetic_trials
from pourfeel.estimators.training import TrainConfig, train_estimator
kind, n_trials, rows, seed, epochs = sys.argv[1], *map(int, sys.argv[2:6])
trials = synthetic_trials(n_trials, rows, seed=seed)
cpu0 = time.process_time()
est, h = train_estimator(kind, trials, TrainConfig(epochs=epochs), seed=seed)
print(json.dumps({"seconds": h.seconds, "cpu_seconds": time.process_time() - cpu0, "engine": h.engine,
                  "steps": h.steps, "warmup_seconds": h.to_json().get("warmup_seconds", 0.0),
                  "best_epoch": h.best_epoch, "best_val_loss": h.best_val_loss}))
"""


def unpack_baseline(rev: str, into: str) -> str:
    """The ``pourfeel/`` package of git revision ``rev`` of this repository, unpacked under ``into``."""
    return str(export_revision(rev, into, ("pourfeel",)))


def baseline_run(tree: str, kind: str, args: argparse.Namespace) -> dict[str, Any]:
    """The full regime for ``kind`` with the pourfeel package in ``tree``, in a child process."""
    env = tree_env(tree, PYTHONDONTWRITEBYTECODE="1")
    res = subprocess.run([sys.executable, "-c", _BASELINE_CHILD, kind, str(args.trials), str(args.rows_per_trial),
                          str(args.seed), str(args.epochs)], env=env, cwd=tree, capture_output=True, text=True,
                         check=False)
    if res.returncode != 0:
        raise SystemExit(f"baseline run failed: {res.stderr.strip()[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def load_note() -> str:
    try:
        a, b, c = os.getloadavg()
    except OSError:
        return "load average unknown"
    return f"load average {a:.2f} {b:.2f} {c:.2f}"


def predict_latency(est: Estimator, n: int = 20000) -> dict[str, dict[str, float]]:
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(256, est.dim)) * est.normalizer.std + est.normalizer.mean
    net = est.module()
    mean, std = est.normalizer.mean, est.normalizer.std

    def torch_one(x: np.ndarray) -> float:
        with torch.inference_mode():
            z = torch.from_numpy(((x - mean) / std).astype(np.float32)).unsqueeze(0)
            return float(net(z)[0]) * est.target_std + est.target_mean

    out = {}
    for name, fn in (("numpy", est.predict_one), ("torch_inference_mode", torch_one)):
        for i in range(500):
            fn(xs[i % 256])
        t = np.empty(n)
        for i in range(n):
            x = xs[i % 256]
            t0 = time.perf_counter_ns()
            fn(x)
            t[i] = time.perf_counter_ns() - t0
        out[name] = {"p50_us": float(np.percentile(t, 50) / 1e3), "p99_us": float(np.percentile(t, 99) / 1e3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--trials", type=int, default=250)
    ap.add_argument("--rows-per-trial", type=int, default=2400)
    ap.add_argument("--epochs", type=int, default=2000, help="epochs of the timed full run")
    ap.add_argument("--equiv-epochs", type=int, default=4, help="epochs of the reduced equivalence run")
    ap.add_argument("--equiv-steps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-reference", action="store_true", help="no reduced-run comparison")
    ap.add_argument("--skip-full", action="store_true", help="no full-regime timing")
    ap.add_argument("--full-engine", default="fast", choices=["fast", "torch", "reference"],
                    help="engine of the timed full run")
    ap.add_argument("--skip-warmup", action="store_true", help="no compile / cache-load timing")
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also run the full regime with the pourfeel package of git revision REV (e.g. main)")
    ap.add_argument("--json", type=str, default=None, help="write the results here")
    args = ap.parse_args()

    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, intra-op threads {torch.get_num_threads()}, {load_note()}")
    baseline_tree = None
    if args.baseline and not args.skip_full:
        baseline_tree = unpack_baseline(args.baseline, tempfile.mkdtemp(prefix="pourfeel-baseline-"))
    t0 = time.perf_counter()
    trials = synthetic_trials(args.trials, args.rows_per_trial, seed=args.seed)
    print(f"synthetic data: {args.trials} trials x {args.rows_per_trial} rows ({time.perf_counter() - t0:.1f} s)")
    results: dict[str, Any] = {"torch": torch.__version__, "kinds": {}}
    for kind in args.kinds:
        r: dict[str, Any] = {}
        base = TrainConfig(epochs=args.equiv_epochs)
        prep = prepare(kind, trials, base, args.seed)
        r["rows"] = prep.rows
        r["params"] = prep.arch.param_count()
        print(f"\n== {kind}: {prep.arch.param_count()} parameters, hidden {prep.arch.hidden}, rows {prep.rows}")
        if not args.skip_warmup:
            r["warmup"] = w = jit_warmup(kind)
            print(f"  compiled step, fresh process: {w['compile_s']:.1f} s to compile into an empty cache, "
                  f"{w['cache_load_s']:.2f} s to load from it (numba import {w['import_s']:.1f} s)")
        diffs = step_equivalence(prep, base, args.seed, args.equiv_steps)
        r["step_max_abs_param_diff"] = diffs
        shown = ", ".join(f"{d:.1e}" for d in diffs)
        print(f"  max |param_fast - param_ref| after steps 1..{len(diffs)}: {shown}")
        if not args.skip_reference:
            runs, per_epoch = {}, {}
            default_threads = torch.get_num_threads()
            # "reference-1t": the plain loop on one thread. Its distance from the default-thread
            # run is the float-rounding noise floor of the comparison (BLAS sums in another order).
            for name, engine, threads in (("reference", "reference", default_threads),
                                          ("reference-1t", "reference", 1),
                                          ("torch", "torch", default_threads),
                                          ("fast", "fast", default_threads)):
                cfg = TrainConfig(epochs=args.equiv_epochs, engine=engine)
                stamps: list[float] = []
                idle = idle_fraction()
                torch.set_num_threads(threads)
                try:
                    runs[name] = fit(prep.arch, prep.train, prep.val, cfg, args.seed,
                                     progress=lambda p, st=stamps: st.append(p.elapsed_s))
                finally:
                    torch.set_num_threads(default_threads)
                h = runs[name].history
                # median epoch time, not counting the first (buffers, kernel build, page faults)
                steps = np.diff(stamps) if len(stamps) > 2 else np.array([h.seconds / args.equiv_epochs])
                per_epoch[name] = float(np.median(steps))
                print(f"  {name:12s} ({h.engine}) {args.equiv_epochs} epochs: {per_epoch[name]:.4f} s/epoch "
                      f"(x2000 = {per_epoch[name] * 2000:.0f} s), val MSE {h.val_loss[-1]:.9g} N^2 "
                      f"(idle CPU before {idle:.0%})")
            ref = runs["reference"].history
            r["equiv"] = {"epochs": args.equiv_epochs, "val_loss_reference": ref.val_loss,
                          "s_per_epoch_reference": per_epoch["reference"],
                          "s_per_epoch_reference_1thread": per_epoch["reference-1t"], "engines": {}}
            for engine in ("reference-1t", "torch", "fast"):
                f = runs[engine].history
                e = {
                    "engine": f.engine,
                    "val_loss": f.val_loss,
                    "max_rel_val_loss_diff": max(abs(a - b) / abs(b) for a, b in zip(f.val_loss, ref.val_loss, strict=True)),
                    "max_abs_param_diff": max_abs_diff(runs[engine].state, runs["reference"].state),
                    "s_per_epoch": per_epoch[engine],
                    "speedup": per_epoch["reference"] / per_epoch[engine],
                }
                r["equiv"]["engines"][engine] = e
                print(f"  {engine:12s} vs reference: relative val-loss difference {e['max_rel_val_loss_diff']:.1e}, "
                      f"max |param diff| {e['max_abs_param_diff']:.1e}; {e['speedup']:.1f}x the reference's speed")
        if not args.skip_full:
            cfg = TrainConfig(epochs=args.epochs, engine=args.full_engine)
            r["full"] = {}
            if baseline_tree:
                idle, load = idle_fraction(), load_note()
                b = baseline_run(baseline_tree, kind, args)
                b.update(idle_before=idle, load_before=load)
                r["full"]["baseline"] = b
                print(f"  FULL baseline {args.baseline} ({b['engine']}) {args.epochs} epochs ({b['steps']} steps): "
                      f"{b['seconds']:.1f} s wall, {b['cpu_seconds']:.1f} s CPU "
                      f"({b['seconds'] / b['steps'] * 1e6:.0f} us/step), best val MSE {b['best_val_loss']:.9g} N^2 at "
                      f"epoch {b['best_epoch']} ({load}, idle CPU before {idle:.0%})")
            idle, load = idle_fraction(), load_note()
            cpu0 = time.process_time()
            est, h = train_estimator(kind, trials, cfg, seed=args.seed)
            cpu = time.process_time() - cpu0
            f = r["full"]["this"] = {"epochs": args.epochs, "steps": h.steps, "seconds": h.seconds, "cpu_seconds": cpu,
                                     "engine": h.engine, "warmup_seconds": h.warmup_seconds,
                                     "best_epoch": h.best_epoch, "best_val_loss": h.best_val_loss,
                                     "idle_before": idle, "load_before": load}
            print(f"  FULL ({h.engine}) {args.epochs} epochs ({h.steps} steps): {h.seconds:.1f} s wall, {cpu:.1f} s CPU "
                  f"(of which warm-up {h.warmup_seconds:.2f} s) "
                  f"({h.seconds / h.steps * 1e6:.0f} us/step), best val MSE {h.best_val_loss:.9g} N^2 at epoch "
                  f"{h.best_epoch} ({load}, idle CPU before {idle:.0%})")
            if "baseline" in r["full"]:
                b = r["full"]["baseline"]
                print(f"  this vs baseline: {f['seconds'] / b['seconds']:.2f}x the wall time, "
                      f"{f['cpu_seconds'] / b['cpu_seconds']:.2f}x the CPU time; relative best-val difference "
                      f"{abs(f['best_val_loss'] - b['best_val_loss']) / b['best_val_loss']:.1e}, best epoch "
                      f"{f['best_epoch']} vs {b['best_epoch']}")
        else:
            est, _ = train_estimator(kind, trials, TrainConfig(epochs=1), seed=args.seed)
        lat = predict_latency(est)
        r["predict_one"] = lat
        print("  predict_one: " + "; ".join(f"{k} p50 {v['p50_us']:.1f} us, p99 {v['p99_us']:.1f} us" for k, v in lat.items()))
        results["kinds"][kind] = r
    if baseline_tree:
        shutil.rmtree(baseline_tree, ignore_errors=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
