"""Speed of the simulated cell: real-time factor, per-tick cost, and where the time goes.

Four workloads, each a whole trial of about 25 s of dynamically simulated time:

(a) ``bare``: ``SimCell.tick`` with a constant wrist command (0.04 rad/s, so the cup reaches
    ~57 deg and starts pouring near the end), 2500 ticks after the settle at the pour pose;
    ``bare_no_tactile`` the same with the BioTacs off;
(b) ``closed_loop_ft``: one closed-loop pour on the F/T plate (``closed_loop_pour``, Table II's
    T1: 220 ml source, 120 ml target, 15 ml/s), everything included (set-up, settle, tail);
(c) ``logged_trial``: one campaign trial, ``run_logged_trial(sample_trial(0, i))``: the pour
    plus the 100 Hz logger, its table and the ground-truth shift.

Real-time factor = dynamically simulated seconds (control ticks x 10 ms; the kinematic transfer
phases cost nothing and are not counted) per wall second. Then a per-component breakdown, measured
with ``time.perf_counter`` around each component in a replica run of the same workloads (the
components' methods are wrapped for that run only; the timers cost ~0.3 us per call, so the
instrumented total is a little above the plain one). Where the world runs its compiled tick, the
servo, the physics steps, the liquid and its load are one call (``SimCell._fused_tick``) and the
sensing another (``SimCell._sense_fused``): the first two rows. The rows of the single components
below them are those of the Python path, and appear only where it runs.

Pinned to one core (``--cpu``, default 0) with single-threaded BLAS. Other work on the machine
shows up as noise: the best of ``--repeat`` runs is the figure to quote, the median says how
noisy it was.

Old and new side by side: ``--compare REV`` exports git revision REV of this repository (e.g.
``main``) to a temporary folder and, for each of ``--repeat`` rounds, runs one plain timing of
every workload there and here, alternately, each in a fresh process pinned to the same core, so
both see the same machine load; the table gives the best round of each. ``--warmup`` reports
what the compiled kernels cost a fresh process: with an empty cache (compilation) and with the
cache filled (loading), each in a process of its own with its own cache folder.

    python benchmarks/bench_sim.py                    # table
    python benchmarks/bench_sim.py --json             # for scripts
    python benchmarks/bench_sim.py --compare main --warmup --repeat 5

``--world FILE`` runs every workload in that world (a ``--world`` TOML as the CLI takes it,
e.g. one that switches an error term on) instead of the default one, to measure what a term
costs per tick: run once with and once without it.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

try:
    import pourfeel  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
from revisions import export_revision, tree_env  # noqa: E402

from pourfeel.control.controller import PourController  # noqa: E402
from pourfeel.control.feedback import FTFeedback  # noqa: E402
from pourfeel.data.campaign import sample_trial  # noqa: E402
from pourfeel.data.collect import run_logged_trial  # noqa: E402
from pourfeel.data.logger import PourLogger  # noqa: E402
from pourfeel.errors import ConfigError  # noqa: E402
from pourfeel.kinematics import EndEffectorWrench  # noqa: E402
from pourfeel.pour import closed_loop_pour  # noqa: E402
from pourfeel.sim.biotac import BioTacPair  # noqa: E402
from pourfeel.sim.liquid import Liquid  # noqa: E402
from pourfeel.sim.sensors import ForceTorquePlate, JointTorqueSensors, RowStream  # noqa: E402
from pourfeel.sim.world import SimCell, WorldConfig, load_world  # noqa: E402

BARE_TICKS = 2500
BARE_OMEGA = 0.04
WORLD: WorldConfig | None = None
"""The world every workload runs in (``--world``; None: the default world)."""


# -- bookkeeping ----------------------------------------------------------------------------------


class _Registry:
    """Remembers every SimCell built while active (to count its ticks afterwards)."""

    def __init__(self) -> None:
        self.cells: list[SimCell] = []
        self._orig = SimCell.__init__

    def __enter__(self) -> _Registry:
        orig, cells = self._orig, self.cells

        def init(cell, *a, **k):
            orig(cell, *a, **k)
            cells.append(cell)

        SimCell.__init__ = init  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc) -> None:
        SimCell.__init__ = self._orig  # type: ignore[method-assign]

    @property
    def ticks(self) -> int:
        return sum(c.tick_count for c in self.cells)


# The components timed in the breakdown: (row name, owner, attribute). Module-level functions
# (mj_step) are replaced on the mujoco module, methods on their class.
COMPONENTS: list[tuple[str, object, str]] = [
    ("tick: servo, physics, liquid, load (1 call)", SimCell, "_fused_tick"),
    ("sensing: torque, F/T, BioTac, state (1 call)", SimCell, "_sense_fused"),
    ("  of which noise blocks drawn ahead", RowStream, "take"),
    ("mj_step (5 x 2 ms)", mujoco, "mj_step"),
    ("physics steps (5 x mj_step, compiled)", SimCell, "_step_physics"),
    ("liquid.step", Liquid, "step"),
    ("liquid load -> model", SimCell, "_set_liquid_load"),
    ("torque sensors (1 kHz x 10)", JointTorqueSensors, "measure_interpolated"),
    ("F/T plate (filter, 200 Hz)", ForceTorquePlate, "measure"),
    ("BioTac: fingertip loads", SimCell, "_fingertip_loads"),
    ("BioTac: electrodes", BioTacPair, "sample_vector"),
    ("logger.tick", PourLogger, "tick"),
    ("  of which J^+T wrench", EndEffectorWrench, "wrench"),
    ("logger.to_table (once, with GT)", PourLogger, "to_table"),
    ("lip height (nominal FK, logger)", SimCell, "lip_height_above_receiver"),
    ("feedback.update (F/T)", FTFeedback, "update"),
    ("controller.step", PourController, "step"),
]
NESTED = {"  of which J^+T wrench", "  of which noise blocks drawn ahead"}
"""Rows timed inside another row (not added to the sum)."""


class _Instrumented:
    """Wrap every component with a perf_counter timer while active."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._saved: list[tuple[object, str, object]] = []

    def _wrap(self, name: str, fn: Callable) -> Callable:
        acc, calls, pc = self.acc, self.calls, time.perf_counter

        def timed(*a, **k):
            t0 = pc()
            out = fn(*a, **k)
            acc[name] += pc() - t0
            calls[name] += 1
            return out

        return timed

    def __enter__(self) -> _Instrumented:
        for name, owner, attr in COMPONENTS:
            fn = getattr(owner, attr)
            self._saved.append((owner, attr, fn))
            setattr(owner, attr, self._wrap(name, fn))
        return self

    def __exit__(self, *exc) -> None:
        for owner, attr, fn in reversed(self._saved):
            setattr(owner, attr, fn)
        self._saved.clear()


