"""Closed-loop evaluation: every trial of a protocol poured with every feedback source.

This is the paper's second evaluation (Tables I and III): the controller is fed by one poured-
weight source at a time (Analytical Fz, the three learned estimators, and the receiver's F/T
plate as a reference row the paper does not have), and accuracy is the receiver's content weighed
after the pour minus the target, ``error_ml`` of :class:`~pourfeel.pour.PourResult` (positive:
poured too much).

Trial ``i`` of a protocol runs with a seed derived from ``(seed, i)`` only, the same for every
source, so all sources see the same grasp perturbation and sensor noise: the rows of a table
differ by their feedback alone. Pours are independent, so they may run in a process pool; the
results do not depend on the worker count (wall times aside).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import multiprocessing
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pourfeel import fastexit
from pourfeel.control.controller import ControllerParams
from pourfeel.errors import ConfigError, PourfeelError
from pourfeel.evaluation.protocols import Protocol, ProtocolTrial, load_protocol
from pourfeel.pour import FEEDBACKS, LEARNED, closed_loop_pour
from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES
from pourfeel.sim.world import WorldConfig

DEFAULT_SOURCES: tuple[str, ...] = ("analytical-fz", "tactile", "proprioceptive", "multimodal", "ft")
"""The paper's four rows, then the F/T-fed reference row."""

_SEED_TAG = 0xE7A1
"""Keeps evaluation seeds apart from the campaign's ``SeedSequence([seed, i])`` streams."""


WORKERS_PER_CORE = 4
"""At most this many worker processes per usable core: each imports the simulator (and torch
for learned sources), so thousands of them would exhaust memory long before they help."""

SEED_MAX = 2**63 - 1
"""Largest seed any command takes (seeds are 0 .. 2**63 - 1)."""


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells, else the CPU count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def default_workers() -> int:
    """Worker processes when none is asked for: one per usable core."""
    return usable_cores()


def max_workers() -> int:
    """The largest worker count accepted: :data:`WORKERS_PER_CORE` per usable core."""
    return WORKERS_PER_CORE * usable_cores()


def check_workers(workers: Any, option: str = "workers") -> int:
    """``workers`` if it is an integer in 1 .. :func:`max_workers`, else a ConfigError that
    names ``option`` and the valid range."""
    hi = max_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= hi:
        raise ConfigError(f"{option} {workers!r} is out of range; valid range is 1 .. {hi} "
                          f"({WORKERS_PER_CORE} per usable core, {usable_cores()} here)")
    return workers


