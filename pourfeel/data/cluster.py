"""A campaign's trials as Ray tasks: the same trials as the local process pool, on a cluster.

:func:`~pourfeel.data.campaign.run_campaign` with ``ray=RayTarget(...)`` sends each trial to a Ray
cluster instead of the process pool. A task runs the same trial function on the same
:class:`~pourfeel.data.campaign.TrialSpec` and returns its table and results to this process,
which writes the trial file and indexes it with the same writer the pool uses: the nodes need no
shared filesystem, and a seed gives the same files, bit for bit, on either backend.

Where to run (``RayTarget.address``, passed to ``ray.init(address=...)``):

* ``auto``: a running cluster (``ray start --head`` on this machine or ``RAY_ADDRESS``); an error
  if there is none.
* ``local``: a new Ray instance on this machine with ``num_cpus`` CPUs, stopped afterwards.
* ``HOST:PORT`` (a head node's GCS address, e.g. ``10.0.0.5:6379``) or ``ray://HOST:PORT`` (Ray
  Client, which needs ``ray[client]``).

At most ``max_inflight`` trials are submitted at once (default: twice the cluster's CPUs, so a
node never waits for its next trial while results, whole tables, stay bounded). A task that dies
(a crash in native code, a lost node) is a failed trial in the index, as in the pool; it is not
retried within the run, and a resume runs it again. Ctrl-C or SIGTERM stops submitting, lets the
trials in flight finish for up to :data:`CANCEL_GRACE_S` (they are kept, as every finished one
is), and cancels those still running; a second Ctrl-C cancels them at once. A cluster runs no task of a campaign whose process died; a
``local`` instance ends with it, but for two idle Ray agent processes when it is SIGKILLed (Ray
2.61.0 sees its raylet gone and does not exit them). Every node must run the same pourfeel: each
task checks a hash of the pourfeel code it imported against this process's, and a trial on a
node whose code differs is failed instead of written.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from pourfeel.data.campaign import (
    RunTrial,
    TrialSpec,
    _call_trial,
    _Outcome,
    _sigterm_as_interrupt,
    _trial_error,
    _write_outcome,
)
from pourfeel.data.dataset import DatasetInfo
from pourfeel.errors import ConfigError, PourfeelError

RAY_HINT = 'Ray is not installed; install the extra with: pip install -e ".[ray]"'
"""The one line shown when a Ray backend is asked for without Ray installed."""

CANCEL_GRACE_S = 10.0
"""On Ctrl-C or SIGTERM, how long the trials in flight may still finish (and be kept) before the
rest are cancelled [s]."""

_ADDRESS_RE = re.compile(r"^(ray://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})$")
MAX_INFLIGHT = 100_000
"""The largest ``max_inflight`` accepted (a cluster may have many more CPUs than this machine)."""


def load_ray() -> Any:
    """The ``ray`` module, or a ConfigError with :data:`RAY_HINT`."""
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_HINT) from None
    return ray


@dataclass(frozen=True)
class RayTarget:
    """Where a campaign's trials run on Ray.

    Attributes:
        address: ``"auto"``, ``"local"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` (see the module).
        num_cpus: CPUs of a ``local`` instance (default: this machine's); must be None otherwise
            (a cluster's CPUs are its nodes').
        max_inflight: trials submitted at once (default: twice the cluster's CPUs).
    """

    address: str
    num_cpus: int | None = None
    max_inflight: int | None = None

    def __post_init__(self) -> None:
        check_address(self.address)
        if self.num_cpus is not None:
            if not self.local:
                raise ConfigError(f"num_cpus applies to a local Ray instance only, not to the cluster at {self.address!r}")
            if isinstance(self.num_cpus, bool) or not isinstance(self.num_cpus, int) or self.num_cpus < 1:
                raise ConfigError(f"num_cpus {self.num_cpus!r} is out of range; valid: an integer >= 1")
        m = self.max_inflight
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= MAX_INFLIGHT):
            raise ConfigError(f"max_inflight {m!r} is out of range; valid range is 1 .. {MAX_INFLIGHT}")

    @property
    def local(self) -> bool:
        """Whether this starts a Ray instance of its own on this machine."""
        return self.address == "local"


def check_address(value: Any, option: str = "--ray") -> str:
    """``value`` if it is a Ray address pourfeel accepts, else a ConfigError naming ``option``."""
    if isinstance(value, str):
        if value in ("auto", "local"):
            return value
        m = _ADDRESS_RE.match(value)
        if m and 1 <= int(m.group(3)) <= 65535:
            return value
    raise ConfigError(
        f"{option} {value!r} is not a Ray address; valid: auto (a running cluster), local (a new "
        "instance on this machine), HOST:PORT (a head node, e.g. 10.0.0.5:6379) or ray://HOST:PORT"
    )


@contextlib.contextmanager
def ray_session(target: RayTarget) -> Iterator[Any]:
    """Connected to Ray for the ``with`` block: the ``ray`` module.

    A session this process already has (``ray.is_initialized()``, e.g. a test's or a notebook's)
    is used as it is and left running; otherwise this connects (or starts the local instance) and
    disconnects (stops it) at the end.

    Raises:
        ConfigError: Ray is not installed, or ``auto`` found no running cluster.
        PourfeelError: Ray could not connect or start (one line with Ray's reason).
    """
    ray = load_ray()
    if ray.is_initialized():
        yield ray
        return
    _probe(target.address)
    kwargs: dict[str, Any] = {"address": target.address, "log_to_driver": False}
    if target.local:
        kwargs.update(num_cpus=target.num_cpus or os.cpu_count() or 1, include_dashboard=False)
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        if target.address == "auto":
            raise ConfigError("--ray auto found no running Ray cluster; start one with `ray start --head` "
                              "(see the README) or use --ray local") from None
        raise PourfeelError(f"cannot connect to the Ray cluster at {target.address}: {_first_line(exc)}") from None
    except Exception as exc:  # Ray raises many kinds (RuntimeError, ValueError, grpc errors)
        raise PourfeelError(f"cannot start Ray at {target.address!r}: {type(exc).__name__}: {_first_line(exc)}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


_ANSI_RE = re.compile(r"\x1b\[[0-9;]*m")


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """A HOST:PORT that does not answer is one line now (Ray itself retries for minutes)."""
    m = _ADDRESS_RE.match(address)
    if m is None:
        return  # auto or local
    import socket

    host, port = m.group(2).strip("[]"), int(m.group(3))
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        why = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        raise PourfeelError(f"no Ray cluster answers at {address} ({why}); start its head node with "
                            "`ray start --head` there, or check the address (see the README)") from None


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in _ANSI_RE.sub("", str(exc)).splitlines() if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith("ray::")] or lines  # a task error's "ray::f() (pid=...)" header
    return lines[0] if lines else type(exc).__name__


def _task_error(exc: BaseException) -> str:
    """One line for a task that returned no result: what Ray says went wrong, and its cause."""
    cause = getattr(exc, "cause", None)
    inner = cause if isinstance(cause, BaseException) else exc
    return f"Ray task failed ({type(inner).__name__}: {_first_line(inner)}); resume to retry"


@functools.cache
def code_id() -> str:
    """A hash of the pourfeel code this process imported (its version, and every ``.py`` file and
    packaged data file, protocols and assets, with its relative path): equal on nodes that run
    the same pourfeel, whether installed from a wheel or editable from the same commit."""
    import pourfeel

    pkg = Path(pourfeel.__file__).parent

    def is_code(q: Path) -> bool:
        rel = q.relative_to(pkg).parts
        return q.is_file() and "__pycache__" not in rel and (
            q.suffix == ".py" or (rel[0] == "protocols" and q.suffix == ".toml") or rel[0] == "assets")

    h = hashlib.sha256(pourfeel.__version__.encode() + b"\0")
    for p in sorted(q for q in pkg.rglob("*") if is_code(q)):
        h.update(p.relative_to(pkg).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return f"{pourfeel.__version__}+{h.hexdigest()[:16]}"


@dataclass(frozen=True)
class _Produced:
    """What a Ray task sends back: the trial's table and results, or why it failed."""

    index: int
    table: pa.Table | None
    result: Mapping[str, Any] | None
    error: str | None
    run_s: float
    node: str


def _remote_trial(spec: TrialSpec, run_trial: RunTrial, driver_code: str) -> _Produced:
    """The body of a trial's Ray task (on a cluster node): run the trial, return its data."""
    import socket

    t0 = time.perf_counter()
    node = socket.gethostname()
    try:
        here = code_id()
        if here != driver_code:
            raise PourfeelError(f"node {node} runs pourfeel {here}, the campaign's driver {driver_code}; "
                                "install the same pourfeel on every node")
        table, result = _call_trial(run_trial, spec)
        return _Produced(spec.index, table, dict(result), None, time.perf_counter() - t0, node)
    except Exception as exc:  # a failing trial must not take the campaign down
        return _Produced(spec.index, None, None, _trial_error(exc), time.perf_counter() - t0, node)


def _outcome(root: str, info: DatasetInfo, spec: TrialSpec, got: _Produced) -> _Outcome:
    if got.error is not None or got.table is None:
        return _Outcome(spec.index, None, got.error or "the task returned no table", got.run_s)
    t0 = time.perf_counter() - got.run_s  # the trial's wall time: its run on the node and its write here
    try:
        return _write_outcome(root, info, spec, got.table, got.result or {}, t0)
    except Exception as exc:  # as in a pool worker: a file that cannot be written is a failed trial
        return _Outcome(spec.index, None, _trial_error(exc), time.perf_counter() - t0)


def run_on_ray(
    target: RayTarget,
    root: str,
    info: DatasetInfo,
    specs: dict[int, TrialSpec],
    todo: list[int],
    run_trial: RunTrial,
    record: Callable[[_Outcome, TrialSpec], None],
    *,
    driver_code: str | None = None,
) -> None:
    """Run ``todo`` as Ray tasks, writing and recording each trial here as its task completes.

    ``driver_code`` is the code hash tasks must match (default :func:`code_id`; tests change it).
    """
    with ray_session(target) as ray, _sigterm_as_interrupt():  # ray.init sets its own SIGTERM handler
        task = ray.remote(num_cpus=1, max_retries=0)(_remote_trial)
        cap = target.max_inflight or 2 * max(1, int(ray.cluster_resources().get("CPU", 1)))
        fn = ray.put(run_trial)  # sent once, not with every task
        code = driver_code or code_id()
        queue = list(reversed(todo))
        inflight: dict[Any, int] = {}

        def collect(timeout: float) -> None:
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=timeout)
            for ref in ready:
                i = inflight.pop(ref)
                try:
                    got = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the task's worker or node died
                    out = _Outcome(i, None, _task_error(exc), 0.0)
                else:
                    out = _outcome(root, info, specs[i], got)
                record(out, specs[i])

        try:
            while queue or inflight:
                while queue and len(inflight) < cap:
                    i = queue.pop()
                    inflight[task.remote(specs[i], fn, code)] = i
                collect(0.5)  # short: Ctrl-C is seen
        except BaseException:
            # Interrupted: nothing of this campaign keeps running on the cluster. The trials in
            # flight first get a short grace to finish, and are kept; only those still running
            # after it are cancelled. (Cancelling a task whose result is on its way can crash
            # this process inside Ray: a race in Ray's task manager, seen with Ray 2.61.0 as
            # "Check failed: it != submissible_tasks_.end()", and a campaign's trials are short.)
            with contextlib.suppress(BaseException):  # a second Ctrl-C: cancel the rest now
                deadline = time.monotonic() + CANCEL_GRACE_S
                while inflight and time.monotonic() < deadline:
                    collect(max(0.0, deadline - time.monotonic()))
            for ref in inflight:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