# -- workloads ------------------------------------------------------------------------------------


def bare(seed: int = 0, tactile: bool = True) -> int:
    """(a) Constant wrist command, BARE_TICKS ticks. Returns the ticks simulated."""
    cell = SimCell(WORLD, source_ml=220.0, seed=seed, tactile=tactile)
    cell.go_to_pour_pose()
    cell.command_wrist_velocity(BARE_OMEGA)
    tick = cell.tick
    for _ in range(BARE_TICKS):
        tick()
    return cell.tick_count


def bare_no_tactile(seed: int = 0) -> int:
    """(a') As ``bare`` with the BioTacs off (what a pour that does not read them simulates)."""
    return bare(seed, tactile=False)


def closed_loop_ft(seed: int = 0) -> None:
    """(b) Table II's T1 on the F/T plate."""
    closed_loop_pour(WORLD, source_ml=220.0, target_ml=120.0, speed_mlps=15.0, feedback="ft", seed=seed)


def logged_trial(index: int = 0) -> None:
    """(c) One campaign trial with the logger."""
    run_logged_trial(sample_trial(0, index), WORLD)


WORKLOADS: dict[str, Callable[[int], object]] = {
    "bare": bare,
    "bare_no_tactile": bare_no_tactile,
    "closed_loop_ft": closed_loop_ft,
    "logged_trial": logged_trial,
}