def trial_seed(seed: int, index: int) -> int:
    """The simulator seed of protocol trial ``index`` under evaluation ``seed`` (0 <= s < 2**63)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise ConfigError(f"evaluation seed = {seed!r} is out of range; valid range is 0 .. 2**63 - 1")
    state = np.random.SeedSequence([_SEED_TAG, seed, index]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class TrialOutcome:
    """One pour of the evaluation.

    Attributes:
        name: the protocol trial's name.
        index: its position in the protocol (0-based).
        error_ml: poured - target, the receiver weighed after the pour [ml]; None if the pour
            could not run (see ``detail``).
        all_poured: the source ended (nearly) empty: the paper's ``*``.
        outcome: the controller's outcome (``target_reached``, ``source_empty``, ...) or
            ``"error"`` when the pour raised.
        spilled_ml: liquid that missed the receiver [ml].
        poured_ml, target_ml, source_ml: volumes [ml].
        duration_s: controller time from the tilt to done [s].
        wall_s: wall-clock time of the pour [s] (the only field that varies between runs).
        seed: the simulator seed used.
        detail: the controller's or the error's message.
    """

    name: str
    index: int
    error_ml: float | None
    all_poured: bool
    outcome: str
    spilled_ml: float
    poured_ml: float | None
    target_ml: float
    source_ml: float
    duration_s: float | None
    wall_s: float
    seed: int
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k in ("error_ml", "spilled_ml", "poured_ml", "duration_s", "wall_s"):
            d[k] = _finite(d[k])
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> TrialOutcome:
        return cls(
            name=str(d["name"]), index=int(d.get("index", 0)), error_ml=_finite(d.get("error_ml")),
            all_poured=bool(d.get("all_poured", False)), outcome=str(d.get("outcome", "")),
            spilled_ml=float(d.get("spilled_ml") or 0.0), poured_ml=_finite(d.get("poured_ml")),
            target_ml=float(d.get("target_ml", math.nan)), source_ml=float(d.get("source_ml", math.nan)),
            duration_s=_finite(d.get("duration_s")), wall_s=float(d.get("wall_s") or 0.0),
            seed=int(d.get("seed", 0)), detail=str(d.get("detail", "")),
        )


@dataclass(frozen=True)
class SourceResult:
    """Every trial of the protocol with one feedback source, and its summary [ml].

    ``avg_ml`` (bias), ``rmse_ml`` and ``std_ml`` (sample std, ddof = 1, as the paper) are over
    the trials that ran; None where there are too few of them.
    """

    source: str
    trials: tuple[TrialOutcome, ...]

    @property
    def errors_ml(self) -> np.ndarray:
        """Errors of the trials that ran [ml], shape (n,)."""
        return np.array([t.error_ml for t in self.trials if t.error_ml is not None], dtype=float)

    @property
    def avg_ml(self) -> float | None:
        e = self.errors_ml
        return float(e.mean()) if e.size else None

    @property
    def rmse_ml(self) -> float | None:
        e = self.errors_ml
        return float(np.sqrt(np.mean(e**2))) if e.size else None

    @property
    def std_ml(self) -> float | None:
        e = self.errors_ml
        return float(e.std(ddof=1)) if e.size >= 2 else None

    @property
    def n_all_poured(self) -> int:
        return sum(t.all_poured for t in self.trials)

    @property
    def n_failed(self) -> int:
        """Trials that could not run (error_ml is None)."""
        return sum(t.error_ml is None for t in self.trials)

    def summary(self) -> dict[str, Any]:
        """The summary numbers only (no per-trial list)."""
        return {
            "avg_ml": self.avg_ml,
            "rmse_ml": self.rmse_ml,
            "std_ml": self.std_ml,
            "n": len(self.trials) - self.n_failed,
            "all_poured": self.n_all_poured,
            "spilled_ml": float(sum(t.spilled_ml for t in self.trials)),
            "failed": self.n_failed,
        }

    def to_json(self) -> dict[str, Any]:
        return {"trials": [t.to_json() for t in self.trials], **self.summary()}


@dataclass(frozen=True)
class EvaluationResult:
    """A protocol evaluated with several feedback sources.

    Attributes:
        protocol: the protocol's name.
        sources: source -> its result, in the order evaluated.
        skipped: source -> why it was not evaluated (e.g. no trained model).
        trial_names: the protocol's trial names, in order.
        seed: the evaluation seed.
        wall_s: wall-clock time of the evaluation [s].
        workers: processes used.
        stop, approach: the controller's stop rule and approach (``paper`` for the paper's).
    """

    protocol: str
    sources: dict[str, SourceResult]
    skipped: dict[str, str] = field(default_factory=dict)
    trial_names: tuple[str, ...] = ()
    seed: int = 0
    wall_s: float = 0.0
    workers: int = 1
    stop: str = "paper"
    approach: str = "paper"

    def to_json(self) -> dict[str, Any]:
        """The ``metrics.json`` layout: ``{"protocol", "sources": {source: {"trials", "avg_ml",
        "rmse_ml", "std_ml", ...}}, "skipped", ...}``."""
        return {
            "protocol": self.protocol,
            "sources": {s: r.to_json() for s, r in self.sources.items()},
            "skipped": dict(self.skipped),
            "trial_names": list(self.trial_names),
            "seed": self.seed,
            "wall_s": self.wall_s,
            "workers": self.workers,
            "stop": self.stop,
            "approach": self.approach,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> EvaluationResult:
        """Rebuild from :meth:`to_json` output (e.g. one protocol of a ``metrics.json``)."""
        if not isinstance(d, Mapping) or "sources" not in d:
            raise ConfigError("an evaluation result needs a 'sources' mapping (the metrics.json layout)")
        sources = {
            s: SourceResult(s, tuple(TrialOutcome.from_json(t) for t in r.get("trials", ())))
            for s, r in d["sources"].items()
        }
        names = tuple(d.get("trial_names") or ())
        if not names and sources:
            names = tuple(t.name for t in next(iter(sources.values())).trials)
        return cls(str(d.get("protocol", "")), sources, dict(d.get("skipped") or {}), names,
                   int(d.get("seed", 0)), float(d.get("wall_s") or 0.0), int(d.get("workers", 1)),
                   str(d.get("stop", "paper")), str(d.get("approach", "paper")))

    def summary(self) -> dict[str, dict[str, Any]]:
        """source -> summary numbers (no per-trial list)."""
        return {s: r.summary() for s, r in self.sources.items()}


# ------------------------------------------------------------------------------ running pours


def trial_grasp(trial: ProtocolTrial, world: WorldConfig) -> Any:
    """What ``closed_loop_pour`` takes as ``grasp`` for this trial: a name or a GraspParams."""
    if trial.grasp is not None:
        return trial.grasp
    trained = world.cell.grasps.trained
    return dataclasses.replace(trained, height=trained.height + trial.grasp_height_mm / 1000.0,
                               offset=trained.offset + trial.grasp_offset_mm / 1000.0)


def check_trial_grasps(protocol: Protocol, world: WorldConfig) -> None:
    """Refuse, before any pour, a trial whose ``grasp_height_mm`` / ``grasp_offset_mm`` puts the
    grasp off this world's cup (the protocol's own range does not know the cup)."""
    from pourfeel.sim.scene import check_grasp, grasp_height_limits

    trained = world.cell.grasps.trained
    cup = world.cell.cup
    lo_mm, hi_mm = ((h - trained.height) * 1e3 for h in grasp_height_limits(world.cell))
    for i, trial in enumerate(protocol.trials):
        if trial.grasp is not None:
            continue
        where = f"{protocol.name} trial[{i}] {trial.name!r}"
        if not lo_mm - 1e-9 <= trial.grasp_height_mm <= hi_mm + 1e-9:
            raise ConfigError(f"{where}: grasp_height_mm = {trial.grasp_height_mm:g} puts the grasp "
                              f"{(trained.height * 1e3 + trial.grasp_height_mm):g} mm up a cup "
                              f"{cup.inner_height * 1e3:g} mm deep, off the cup or too low for the tilt; valid for "
                              f"this cup and pour pose: [{lo_mm:.1f}, {hi_mm:.1f}] mm (from the trained grasp at {trained.height * 1e3:g} mm)")
        if world.arm.name == "gen3":  # the fingertip and palm checks are the Gen3 gripper's
            try:
                check_grasp(world.cell, trial_grasp(trial, world), what="grasp")
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None


def trial_location(trial: ProtocolTrial) -> str | tuple[float, float]:
    """What ``closed_loop_pour`` takes as ``location``: a name or the receiver's (x, y) [m]."""
    if trial.receiver_xy_m is not None:
        return trial.receiver_xy_m
    return trial.location or "trained"


