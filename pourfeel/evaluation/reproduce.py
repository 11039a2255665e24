"""The whole paper in one call: collect, train, evaluate offline and in closed loop, report.

``reproduce(out_dir)`` runs, into one run folder::

    OUT/
      dataset/        the campaign (250 F/T-fed pours; quick: 24), resumable
      models/<kind>/  the three estimators (2000 epochs; quick: 100), reused when they exist
                      with the same training config, seed and dataset
      figures/        Fig. 3, Fig. 5, per-trial errors of each protocol, one pour's traces
      metrics.json    {"table2", "novel-locations", "novel-grasps": evaluation results,
                       "offline": {"test_trials", "scores"}, "protocol": "table2",
                       "sources": per-source summary of table2, "dataset", "training",
                       "timings_s", "mode", ...}
      config.json     the world, campaign, training and reproduction settings
      report.md       our tables next to the paper's, and what differs

Re-running with the same folder reuses the completed dataset (the campaign resumes itself) and the
trained models; the closed-loop evaluation and the figures are redone (about a minute).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pourfeel import fastexit
from pourfeel.config import flatten
from pourfeel.data import schema
from pourfeel.data.campaign import CampaignParams
from pourfeel.data.collect import collect
from pourfeel.data.dataset import Dataset
from pourfeel.errors import CheckpointError, ConfigError, DatasetError
from pourfeel.evaluation.calibration import summary as calibration_summary
from pourfeel.evaluation.protocols import BUILTIN, EXTRA, load_protocol
from pourfeel.evaluation.report import FIGURES, METRICS_FILE, REPORT_FILE, write_report
from pourfeel.evaluation.runner import (
    DEFAULT_SOURCES,
    EvaluationResult,
    check_workers,
    default_workers,
    evaluate,
    evaluation_pool,
    subset,
)
from pourfeel.outputs import atomic_write_json, check_output_dir
from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES
from pourfeel.sim.world import WorldConfig

KINDS: tuple[str, ...] = ("proprioceptive", "tactile", "multimodal")
CONFIG_FILE = "config.json"


@dataclass(frozen=True)
class ReproduceSizes:
    """How big a reproduction is.

    Attributes:
        trials: campaign trials (the paper: 250).
        epochs: training epochs per estimator (the paper: 2000).
        table2_trials: first n trials of Table II to pour (None: all 12).
        novel_trials: trials of each novel protocol, evenly spread so both locations / both grasps
            are visited (None: all 8).
    """

    trials: int = 250
    epochs: int = 2000
    table2_trials: int | None = None
    novel_trials: int | None = None

    def __post_init__(self) -> None:
        for name in ("trials", "epochs", "table2_trials", "novel_trials"):
            v = getattr(self, name)
            if v is None and name in ("table2_trials", "novel_trials"):
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"ReproduceSizes.{name} must be an integer >= 1, got {v!r}")
        if self.trials < 3:
            raise ConfigError(f"ReproduceSizes.trials = {self.trials}: training needs at least 3 trials "
                              "(train / validation / test)")


FULL = ReproduceSizes()
"""The paper's sizes."""

QUICK = ReproduceSizes(trials=24, epochs=100, table2_trials=4, novel_trials=2)
"""A pipeline check in about a minute or two on two cores."""


def sized_protocol(name: str, sz: ReproduceSizes) -> Any:
    """Built-in protocol ``name`` cut to the run's sizes: Table II's first ``table2_trials``,
    the others' ``novel_trials`` spread through them (all trials where the size is None)."""
    proto = load_protocol(name, LOCATION_NAMES, GRASP_NAMES)
    return subset(proto, sz.table2_trials) if name == "table2" else subset(proto, sz.novel_trials, spread=True)