def measure(name: str, repeat: int) -> dict:
    """Plain timing (no instrumentation) of ``repeat`` runs of one workload."""
    fn = WORKLOADS[name]
    fn(0)  # warm-up: model compilation, container tables, imports
    walls, ticks = [], []
    for _ in range(repeat):
        with _Registry() as reg:
            t0 = time.perf_counter()
            fn(0)
            walls.append(time.perf_counter() - t0)
        ticks.append(reg.ticks)
    n = ticks[0]
    dt = 0.01
    best, med = min(walls), statistics.median(walls)
    return {
        "ticks": n,
        "sim_s": n * dt,
        "wall_s_best": best,
        "wall_s_median": med,
        "rtf_best": n * dt / best,
        "rtf_median": n * dt / med,
        "us_per_tick_best": best / n * 1e6,
        "us_per_tick_median": med / n * 1e6,
    }


def breakdown(name: str) -> dict:
    """Per-component time of one instrumented run: us per control tick and share of the total."""
    fn = WORKLOADS[name]
    with _Registry() as reg, _Instrumented() as ins:
        t0 = time.perf_counter()
        fn(0)
        total = time.perf_counter() - t0
    n = reg.ticks
    rows = {}
    summed = 0.0
    for row, _, _ in COMPONENTS:
        s = ins.acc.get(row, 0.0)
        if ins.calls.get(row, 0) == 0:
            continue
        rows[row] = {"us_per_tick": s / n * 1e6, "share": s / total, "calls": ins.calls[row]}
        if row not in NESTED:
            summed += s
    rows["rest (servo, poses, snapshots, glue)"] = {
        "us_per_tick": (total - summed) / n * 1e6, "share": (total - summed) / total, "calls": n}
    return {"ticks": n, "instrumented_us_per_tick": total / n * 1e6, "components": rows}


# -- old and new side by side; warm-up ---------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]

_CHILD = """
import json, os, sys
sys.path.insert(0, {root!r}); sys.path.insert(0, os.path.join({root!r}, "benchmarks"))
if {cpu} >= 0 and hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {{{cpu}}})
import bench_sim
print(json.dumps({{n: bench_sim.measure(n, 1) for n in {names!r}}}))
"""


def _timed_child(root: Path, names: list[str], cpu: int) -> dict:
    """One plain timing of each workload by the checkout at ``root``, in a fresh process."""
    code = _CHILD.format(root=str(root), cpu=cpu, names=names)
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=tree_env(root), check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def compare(rev: str, names: list[str], rounds: int, cpu: int) -> dict:
    """Best of ``rounds`` alternating plain timings of revision ``rev`` (old) and this tree (new)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_old_"))
    try:
        old_root = export_revision(rev, tmp)
        runs: dict[str, dict[str, list[dict]]] = {"old": defaultdict(list), "new": defaultdict(list)}
        for _ in range(rounds):
            for side, root in (("old", old_root), ("new", ROOT)):
                for n, r in _timed_child(root, names, cpu).items():
                    runs[side][n].append(r)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict = {"revision": rev, "rounds": rounds, "workloads": {}}
    for n in names:
        row = {}
        for side in ("old", "new"):
            rs = runs[side][n]
            walls = [r["wall_s_best"] for r in rs]
            ticks = rs[0]["ticks"]
            row[side] = {"ticks": ticks, "rtf_best": ticks * 0.01 / min(walls),
                         "rtf_median": ticks * 0.01 / statistics.median(walls),
                         "us_per_tick_best": min(walls) / ticks * 1e6}
        row["speedup"] = row["new"]["rtf_best"] / row["old"]["rtf_best"]
        out["workloads"][n] = row
    return out


_WARM = """
import json, time
t0 = time.perf_counter()
from pourfeel.sim import kernels
t1 = time.perf_counter()
kernels.warm_up()
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "kernels_s": t2 - t1, "per_kernel_s": kernels.warmup_seconds(),
                  "notes": kernels.notes()}))
