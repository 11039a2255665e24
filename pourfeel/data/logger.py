"""The 100 Hz pour logger: window means, the 1 s baseline, and the paper's logging phases.

Fed once per 10 ms control tick with the robot's :class:`SensorSnapshot` and a few values from the
world and the controller (:class:`TickExtras`), it logs one row per tick, as the paper does:

* joint positions and velocities: the latest values;
* joint torques and BioTac impedances: the mean over the last 100 ms (100 torque samples at
  1 kHz, 10 BioTac samples at 100 Hz);
* the end-effector wrench J^{+T} tau from the window-mean torques (``wrench_fn``);
* the receiver F/T Fz: its latest sample (the plate low-passes internally);
* BioTac, EE wrench and F/T Fz have their 1 s baseline mean removed.

Phases (the caller drives the events, the logger keeps the clock)::

    idle --begin_baseline()--> baseline (1 s) --> pre-tilt: logging, ready_to_tilt after 2 s
         --mark_tilt()--> pouring --mark_target()--> post-target (4 s) --> done

Rows logged between the end of the baseline and 2 s before the tilt are dropped, so every trial
starts exactly ``pre_tilt_s`` before its tilt. ``fall_time_s`` and ``gt_poured_n`` are filled by
:meth:`PourLogger.to_table` (they look ahead in time; see :mod:`pourfeel.data.groundtruth`).

Per tick the work is two window pushes, one ``wrench_fn`` call and one row write into a
preallocated float64 row buffer (doubled when full); idle ticks (before the baseline) only keep
references to the latest sample blocks.
"""

from __future__ import annotations

import copy
import enum
import json
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from pourfeel.config import Params, param
from pourfeel.data import schema
from pourfeel.data.groundtruth import shifted_ground_truth
from pourfeel.data.windows import Baseline, RollingMean
from pourfeel.errors import PourfeelError
from pourfeel.robot.base import N_ELECTRODES, N_FINGERS, N_JOINTS, WRIST_JOINT, SensorSnapshot
from pourfeel.sim import kernels

if TYPE_CHECKING:
    from pourfeel.kinematics import EndEffectorWrench

WrenchFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``wrench_fn(q [rad] (7,), tau_mean [N m] (7,)) -> EE wrench (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]) (6,)``."""

COLUMN_INDEX: dict[str, int] = {c: i for i, c in enumerate(schema.ALL_COLUMNS)}
"""Position of each column in a logged row (:data:`schema.ALL_COLUMNS` order)."""

LOG_METADATA_KEY = b"pourfeel.log"
"""Schema-metadata key of :meth:`PourLogger.to_table`: JSON with the event times and baselines."""

# Tolerance on event times [s]: snapshot times are sums of 10 ms steps and carry rounding error;
# far below one tick, so it never moves a boundary by a whole row.
_EPS_S = 1e-6


class LoggingError(PourfeelError):
    """The logger was driven out of order (e.g. a tilt before the pre-tilt logging was complete)."""


class Phase(enum.IntEnum):
    """Where the logger is in a trial."""

    IDLE = 0
    BASELINE = 1
    PRE_TILT = 2
    POURING = 3
    POST_TARGET = 4
    DONE = 5


@dataclass(frozen=True)
class LoggerParams(Params):
    """Windows and phase lengths of the logger (defaults: the paper's)."""

    window_s: float = param(schema.WINDOW_S, lo=0.001, hi=1.0, unit="s",
                            doc="sliding window of the torque and BioTac means", source="paper, Data Collection")
    baseline_s: float = param(schema.BASELINE_S, lo=0.01, hi=10.0, unit="s",
                              doc="baseline averaging time before logging", source="paper, Data Collection")
    pre_tilt_s: float = param(schema.PRE_TILT_S, lo=0.0, hi=30.0, unit="s",
                              doc="logged time before the tilt starts", source="paper, Data Collection")
    post_target_s: float = param(schema.POST_TARGET_S, lo=0.0, hi=60.0, unit="s",
                                 doc="logged time after the target is reached", source="paper, Data Collection")
    joint_rate_hz: float = param(schema.SENSOR_RATES_HZ["joints"], lo=1.0, hi=100_000.0, unit="Hz",
                                 doc="joint torque sample rate", source="the arms' joint torque rate: Gen3 low-level loop (paper: 1 kHz), FR3 tau_J at 1 kHz")
    biotac_rate_hz: float = param(schema.SENSOR_RATES_HZ["biotac"], lo=1.0, hi=10_000.0, unit="Hz",
                                  doc="BioTac sample rate", source="paper: 100 Hz")
    initial_rows: int = param(4096, lo=1, hi=100_000_000, unit="rows",
                              doc="preallocated rows (the buffer doubles when full)",
                              source="~40 s at 100 Hz, a typical trial")

    @property
    def torque_window(self) -> int:
        """Torque window length [samples] (100)."""
        return max(1, round(self.window_s * self.joint_rate_hz))

    @property
    def biotac_window(self) -> int:
        """BioTac window length [samples] (10)."""
        return max(1, round(self.window_s * self.biotac_rate_hz))


@dataclass(slots=True)
class TickExtras:
    """Values from the world and the controller at a tick (mutable: one instance may be reused).

    Attributes:
        lip_height_m: height of the pouring lip above the receiver's liquid surface [m].
        true_poured_n: weight that has truly left the source container [N] (simulator only; NaN
            on hardware).
        state: controller state (0 idle, 1 tilt, 2 pid, 3 return).
        feedback_n: the controller's poured-weight feedback [N].
        reference_n: its reference [N].
        wrist_cmd: the wrist velocity command [rad/s].
        tilt: container tilt from upright [rad]; None takes the snapshot's ``tilt``.
        received_n: weight the receiver holds by the F/T reading [N], from which a logger made
            with a :class:`LipHeight` computes the lip height (its ``lip_height_m`` is then not read).
    """

    lip_height_m: float = math.nan
    true_poured_n: float = math.nan
    state: int = 0
    feedback_n: float = math.nan
    reference_n: float = math.nan
    wrist_cmd: float = 0.0
    tilt: float | None = None
    received_n: float = math.nan


_EXTRA_FIELDS = frozenset(TickExtras.__slots__)


def _as_extras(extras: TickExtras | Mapping[str, float] | None) -> TickExtras:
    if extras is None:
        return TickExtras()
    if isinstance(extras, TickExtras):
        return extras
    unknown = set(extras) - _EXTRA_FIELDS
    if unknown:
        raise LoggingError(f"unknown tick extras {sorted(unknown)}; valid keys are {sorted(_EXTRA_FIELDS)}")
    return TickExtras(**extras)  # type: ignore[arg-type]


def _span(names: list[str]) -> slice:
    i = COLUMN_INDEX[names[0]]
    assert [COLUMN_INDEX[n] for n in names] == list(range(i, i + len(names)))
    return slice(i, i + len(names))


_S_Q = _span(schema.JOINTS)
_S_DQ = _span(schema.JOINT_VELS)
_S_TAU = _span(schema.TORQUES)
_S_EE = _span(schema.EE_WRENCH)
_S_BT = _span(schema.BIOTAC)
_I_T = COLUMN_INDEX[schema.TIME]
_I_WPOS, _I_WVEL = COLUMN_INDEX[schema.WRIST[0]], COLUMN_INDEX[schema.WRIST[1]]
_I_TILT = COLUMN_INDEX[schema.TILT]
_I_FZ = COLUMN_INDEX[schema.FT_FZ]
_I_LIP = COLUMN_INDEX[schema.LIP_HEIGHT]
_I_FALL = COLUMN_INDEX[schema.FALL_TIME]
_I_GT = COLUMN_INDEX[schema.GROUND_TRUTH]
_I_TRUE = COLUMN_INDEX[schema.TRUE_POURED]
_I_STATE, _I_FB, _I_REF, _I_CMD = (COLUMN_INDEX[c] for c in schema.CONTROL)
_N_COLS = len(schema.ALL_COLUMNS)
_N_BT = N_FINGERS * N_ELECTRODES
_ROW_COLS = np.array([_I_T, _S_Q.start, _S_DQ.start, _S_TAU.start, _S_EE.start, _S_BT.start, _I_WPOS, _I_WVEL,
                      _I_TILT, _I_FZ, _I_LIP, _I_TRUE, _I_STATE, _I_FB, _I_REF, _I_CMD], dtype=np.int64)
"""Where the row kernel (:func:`pourfeel.sim.kernels.log_row`) writes: the first column of each
block (t, q, dq, tau, EE wrench, BioTacs), then the single columns."""


def _window_table(tw: RollingMean, bw: RollingMean) -> np.ndarray:
    """The addresses and shapes of the two windows' ring arrays and the row's column starts, as
    :func:`pourfeel.sim.kernels.log_tick_packed` reads them (``kernels.G_*``): arrays a window
    makes once and only writes in place."""
    arrays = (tw._buf2, tw._sum, tw._st, tw._mean, bw._buf2, bw._sum, bw._st, bw._mean, _ROW_COLS)
    assert len(arrays) == kernels.G_ARRAYS
    return kernels.address_table(arrays)


def _f64(x: np.ndarray) -> np.ndarray:
    """``x`` as a C-contiguous float64 array (no copy when it is one)."""
    return x if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous else \
        np.ascontiguousarray(x, dtype=np.float64)


class LipHeight:
    """The logged lip height: the pouring lip's height above the receiver's liquid surface [m],
    ``max(z_lip(q) - (bottom_z + max(received_n, 0) / rho_g / area), 0)``, the lip from the
    nominal kinematics ``ee`` (the same :class:`~pourfeel.kinematics.EndEffectorWrench` as the
    logged wrench: one ``mj_kinematics`` at a q serves both) and the surface from the receiver's
    geometry and the weight it holds.

    Args:
        ee: the nominal arm's wrench kinematics.
        site: id of the lip site in ``ee``'s model.
        rho_g: the liquid's density times gravity [N/m^3].
        area_m2: the receiver's inner cross-section [m^2].
        bottom_z_m: height of the receiver's inner bottom [m].
    """

    def __init__(self, ee: EndEffectorWrench, site: int, rho_g: float, area_m2: float, bottom_z_m: float) -> None:
        self.ee, self.site = ee, int(site)
        self.rho_g, self.area_m2, self.bottom_z_m = float(rho_g), float(area_m2), float(bottom_z_m)
        self._k = np.array([self.rho_g, self.area_m2, self.bottom_z_m])  # as the compiled tick reads them

    def __call__(self, q: np.ndarray, received_n: float) -> float:
        depth = max(received_n, 0.0) / self.rho_g / self.area_m2
        return max(self.ee.site_z(q, self.site) - (self.bottom_z_m + depth), 0.0)


_EE_AGREES: dict[str, bool] = {}
"""Whether the compiled wrench and lip height (:func:`pourfeel.sim.kernels.ee_wrench`) give the
Python path's numbers bit for bit on this machine (checked once per process)."""


def _ee_table(lip: LipHeight) -> np.ndarray | None:
    """The table of :func:`pourfeel.sim.kernels.log_tick_ee` for ``lip`` (its kinematics' arrays
    and MuJoCo's and numpy's BLAS functions), or None where the compiled wrench cannot be used:
    the kinematics are not compiled, the arm's Jacobian columns are not one block, numpy's
    BLAS function is not found, or the compiled result differs from the Python path's in a bit."""
    ee = lip.ee
    fast = ee._fast
    fns = [kernels.mj_function_address("mju_cholSolve"), kernels.blas_dgemv_address()]
    if fast is None or not isinstance(ee._cols, slice) or any(f is None for f in fns):
        return None
    fk, fc, fj, fchol, model, data, qpos, qadr = fast[1]
    d = ee._data
    # every array is held by the kinematics or the LipHeight, so the addresses stay valid
    arrays = (qpos, qadr, ee._jac_full, fast[2], ee._jjt_q, ee._rhs, ee._out, d.site_xpos, lip._k)
    assert len(arrays) == kernels.E_ARRAYS
    tail = (fk, fc, fj, fchol, fns[0], fns[1], model, data, ee._sid, lip.site, ee._cols.start, ee._jac_full.shape[1])
    assert len(tail) == kernels.E_TAIL
    EE = kernels.address_table(arrays, tail)
    if "ok" not in _EE_AGREES:
        _EE_AGREES["ok"] = _ee_agrees(lip, EE)
    ee._kin_q = None  # the check moved the kinematics
    return EE if _EE_AGREES["ok"] else None


def _ee_agrees(lip: LipHeight, EE: np.ndarray) -> bool:
    ee = lip.ee
    fn = kernels.kernel("ee_wrench")
    rng = np.random.default_rng(0)
    q0 = ee._data.qpos[ee._qadr].copy()
    got = np.zeros(7)
    for k in range(24):
        q = q0 + rng.normal(scale=0.7, size=7) if k else q0
        tau = rng.normal(scale=10.0, size=7)
        received = float(rng.uniform(-1.0, 5.0))
        rank = fn(EE, q, tau, received, got)
        ee._kin_q = None
        h = lip(q, received)
        try:
            w = ee.wrench(q, tau)
        except PourfeelError:
            continue
        if not (rank == 6 and np.array_equal(got[:6], w) and got[6] == h):
            return False
    return True


class PourLogger:
    """One trial's 100 Hz log. Create one per trial.

    Args:
        wrench_fn: EE wrench from joints and window-mean torques, see :data:`WrenchFn`.
        params: window and phase lengths.
        lip: the logged lip height's source: the logger computes the column from each tick's
            ``TickExtras.received_n`` (None: it logs ``TickExtras.lip_height_m`` as given). With
            ``wrench_fn`` its kinematics' ``wrench``, a logging tick's wrench, lip height and
            row are one compiled call (:func:`pourfeel.sim.kernels.log_tick_ee`).
    """

    def __init__(self, wrench_fn: WrenchFn, params: LoggerParams | None = None, lip: LipHeight | None = None):
        self.params = params or LoggerParams()
        self._wrench_fn = wrench_fn
        self._lip = lip
        self._ee_fused = lip is not None and wrench_fn == lip.ee.wrench
        self._EE: np.ndarray | None = None
        self._tau_win = RollingMean(self.params.torque_window, (N_JOINTS,))
        self._bt_win = RollingMean(self.params.biotac_window, (N_FINGERS, N_ELECTRODES))
        self._idle_tau: deque[np.ndarray] = deque(maxlen=self._tau_win.length)
        self._idle_bt: deque[np.ndarray] = deque(maxlen=self._bt_win.length)
        self._fz = math.nan  # latest F/T Fz sample [N], held between F/T samples
        self._ticks = 0
        self._last_t = math.nan
        self._phase = Phase.IDLE
        self._t_baseline_end = math.nan
        self._t_tilt = math.nan
        self._t_target = math.nan
        self._t_end = math.nan
        self._base_ee = Baseline((6,))
        self._base_bt = Baseline((_N_BT,))
        self._base_fz = Baseline((1,))
        self._ee0 = np.zeros(6)
        self._bt0 = np.zeros(_N_BT)
        self._fz0 = 0.0
        self._buf = np.full((self.params.initial_rows, _N_COLS), np.nan)
        self._n = 0  # rows written
        self._scal = np.zeros(8)
        self._row_kernel = kernels.kernel("log_row")
        self._tick_kernel = kernels.kernel("log_tick_packed")
        self._ee_kernel = kernels.kernel("log_tick_ee") if self._ee_fused else None
        self._tick_PT: np.ndarray | None = None
        self._tau_shape = (N_JOINTS,)
        self._bt_shape = (N_FINGERS, N_ELECTRODES)

    # --- state -----------------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        return self._phase

    @property
    def ready_to_tilt(self) -> bool:
        """True once ``pre_tilt_s`` have been logged after the baseline: the tilt may start."""
        return bool(
            self._phase is Phase.PRE_TILT
            and self._n > 0
            and self._last_t - self._buf[0, _I_T] >= self.params.pre_tilt_s - _EPS_S
        )

    @property
    def done(self) -> bool:
        """True once ``post_target_s`` have been logged after the target; later ticks are ignored."""
        return self._phase is Phase.DONE

    @property
    def rows(self) -> int:
        """Rows that :meth:`to_table` would return now."""
        return self._n

    def last_row(self) -> np.ndarray:
        """The latest logged row, float64 (:data:`schema.ALL_COLUMNS` order, see
        :data:`COLUMN_INDEX`); ``t`` is absolute robot time and the ground-truth columns are NaN.

        A view: copy it to keep it past the next tick.
        """
        if self._n == 0:
            raise LoggingError("no row logged yet; rows start after the 1 s baseline")
        return self._buf[self._n - 1]

    @property
    def baselines(self) -> dict[str, np.ndarray | float]:
        """The frozen baselines: ``ee_wrench`` (6,), ``biotac`` (38,) [counts], ``ft_fz`` [N]."""
        return {"ee_wrench": self._ee0.copy(), "biotac": self._bt0.copy(), "ft_fz": self._fz0}

    @property
    def computes_lip(self) -> bool:
        """The logger computes the lip height column itself (it was made with a :class:`LipHeight`):
        the ticks' extras give ``received_n``, not ``lip_height_m``."""
        return self._lip is not None

    @property
    def ft_fz_baseline(self) -> float:
        """The frozen F/T Fz baseline [N] (0.0 before the baseline is frozen)."""
        return self._fz0

    # --- events ------------------------------------------------------------------------------

    def begin_baseline(self) -> None:
        """Start the 1 s baseline with the next tick (the arm holds the container still above the
        receiver). Call after at least one tick, ideally after 100 ms of ticks so that the window
        means are full."""
        if self._phase is not Phase.IDLE:
            raise LoggingError(f"begin_baseline() is only valid once, while idle; the logger is {self._phase.name}")
        if self._ticks == 0:
            raise LoggingError("begin_baseline() needs at least one tick first (the windows fill from ticks)")
        self._t_baseline_end = self._last_t + self.params.baseline_s
        for win, blocks in ((self._tau_win, self._idle_tau), (self._bt_win, self._idle_bt)):
            if blocks:
                win.push(np.concatenate(list(blocks)))
            blocks.clear()
        self._phase = Phase.BASELINE

    def mark_tilt(self, t: float | None = None) -> None:
        """The controller starts tilting after the latest tick (or at robot time ``t`` [s]).

        Raises:
            LoggingError: not in the pre-tilt phase, or fewer than ``pre_tilt_s`` logged yet
                (wait for :attr:`ready_to_tilt`).
        """
        if self._phase is not Phase.PRE_TILT:
            raise LoggingError(f"mark_tilt() is only valid after the baseline, before the tilt; the logger is {self._phase.name}")
        t_tilt = self._last_t if t is None else float(t)
        t_first = self._buf[0, _I_T]
        if t_tilt - t_first < self.params.pre_tilt_s - _EPS_S:
            raise LoggingError(
                f"tilt at t = {t_tilt:.3f} s is only {t_tilt - t_first:.3f} s after logging started; "
                f"the paper logs {self.params.pre_tilt_s} s before the tilt: wait for ready_to_tilt"
            )
        self._t_tilt = t_tilt
        times = self._buf[: self._n, _I_T]
        start = int(np.searchsorted(times, t_tilt - self.params.pre_tilt_s - _EPS_S, side="left"))
        if start:  # drop the rows logged while the caller waited longer than pre_tilt_s
            keep = self._n - start
            self._buf[:keep] = self._buf[start : self._n].copy()
            self._buf[keep : self._n] = np.nan
            self._n = keep
        self._phase = Phase.POURING

    def mark_target(self, t: float | None = None) -> None:
        """The controller deems the target reached at the latest tick (or at robot time ``t`` [s]);
        logging goes on for ``post_target_s``."""
        if self._phase is not Phase.POURING:
            raise LoggingError(f"mark_target() is only valid after mark_tilt(); the logger is {self._phase.name}")
        self._t_target = self._last_t if t is None else float(t)
        self._t_end = self._t_target + self.params.post_target_s
        self._phase = Phase.POST_TARGET
        if self._last_t >= self._t_end - _EPS_S:  # post_target_s = 0
            self._phase = Phase.DONE

    def follow(self, tick_start_t: float, tilting: bool, stop_t: float | None) -> None:
        """Mark the trial's phases from a pour controller's tick, each once: the baseline starts
        at the first call, the tilt when the controller first tilts (at the start of that tick,
        ``tick_start_t`` [s]), the target when it has stopped at robot time ``stop_t`` [s]
        (``None`` or NaN while pouring)."""
        if self._phase is Phase.IDLE:
            self.begin_baseline()
        if self._phase < Phase.POURING and tilting:
            self.mark_tilt(tick_start_t)
        if self._phase is Phase.POURING and stop_t is not None and stop_t == stop_t:
            self.mark_target(stop_t)

    @property
    def target_marked(self) -> bool:
        """The target has been marked (logging goes on for ``post_target_s``, or is done)."""
        return self._phase >= Phase.POST_TARGET

    # --- the tick ------------------------------------------------------------------------------

    def tick(self, snap: SensorSnapshot, extras: TickExtras | Mapping[str, float] | None = None) -> None:
        """Take one control period's samples and, when logging, write one row.

        Args:
            snap: the samples since the previous tick (``tau`` (n, 7), ``ft`` (m, 6),
                ``biotac`` (k, 2, 19)); an empty block leaves that window (or the held Fz) as is.
            extras: world and controller values at ``snap.t``.
        """
        phase = self._phase
        if phase is Phase.DONE:
            return
        if snap.ft.shape[0]:
            self._fz = float(snap.ft[-1, 2])
        self._ticks += 1
        t = float(snap.t)
        self._last_t = t
        if phase is Phase.IDLE:
            # Nothing is logged yet: keep references to the latest blocks only (each non-empty
            # block holds >= 1 sample, so the last `length` blocks cover a full window) and fill
            # the windows from them when the baseline starts. Same means, ~1 us instead of ~7 us.
            if snap.tau.shape[0]:
                self._idle_tau.append(snap.tau)
            if snap.biotac.shape[0]:
                self._idle_bt.append(snap.biotac)
            return
        if phase is not Phase.BASELINE and self._fused_tick(snap, extras, t):
            return
        tau_mean = self._tau_win.push_mean(snap.tau)
        bt_mean = self._bt_win.push_mean(snap.biotac)
        wrench = np.asarray(self._wrench_fn(snap.q, tau_mean), dtype=np.float64)

        if phase is Phase.BASELINE:
            # Baselines average the values the logger would log (wrench from window-mean torques,
            # window-mean BioTac, latest Fz) over the baseline ticks, so that each logged channel
            # is zero-mean over its baseline second.
            self._base_ee.push(wrench[None])
            self._base_bt.push(bt_mean[None])
            self._base_fz.push(np.array([[self._fz]]))
            if t >= self._t_baseline_end - _EPS_S:
                self._ee0 = self._base_ee.freeze()
                self._bt0 = self._base_bt.freeze()
                self._fz0 = float(self._base_fz.freeze()[0])
                self._phase = Phase.PRE_TILT
            return

        if phase is Phase.POST_TARGET and t > self._t_end + _EPS_S:
            self._phase = Phase.DONE
            return
        ex = extras if isinstance(extras, TickExtras) else _as_extras(extras)
        if self._n == self._buf.shape[0]:
            grown = np.full((2 * self._buf.shape[0], _N_COLS), np.nan)
            grown[: self._n] = self._buf
            self._buf = grown
        sc = self._scal
        sc[0] = snap.tilt if ex.tilt is None else ex.tilt
        sc[1] = self._fz - self._fz0
        sc[2] = ex.lip_height_m if self._lip is None else self._lip(snap.q, ex.received_n)
        sc[3] = ex.true_poured_n
        sc[4] = ex.state
        sc[5] = ex.feedback_n
        sc[6] = ex.reference_n
        sc[7] = ex.wrist_cmd
        self._row_kernel(self._buf[self._n], _ROW_COLS, t, _f64(snap.q), _f64(snap.dq), tau_mean, wrench, self._ee0,
                         bt_mean, self._bt0, WRIST_JOINT, sc)
        self._n += 1
        if phase is Phase.POST_TARGET and t >= self._t_end - _EPS_S:
            self._phase = Phase.DONE

    def __deepcopy__(self, memo: dict) -> PourLogger:
        """A copy with windows of its own (the kernel's table of their addresses is made again)."""
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update({k: copy.deepcopy(v, memo) for k, v in self.__dict__.items() if k not in ("_tick_PT", "_EE")})
        new._tick_PT = new._EE = None
        return new

    def _fused_tick(self, snap: SensorSnapshot, extras: TickExtras | Mapping[str, float] | None, t: float) -> bool:
        """A row-writing tick in one compiled call (:func:`pourfeel.sim.kernels.log_tick`: both
        window pushes and the row, the wrench columns written here), where both windows keep
        their samples as rings (as they do once the baseline has filled them from the idle
        ticks' blocks) and the blocks are the kernel's types. Same numbers as the general path
        below. Returns False (nothing done) where it does not apply."""
        tw, bw = self._tau_win, self._bt_win
        if tw._block or bw._block or not tw._st[4] or not bw._st[4]:
            return False  # a window in block mode, or empty: the general path
        tau, bt, q = snap.tau, snap.biotac, snap.q
        # the shapes the kernel indexes by; the types and layouts (float64 torques, int16 or
        # float64 BioTac counts, C order) are the compiled signatures' (a TypeError otherwise,
        # raised before anything runs)
        if (not tau.shape[0] or not bt.shape[0] or tau.shape[1:] != self._tau_shape or bt.shape[1:] != self._bt_shape
                or q.shape != self._tau_shape or (self._phase is Phase.POST_TARGET and t > self._t_end + _EPS_S)):
            return False
        ex = extras if isinstance(extras, TickExtras) else _as_extras(extras)
        if self._n == self._buf.shape[0]:
            grown = np.full((2 * self._buf.shape[0], _N_COLS), np.nan)
            grown[: self._n] = self._buf
            self._buf = grown
        PT = self._tick_PT
        if PT is None:
            PT = self._tick_PT = _window_table(tw, bw)
        tilt = snap.tilt if ex.tilt is None else ex.tilt
        if self._ee_fused and self._EE is None:  # first row: the table, or the Python kinematics for good
            self._EE = _ee_table(self._lip)
            self._ee_fused = self._EE is not None
        if self._ee_fused:
            try:
                rank = self._ee_kernel(PT, self._EE, tau, bt, self._buf, self._n, t, q, snap.dq, self._bt0, self._ee0,
                                       WRIST_JOINT, tilt, self._fz - self._fz0, ex.received_n, ex.true_poured_n,
                                       float(ex.state), ex.feedback_n, ex.reference_n, ex.wrist_cmd)
            except TypeError:  # a block of another type or layout: the general path
                return False
            self._lip.ee._kin_q = None  # the kernel moved the kinematics
            if rank < 6:
                self._wrench_fn(q, tw._mean)  # raises the singularity's error
        else:
            lip = ex.lip_height_m if self._lip is None else self._lip(q, ex.received_n)
            try:
                self._tick_kernel(PT, tau, bt, self._buf, self._n, t, q, snap.dq, self._bt0, WRIST_JOINT, tilt,
                                  self._fz - self._fz0, lip, ex.true_poured_n, float(ex.state), ex.feedback_n,
                                  ex.reference_n, ex.wrist_cmd)
            except TypeError:  # a block of another type or layout: the general path
                return False
            wrench = np.asarray(self._wrench_fn(q, tw._mean), dtype=np.float64)
            np.subtract(wrench, self._ee0, out=self._buf[self._n, _S_EE])
        self._n += 1
        if self._phase is Phase.POST_TARGET and t >= self._t_end - _EPS_S:
            self._phase = Phase.DONE
        return True

    # --- output --------------------------------------------------------------------------------

    def to_table(self) -> pa.Table:
        """The logged rows as a table with :func:`schema.arrow_schema` (float32 sensor columns,
        float64 ``t`` starting at 0 ``pre_tilt_s`` before the tilt, int8 ``state``), the ground
        truth filled in. Schema metadata ``pourfeel.log``: JSON with ``t0_s`` (robot time of
        row 0), ``t_tilt_s`` and ``t_target_s`` (relative to row 0; null if not reached) and the
        baselines.

        Callable at any phase (e.g. after a trial that never reached its target); before the tilt
        it returns every row logged so far.
        """
        rows = self._buf[: self._n]
        t_abs = rows[:, _I_T]
        t0 = float(t_abs[0]) if len(rows) else math.nan
        t_rel = t_abs - t0
        fall, gt = shifted_ground_truth(t_rel, rows[:, _I_FZ], rows[:, _I_LIP])
        arrays = []
        for i, name in enumerate(schema.ALL_COLUMNS):
            if i == _I_T:
                col = t_rel
            elif i == _I_FALL:
                col = fall
            elif i == _I_GT:
                col = gt
            else:
                col = rows[:, i]
            dtype = schema.COLUMN_DTYPES[name]
            if dtype.startswith("int"):
                col = np.rint(np.nan_to_num(col)).astype(dtype)
            else:
                col = np.ascontiguousarray(col, dtype=dtype)
            arrays.append(pa.array(col))

        def rel(x: float) -> float | None:
            return None if math.isnan(x) else x - t0

        meta = {
            "t0_s": None if math.isnan(t0) else t0,
            "t_tilt_s": rel(self._t_tilt),
            "t_target_s": rel(self._t_target),
            "phase": self._phase.name,
            "params": {k: getattr(self.params, k) for k in ("window_s", "baseline_s", "pre_tilt_s", "post_target_s")},
            "baseline": {
                "ee_wrench": self._ee0.tolist(),
                "biotac": self._bt0.tolist(),
                "ft_fz": self._fz0,
            },
        }
        sch = schema.arrow_schema().with_metadata({LOG_METADATA_KEY: json.dumps(_finite_or_none(meta)).encode()})
        return pa.Table.from_arrays(arrays, schema=sch)


def _finite_or_none(x: object) -> object:
    """JSON has no NaN: write it as null (e.g. the BioTac baseline of a robot without BioTacs)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    return x


def log_metadata(table: pa.Table) -> dict:
    """The ``pourfeel.log`` metadata of a logged table ({} if absent)."""
    raw = (table.schema.metadata or {}).get(LOG_METADATA_KEY)
    return json.loads(raw) if raw else {}
