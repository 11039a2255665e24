"""Studies over many simulated robots: which findings are the method's, which one robot's.

``study_robots(out_dir, robots=N)`` runs, for every grid cell (torque-noise scale x grasp
tolerance) and every robot ``i`` in ``0 .. N-1`` (``robot_seed = i``, see
:mod:`pourfeel.sim.population`), a reproduction without its figures and without the "Beyond the
paper" section: the campaign, the three estimators, their offline MSE and the closed loop on
``table2``, ``novel-locations`` and ``novel-grasps``. Each robot uses its robot seed for its
campaign, training split and evaluation too, so a robot is one whole independent draw. Then::

    OUT/
      robot_<i>/                 the default cell (noise scale 1, grasp tolerance 1 mm)
        dataset/ models/         as in a reproduce run (the campaign resumes itself; models are reused)
        robot.json               the robot's values, its summary per protocol and source, timings
        evaluations.json         every pour of every protocol (the evaluate metrics.json layout)
      noise<s>_grasp<g>mm/robot_<i>/   the other cells, laid out the same
      figures/rmse_<cell>.png    box plots across robots: RMSE and bias per source and protocol
      metrics.json               per cell: median / p10 / p90 across robots, findings' fractions
      report.md

A robot whose ``robot.json`` records the same plan is skipped; an interrupted one resumes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from pourfeel.config import json_safe
from pourfeel.errors import ConfigError
from pourfeel.evaluation.reproduce import FULL, QUICK, ReproduceSizes
from pourfeel.outputs import atomic_write_json, check_output_dir

PROTOCOLS: tuple[str, ...] = ("table2", "novel-locations", "novel-grasps")
ROBOT_FILE = "robot.json"
EVALUATIONS_FILE = "evaluations.json"
METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"
MAX_ROBOTS = 10_000
STATS: tuple[str, ...] = ("rmse_ml", "avg_ml", "std_ml")
"""Per-source numbers aggregated across robots (``avg_ml`` is the bias)."""


@dataclass(frozen=True)
class Cell:
    """One grid cell: a torque-noise scale (on :data:`~pourfeel.sim.population.NOISE_KEYS`) and the
    per-trial grasp tolerance [mm]: the fixture's bound, with the arm's repeatability scaled by it
    / 1 mm (:func:`~pourfeel.sim.population.with_grasp_tolerance`)."""

    noise_scale: float = 1.0
    grasp_tolerance_mm: float = 1.0

    @property
    def name(self) -> str:
        """The cell's folder ("" for the default cell, whose robots sit in OUT itself)."""
        if self == Cell():
            return ""
        return f"noise{self.noise_scale:g}_grasp{self.grasp_tolerance_mm:g}mm"

    @property
    def label(self) -> str:
        return f"noise x{self.noise_scale:g}, grasp +-{self.grasp_tolerance_mm:g} mm"


# -------------------------------------------------------------------------------- the findings

def _rmse(doc: Mapping[str, Any], protocol: str, source: str, key: str = "rmse_ml") -> float | None:
    v = (((doc.get("protocols") or {}).get(protocol) or {}).get(source) or {}).get(key)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _cmp(a: float | None, b: float | None, op: Callable[[float, float], bool]) -> bool | None:
    return None if a is None or b is None else bool(op(a, b))


TACTILE_FAIL_FACTOR = 2.0
"""Tactile "fails" when its RMSE is at least this many times the Proprioceptive estimator's."""


def _tactile_fails(d: Mapping[str, Any]) -> bool | None:
    parts = [_cmp(_rmse(d, p, "tactile"), _rmse(d, p, "proprioceptive"),
                  lambda t, q: t >= TACTILE_FAIL_FACTOR * q) for p in ("table2", "novel-grasps")]
    return None if None in parts else all(parts)


