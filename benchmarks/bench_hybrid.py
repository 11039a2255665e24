"""Offline accuracy of Analytical Fz, Proprioceptive and hybrid at the trained spot and beyond it.

The trained spot: the 20 test trials of the models' recorded split. Beyond it: campaign-style
F/T-fed logged pours (the paper's sampling ranges, campaign seed ``--seed``) at each novel location
and with each novel grasp, written once to ``--novel`` and reused. Per set: MSE [10^-3 N^2], RMSE
and mean error [ml] of the estimate against the ground truth, over every row.

    python benchmarks/bench_hybrid.py --data runs/ds --models runs/models --novel runs/novel
    python benchmarks/bench_hybrid.py --data runs/ds --models runs/models --novel runs/novel --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pourfeel.data import schema  # noqa: E402
from pourfeel.units import newton_to_ml  # noqa: E402

SETS = (("location", "novel_left"), ("location", "novel_right"), ("grasp", "novel_high"), ("grasp", "novel_low"))


def novel_sets(folder: Path, n: int, seed: int) -> dict[str, list[tuple[object, float]]]:
    """``{set name: [(logged table, source weight [N]), ...]}``, pouring what is missing."""
    import pyarrow.parquet as pq

    from pourfeel.data.campaign import sample_trial
    from pourfeel.pour import closed_loop_pour
    from pourfeel.sim.world import WorldConfig

    out: dict[str, list[tuple[object, float]]] = {}
    for what, name in SETS:
        d = folder / name
        d.mkdir(parents=True, exist_ok=True)
        out[name] = []
        for i in range(n):
            spec = sample_trial(seed, i)
            f = d / f"{i:03d}.parquet"
            if not f.exists():
                res = closed_loop_pour(WorldConfig(), source_ml=spec.source_ml, target_ml=spec.target_ml,
                                       speed_mlps=spec.speed_mlps, feedback="ft", seed=spec.sim_seed,
                                       kp=spec.p_gain, kd=spec.d_gain, ki=0.0, log=True, **{what: name})
                pq.write_table(res.table, f)
            out[name].append((pq.read_table(f), spec.source_n))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the campaign the models were trained on")
    ap.add_argument("--models", type=Path, required=True, help="models folder with proprioceptive/ and hybrid/")
    ap.add_argument("--novel", type=Path, required=True, help="folder for the novel-location/grasp pours")
    ap.add_argument("--trials", type=int, default=12, help="pours per novel set")
    ap.add_argument("--seed", type=int, default=77, help="campaign seed of the novel pours")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from pourfeel.data.dataset import Dataset
    from pourfeel.estimators.checkpoint import ModelsFolder
    from pourfeel.estimators.hybrid import trial_features

    models = ModelsFolder(a.models)
    names = [k for k in ("proprioceptive", "hybrid") if k in models]
    ds = Dataset.open(a.data)
    recs = {r.index: r for r in ds.trials()}
    test = models[names[0]].info["split"]["test"] if names else []
    sets = {"trained (test split)": [(ds.read_trial(int(i)), float(recs[int(i)].params["source_n"])) for i in test]}
    sets.update(novel_sets(a.novel, a.trials, a.seed))
    result: dict[str, dict[str, dict[str, float]]] = {}
    for sname, trials in sets.items():
        errs: dict[str, list[np.ndarray]] = {"analytical-fz": [], **{k: [] for k in names}}
        for tab, src in trials:
            y = np.asarray(tab[schema.TARGET], dtype=float)
            errs["analytical-fz"].append(-np.asarray(tab["ee_fz"], dtype=float) - y)
            if "proprioceptive" in models:
                errs["proprioceptive"].append(models["proprioceptive"].predict_trial(tab) - y)
            if "hybrid" in models:
                errs["hybrid"].append(models["hybrid"].predict(trial_features(tab, src)) - y)
        result[sname] = {}
        for k, e in errs.items():
            e = np.concatenate(e)
            e = e[np.isfinite(e)]
            result[sname][k] = {"mse_1e-3_n2": 1e3 * float(np.mean(e**2)),
                                "rmse_ml": newton_to_ml(float(np.sqrt(np.mean(e**2)))),
                                "mean_ml": newton_to_ml(float(np.mean(e)))}
    if a.json:
        print(json.dumps(result, indent=2))
        return
    for sname, row in result.items():
        cells = "  ".join(f"{k} {v['mse_1e-3_n2']:.2f} / {v['rmse_ml']:.1f} / {v['mean_ml']:+.1f}" for k, v in row.items())
        print(f"{sname:22s} {cells}")
    print("(MSE 10^-3 N^2 / RMSE ml / mean ml)")


if __name__ == "__main__":
    main()