def run_trial(trial: ProtocolTrial, index: int, source: str, world: WorldConfig,
              models: Mapping[str, Any] | None, seed: int,
              controller: ControllerParams | None = None, live: Any = None) -> TrialOutcome:
    """One closed-loop pour of ``trial`` fed by ``source``; a refused or failing pour is recorded
    (error_ml None, outcome ``"error"``) rather than raised, so one bad trial keeps the table.
    ``live``: a :class:`~pourfeel.live.LiveTarget` the pour is streamed to (its own recording)."""
    t0 = time.perf_counter()
    s = trial_seed(seed, index)
    opened = (live.open(f"{trial.name} ({source})", f"{index:03d}_{trial.name}_{source}") if live is not None
              else contextlib.nullcontext(None))
    try:
        with opened as view:
            res = closed_loop_pour(
                world, source_ml=trial.source_ml, target_ml=trial.target_ml, speed_mlps=trial.speed_mlps,
                feedback=source, models=dict(models) if models else None, location=trial_location(trial),
                grasp=trial_grasp(trial, world), seed=s, controller=controller, view=view,
            )
    except PourfeelError as exc:
        return TrialOutcome(trial.name, index, None, False, "error", 0.0, None, trial.target_ml,
                            trial.source_ml, None, time.perf_counter() - t0, s,
                            f"{type(exc).__name__}: {exc}")
    return TrialOutcome(
        name=trial.name, index=index, error_ml=_finite(res.error_ml), all_poured=bool(res.all_poured),
        outcome=res.outcome, spilled_ml=float(res.spilled_ml), poured_ml=_finite(res.poured_ml),
        target_ml=trial.target_ml, source_ml=trial.source_ml, duration_s=_finite(res.duration_s),
        wall_s=time.perf_counter() - t0, seed=s, detail=res.detail,
    )


