"""The data-collection campaign: sample trial parameters as the paper does, run them, keep them.

The paper collects 250 trials, each with parameters drawn uniformly from: P gain 0.15-0.8, D gain
0-0.04, pour speed 0.1-0.8 N/s, source 200-350 ml and target 101-306 ml, the target then capped
at 75 % of the source ("to ensure pouring trials never result in simply dumping all contents").

Trial ``i``'s parameters and its simulator seed come from ``SeedSequence([campaign_seed, i])``
alone, so the data do not depend on the worker count, the order trials finish in, or on which
trials an interrupted run had already done. :func:`run_campaign` runs the trials in a process pool
(or as tasks on a Ray cluster, :mod:`pourfeel.data.cluster`: the same files bit for bit), writes
each as it completes (atomically, see :mod:`pourfeel.data.dataset`) and resumes: run it again on
the same folder and it does only what is missing.

On resume, a trial counts as done only if its file is whole, belongs to this dataset and holds
this campaign's parameters for its index; any other trial file is moved into ``quarantine/``
(with the reason) and the trial runs again. Worker processes end with the campaign process, also
when it is killed (``PR_SET_PDEATHSIG`` on Linux, and a watchdog on the parent's pid everywhere);
SIGTERM stops a campaign the way Ctrl-C does: finished trials are kept, the workers are stopped.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from pourfeel import fastexit
from pourfeel.config import Params, param
from pourfeel.data.dataset import Dataset, DatasetInfo, TrialRecord, write_trial_file
from pourfeel.errors import ConfigError, PourfeelError
from pourfeel.units import ml_to_newton, newton_to_ml

if TYPE_CHECKING:
    from pourfeel.data.cluster import RayTarget

_PAPER = "paper, Data Collection"


@dataclass(frozen=True)
class CampaignParams(Params):
    """How many trials, the campaign seed, and the paper's sampling ranges (uniform, [lo, hi])."""

    trials: int = param(250, lo=1, hi=1_000_000, unit="trials", doc="trials to collect", source=_PAPER)
    seed: int = param(0, lo=0, hi=2**63 - 1, doc="campaign seed; trial i's draws depend on (seed, i) only",
                      source="explicit seeds")
    p_gain: tuple[float, float] = param((0.15, 0.8), lo=0.0, hi=100.0, unit="(N/s)/N",
                                        doc="PID P gain range", source=_PAPER)
    d_gain: tuple[float, float] = param((0.0, 0.04), lo=0.0, hi=100.0, doc="PID D gain range", source=_PAPER)
    speed_nps: tuple[float, float] = param((0.1, 0.8), lo=0.001, hi=100.0, unit="N/s",
                                           doc="pour speed range (max rate of the reference)", source=_PAPER)
    source_ml: tuple[float, float] = param((200.0, 350.0), lo=1.0, hi=10_000.0, unit="ml",
                                           doc="water in the source container", source=_PAPER)
    target_ml: tuple[float, float] = param((101.0, 306.0), lo=1.0, hi=10_000.0, unit="ml",
                                           doc="target poured volume, before the cap", source=_PAPER)
    target_cap_fraction: float = param(0.75, lo=0.01, hi=1.0, doc="target capped at this fraction of the source",
                                       source=_PAPER)

    def validate(self) -> None:
        for name in ("p_gain", "d_gain", "speed_nps", "source_ml", "target_ml"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"CampaignParams.{name} = ({lo}, {hi}): the lower bound must not exceed the upper")

    def dataset_config(self) -> dict[str, Any]:
        """The parameters that define the data (all but ``trials``: a campaign may be extended)."""
        d = dataclasses.asdict(self)
        del d["trials"]
        return d


