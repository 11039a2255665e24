"""Poured-weight feedback sources behind one interface.

A source turns each control tick's :class:`~pourfeel.robot.base.SensorSnapshot` into the weight
that has left (or, for the F/T plate, arrived from) the source container [N], relative to a
baseline taken while the arm holds still before the tilt (the paper's 1 s baseline):

* :class:`FTFeedback`: the receiver F/T plate's latest Fz sample minus its baseline (training
  only: the signal the dataset's ground truth comes from);
* :class:`AnalyticalFzFeedback`: the paper's "Analytical Fz" baseline, Fz of ``J^{+T} tau`` from
  the 100 ms mean joint torques, ``Fz_baseline - Fz``;
* :class:`LearnedFeedback`: a trained estimator applied to the features of :class:`FeatureBuilder`,
  which assembles them exactly as the dataset stores them (pourfeel.data.schema column names).

Life cycle, driven by :func:`pourfeel.control.controller.run_pour`: ``reset()``, then
``start_baseline()``, ``update()`` every tick for the baseline period, ``freeze_baseline()``, then
``update()`` every tick of the pour. :meth:`WeightFeedback.update` returns a
:class:`FeedbackReading` whose ``t`` is the time of the newest sensor sample behind it, so that
the controller can tell a stale stream (no new sample for 50 ms) from a live one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from pourfeel.data import schema
from pourfeel.data.windows import RollingMean
from pourfeel.errors import PourfeelError
from pourfeel.robot.base import N_ELECTRODES, N_FINGERS, N_JOINTS, WRIST_JOINT, SensorSnapshot

_NAN = float("nan")

WrenchFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``wrench_fn(q (7,), tau (7,)) -> (6,)`` Fx, Fy, Fz [N], Tx, Ty, Tz [N m] in the base frame;
a held payload of mass m gives Fz ~ +m g (e.g. ``EndEffectorWrench(model).wrench``)."""

PredictFn = Callable[[np.ndarray], float]
"""``predict_fn(features (n,)) -> poured weight [N]``, features in the estimator's column order."""


class FeedbackReading(NamedTuple):
    """One poured-weight reading.

    Attributes:
        t: time of the newest sensor sample the value rests on [s] (robot time); NaN before any.
        value_n: poured weight [N]; NaN when not available.
        ok: True when ``value_n`` is a valid reading (a sample arrived, the baseline is frozen
            and the value is finite).
    """

    t: float
    value_n: float
    ok: bool


@runtime_checkable
class WeightFeedback(Protocol):
    """A poured-weight source the pour controller closes its loop on."""

    name: str
    """Short name (``"ft"``, ``"analytical-fz"``, ``"proprioceptive"``, ...)."""

    def reset(self) -> None:
        """Forget every sample and the baseline."""
        ...

    def start_baseline(self) -> None:
        """Start accumulating the baseline (the arm is still, before the tilt)."""
        ...

    def freeze_baseline(self) -> None:
        """Fix the baseline; raises PourfeelError when no sample arrived since the start."""
        ...

    @property
    def baseline_frozen(self) -> bool:
        """True once the baseline is fixed and readings are meaningful."""
        ...

    @property
    def last_sample_t(self) -> float:
        """Time of the newest sensor sample seen [s]; NaN before any (for staleness checks)."""
        ...

    def update(self, snapshot: SensorSnapshot) -> FeedbackReading:
        """Take this tick's samples and return the poured weight [N]."""
        ...