def evaluate_protocols(models: Mapping[str, Any], names: Sequence[str], world: WorldConfig,
                       sources: Sequence[str], seed: int, progress: bool, workers: int, sz: ReproduceSizes,
                       timings: dict[str, float]) -> Iterator[tuple[str, EvaluationResult]]:
    """The built-in protocols ``names``, each cut to the run's sizes (:func:`sized_protocol`),
    poured with ``sources`` on one evaluation pool whose workers start once for all of them;
    yields ``(name, result)`` as each finishes (the pool stays open meanwhile), its wall time in
    ``timings[f"evaluate {name}"]``."""
    with evaluation_pool(world, models, workers) as pool:
        for name in names:
            proto = sized_protocol(name, sz)
            t0 = time.perf_counter()
            ev = evaluate(models, proto, world, sources, seed, progress, workers=workers, pool=pool)
            timings[f"evaluate {name}"] = time.perf_counter() - t0
            yield name, ev


def dataset_fingerprint(ds: Dataset, indices: Sequence[int] | None = None) -> str:
    """Identity of the training data: the dataset's config and the trials used (default: every
    complete one), 16 hex digits."""
    used = sorted(ds.completed_indices() if indices is None else indices)
    doc = {"identity": ds.info.identity(), "trials": used}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def arm_kinds(world: WorldConfig) -> tuple[str, ...]:
    """The estimators a reproduction trains on the world's arm: all three with BioTacs, else
    Proprioceptive only (the FR3 has no tactile fingertips)."""
    from pourfeel.sim.arms import arm_spec

    return KINDS if arm_spec(world.arm).has_tactile else ("proprioceptive",)


def _columns(kinds: Sequence[str] = KINDS) -> list[str]:
    from pourfeel.estimators.features import feature_names

    cols: list[str] = []
    for k in kinds:
        cols += [c for c in feature_names(k) if c not in cols]
    return cols + [c for c in (schema.TARGET, "ee_fz", schema.TIME) if c not in cols]


def _reusable(model_dir: Path, kind: str, cfg_json: Mapping[str, Any], seed: int, fp: str) -> Any:
    """The saved estimator if it was trained with this config, seed and dataset, else None."""
    from pourfeel.estimators.checkpoint import load_estimator
    from pourfeel.estimators.features import feature_names

    if not (model_dir / kind).is_dir():
        return None
    try:
        est = load_estimator(model_dir / kind, expect_features=feature_names(kind))
    except CheckpointError:
        return None  # unreadable or foreign: retrain over it
    info = est.info
    if info.get("train_config") == dict(cfg_json) and info.get("seed") == seed and info.get("dataset_fingerprint") == fp:
        return est
    return None


def _train_one(dataset_dir: str, kind: str, cfg_json: dict[str, Any], seed: int, fp: str,
               model_dir: str, indices: list[int]) -> dict[str, Any]:
    """Train ``kind`` from the dataset on disk and save it (a worker process's task)."""
    from pourfeel.estimators.checkpoint import save_estimator
    from pourfeel.estimators.features import feature_names
    from pourfeel.estimators.training import TrainConfig, train_estimator

    ds = Dataset.open(dataset_dir)
    arrays, tid = ds.load_arrays([*feature_names(kind), schema.TARGET], indices=indices)
    est, hist = train_estimator(kind, arrays, TrainConfig.from_json(cfg_json), seed,
                                trial_ids=tid, dataset_fingerprint=fp)
    est.info["arm"] = _data_arm(ds)  # a checkpoint says which arm's data made it
    save_estimator(est, Path(model_dir) / kind)
    return {"kind": kind, "seconds": hist.seconds}