@dataclass(frozen=True)
class TrialSpec:
    """One trial's sampled parameters.

    Attributes:
        index: trial index (0-based).
        campaign_seed: the campaign seed it was drawn from.
        sim_seed: seed for the simulator's randomness in this trial (noise, grasp perturbation),
            0 <= sim_seed < 2**63.
        p_gain, d_gain: PID gains.
        speed_nps: pour speed [N/s].
        source_ml: water in the source container [ml].
        target_ml: target poured volume after the cap [ml].
        target_ml_drawn: the target as drawn, before the cap [ml].
    """

    index: int
    campaign_seed: int
    sim_seed: int
    p_gain: float
    d_gain: float
    speed_nps: float
    source_ml: float
    target_ml: float
    target_ml_drawn: float

    @property
    def capped(self) -> bool:
        """Whether the 75 % cap lowered the target."""
        return self.target_ml < self.target_ml_drawn

    @property
    def speed_mlps(self) -> float:
        """Pour speed [ml/s]."""
        return newton_to_ml(self.speed_nps)

    @property
    def source_n(self) -> float:
        """Weight of the source water [N]."""
        return ml_to_newton(self.source_ml)

    @property
    def target_n(self) -> float:
        """Target poured weight [N]."""
        return ml_to_newton(self.target_ml)

    def to_params(self) -> dict[str, Any]:
        """Plain-JSON parameters for the dataset index (with the derived ml/s and N values)."""
        d = dataclasses.asdict(self)
        d.update(capped=self.capped, speed_mlps=self.speed_mlps, source_n=self.source_n, target_n=self.target_n)
        return d


def sample_trial(campaign_seed: int, index: int, params: CampaignParams | None = None) -> TrialSpec:
    """Trial ``index`` of the campaign with ``campaign_seed`` (ranges from ``params``, default the paper's).

    Deterministic in (campaign_seed, index, the ranges): the same trial whatever else runs.
    """
    p = params or CampaignParams()
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ConfigError(f"trial index must be an integer >= 0, got {index!r}")
    if isinstance(campaign_seed, bool) or not isinstance(campaign_seed, int) or campaign_seed < 0:
        raise ConfigError(f"campaign seed must be an integer >= 0, got {campaign_seed!r}")
    draws_ss, sim_ss = np.random.SeedSequence([campaign_seed, index]).spawn(2)
    rng = np.random.default_rng(draws_ss)
    # Fixed draw order: changing it would change every trial of every existing campaign seed.
    p_gain = float(rng.uniform(*p.p_gain))
    d_gain = float(rng.uniform(*p.d_gain))
    speed = float(rng.uniform(*p.speed_nps))
    source = float(rng.uniform(*p.source_ml))
    target_drawn = float(rng.uniform(*p.target_ml))
    target = min(target_drawn, p.target_cap_fraction * source)
    sim_seed = int(sim_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
    return TrialSpec(
        index=index,
        campaign_seed=campaign_seed,
        sim_seed=sim_seed,
        p_gain=p_gain,
        d_gain=d_gain,
        speed_nps=speed,
        source_ml=source,
        target_ml=target,
        target_ml_drawn=target_drawn,
    )


RunTrial = Callable[[TrialSpec], tuple[pa.Table, Mapping[str, Any]]]
"""``run_trial(spec) -> (table with the logger's columns, results as plain JSON)``. Must be a
picklable top-level function (it is sent to worker processes); its only randomness must come
from ``spec.sim_seed``."""


@dataclass(frozen=True)
class CampaignReport:
    """What a :func:`run_campaign` call did.

    Attributes:
        out_dir: the dataset folder.
        planned: trials in the campaign.
        skipped: trials already complete before this run.
        written: trials completed by this run.
        failed: the trials whose latest attempt failed, with their params and errors.
        rows_written: rows in the trials written by this run.
        wall_s: wall-clock time of this run [s].
        interrupted: whether the run stopped early (Ctrl-C, SIGTERM); run again to resume.
        quarantined: trial files found bad and moved into ``quarantine/`` before the run (their
            trials ran again): ``{"index", "file", "moved_to", "reason"}`` each.
    """

    out_dir: str
    planned: int
    skipped: int
    written: int
    failed: tuple[TrialRecord, ...]
    rows_written: int
    wall_s: float
    interrupted: bool = False
    quarantined: tuple[Mapping[str, Any], ...] = ()

    @property
    def trials_per_s(self) -> float:
        return self.written / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def complete(self) -> int:
        """Trials complete in the dataset now."""
        return self.skipped + self.written

    def to_dict(self) -> dict[str, Any]:
        return {
            "out_dir": self.out_dir,
            "planned": self.planned,
            "skipped": self.skipped,
            "written": self.written,
            "complete": self.complete,
            "failed": [{"index": r.index, "error": r.error, "params": dict(r.params)} for r in self.failed],
            "rows_written": self.rows_written,
            "wall_s": self.wall_s,
            "trials_per_s": self.trials_per_s,
            "interrupted": self.interrupted,
            "quarantined": [dict(q) for q in self.quarantined],
        }


class CampaignInterrupted(PourfeelError):
    """The campaign was interrupted; what completed is kept. ``.report`` says how far it got."""

    def __init__(self, report: CampaignReport):
        super().__init__(
            f"campaign interrupted: {report.complete} of {report.planned} trials complete in "
            f"{report.out_dir}; run the same command again to resume"
        )
        self.report = report


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised as an interrupt so that the campaign stops the way Ctrl-C stops it."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """While inside, the first SIGTERM raises :class:`_Terminated` in the main thread (later ones
    are ignored, so that the clean-up is not cut short). Does nothing outside the main thread."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        yield
        return
    fired = False

    def handler(signum: int, frame: Any) -> None:
        nonlocal fired
        if not fired:
            fired = True
            raise _Terminated(f"signal {signum}")

    prev = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev if prev is not None else signal.SIG_DFL)