"""


def warmup() -> dict:
    """Kernel warm-up of a fresh process: empty cache (compile and save), then warm cache (load)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_cache_"))
    try:
        env = tree_env(ROOT, POURFEEL_CACHE_DIR=str(tmp / "cache"))
        res = {}
        for label in ("empty_cache", "warm_cache"):
            out = subprocess.run([sys.executable, "-c", _WARM], cwd=ROOT, env=env, check=True, capture_output=True,
                                 text=True).stdout
            res[label] = json.loads(out.strip().splitlines()[-1])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


# -- main -----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of tables")
    ap.add_argument("--repeat", type=int, default=3, help="plain runs per workload (best and median)")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    ap.add_argument("--only", choices=sorted(WORKLOADS), action="append", help="run only these workloads")
    ap.add_argument("--compare", metavar="REV", help="also time git revision REV (e.g. main) side by side")
    ap.add_argument("--warmup", action="store_true", help="report the kernels' warm-up (empty and warm cache)")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the per-component breakdown")
    ap.add_argument("--world", metavar="FILE", help="run the workloads in this world (TOML) instead of the default one")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {args.repeat}")
    if args.world and args.compare:
        ap.error("--world times this tree only; it does not combine with --compare")
    global WORLD
    try:
        WORLD = load_world(args.world) if args.world else None
    except ConfigError as exc:
        ap.error(str(exc))
    if args.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    names = args.only or list(WORKLOADS)
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    out = {
        "world": args.world,
        "machine": {"cpu_count": os.cpu_count(), "pinned_cpu": args.cpu, "loadavg_before": load0,
                    "python": sys.version.split()[0], "mujoco": mujoco.__version__},
        "speed": {n: measure(n, args.repeat) for n in names},
        "breakdown": {} if args.no_breakdown else {n: breakdown(n) for n in names},
    }
    if args.compare:
        out["compare"] = compare(args.compare, names, args.repeat, args.cpu)
    if args.warmup:
        out["warmup"] = warmup()
    out["machine"]["loadavg_after"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    m = out["machine"]
    print(f"pourfeel simulated cell, one core (cpu {m['pinned_cpu']} of {m['cpu_count']}), "
          f"mujoco {m['mujoco']}, load avg {m['loadavg_before'][0]:.2f} -> {m['loadavg_after'][0]:.2f}"
          + (f", world {out['world']}" if out["world"] else ""))
    print()
    print(f"{'workload':<16} {'ticks':>6} {'sim s':>7} {'wall s':>7} {'RTF best':>9} {'RTF med':>8} "
          f"{'us/tick':>8}")
    for n, r in out["speed"].items():
        print(f"{n:<16} {r['ticks']:>6} {r['sim_s']:>7.1f} {r['wall_s_best']:>7.3f} {r['rtf_best']:>8.0f}x "
              f"{r['rtf_median']:>7.0f}x {r['us_per_tick_best']:>8.1f}")
    if "compare" in out:
        c = out["compare"]
        print()
        print(f"old ({c['revision']}) and new, alternating fresh processes, best of {c['rounds']} rounds")
        print(f"{'workload':<16} {'old RTF':>8} {'new RTF':>8} {'old us/tick':>12} {'new us/tick':>12} {'speedup':>8}")
        for n, r in c["workloads"].items():
            print(f"{n:<16} {r['old']['rtf_best']:>7.0f}x {r['new']['rtf_best']:>7.0f}x "
                  f"{r['old']['us_per_tick_best']:>12.1f} {r['new']['us_per_tick_best']:>12.1f} {r['speedup']:>7.2f}x")
    if "warmup" in out:
        print()
        for label, w in out["warmup"].items():
            print(f"kernel warm-up, {label.replace('_', ' ')}: import {w['import_s']:.2f} s, "
                  f"kernels {w['kernels_s']:.2f} s")
    for n, b in out["breakdown"].items():
        print()
        print(f"breakdown: {n} ({b['ticks']} ticks, instrumented {b['instrumented_us_per_tick']:.1f} us/tick)")
        for row, r in b["components"].items():
            print(f"  {row:<38} {r['us_per_tick']:>7.1f} us/tick {100 * r['share']:>5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