class FTFeedback:
    """Receiver F/T plate: latest Fz sample minus its baseline [N].

    The baseline is the mean over the baseline ticks of the per-tick latest sample, the same
    value the logger tares its ``ft_fz`` column with.

    Args:
        sign: +1 when the snapshot's Fz rises by m g as mass m lands on the plate (the convention
            of the schema's ``ft_fz``), -1 for a sensor that reports the load as negative Fz.
    """

    name = "ft"

    def __init__(self, sign: float = 1.0, delay_s: float = 0.0):
        if sign not in (1.0, -1.0):
            raise PourfeelError(f"FTFeedback sign must be +1 or -1, got {sign!r}")
        self.sign = float(sign)
        self.delay_s = float(delay_s)
        """Lag of the reading behind the water leaving the lip [s]: the fall to the receiver and
        the plate's low-pass (see :func:`plate_delay_s`); the predictive stop adds what it hides."""
        self.reset()

    def reset(self) -> None:
        self._fz = _NAN
        self._t = _NAN
        self._collecting = False
        self._bsum = 0.0
        self._bn = 0
        self._base: float | None = None

    def start_baseline(self) -> None:
        self._collecting = True
        self._bsum, self._bn, self._base = 0.0, 0, None

    def freeze_baseline(self) -> None:
        if self._bn == 0:
            raise PourfeelError(
                "F/T baseline has no samples: the plate produced no Fz sample between "
                "start_baseline() and freeze_baseline(); check that the robot has an F/T plate"
            )
        self._base = self._bsum / self._bn
        self._collecting = False

    @property
    def baseline_frozen(self) -> bool:
        return self._base is not None

    @property
    def baseline_n(self) -> float:
        """The frozen Fz baseline [N] (NaN before freezing)."""
        return _NAN if self._base is None else self._base

    @property
    def last_sample_t(self) -> float:
        return self._t

    def update(self, snapshot: SensorSnapshot) -> FeedbackReading:
        ft = snapshot.ft
        m = ft.shape[0]
        if m:
            self._fz = float(ft[m - 1, 2])
            self._t = float(snapshot.ft_t[m - 1])
        if self._collecting and self._fz == self._fz:
            # the mean of the per-tick value (latest sample), as the logger tares its ft_fz
            self._bsum += self._fz
            self._bn += 1
        if self._base is None:
            return FeedbackReading(self._t, _NAN, False)
        v = self.sign * (self._fz - self._base)
        return FeedbackReading(self._t, v, math.isfinite(v))


class _TorqueWrench:
    """100 ms mean joint torques -> EE wrench, with a baseline of the per-tick wrench."""

    def __init__(self, wrench_fn: WrenchFn, window: int):
        self.wrench_fn = wrench_fn
        self.win = RollingMean(window, (N_JOINTS,))
        self.wrench = np.full(6, _NAN)
        self.t = _NAN
        self._bsum = np.zeros(6)
        self._bn = 0
        self.collecting = False
        self.base: np.ndarray | None = None

    def reset(self) -> None:
        self.win.reset()
        self.wrench[:] = _NAN
        self.t = _NAN
        self.collecting = False
        self._bsum[:] = 0.0
        self._bn = 0
        self.base = None

    def start_baseline(self) -> None:
        self.collecting = True
        self._bsum[:] = 0.0
        self._bn = 0
        self.base = None

    def freeze_baseline(self, what: str) -> None:
        if self._bn == 0:
            raise PourfeelError(
                f"{what} baseline has no samples: no joint torque sample arrived between "
                "start_baseline() and freeze_baseline()"
            )
        self.base = self._bsum / self._bn
        self.collecting = False

    def update(self, snapshot: SensorSnapshot) -> bool:
        """Push the torques; recompute the wrench when it is needed. True when it is valid."""
        tau = snapshot.tau
        n = tau.shape[0]
        if n:
            self.win.push(tau)
            self.t = float(snapshot.tau_t[n - 1])
        if self.win.count == 0 or not (self.collecting or self.base is not None):
            return False
        w = np.asarray(self.wrench_fn(snapshot.q, self.win.mean()), dtype=float)
        self.wrench[:] = w
        if self.collecting:
            self._bsum += w
            self._bn += 1
        return True


class AnalyticalFzFeedback:
    """The paper's Analytical Fz: poured = Fz_baseline - Fz(J^{+T} tau_mean) [N].

    Args:
        wrench_fn: ``(q (7,), tau (7,)) -> (6,)`` end-effector wrench in the base frame, payload
            weight as +Fz (e.g. ``EndEffectorWrench(model).wrench``).
        torque_window: samples in the joint-torque mean (100 = 100 ms at 1 kHz, as the paper).

    The baseline is the mean of the per-tick Fz over the baseline period (the paper's 1 s mean of
    the computed end-effector forces).
    """

    name = "analytical-fz"

    def __init__(self, wrench_fn: WrenchFn, torque_window: int = 100):
        self._w = _TorqueWrench(wrench_fn, torque_window)
        self.delay_s = 0.5e-3 * torque_window
        """Lag behind the water leaving the cup [s]: half the 1 kHz torque window."""

    def reset(self) -> None:
        self._w.reset()

    def start_baseline(self) -> None:
        self._w.start_baseline()

    def freeze_baseline(self) -> None:
        self._w.freeze_baseline("Analytical Fz")

    @property
    def baseline_frozen(self) -> bool:
        return self._w.base is not None

    @property
    def last_sample_t(self) -> float:
        return self._w.t

    @property
    def wrench(self) -> np.ndarray:
        """Latest end-effector wrench [N, N m], shape (6,), not baseline-subtracted."""
        return self._w.wrench

    def update(self, snapshot: SensorSnapshot) -> FeedbackReading:
        w = self._w
        if not w.update(snapshot) or w.base is None:
            return FeedbackReading(w.t, _NAN, False)
        v = float(w.base[2]) - float(w.wrench[2])
        return FeedbackReading(w.t, v, math.isfinite(v))