_PR_SET_PDEATHSIG = 1


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(0.25)
        if os.getppid() != parent_pid:
            os._exit(1)  # orphaned: the campaign process is gone, nobody will record this trial


def _worker_init(campaign_pid: int, direct_child: bool) -> None:
    """First thing in each worker process: end with the campaign process.

    On Linux the kernel sends SIGKILL when the parent dies (``prctl(PR_SET_PDEATHSIG)``); a daemon
    thread also exits when the parent pid changes (any POSIX system, and the window before the
    prctl). With ``forkserver`` the parent is the fork server, which ends with the campaign.
    Ctrl-C in a terminal reaches the whole process group: the worker ignores it and the campaign
    process stops the pool itself."""
    fastexit.register()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "SIGTERM"):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = campaign_pid if direct_child else os.getppid()
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:
        os._exit(1)  # the parent died before the prctl took effect
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="pourfeel-parent-watch").start()


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: SIGTERM its workers (a trial in flight is dropped; a half-written file is
    only a temporary file), then SIGKILL any still alive after a few seconds."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + 5.0
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(1.0)


@dataclass(frozen=True)
class _Outcome:
    index: int
    record: TrialRecord | None
    error: str | None
    wall_s: float


def _trial_error(exc: BaseException) -> str:
    """How a failed trial's error reads in the index: type, message and where it was raised."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {tb[-1].filename}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _call_trial(run_trial: RunTrial, spec: TrialSpec) -> tuple[pa.Table, Mapping[str, Any]]:
    table, result = run_trial(spec)
    if not isinstance(table, pa.Table):
        raise TypeError(f"run_trial must return (pyarrow.Table, dict), got a {type(table).__name__} first")
    return table, result


def _write_outcome(root: str, info: DatasetInfo, spec: TrialSpec, table: pa.Table, result: Mapping[str, Any],
                   t0: float) -> _Outcome:
    """Write a trial's file (the one writer of every backend, so equal trials give equal bytes)."""
    rec = write_trial_file(root, info, spec.index, spec.to_params(), table, result)
    wall = time.perf_counter() - t0
    return _Outcome(spec.index, dataclasses.replace(rec, wall_s=wall), None, wall)


def _run_one(root: str, info: DatasetInfo, spec: TrialSpec, run_trial: RunTrial) -> _Outcome:
    """Run one trial and write its file (in a worker process, or inline with one worker)."""
    t0 = time.perf_counter()
    try:
        table, result = _call_trial(run_trial, spec)
        return _write_outcome(root, info, spec, table, result, t0)
    except Exception as exc:  # a failing trial must not take the campaign down
        return _Outcome(spec.index, None, _trial_error(exc), time.perf_counter() - t0)


def _world_config(world: Mapping[str, Any] | str | None) -> dict[str, Any]:
    if world is None:
        return {}
    if isinstance(world, str):
        try:
            world = json.loads(world)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"world_config_json is not valid JSON: {exc}") from exc
    if not isinstance(world, Mapping):
        raise ConfigError(f"world_config_json must be a JSON object, got {type(world).__name__}")
    return dict(world)