# worker-process state, set once per worker by the pool initialiser (models can be large-ish)
_W: dict[str, Any] = {}


def _init_worker(world: WorldConfig, models: Mapping[str, Any] | None, live: Any) -> None:
    fastexit.register()
    _W.update(world=world, models=models, live=live)


def _pool_task(trial: ProtocolTrial, index: int, source: str, seed: int,
               controller: ControllerParams | None) -> tuple[str, TrialOutcome]:
    return source, run_trial(trial, index, source, _W["world"], _W["models"], seed, controller, _W["live"])


class EvaluationPool:
    """Worker processes kept for several :func:`evaluate` calls on one world and one set of models.

    A pool's workers start once (each imports the simulator and torch and receives the models),
    where every :func:`evaluate` call would otherwise start its own: the reproduction makes
    about twenty such calls. The seed and the controller travel with each pour, so a call on the
    pool gives the same results as one without it. Make one with :func:`evaluation_pool`.
    """

    def __init__(self, executor: ProcessPoolExecutor, world: WorldConfig,
                 models: Mapping[str, Any] | None, workers: int):
        self.executor, self.world, self.workers = executor, world, workers
        self.models: dict[str, Any] = dict(models or {})

    def check(self, world: WorldConfig, used: Mapping[str, Any] | None) -> None:
        """Raise ValueError unless this pool's workers hold ``world`` and the models ``used``."""
        if world is not self.world and world != self.world:
            raise ValueError("the evaluation pool was started for another world")
        for kind, est in (used or {}).items():
            if self.models.get(kind) is not est:
                raise ValueError(f"the evaluation pool's workers do not hold this {kind} estimator")


@contextlib.contextmanager
def evaluation_pool(world: WorldConfig | None, models: Mapping[str, Any] | None, workers: int,
                    live: Any = None):
    """An :class:`EvaluationPool` of ``workers`` processes for ``world`` (default world if None)
    and ``models`` (every pour streamed to ``live`` too, when given), closed on exit; ``None``
    for one worker (:func:`evaluate` then pours in this process)."""
    check_workers(workers)
    if workers == 1:
        yield None
        return
    world = world or WorldConfig()
    # spawn: safe next to threads (Rich's refresh thread, BLAS pools) that fork can deadlock on
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(world, dict(models) if models else None, live)) as ex:
        yield EvaluationPool(ex, world, models, workers)


def _check_sources(sources: Sequence[str]) -> tuple[str, ...]:
    if isinstance(sources, str):
        sources = (sources,)
    out = tuple(sources)
    bad = [s for s in out if s not in FEEDBACKS]
    if bad:
        raise ConfigError(f"unknown feedback source(s) {bad}; valid sources are {list(FEEDBACKS)}")
    if len(set(out)) != len(out):
        raise ConfigError(f"feedback sources repeat: {list(out)}")
    if not out:
        raise ConfigError(f"no feedback source given; valid sources are {list(FEEDBACKS)}")
    return out