FEATURE_COLUMNS: tuple[str, ...] = tuple(schema.WRIST + schema.EE_WRENCH + schema.BIOTAC)
"""Every column a :class:`FeatureBuilder` can produce, in its internal order."""


class FeatureBuilder:
    """Estimator features from the sensor windows, built online exactly as the logger stores them.

    Per tick: wrist position and velocity are the latest ``q[6]``, ``dq[6]`` [rad, rad/s]; the EE
    wrench is ``wrench_fn(q, mean of the last 100 torque samples)`` minus its baseline [N, N m];
    each BioTac electrode is the mean of its last 10 samples minus its baseline [counts]. A
    baseline is the mean of the per-tick (window-mean) values over the baseline period.

    Args:
        columns: feature names in the estimator's order, from pourfeel.data.schema (e.g.
            ``schema.PROPRIOCEPTIVE_FEATURES``); shape of :meth:`features` is ``(len(columns),)``.
        wrench_fn: needed when any EE wrench column is requested.
        torque_window: joint torque window [samples] (100 = 100 ms at 1 kHz).
        biotac_window: BioTac window [samples] (10 = 100 ms at 100 Hz).
    """

    def __init__(
        self,
        columns: Sequence[str],
        wrench_fn: WrenchFn | None = None,
        torque_window: int = 100,
        biotac_window: int = 10,
    ):
        columns = tuple(columns)
        if not columns:
            raise PourfeelError("FeatureBuilder needs at least one column; valid columns are: "
                                + ", ".join(FEATURE_COLUMNS))
        unknown = [c for c in columns if c not in FEATURE_COLUMNS]
        if unknown:
            raise PourfeelError(
                f"unknown feature column(s) {unknown}; valid columns are: " + ", ".join(FEATURE_COLUMNS)
            )
        self.columns = columns
        self.needs_wrench = any(c in schema.EE_WRENCH for c in columns)
        self.needs_biotac = any(c in schema.BIOTAC for c in columns)
        if self.needs_wrench and wrench_fn is None:
            raise PourfeelError("the EE wrench columns need a wrench_fn(q, tau) -> (6,)")
        self._idx = np.array([FEATURE_COLUMNS.index(c) for c in columns], dtype=np.intp)
        self._full = np.zeros(len(FEATURE_COLUMNS))
        self._out = np.zeros(len(columns))
        self._w = _TorqueWrench(wrench_fn, torque_window) if self.needs_wrench else None
        self._bt = RollingMean(biotac_window, (N_FINGERS, N_ELECTRODES)) if self.needs_biotac else None
        self._bt_mean = np.zeros(N_FINGERS * N_ELECTRODES)
        self._bt_sum = np.zeros(N_FINGERS * N_ELECTRODES)
        self.reset()

    def reset(self) -> None:
        """Forget every sample and baseline."""
        if self._w is not None:
            self._w.reset()
        if self._bt is not None:
            self._bt.reset()
        self._bt_sum[:] = 0.0
        self._bt_n = 0
        self._bt_base: np.ndarray | None = None
        self._bt_t = _NAN
        self._collecting = False
        self._frozen = False
        self._full[:] = _NAN

    def start_baseline(self) -> None:
        self._collecting = True
        self._frozen = False
        if self._w is not None:
            self._w.start_baseline()
        self._bt_sum[:] = 0.0
        self._bt_n = 0
        self._bt_base = None

    def freeze_baseline(self) -> None:
        if self._w is not None:
            self._w.freeze_baseline("EE wrench")
        if self._bt is not None:
            if self._bt_n == 0:
                raise PourfeelError(
                    "BioTac baseline has no samples: no BioTac sample arrived between "
                    "start_baseline() and freeze_baseline(); the robot may lack tactile fingertips"
                )
            self._bt_base = self._bt_sum / self._bt_n
        self._collecting = False
        self._frozen = True

    @property
    def baseline_frozen(self) -> bool:
        return self._frozen

    @property
    def last_sample_t(self) -> float:
        """Oldest of the newest sample times of the streams in use [s] (the stalest stream)."""
        t = _NAN
        if self._w is not None:
            t = self._w.t
        if self._bt is not None:
            t = self._bt_t if t != t else min(t, self._bt_t)
        return t

    @property
    def tau_mean(self) -> np.ndarray | None:
        """Window-mean joint torques [N m], shape (7,) (None without wrench columns)."""
        return None if self._w is None else self._w.win.mean()

    def update(self, snapshot: SensorSnapshot) -> bool:
        """Push this tick's samples; True when :meth:`features` is valid (baseline frozen, data in)."""
        full = self._full
        full[0] = snapshot.q[WRIST_JOINT]
        full[1] = snapshot.dq[WRIST_JOINT]
        valid = True
        if self._w is not None:
            if self._w.update(snapshot) and self._w.base is not None:
                np.subtract(self._w.wrench, self._w.base, out=full[2:8])
            else:
                valid = False
        if self._bt is not None:
            bt = snapshot.biotac
            k = bt.shape[0]
            if k:
                self._bt.push(bt)
                self._bt_t = float(snapshot.biotac_t[k - 1])
            if self._bt.count:
                self._bt_mean[:] = self._bt.mean().reshape(-1)
                if self._collecting:
                    self._bt_sum += self._bt_mean
                    self._bt_n += 1
                if self._bt_base is not None:
                    np.subtract(self._bt_mean, self._bt_base, out=full[8:])
                else:
                    valid = False
            else:
                valid = False
        return valid and self._frozen

    def features(self) -> np.ndarray:
        """Latest feature vector, shape ``(len(columns),)``, in ``columns`` order.

        The array is reused between ticks: copy it to keep it.
        """
        np.take(self._full, self._idx, out=self._out)
        return self._out