FINDINGS: tuple[tuple[str, str, Callable[[Mapping[str, Any]], bool | None]], ...] = (
    ("proprioceptive_beats_analytical",
     "Proprioceptive beats Analytical Fz: table2 RMSE(proprioceptive) < RMSE(analytical-fz)",
     lambda d: _cmp(_rmse(d, "table2", "proprioceptive"), _rmse(d, "table2", "analytical-fz"), lambda a, b: a < b)),
    ("tactile_fails_under_grasp_variation",
     f"Tactile fails under grasp variation: RMSE(tactile) >= {TACTILE_FAIL_FACTOR:g} x RMSE(proprioceptive) "
     "on table2 (per-trial grasp error) and on novel-grasps",
     _tactile_fails),
    ("multimodal_no_better_than_proprioceptive",
     "Multimodal is no better than Proprioceptive: table2 RMSE(multimodal) >= RMSE(proprioceptive)",
     lambda d: _cmp(_rmse(d, "table2", "multimodal"), _rmse(d, "table2", "proprioceptive"), lambda a, b: a >= b)),
    ("novel_locations_cost_proprioceptive",
     "Novel locations cost the Proprioceptive estimator accuracy: RMSE(proprioceptive) on novel-locations "
     "> on table2",
     lambda d: _cmp(_rmse(d, "novel-locations", "proprioceptive"), _rmse(d, "table2", "proprioceptive"),
                    lambda a, b: a > b)),
)
"""(key, criterion as stated in the report, test on one robot's summary: True, False or None when
a number it needs is missing)."""


# -------------------------------------------------------------------------------- aggregation

def spread(values: Sequence[float | None]) -> dict[str, Any]:
    """``{"median", "p10", "p90", "n"}`` of the finite values (linear-interpolated percentiles,
    NumPy's default); None for each statistic when there are none."""
    v = np.array([float(x) for x in values if x is not None and math.isfinite(float(x))], dtype=float)
    if not v.size:
        return {"median": None, "p10": None, "p90": None, "n": 0}
    p10, med, p90 = np.percentile(v, [10, 50, 90])
    return {"median": float(med), "p10": float(p10), "p90": float(p90), "n": int(v.size)}