def _progress(enabled: bool, total: int) -> tuple[Any, Any]:
    """A started-later Rich progress bar and its task, or (None, None)."""
    if not enabled:
        return None, None
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class _Rate(ProgressColumn):
        def render(self, task) -> Text:  # type: ignore[no-untyped-def]
            speed = task.finished_speed or task.speed
            return Text(f"{speed:.2f} trials/s" if speed else "-- trials/s", style="progress.data.speed")

    prog = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        _Rate(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    return prog, prog.add_task("collecting", total=total)


def _connected(ray: RayTarget | None) -> contextlib.AbstractContextManager[Any]:
    """Connected to Ray for the campaign's duration (nothing without ``ray``)."""
    if ray is None:
        return contextlib.nullcontext()
    from pourfeel.data.cluster import ray_session

    return ray_session(ray)


def run_campaign(
    out_dir: str | Path,
    params: CampaignParams,
    run_trial: RunTrial,
    workers: int | None = None,
    progress: bool = True,
    world_config_json: Mapping[str, Any] | str | None = None,
    *,
    retry_failed: bool = True,
    mp_context: str = "spawn",
    ray: RayTarget | None = None,
) -> CampaignReport:
    """Collect (or resume) a campaign into the dataset folder ``out_dir``.

    Args:
        out_dir: a new or empty folder, or a dataset made with the same config (resume).
        params: trials, seed and sampling ranges.
        run_trial: see :data:`RunTrial`.
        workers: worker processes (default ``os.cpu_count()``); 1 runs the trials in this process.
        progress: show a Rich progress bar (trials/s, ETA).
        world_config_json: the world parameters (a JSON object or its text), stored in info.json;
            with ``params`` it is the identity a resume must match.
        retry_failed: on resume, run again the trials whose last attempt failed.
        mp_context: ``"spawn"`` (default: safe next to threads, e.g. Rich's refresh thread or BLAS
            pools, which ``"fork"`` can deadlock on), ``"forkserver"`` or ``"fork"``.
        ray: run the trials as Ray tasks there instead of in the process pool (``workers`` must
            then be None and ``mp_context`` does not apply; see :mod:`pourfeel.data.cluster`); the
            files written are the pool's, bit for bit.

    Returns:
        A :class:`CampaignReport`; failed trials are in the index with their params and error.

    Raises:
        DatasetError: the folder holds another dataset or foreign files, or another process is
            writing to it.
        ConfigError: ``ray`` is given and Ray is not installed, or ``auto`` finds no cluster
            (before anything is written).
        PourfeelError: Ray cannot connect or start.
        CampaignInterrupted: Ctrl-C or SIGTERM; every trial finished so far is kept, the workers
            are stopped.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")
    if ray is not None and workers is not None:
        raise ConfigError("workers is the process pool's; on Ray give RayTarget(num_cpus=...) for a local "
                          "instance or RayTarget(max_inflight=...) for a cluster")
    if mp_context not in multiprocessing.get_all_start_methods():
        raise ConfigError(f"mp_context {mp_context!r} is not available; choose one of {multiprocessing.get_all_start_methods()}")
    t_start = time.perf_counter()
    with _connected(ray):  # a bad or unreachable Ray address fails before the folder is made
        info = DatasetInfo(
            config={"world": _world_config(world_config_json), "campaign": params.dataset_config()},
            seed=params.seed,
            planned_trials=params.trials,
        )
        ds = Dataset.create(out_dir, info, exist_ok=True)
        root = str(ds.root)
        with _sigterm_as_interrupt(), ds.lock():
            ds.prepare_writer()  # only under the lock: no live writer owns the temporary files
            quarantined = tuple(ds.quarantine())  # bad files of this dataset, or not this campaign's trials
            if ds._index_dirty:
                ds.repair_index()
            done = set(ds.completed_indices())
            failed_before = {r.index for r in ds.failed()}
            todo = [
                i for i in range(params.trials) if i not in done and (retry_failed or i not in failed_before)
            ]
            skipped = len([i for i in range(params.trials) if i in done])
            n_workers = min(workers or os.cpu_count() or 1, max(1, len(todo)))
            written = rows = 0
            prog, task = _progress(progress and bool(todo), len(todo))
            n_failed = 0
            if prog is not None and quarantined:
                prog.console.print(f"[yellow]{len(quarantined)} bad trial file(s) moved into quarantine/ and run again:")
                for q in quarantined[:20]:
                    prog.console.print(f"  {q['file']}: {q['reason']}", markup=False, highlight=False)

            def record(out: _Outcome, spec: TrialSpec) -> None:
                nonlocal written, rows, n_failed
                if out.record is not None:
                    ds.add_record(out.record)
                    written += 1
                    rows += out.record.rows
                else:
                    ds.write_failure(out.index, spec.to_params(), out.error or "unknown error", wall_s=out.wall_s)
                    n_failed += 1
                if prog is not None:
                    prog.update(task, advance=1, description=f"collecting ({n_failed} failed)" if n_failed else "collecting")

            specs = {i: sample_trial(params.seed, i, params) for i in todo}
            interrupted = False
            try:
                if prog is not None:
                    prog.start()
                if ray is not None:
                    from pourfeel.data.cluster import run_on_ray

                    if todo:
                        run_on_ray(ray, root, ds.info, specs, todo, run_trial, record)
                elif n_workers == 1:
                    for i in todo:
                        record(_run_one(root, ds.info, specs[i], run_trial), specs[i])
                else:
                    _run_pool(root, ds.info, specs, todo, run_trial, n_workers, mp_context, record)
            except KeyboardInterrupt:
                interrupted = True
            finally:
                if prog is not None:
                    prog.stop()
            failed_now = [r for r in ds.failed() if r.index in specs]
            if prog is not None and failed_now:
                # the bar shows a count; say which trials failed and why before the caller moves on
                prog.console.print(f"[yellow]{len(failed_now)} trial(s) failed (recorded in the index; a resume retries them):")
                for r in failed_now[:20]:
                    prog.console.print(f"  trial {r.index}: {r.error}", markup=False, highlight=False)
                if len(failed_now) > 20:
                    prog.console.print(f"  ... and {len(failed_now) - 20} more")
            report = CampaignReport(
                out_dir=root,
                planned=params.trials,
                skipped=skipped,
                written=written,
                failed=tuple(r for r in ds.failed() if r.index < params.trials),
                rows_written=rows,
                wall_s=time.perf_counter() - t_start,
                interrupted=interrupted,
                quarantined=quarantined,
            )
        if interrupted:
            raise CampaignInterrupted(report)
        return report


def _run_pool(
    root: str,
    info: DatasetInfo,
    specs: dict[int, TrialSpec],
    todo: list[int],
    run_trial: RunTrial,
    n_workers: int,
    mp_context: str,
    record: Callable[[_Outcome, TrialSpec], None],
) -> None:
    """Run ``todo`` in a process pool, at most 2 trials per worker in flight (bounded memory:
    results are whole tables), recording each as it completes. A worker that dies (e.g. a crash
    in native code) breaks the pool: its in-flight trials are recorded as failed (a resume retries
    them) and a fresh pool runs the rest."""
    ctx = multiprocessing.get_context(mp_context)
    queue = list(reversed(todo))
    restarts = 0
    while queue:
        pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_worker_init,
                                   initargs=(os.getpid(), mp_context != "forkserver"))
        inflight: dict[Future[_Outcome], int] = {}
        broken = False
        try:
            while queue or inflight:
                while queue and len(inflight) < 2 * n_workers and not broken:
                    i = queue.pop()
                    try:
                        inflight[pool.submit(_run_one, root, info, specs[i], run_trial)] = i
                    except BrokenProcessPool:
                        queue.append(i)
                        broken = True
                if not inflight:
                    break
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    i = inflight.pop(fut)
                    try:
                        out = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        out = _Outcome(i, None, "worker process died while running this trial or one "
                                       "beside it (BrokenProcessPool); resume to retry", 0.0)
                    except Exception as exc:  # e.g. an unpicklable result
                        out = _Outcome(i, None, f"{type(exc).__name__}: {exc}", 0.0)
                    record(out, specs[i])
        except BaseException:
            _stop_pool(pool)  # interrupted: no worker outlives the campaign
            raise
        pool.shutdown(wait=True)
        if broken:
            restarts += 1
            if restarts > max(3, n_workers):
                for i in reversed(queue):
                    record(_Outcome(i, None, "not run: the worker pool kept dying", 0.0), specs[i])
                return
