"""Beyond the paper's controller: accuracy and duration of the predictive stop and the fast approach.

Modes:

* default: each protocol poured with the paper's controller and with ``--stop``/``--approach``
  (default predictive + fast), per source: Avg / RMSE / Std [ml], mean duration (tilt start to
  upright) and its change, and any trial that did not end cleanly (spill, all poured, abort).
* ``--sensitivity``: the predictive stop with the F/T plate on Table II for a range of the
  controller's assumed discharge coefficient and lag factor (the world's own water keeps its
  values): how much a mis-calibrated outflow model costs.
* ``--calibrate``: each source's stop rule for the new controller (``reproduce``'s
  ``BEYOND_STOP``), chosen on campaign-style pours (campaign seed 777, drawn as the training
  campaign draws its trials; none of the protocols' trials) with the fast approach: Avg / RMSE /
  Std of the paper's stop and of the predictive one.
* ``--noise``: Analytical Fz pours with the torque sensors' white noise at 1, 4, 6 and 10 times
  its default (Table II's first fill, 100 ml at 45 ml/s, seeds 0-2): outcome, error, the onset
  tilt, and the noise the controller measured over the still hold (its limits follow it).
* ``--weigh``: why the fast approach plans with the stated fill rather than a weighed one. At
  the pour pose the held cup is weighed from the joint torques alone (``J^{+T}`` of the torques
  less the nominal arm's gravity load, the cup and its water removed from the model): the error
  against the true fill over simulated trials.

Usage:
  python benchmarks/bench_beyond.py [--protocols table2,novel-locations,novel-grasps,user]
      [--sources ft,analytical-fz,proprioceptive] [--models DIR] [--workers 2] [--json]
  python benchmarks/bench_beyond.py --sensitivity
  python benchmarks/bench_beyond.py --calibrate --models DIR [--trials 16]
  python benchmarks/bench_beyond.py --weigh [--trials 12]
  python benchmarks/bench_beyond.py --noise
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np


def _row(res) -> tuple[float, float, float, float]:
    d = [t.duration_s for t in res.trials if t.duration_s is not None]
    return res.avg_ml, res.rmse_ml, res.std_ml, float(np.mean(d)) if d else math.nan


def compare(protocols, sources, models_dir, workers, stop, approach) -> dict:
    from pourfeel.control.controller import ControllerParams
    from pourfeel.evaluation.runner import evaluate
    from pourfeel.pour import load_models_dir

    models = load_models_dir(models_dir) if models_dir else None
    new = ControllerParams(stop=stop, approach=approach)
    out = {}
    for name in protocols:
        t0 = time.perf_counter()
        a = evaluate(models, name, sources=sources, progress=False, workers=workers)
        b = evaluate(models, name, sources=sources, progress=False, workers=workers, controller=new)
        out[name] = {"wall_s": time.perf_counter() - t0, "sources": {}}
        for s in a.sources:
            pa, pb = _row(a.sources[s]), _row(b.sources[s])
            bad = [f"{t.name}:{t.outcome}" for t in b.sources[s].trials
                   if t.outcome != "target_reached" or t.all_poured or (t.spilled_ml or 0.0) > 0.5]
            out[name]["sources"][s] = {"paper": pa, "new": pb, "duration_change": pb[3] / pa[3] - 1.0, "not_clean": bad}
    return out


def sensitivity(workers: int) -> list[dict]:
    from pourfeel.control.controller import ControllerParams
    from pourfeel.control.outflow import OutflowParams
    from pourfeel.evaluation.runner import evaluate

    rows = []
    for cd in (0.45, 0.6, 0.75):
        for lf in (0.3, 0.6, 0.9):
            cp = ControllerParams(stop="predictive", outflow=OutflowParams(discharge_coefficient=cd, lag_factor=lf))
            r = evaluate(None, "table2", sources=["ft"], progress=False, workers=workers, controller=cp).sources["ft"]
            rows.append({"discharge_coefficient": cd, "lag_factor": lf, "avg_ml": r.avg_ml, "rmse_ml": r.rmse_ml,
                         "std_ml": r.std_ml})
    return rows


def calibrate(models_dir, sources, trials: int) -> dict:
    from pourfeel.control.controller import ControllerParams, PourController, run_pour
    from pourfeel.data.campaign import sample_trial
    from pourfeel.pour import LEARNED, cup_model, load_models_dir, make_feedback
    from pourfeel.sim.world import SimCell, SimRobot, WorldConfig

    models = load_models_dir(models_dir) if models_dir else None
    w = WorldConfig()
    out: dict = {}
    for src in sources:
        if src in LEARNED + ("hybrid",) and (not models or src not in models):
            continue
        for stop in ("paper", "predictive"):
            cp = ControllerParams(stop=stop, approach="fast")
            errs = []
            for i in range(trials):
                tr = sample_trial(777, i)
                cell = SimCell(w, source_ml=tr.source_ml, seed=tr.sim_seed)
                fb = make_feedback(src, cell, dict(models) if models else None, source_ml=tr.source_ml)
                ctl = PourController(cp, control_period=cell.dt, cup=cup_model(cell, cp))
                robot = SimRobot(cell)
                cell.go_to_pour_pose()
                for _ in range(20):
                    fb.update(robot.read())
                    robot.tick()
                run_pour(robot, ctl, fb, tr.target_n, pour_rate_nps=tr.speed_nps, source_n=tr.source_n,
                         baseline_s=1.0, pre_tilt_s=2.0)
                cell.settle_liquid()
                errs.append(cell.totals_ml()["received_ml"] - tr.target_ml)
            e = np.array(errs)
            out.setdefault(src, {})[stop] = (float(e.mean()), float(np.sqrt((e ** 2).mean())), float(e.std()))
    return out


def noise(seeds: int = 3) -> list[dict]:
    from pourfeel.control.controller import ControllerParams, PourController, run_pour
    from pourfeel.pour import make_feedback
    from pourfeel.sim.world import SimCell, SimRobot, WorldConfig
    from pourfeel.units import ml_to_newton

    base = WorldConfig()
    rows = []
    for scale in (1.0, 4.0, 6.0, 10.0):
        ts = base.torque_sensors
        w = dataclasses.replace(base, torque_sensors=dataclasses.replace(
            ts, noise_std_nm=tuple(scale * x for x in ts.noise_std_nm)))
        for seed in range(seeds):
            cell = SimCell(w, source_ml=220.0, seed=seed)
            fb = make_feedback("analytical-fz", cell)
            ctl = PourController(ControllerParams(), control_period=cell.dt)
            robot = SimRobot(cell)
            cell.go_to_pour_pose()
            for _ in range(20):
                fb.update(robot.read())
                robot.tick()
            tr = run_pour(robot, ctl, fb, ml_to_newton(100.0), pour_rate_nps=ml_to_newton(45.0),
                          source_n=ml_to_newton(220.0), baseline_s=1.0, pre_tilt_s=2.0)
            cell.settle_liquid()
            rows.append({"noise_scale": scale, "seed": seed, "outcome": str(tr.outcome),
                         "error_ml": cell.totals_ml()["received_ml"] - 100.0,
                         "onset_tilt_deg": math.degrees(tr.onset_tilt), **ctl.noise})
    return rows


def weigh(trials: int) -> dict:
    from pourfeel.pour import weigh_at_pour_pose
    from pourfeel.sim.world import WorldConfig

    w = WorldConfig()
    errs = []
    for seed in range(trials):
        fill = (120.0, 200.0, 300.0, 400.0)[seed % 4]
        errs.append(weigh_at_pour_pose(w, fill, seed).volume_m3 * 1e6 - fill)
    e = np.array(errs)
    return {"trials": trials, "mean_ml": float(e.mean()), "std_ml": float(e.std()), "max_abs_ml": float(np.abs(e).max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocols", default="table2,novel-locations,novel-grasps,user")
    ap.add_argument("--sources", default="ft,analytical-fz")
    ap.add_argument("--models", default=None)
    ap.add_argument("--stop", default="predictive")
    ap.add_argument("--approach", default="fast")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sensitivity", action="store_true")
    ap.add_argument("--weigh", action="store_true")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.weigh:
        res = weigh(a.trials)
        print(json.dumps(res, indent=2) if a.json else
              f"held-weight fill error over {res['trials']} trials: mean {res['mean_ml']:+.1f} ml, "
              f"std {res['std_ml']:.1f} ml, worst {res['max_abs_ml']:.1f} ml")
        return
    if a.noise:
        rows = noise()
        if a.json:
            print(json.dumps(rows, indent=2))
            return
        print("| noise x | seed | outcome | error [ml] | onset [deg] | hold std [N] | rate std [N/s] | limits widened |")
        print("|---:|---:|:---|---:|---:|---:|---:|:---|")
        for r in rows:
            print(f"| {r['noise_scale']:g} | {r['seed']} | {r['outcome']} | {r['error_ml']:+.1f} | "
                  f"{r['onset_tilt_deg']:.1f} | {r['std_n']:.3f} | {r['rate_std_nps']:.2f} | "
                  f"{'yes' if r['scaled'] else 'no'} |")
        return
    if a.calibrate:
        res = calibrate(a.models, a.sources.split(",") if a.sources != "ft,analytical-fz" else
                        ["ft", "analytical-fz", "proprioceptive", "hybrid"], a.trials if a.trials != 12 else 16)
        if a.json:
            print(json.dumps(res, indent=2))
            return
        print("| source | paper's stop Avg/RMSE/Std | predictive Avg/RMSE/Std | chosen |\n|:---|---:|---:|:---|")
        for src, r in res.items():
            p, q = r["paper"], r["predictive"]
            print(f"| {src} | {p[0]:+.1f} / {p[1]:.1f} / {p[2]:.1f} | {q[0]:+.1f} / {q[1]:.1f} / {q[2]:.1f} | "
                  f"{'paper' if p[1] < q[1] else 'predictive'} |")
        return
    if a.sensitivity:
        rows = sensitivity(a.workers)
        if a.json:
            print(json.dumps(rows, indent=2))
            return
        print("| discharge coefficient | lag factor | Avg | RMSE | Std |\n|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['discharge_coefficient']} | {r['lag_factor']} | {r['avg_ml']:+.2f} | {r['rmse_ml']:.2f} | {r['std_ml']:.2f} |")
        return
    res = compare(a.protocols.split(","), a.sources.split(","), a.models, a.workers, a.stop, a.approach)
    if a.json:
        print(json.dumps(res, indent=2))
        return
    for name, r in res.items():
        print(f"\n{name} ({r['wall_s']:.0f} s)\n| source | paper Avg/RMSE/Std | paper s | new Avg/RMSE/Std | new s | duration | not clean |")
        print("|:---|---:|---:|---:|---:|---:|:---|")
        for s, x in r["sources"].items():
            p, n = x["paper"], x["new"]
            print(f"| {s} | {p[0]:+.1f} / {p[1]:.1f} / {p[2]:.1f} | {p[3]:.1f} | {n[0]:+.1f} / {n[1]:.1f} / {n[2]:.1f} | "
                  f"{n[3]:.1f} | {x['duration_change'] * 100:+.0f} % | {', '.join(x['not_clean']) or '-'} |")


if __name__ == "__main__":
    main()