def train_models(dataset_dir: str | Path, model_dir: str | Path, epochs: int, seed: int = 0,
                 train_config: Any = None, workers: int = 1, progress: bool = True,
                 trials: int | None = None, kinds: Sequence[str] = KINDS, hybrid: Any = None,
                 ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Train (or reuse) the estimators ``kinds`` (default all three); return ``(models,
    training summary per kind)``.

    ``trials``: use the complete campaign trials with index < ``trials`` (default: all), so a
    smaller run in a folder that holds a larger campaign trains on its own share.

    A saved estimator is reused when its recorded training config, seed and dataset fingerprint
    equal this run's. With ``workers >= 2`` the kinds train side by side in up to ``workers``
    processes, one core each (each reads the dataset itself, the slowest kinds first); the
    weights are the same as in one process.

    ``hybrid``: a :class:`~pourfeel.estimators.hybrid.HybridTrainConfig`: the hybrid source's
    correction is trained (or reused) too, last, in the same processes; it comes back as
    ``models["hybrid"]`` and ``summary["hybrid"]``
    (:func:`~pourfeel.estimators.pipeline.train_hybrid_into`'s summary).
    """
    from pourfeel.estimators.checkpoint import load_estimator, save_estimator
    from pourfeel.estimators.features import feature_names
    from pourfeel.estimators.hybrid import load_hybrid
    from pourfeel.estimators.pipeline import train_hybrid_into
    from pourfeel.estimators.training import TrainConfig, train_estimator

    ds = Dataset.open(dataset_dir)
    # a bad trial file would silently shrink the campaign and move the trial split: refuse it
    broken = [b for b in ds.bad_trials() if trials is None or b.index < trials]
    if broken:
        first = broken[0]
        raise DatasetError(f"{len(broken)} bad trial file(s) in {ds.root} (first: {first.file}: {first.reason}); "
                           "re-run them with `pourfeel collect` on the same folder and options (the bad files "
                           "are kept in quarantine/), then train")
    indices = [i for i in ds.completed_indices() if trials is None or i < trials]
    if len(indices) < 3:
        raise DatasetError(f"only {len(indices)} complete campaign trials in {ds.root}; training needs at "
                           "least 3 (train / validation / test; see the dataset's index for failures)")
    fp = dataset_fingerprint(ds, indices)
    cfg = train_config or TrainConfig(epochs=epochs)
    cfg_json = cfg.to_json()
    mdir = Path(model_dir)
    models: dict[str, Any] = {}
    reused: set[str] = set()
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ConfigError(f"unknown estimator(s) {bad or list(kinds)}; valid estimators are {list(KINDS)}")
    for kind in kinds:
        est = _reusable(mdir, kind, cfg_json, seed, fp)
        if est is not None:
            models[kind] = est
            reused.add(kind)
    todo = [k for k in kinds if k not in models]
    # The compiled step runs on one core (the next epoch's permutation is drawn on a thread that
    # is idle nearly all the time), so trainers side by side finish sooner than one after the
    # other, though each runs slower beside another (on the 2 cores here up to ~1.5x its time alone
    # on a full campaign; the 8-robot study's training per robot went from 108-150 s to 91-129 s).
    jobs = len(todo) + (hybrid is not None)
    parallel = min(workers, jobs) if todo else 0
    hybrid_summary = None
    if parallel >= 2:
        ctx = multiprocessing.get_context("spawn")
        names = [*todo, *(["hybrid"] if hybrid is not None else [])]
        prog, task = _bar(progress, f"training {', '.join(names)}", jobs)
        try:
            with ProcessPoolExecutor(parallel, mp_context=ctx, initializer=fastexit.register) as pool:
                # the slowest (tactile kinds) first and the short hybrid last, so the tail is short
                order = sorted(todo, key=lambda k: -len(feature_names(k)))
                futs = [pool.submit(_train_one, str(ds.root), k, cfg_json, seed, fp, str(mdir), indices)
                        for k in order]
                if hybrid is not None:
                    futs.append(pool.submit(train_hybrid_into, str(ds.root), str(mdir), seed, hybrid))
                for f in futs:
                    f.result()
                    if prog is not None:
                        prog.update(task, advance=1)
                if hybrid is not None:
                    hybrid_summary = futs[-1].result()
        finally:
            if prog is not None:
                prog.stop()
        for k in todo:
            models[k] = load_estimator(mdir / k, expect_features=feature_names(k))
    elif todo:
        arrays, tid = ds.load_arrays(_columns(kinds), indices=indices)
        for kind in todo:
            prog, task = _bar(progress, f"training {kind}", cfg.epochs)

            def on_epoch(p: Any, prog: Any = prog, task: Any = task) -> None:
                if prog is not None:
                    prog.update(task, completed=p.epoch)

            try:
                est, _ = train_estimator(kind, arrays, cfg, seed, on_epoch, trial_ids=tid,
                                         dataset_fingerprint=fp)
            finally:
                if prog is not None:
                    prog.stop()
            est.info["arm"] = _data_arm(ds)  # a checkpoint says which arm's data made it
            save_estimator(est, mdir / kind)
            models[kind] = est
    summary = {k: {**{key: models[k].info.get(key) for key in
                      ("best_epoch", "val_loss_n2", "final_train_loss_n2", "rows", "dropped_rows",
                       "train_seconds", "seed", "dataset_fingerprint", "train_config")},
                   "reused": k in reused} for k in kinds}
    if hybrid is not None:
        summary["hybrid"] = hybrid_summary or train_hybrid_into(ds.root, mdir, seed, hybrid)
        models["hybrid"] = load_hybrid(mdir / "hybrid")
    return models, summary


def _data_arm(ds: Dataset) -> str:
    """The arm a dataset was collected on (older datasets: gen3)."""
    world = ds.info.config.get("world") or {}
    return str(world.get("arm.name", "gen3")) if isinstance(world, Mapping) else "gen3"


def _bar(enabled: bool, description: str, total: int) -> tuple[Any, Any]:
    if not enabled:
        return None, None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    task = prog.add_task(description, total=total)
    prog.start()
    return prog, task


def offline_evaluation(ds: Dataset, models: Mapping[str, Any]) -> dict[str, Any]:
    """Offline MSE of every estimator and Analytical Fz on the recorded test trials.

    Returns ``{"test_trials": [...], "scores": {name: OfflineScore JSON}}``.
    """
    from pourfeel.estimators.metrics import offline_metrics, recorded_test_ids

    test = list(recorded_test_ids(models))
    arrays, tid = ds.load_arrays(_columns(tuple(k for k in KINDS if k in models)), indices=[int(t) for t in test])
    scores = offline_metrics(models, arrays, trial_ids=tid, test_ids=test)
    return {"test_trials": test, "scores": {k: v.to_json() for k, v in scores.items()}}


def _write_json(path: Path, doc: Any) -> None:
    atomic_write_json(path, doc)


def check_run_folder(out_dir: str | Path, option: str | None = None) -> Path:
    """Check, before any work, that ``out_dir`` can hold a run: a folder (or a place one can be
    made) that takes new files, with no file where ``dataset/``, ``models/`` or ``figures/`` go
    and no folder where ``metrics.json``, ``config.json``, ``report.md`` or a figure go.

    Raises:
        OutputError: what is in the way, or that the place is not writable.
    """
    root = check_output_dir(out_dir, option=option, files=(METRICS_FILE, CONFIG_FILE, REPORT_FILE),
                            folders=("dataset", "models", "figures"))
    if (root / "figures").is_dir():
        check_output_dir(root / "figures", option=option,
                         files=[Path(rel).name for rel, _ in FIGURES.values()])
    return root


def reproduce(
    out_dir: str | Path = "runs/reproduce",
    quick: bool = False,
    world: WorldConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    *,
    sizes: ReproduceSizes | None = None,
    seed: int = 0,
    sources: Sequence[str] = DEFAULT_SOURCES,
    train_config: Any = None,
    ray: Any = None,
) -> dict[str, Any]:
    """Collect, train, evaluate and report, into ``out_dir`` (see the module docstring).

    Args:
        out_dir: the run folder (created; re-running resumes it).
        quick: the :data:`QUICK` sizes instead of the paper's (:data:`FULL`).
        world: the simulated cell (default world if None).
        workers: processes for collection, training and evaluation, 1 ..
            :func:`~pourfeel.evaluation.runner.max_workers` (default: the usable cores).
        progress: Rich progress bars.
        sizes: explicit sizes (override ``quick``).
        seed: one seed for the campaign, the training split / weights and the evaluation.
        sources: feedback sources of the closed-loop evaluation.
        train_config: a :class:`~pourfeel.estimators.training.TrainConfig` (default: the
            paper's regime with ``sizes.epochs``).
        ray: a :class:`~pourfeel.data.cluster.RayTarget`: the campaign runs on Ray (the same
            trial files); training and evaluation stay in local processes.

    Raises:
        OutputError: ``out_dir`` cannot hold a run (checked before any work).
        ConfigError: ``workers`` or ``sources`` out of range.

    Returns:
        The ``metrics.json`` document, plus ``"elapsed_s"`` (wall time [s]) and ``"paths"``
        (out_dir, report, metrics, config, dataset, models, figures).
    """
    from pourfeel.evaluation import figures as F
    from pourfeel.pour import closed_loop_pour

    t_all = time.perf_counter()
    sz = sizes or (QUICK if quick else FULL)
    world = world or WorldConfig()
    n_workers = default_workers() if workers is None else check_workers(workers)
    for name in sources:
        if name not in DEFAULT_SOURCES:
            raise ConfigError(f"unknown feedback source {name!r}; valid sources are {list(DEFAULT_SOURCES)}")
    from pourfeel.pour import check_feedback_for_arm, feedbacks_for

    if tuple(sources) == DEFAULT_SOURCES:  # the default: every source the world's arm can use
        sources = tuple(s for s in DEFAULT_SOURCES if s in feedbacks_for(world))
    for name in sources:
        check_feedback_for_arm(name, world)
    kinds = arm_kinds(world)
    root = check_run_folder(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    (root / "figures").mkdir(exist_ok=True)
    timings: dict[str, float] = {}
    campaign = CampaignParams(trials=sz.trials, seed=seed)

    # 1. the campaign (resumes itself)
    t0 = time.perf_counter()
    report = (collect(root / "dataset", campaign, world, progress=progress, ray=ray) if ray is not None
              else collect(root / "dataset", campaign, world, workers=n_workers, progress=progress))
    timings["collect"] = time.perf_counter() - t0
    ds = Dataset.open(root / "dataset")

    # 2. the three estimators (reused when unchanged)
    t0 = time.perf_counter()
    # the hybrid source (beyond the paper) trains in the same processes, in the others' slack
    models, training = train_models(ds.root, root / "models", sz.epochs, seed, train_config,
                                    workers=n_workers, progress=progress, trials=sz.trials, kinds=kinds,
                                    hybrid=_hybrid_config(sz))
    beyond_models = {"hybrid": models.pop("hybrid")}
    hybrid_training = {"hybrid": training.pop("hybrid")}
    timings["train"] = time.perf_counter() - t0
    cfg_json = training[kinds[0]]["train_config"]

    # 3. offline accuracy on the test trials, and Fig. 3 from the first of them
    t0 = time.perf_counter()
    offline = offline_evaluation(ds, models)
    timings["offline"] = time.perf_counter() - t0
    figs: dict[str, str] = {}
    fig_info: dict[str, Any] = {}
    t_fig = time.perf_counter()
    fig_info["fig3_trial"], fig_info["fig3_mse_n2"] = F.plot_dataset_trial(
        ds, models, root / FIGURES["fig3"][0], offline["test_trials"][0])
    figs["fig3"] = FIGURES["fig3"][0]
    timings["figures"] = time.perf_counter() - t_fig

    # 4. closed loop on the paper's protocols
    evals: dict[str, EvaluationResult] = {}
    for name, ev in evaluate_protocols(models, BUILTIN, world, sources, seed, progress, n_workers, sz, timings):
        evals[name] = ev
        t_fig = time.perf_counter()
        key = f"errors_{name}"
        F.plot_trial_errors(ev, root / FIGURES[key][0])
        figs[key] = FIGURES[key][0]
        timings["figures"] += time.perf_counter() - t_fig

    # 5. beyond the paper: the hybrid source, and the paper's controller next to the new one
    te = time.perf_counter()
    beyond = beyond_the_paper({**models, **beyond_models}, world, evals, sz, seed, progress, n_workers)
    beyond["training"] = hybrid_training
    timings["beyond the paper"] = time.perf_counter() - te

    # 6. Fig. 5 and one pour's traces
    t_fig = time.perf_counter()
    if "tactile" in kinds:  # Fig. 5 is the BioTacs' signals: only on an arm that has them
        fig_info["fig5_electrodes"] = F.plot_tactile_variability(root / FIGURES["fig5"][0], world, seed=seed)
        figs["fig5"] = FIGURES["fig5"][0]
    first = load_protocol("table2").trials[0]
    fb = "proprioceptive" if "proprioceptive" in models else "analytical-fz"
    pour = closed_loop_pour(world, source_ml=first.source_ml, target_ml=first.target_ml,
                            speed_mlps=first.speed_mlps, feedback=fb, models=models, seed=seed, record=True)
    F.plot_pour(pour, root / FIGURES["pour"][0])
    figs["pour"] = FIGURES["pour"][0]
    fig_info["pour"] = {"trial": first.name, "feedback": fb, **pour.to_json()}
    timings["figures"] += time.perf_counter() - t_fig
    timings["total"] = time.perf_counter() - t_all

    t2 = evals["table2"]
    metrics: dict[str, Any] = {
        "arm": world.arm.name,
        "protocol": "table2",
        "sources": t2.summary(),
        **{name: ev.to_json() for name, ev in evals.items()},
        "offline": offline,
        "calibration": calibration_summary(world, offline.get("scores")),
        "beyond": beyond,
        "dataset": {**ds.summary(), "trials_used": sum(i < sz.trials for i in ds.completed_indices()),
                    "campaign_report": report.to_dict()},
        "training": training,
        "timings_s": timings,
        "figures_info": fig_info,
        "mode": "full" if sz == FULL else ("quick" if sz == QUICK else "custom"),
        "sizes": dataclasses.asdict(sz),
        "seed": seed,
        "workers": n_workers,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    config = {
        "world": flatten(world),
        "campaign": dataclasses.asdict(campaign),
        "training": cfg_json,
        "reproduce": {**dataclasses.asdict(sz), "seed": seed, "sources": list(sources), "workers": n_workers},
    }
    _write_json(root / METRICS_FILE, metrics)
    _write_json(root / CONFIG_FILE, config)
    rep = write_report(root, metrics, figs)
    metrics["elapsed_s"] = timings["total"]
    metrics["paths"] = {
        "out_dir": str(root), "report": str(rep), "metrics": str(root / METRICS_FILE),
        "config": str(root / CONFIG_FILE), "dataset": str(root / "dataset"), "models": str(root / "models"),
        "figures": {k: str(root / v) for k, v in figs.items()},
    }
    return metrics


def _hybrid_config(sz: ReproduceSizes) -> Any:
    """The training config of the hybrid source (Analytical Fz plus a learned correction,
    :mod:`pourfeel.estimators.hybrid`; not part of the paper's tables) for a run of sizes ``sz``."""
    from pourfeel.estimators.hybrid import HybridTrainConfig

    # the paper's regime is 2000 epochs; the hybrid's own is 40: a smaller run scales it the same way
    return HybridTrainConfig(epochs=max(2, round(HybridTrainConfig().epochs * min(sz.epochs, FULL.epochs) / FULL.epochs)))


BEYOND_APPROACH = "fast"
"""The approach of the "Beyond the paper" section's new controller (every source)."""

BEYOND_STOP: dict[str, str] = {"ft": "predictive", "analytical-fz": "predictive", "proprioceptive": "predictive",
                               "hybrid": "paper"}
"""Its stop rule per source: the one that ended campaign-style pours (campaign seed 777, none of the
protocols' trials) closer to their targets, with the fast approach (``python
benchmarks/bench_beyond.py --calibrate --models DIR``). RMSE [ml], paper's stop / predictive: F/T
10.1 / 2.3, Analytical Fz 13.1 / 5.1, Proprioceptive 4.4 / 4.3, hybrid 2.8 / 12.1. The readings of
the plate and of Analytical Fz lag the water that has left; the hybrid estimate, trained on the
plate a fall time later with the rate of Analytical Fz and the wrist's speed among its inputs,
already counts what is about to land, and a prediction on top stops it early."""

BEYOND_SOURCES: tuple[str, ...] = ("ft", "analytical-fz", "proprioceptive", "hybrid")
"""Sources compared with both controllers (those the run has: a learned one needs its model)."""


def beyond_the_paper(models: Mapping[str, Any], world: WorldConfig, paper_evals: Mapping[str, EvaluationResult],
                     sz: ReproduceSizes, seed: int, progress: bool, workers: int) -> dict[str, Any]:
    """Every protocol (the paper's three and ``user``) poured with the paper's controller and with
    the fast approach and each source's :data:`BEYOND_STOP`; the paper's tables are untouched (their pours are reused for the
    paper's column where the same source ran them).

    Returns ``{"controller": {"paper": ..., "new": ...}, "sources": [...], "protocols": {name:
    {"paper": evaluation JSON, "new": evaluation JSON}}}``; every trial carries ``error_ml`` and
    ``duration_s`` (tilt start to upright).
    """
    from pourfeel.pour import LEARNED, feedbacks_for

    usable = feedbacks_for(world)
    srcs = [s for s in BEYOND_SOURCES if s in usable and (s not in LEARNED or s in models)]
    stops = {s: BEYOND_STOP.get(s, "predictive") for s in srcs}
    out: dict[str, Any] = {"controller": {"paper": {"stop": "paper", "approach": "paper"},
                                          "new": {"approach": BEYOND_APPROACH, "stop": stops}},
                           "sources": srcs, "protocols": {}}
    used = {k: models[k] for k in models if k in srcs}  # the learned sources of this section
    with evaluation_pool(world, used, workers) as pool:  # its workers start once for every call below
        for name in (*BUILTIN, *EXTRA):
            out["protocols"][name] = _beyond_protocol(name, used, world, paper_evals, srcs, stops, sz, seed,
                                                      progress, workers, pool)
    return out


def _beyond_protocol(name: str, models: Mapping[str, Any], world: WorldConfig,
                     paper_evals: Mapping[str, EvaluationResult], srcs: Sequence[str], stops: Mapping[str, str],
                     sz: ReproduceSizes, seed: int, progress: bool, workers: int, pool: Any) -> dict[str, Any]:
    """One protocol of :func:`beyond_the_paper`: ``{"paper": ..., "new": ...}``."""
    from pourfeel.control.controller import ControllerParams

    proto = sized_protocol(name, sz)
    done = paper_evals.get(name)
    reuse = [s for s in srcs if done is not None and s in done.sources]
    todo = [s for s in srcs if s not in reuse]
    paper = evaluate(models, proto, world, todo, seed, progress, workers=workers, pool=pool) if todo else None
    by_source = {s: (done.sources[s] if s in reuse else paper.sources[s]) for s in srcs  # type: ignore[union-attr]
                 if s in reuse or (paper is not None and s in paper.sources)}
    paper_res = EvaluationResult(proto.name, by_source, trial_names=tuple(t.name for t in proto.trials),
                                 seed=seed, wall_s=(paper.wall_s if paper else 0.0), workers=workers)
    parts: dict[str, Any] = {}
    wall = 0.0
    for rule in dict.fromkeys(stops.values()):
        group = [s for s in srcs if stops[s] == rule]
        ev = evaluate(models, proto, world, group, seed, progress, workers=workers, pool=pool,
                      controller=ControllerParams(stop=rule, approach=BEYOND_APPROACH))
        parts.update(ev.sources)
        wall += ev.wall_s
    new = EvaluationResult(proto.name, {s: parts[s] for s in srcs if s in parts},
                           trial_names=tuple(t.name for t in proto.trials), seed=seed, wall_s=wall,
                           workers=workers, stop="per source", approach=BEYOND_APPROACH)
    return {"paper": paper_res.to_json(), "new": new.to_json()}