def evaluate(
    models: Mapping[str, Any] | None,
    protocol: Protocol | str,
    world: WorldConfig | None = None,
    sources: Sequence[str] = DEFAULT_SOURCES,
    seed: int = 0,
    progress: bool = True,
    workers: int = 1,
    trial_runner: Any = None,
    controller: ControllerParams | None = None,
    live: Any = None,
    pool: EvaluationPool | None = None,
) -> EvaluationResult:
    """Pour every trial of ``protocol`` with every feedback source in ``sources``.

    Args:
        models: trained estimators keyed by kind (:func:`pourfeel.pour.load_models_dir`); a
            learned source whose model is missing is skipped with a note in ``skipped``.
        protocol: a :class:`Protocol`, a built-in protocol name or a protocol file.
        world: the simulated cell (default world if None).
        sources: feedback sources, among :data:`pourfeel.pour.FEEDBACKS`.
        seed: evaluation seed; trial ``i`` uses :func:`trial_seed(seed, i) <trial_seed>` with
            every source.
        progress: show a Rich progress bar over the pours.
        workers: processes, 1 .. :func:`max_workers` (1: in this process). Results are the same
            for any count.
        trial_runner: replaces :func:`run_trial` (same arguments, returns a
            :class:`TrialOutcome`), e.g. a pour on a real arm weighed by a scale
            (:mod:`pourfeel.hardware.trials`); it runs in this process, one pour at a time,
            and is built with the controller settings it pours with.
        controller: the pour controller's settings (default the paper's: ``stop`` and
            ``approach`` ``paper``); e.g. ``ControllerParams(stop="predictive", approach="fast")``.
        live: a :class:`~pourfeel.live.LiveTarget`: every simulated pour is streamed there too,
            each in its own recording (from the worker process that pours it).
        pool: an :class:`EvaluationPool` for this world and these models, whose workers pour
            instead of a pool started for this call (``workers`` is then the pool's); not
            with ``trial_runner`` or ``live``, which keep their own way of pouring.

    Returns:
        An :class:`EvaluationResult`; ``.to_json()`` is the ``metrics.json`` layout.
    """
    check_workers(workers)
    srcs = _check_sources(sources)
    if isinstance(protocol, str) or isinstance(protocol, os.PathLike):
        protocol = load_protocol(protocol, LOCATION_NAMES, GRASP_NAMES)
    world = world or WorldConfig()
    trial_seed(seed, 0)  # validates the seed before anything runs
    check_trial_grasps(protocol, world)
    skipped: dict[str, str] = {}
    run_srcs: list[str] = []
    for s in srcs:
        if s in LEARNED and (not models or s not in models):
            have = sorted(models) if models else []
            skipped[s] = (f"no trained {s} estimator (models given: {have or 'none'}); "
                          f"train one with `pourfeel train` and pass its models folder")
        else:
            run_srcs.append(s)
    # only the models actually used travel to the workers
    used = {k: models[k] for k in (models or {}) if k in run_srcs} or None  # reads only these
    tasks = [(t, i, s) for i, t in enumerate(protocol.trials) for s in run_srcs]
    results: dict[str, dict[int, TrialOutcome]] = {s: {} for s in run_srcs}
    if pool is not None:
        if trial_runner is not None or live is not None:
            raise ValueError("an evaluation pool pours simulated trials only: not with trial_runner or live")
        pool.check(world, used)
        workers = pool.workers
    t0 = time.perf_counter()
    n_workers = 1 if trial_runner is not None else max(1, min(workers, len(tasks)))
    one = trial_runner or functools.partial(run_trial, controller=controller, live=live)
    prog = task_id = None
    if progress and tasks:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), transient=False)
        task_id = prog.add_task(f"evaluating {protocol.name}", total=len(tasks))
        prog.start()
    try:
        if n_workers == 1:
            for t, i, s in tasks:
                results[s][i] = one(t, i, s, world, used, seed)
                if prog is not None:
                    prog.update(task_id, advance=1)
        else:
            with contextlib.ExitStack() as stack:
                if pool is None:  # workers of this call's own
                    pool = stack.enter_context(evaluation_pool(world, used, n_workers, live))
                futs = [pool.executor.submit(_pool_task, t, i, s, seed, controller) for t, i, s in tasks]
                try:
                    for f in as_completed(futs):
                        s, out = f.result()
                        results[s][out.index] = out
                        if prog is not None:
                            prog.update(task_id, advance=1)
                except BaseException:
                    for f in futs:  # a shared pool outlives this call: drop its pours not yet started
                        f.cancel()
                    raise
    finally:
        if prog is not None:
            prog.stop()
    by_source = {s: SourceResult(s, tuple(results[s][i] for i in sorted(results[s]))) for s in run_srcs}
    return EvaluationResult(
        protocol=protocol.name, sources=by_source, skipped=skipped,
        trial_names=tuple(t.name for t in protocol.trials), seed=seed,
        wall_s=time.perf_counter() - t0, workers=n_workers,
        stop=(controller or ControllerParams()).stop, approach=(controller or ControllerParams()).approach,
    )


def subset(protocol: Protocol, n: int | None, spread: bool = False) -> Protocol:
    """The first ``n`` trials of ``protocol`` (all if None), or with ``spread`` ``n`` trials evenly
    spaced through it (so a cut of a novel-locations protocol still visits both locations)."""
    if n is None or n >= len(protocol.trials):
        return protocol
    if n < 1:
        raise ConfigError(f"a protocol subset needs at least 1 trial, got {n}")
    if spread:
        idx = sorted({int(round(k * len(protocol.trials) / n)) for k in range(n)})
        trials = tuple(protocol.trials[i] for i in idx)
    else:
        trials = protocol.trials[:n]
    return Protocol(protocol.name, trials)