class LearnedFeedback:
    """A trained estimator on :class:`FeatureBuilder` features: poured weight [N].

    Args:
        predict_fn: maps the feature vector (shape ``(len(features.columns),)``) to the poured
            weight [N] (the estimators module provides it with its normalisation inside).
        features: the feature builder with the estimator's columns.
        name: the estimator's name (``"proprioceptive"``, ``"tactile"``, ``"multimodal"``).
    """

    def __init__(self, predict_fn: PredictFn, features: FeatureBuilder, name: str = "learned",
                 delay_s: float = 0.05):
        self.predict_fn = predict_fn
        self.features = features
        self.name = name
        self.delay_s = float(delay_s)
        """Lag behind the water leaving the cup [s]: half the 100 ms feature windows (the
        estimators learn the shifted ground truth: the water that has left the source)."""

    def reset(self) -> None:
        self.features.reset()

    def start_baseline(self) -> None:
        self.features.start_baseline()

    def freeze_baseline(self) -> None:
        self.features.freeze_baseline()

    @property
    def baseline_frozen(self) -> bool:
        return self.features.baseline_frozen

    @property
    def last_sample_t(self) -> float:
        return self.features.last_sample_t

    def update(self, snapshot: SensorSnapshot) -> FeedbackReading:
        fb = self.features
        valid = fb.update(snapshot)
        t = fb.last_sample_t
        if not valid:
            return FeedbackReading(t, _NAN, False)
        v = float(self.predict_fn(fb.features()))
        return FeedbackReading(t, v, math.isfinite(v))


def plate_delay_s(cutoff_hz: float, order: int) -> float:
    """Lag of an F/T plate reading behind the water leaving the lip [s]: the low-pass's group
    delay at low frequency. The fall itself hides nothing: a stream that falls for ``t_f`` lands
    with speed ``g t_f``, and its impact on the plate weighs ``m_dot t_f``, the water in flight.

    A Butterworth low-pass of order ``n`` delays low frequencies by ``a1 / omega_c``, ``a1 =
    1 / sin(pi / 2n)`` being the coefficient of ``s`` in its normalised polynomial (1, sqrt 2, 2,
    2.613 for orders 1-4)."""
    return 1.0 / math.sin(math.pi / (2 * order)) / (2.0 * math.pi * cutoff_hz)