def aggregate(robot_docs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Across the robots of one cell: per protocol and source the spread of RMSE, bias and std;
    per source the spread of the offline MSE; per finding how many robots it holds on.

    Each ``robot_docs`` item is a ``robot.json`` document (``"protocols": {protocol: {source:
    {"rmse_ml", "avg_ml", "std_ml", ...}}}``, ``"offline": {source: {"mse_n2", ...}}``).
    """
    protocols: dict[str, Any] = {}
    for proto in PROTOCOLS:
        sources: list[str] = []
        for d in robot_docs:
            sources += [s for s in ((d.get("protocols") or {}).get(proto) or {}) if s not in sources]
        protocols[proto] = {s: {k: spread([_rmse(d, proto, s, k) for d in robot_docs]) for k in STATS}
                            for s in sources}
    offline_sources: list[str] = []
    for d in robot_docs:
        offline_sources += [s for s in (d.get("offline") or {}) if s not in offline_sources]
    offline = {s: {"mse_n2": spread([((d.get("offline") or {}).get(s) or {}).get("mse_n2") for d in robot_docs])}
               for s in offline_sources}
    findings: dict[str, Any] = {}
    for key, criterion, test in FINDINGS:
        verdicts = [test(d) for d in robot_docs]
        decided = [v for v in verdicts if v is not None]
        findings[key] = {"criterion": criterion, "holds": sum(decided), "decided": len(decided),
                         "fraction": (sum(decided) / len(decided)) if decided else None,
                         "per_robot": [None if v is None else bool(v) for v in verdicts]}
    return {"robots": len(robot_docs), "robot_seeds": [d.get("robot_seed") for d in robot_docs],
            "protocols": protocols, "offline": offline, "findings": findings}


# -------------------------------------------------------------------------------- checks

def parse_floats(option: str, text: str | Sequence[float], lo: float, hi: float, *, lo_open: bool = False,
                 unit: str = "") -> tuple[float, ...]:
    """``"1,2,4"`` -> ``(1.0, 2.0, 4.0)``: finite, in range, no repeats; else one ConfigError line."""
    items = [str(t).strip() for t in text.split(",")] if isinstance(text, str) else [str(t) for t in text]
    rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]" + (f" {unit}" if unit else "")
    if not items or any(t == "" for t in items):
        raise ConfigError(f"{option} {text!r}: give comma-separated numbers in {rng}, e.g. 1,2,4")
    out: list[float] = []
    for t in items:
        try:
            v = float(t)
        except ValueError:
            raise ConfigError(f"{option} {text!r}: {t!r} is not a number; give comma-separated numbers in {rng}") from None
        if not math.isfinite(v) or (v <= lo if lo_open else v < lo) or v > hi:
            raise ConfigError(f"{option} {t} is out of range; valid range is {rng}")
        if v in out:
            raise ConfigError(f"{option} {text!r}: {t} is given twice")
        out.append(v)
    return tuple(out)


def check_robots(robots: int, option: str = "--robots") -> int:
    if isinstance(robots, bool) or not isinstance(robots, int) or not 1 <= robots <= MAX_ROBOTS:
        raise ConfigError(f"{option} {robots!r} is out of range; valid range is 1 .. {MAX_ROBOTS}")
    return robots


def check_study_folder(out_dir: str | Path, option: str | None = None) -> Path:
    """Check, before any work, that ``out_dir`` can hold a study (no file where a folder goes)."""
    return check_output_dir(out_dir, option=option, files=(METRICS_FILE, REPORT_FILE), folders=("figures",))


def cell_worlds(robots: int, cells: Sequence[Cell]) -> dict[tuple[Cell, int], Any]:
    """Every (cell, robot) world, built up front so that a value out of range is refused before
    any work (the message names the parameter)."""
    from pourfeel.sim.population import draw_robot, scale_torque_noise, with_grasp_tolerance
    from pourfeel.sim.world import WorldConfig

    base = WorldConfig()
    out: dict[tuple[Cell, int], Any] = {}
    for i in range(robots):
        robot = draw_robot(base, i)
        for c in cells:
            try:
                out[(c, i)] = with_grasp_tolerance(scale_torque_noise(robot, c.noise_scale), c.grasp_tolerance_mm)
            except ConfigError as exc:
                raise ConfigError(f"robot {i} with {c.label}: {exc}") from None
    return out


# -------------------------------------------------------------------------------- one robot

def world_fingerprint(world: Any) -> str:
    """A short hash of every value of ``world``: a finished robot is reused only for the same
    world (a changed default, e.g. a new error term or a recalibration, reruns it)."""
    import hashlib
    import json

    from pourfeel.config import flatten

    text = json.dumps(json_safe(flatten(world)), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_robot(robot_dir: str | Path, world: Any, cell: Cell, sizes: ReproduceSizes, workers: int = 1,
              progress: bool = False, sources: Sequence[str] | None = None, ray: Any = None) -> dict[str, Any]:
    """Collect, train, evaluate offline and on :data:`PROTOCOLS` one robot into ``robot_dir``
    (the campaign on Ray with ``ray``, a :class:`~pourfeel.data.cluster.RayTarget`).

    Returns its ``robot.json`` document, with ``"skipped": True`` when ``robot_dir`` already held
    it for the same plan (nothing is rerun).
    """
    from pourfeel.data.campaign import CampaignParams
    from pourfeel.data.collect import collect
    from pourfeel.data.dataset import Dataset
    from pourfeel.evaluation.reproduce import (
        arm_kinds,
        evaluate_protocols,
        offline_evaluation,
        train_models,
    )
    from pourfeel.evaluation.runner import DEFAULT_SOURCES
    from pourfeel.sim.population import robot_values

    root = Path(robot_dir)
    seed = int(world.robot_seed)
    srcs = tuple(sources or DEFAULT_SOURCES)
    plan = {"robot_seed": seed, "noise_scale": cell.noise_scale, "grasp_tolerance_mm": cell.grasp_tolerance_mm,
            "sizes": dataclasses.asdict(sizes), "sources": list(srcs), "protocols": list(PROTOCOLS),
            "world": world_fingerprint(world)}
    done = _read_json(root / ROBOT_FILE)
    if done is not None and done.get("plan") == plan and done.get("complete"):
        return {**done, "skipped": True}
    root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    camp = CampaignParams(trials=sizes.trials, seed=seed)
    if ray is not None:
        collect(root / "dataset", camp, world, progress=progress, ray=ray)
    else:
        collect(root / "dataset", camp, world, workers=workers, progress=progress)
    timings["collect"] = time.perf_counter() - t0
    ds = Dataset.open(root / "dataset")
    t0 = time.perf_counter()
    models, training = train_models(ds.root, root / "models", sizes.epochs, seed, workers=workers,
                                    progress=progress, trials=sizes.trials, kinds=arm_kinds(world))
    timings["train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    offline = offline_evaluation(ds, models)
    timings["offline"] = time.perf_counter() - t0
    evals = dict(evaluate_protocols(models, PROTOCOLS, world, srcs, seed, progress, workers, sizes, timings))
    timings["total"] = time.perf_counter() - t_all
    atomic_write_json(root / EVALUATIONS_FILE, json_safe({n: ev.to_json() for n, ev in evals.items()}))
    doc = {
        "plan": plan,
        "robot_seed": seed,
        "cell": dataclasses.asdict(cell),
        "robot": robot_values(world),
        "offline": {s.replace("_", "-"): {k: v.get(k) for k in ("mse_n2", "rmse_ml", "rows")}
                    for s, v in offline["scores"].items()},
        "offline_test_trials": offline["test_trials"],
        "protocols": {n: ev.summary() for n, ev in evals.items()},
        "training": {k: {key: v.get(key) for key in ("best_epoch", "val_loss_n2", "reused")} for k, v in training.items()},
        "timings_s": timings,
        "workers": workers,
        "complete": True,
    }
    atomic_write_json(root / ROBOT_FILE, json_safe(doc))
    return {**doc, "skipped": False}


def _read_json(path: Path) -> dict[str, Any] | None:
    import json

    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


# -------------------------------------------------------------------------------- the study

def study_robots(out_dir: str | Path, robots: int, noise_scales: Sequence[float] = (1.0,),
                 grasp_tolerances_mm: Sequence[float] = (1.0,), quick: bool = False, workers: int | None = None,
                 progress: bool = True, *, sizes: ReproduceSizes | None = None,
                 sources: Sequence[str] | None = None, on_robot: Callable[[dict[str, Any]], None] | None = None,
                 ray: Any = None) -> dict[str, Any]:
    """Every robot of every cell, then ``metrics.json``, ``report.md`` and the box plots.

    Raises:
        ConfigError / OutputError: bad sizes, robots, grid values, workers or out folder (all
            checked before any work).

    Returns:
        The ``metrics.json`` document plus ``"paths"``.
    """
    from pourfeel.evaluation.runner import check_workers, default_workers

    t_all = time.perf_counter()
    check_robots(robots)
    sz = sizes or (QUICK if quick else FULL)
    noise = parse_floats("--noise-scale", list(noise_scales), 0.0, 100.0, lo_open=True)
    grasp = parse_floats("--grasp-tolerance-mm", list(grasp_tolerances_mm), 0.0, 5.0, unit="mm")
    n_workers = default_workers() if workers is None else check_workers(workers)
    cells = [Cell(float(s), float(g)) for s in noise for g in grasp]
    root = check_study_folder(out_dir)
    for c in cells:
        for i in range(robots):
            check_output_dir(root / c.name / f"robot_{i}", files=(ROBOT_FILE, EVALUATIONS_FILE),
                             folders=("dataset", "models"))
    worlds = cell_worlds(robots, cells)
    root.mkdir(parents=True, exist_ok=True)
    (root / "figures").mkdir(exist_ok=True)

    per_cell: dict[str, Any] = {}
    robot_rows: list[dict[str, Any]] = []
    figures: dict[str, str] = {}
    for c in cells:
        docs = []
        for i in range(robots):
            d = run_robot(root / c.name / f"robot_{i}", worlds[(c, i)], c, sz, n_workers, progress, sources, ray)
            docs.append(d)
            row = {"cell": c.name or "default", "robot_seed": i, "skipped": d["skipped"],
                   "wall_s": (d.get("timings_s") or {}).get("total")}
            robot_rows.append(row)
            if on_robot is not None:
                on_robot(row)
        agg = aggregate(docs)
        key = c.name or "default"
        per_cell[key] = {**dataclasses.asdict(c), "label": c.label, **agg}
        fig = Path("figures") / f"rmse_{key}.png"
        plot_boxes(docs, root / fig, title=f"{robots} robots, {c.label}")
        figures[key] = str(fig)
    metrics = {
        "study": "robots",
        "robots": robots,
        "cells": per_cell,
        "sizes": dataclasses.asdict(sz),
        "mode": "full" if sz == FULL else ("quick" if sz == QUICK else "custom"),
        "workers": n_workers,
        "per_robot": robot_rows,
        "findings_criteria": {k: crit for k, crit, _ in FINDINGS},
        "figures": figures,
        "wall_s": time.perf_counter() - t_all,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    atomic_write_json(root / METRICS_FILE, json_safe(metrics))
    (root / REPORT_FILE).write_text(render_report(metrics))
    return {**metrics, "paths": {"out_dir": str(root), "metrics": str(root / METRICS_FILE),
                                 "report": str(root / REPORT_FILE)}}


# -------------------------------------------------------------------------------- figures, report

def plot_boxes(docs: Sequence[Mapping[str, Any]], path: Path, title: str = "") -> None:
    """RMSE (top) and bias (bottom) across robots, one box per source, one column per protocol."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(PROTOCOLS), figsize=(4.2 * len(PROTOCOLS), 6.5), squeeze=False)
    for j, proto in enumerate(PROTOCOLS):
        sources: list[str] = []
        for d in docs:
            sources += [s for s in ((d.get("protocols") or {}).get(proto) or {}) if s not in sources]
        for r, (key, ylabel) in enumerate((("rmse_ml", "RMSE [ml]"), ("avg_ml", "bias [ml]"))):
            ax = axes[r][j]
            data = [[v for v in (_rmse(d, proto, s, key) for d in docs) if v is not None] for s in sources]
            keep = [(s, v) for s, v in zip(sources, data, strict=True) if v]
            if keep:
                ax.boxplot([v for _, v in keep], whis=(10, 90), showfliers=False)
                for k, (_, v) in enumerate(keep, start=1):  # every robot, as a dot
                    ax.plot(np.full(len(v), k) + np.linspace(-0.12, 0.12, len(v)), v, "o", ms=3, color="0.3")
                ax.set_xticks(range(1, len(keep) + 1), [s for s, _ in keep], rotation=30, ha="right", fontsize=8)
            if key == "avg_ml":
                ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_ylabel(ylabel)
            if r == 0:
                ax.set_title(proto)
            ax.grid(axis="y", alpha=0.3)
    if title:
        fig.suptitle(title + " (boxes: quartiles; whiskers: p10 .. p90; dots: robots)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(s: Mapping[str, Any]) -> str:
    if s.get("median") is None:
        return "-"
    return f"{s['median']:.1f} [{s['p10']:.1f}, {s['p90']:.1f}]"


def render_report(metrics: Mapping[str, Any]) -> str:
    """``report.md``: per cell the tables across robots, the findings and the per-robot times."""
    lines = [f"# A population of robots: {metrics['robots']} robot(s)", "",
             f"Sizes: {metrics['sizes']} ({metrics['mode']}); workers: {metrics['workers']}; "
             f"wall time {metrics['wall_s']:.0f} s; {metrics['created_utc']}.", "",
             "Robot i is `robot_seed = i` (docs/population.md): its true masses and centres of mass, its "
             "sensors' per-unit errors and error magnitudes, and the seeds of its own campaign, training "
             "split and evaluation. Each number below is the median across robots with [p10, p90].", ""]
    for key, cell in metrics["cells"].items():
        lines += [f"## {cell['label']} ({cell['robots']} robots)", ""]
        lines += [f"![box plots]({metrics['figures'][key]})", ""]
        for proto, by_source in cell["protocols"].items():
            lines += [f"### {proto} [ml]", "", "| source | RMSE | bias (avg) | std | robots |", "|---|---|---|---|---|"]
            for s, st in by_source.items():
                lines.append(f"| {s} | {_fmt(st['rmse_ml'])} | {_fmt(st['avg_ml'])} | {_fmt(st['std_ml'])} | "
                             f"{st['rmse_ml']['n']} |")
            lines.append("")
        lines += ["### Offline MSE on the test trials [10^-3 N^2]", "", "| source | MSE |", "|---|---|"]
        for s, st in cell["offline"].items():
            m = st["mse_n2"]
            lines.append(f"| {s} | " + ("-" if m["median"] is None else
                                         f"{m['median'] * 1e3:.2f} [{m['p10'] * 1e3:.2f}, {m['p90'] * 1e3:.2f}]") + " |")
        lines += ["", "### The paper's findings", "", "| finding (criterion) | holds on | fraction |", "|---|---|---|"]
        for f in cell["findings"].values():
            frac = "-" if f["fraction"] is None else f"{f['fraction']:.2f}"
            lines.append(f"| {f['criterion']} | {f['holds']} of {f['decided']} | {frac} |")
        lines.append("")
    lines += ["## Robots", "", "| cell | robot | wall [s] | |", "|---|---|---|---|"]
    for r in metrics["per_robot"]:
        w = "-" if r["wall_s"] is None else f"{r['wall_s']:.0f}"
        lines.append(f"| {r['cell']} | {r['robot_seed']} | {w} | {'reused' if r['skipped'] else 'run'} |")
    return "\n".join(lines) + "\n"


__all__ = ["FINDINGS", "PROTOCOLS", "Cell", "aggregate", "check_robots", "check_study_folder", "parse_floats",
           "render_report", "run_robot", "spread", "study_robots"]
