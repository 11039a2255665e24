"""The ``hybrid`` feedback source: Analytical Fz with a learned, pose-independent correction.

Each tick it builds the inputs of :mod:`pourfeel.estimators.hybrid` exactly as
:func:`~pourfeel.estimators.hybrid.trial_features` builds them from a logged trial: the
Analytical Fz poured weight (100 ms mean torques, baseline of the per-tick Fz), the wrist's
rotation since its baseline mean, the wrist velocity and the Analytical Fz's rate of change. The
estimate then goes through an alpha-beta filter (a steady-state Kalman filter for a weight that
rises at a slowly changing rate): the joint-torque noise reaches the estimate one to one (about
2 ml rms on the Gen3), and the controller, which stops on the first tick the estimate reaches the
target, stops early on an upward noise excursion, the more so the slower the pour. The filter
follows a constant-rate pour with no lag once settled (see :class:`AlphaBetaFilter`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pourfeel.control.feedback import FeedbackReading, WrenchFn, _TorqueWrench
from pourfeel.data import schema
from pourfeel.errors import PourfeelError
from pourfeel.estimators.hybrid import FEATURES, RATE_ROWS
from pourfeel.robot.base import WRIST_JOINT, SensorSnapshot

_NAN = float("nan")

FILTER_ALPHA = 0.2
"""Level gain of the estimate's alpha-beta filter, per 100 Hz tick. Chosen by measurement
(``docs/hybrid.md``): on Table II the filter took the RMSE from 3.71 to 3.60 ml; alpha 0.1 gave
the same RMSE as 0.2."""
FILTER_BETA = FILTER_ALPHA**2 / (2.0 - FILTER_ALPHA)
"""Rate gain (the critically damped choice for ``FILTER_ALPHA``): white noise is cut to ~0.4 of its
rms; a flow rate that changes by 1 N/s^2 (100 ml/s per second) is followed ~0.5 ml behind."""


class AlphaBetaFilter:
    """``x_k = x_pred + alpha (z_k - x_pred)``, ``v_k = v + beta (z_k - x_pred)``, ``x_pred = x + v``.

    ``v`` is the change per sample. A ramp ``z_k = a + b k`` is followed with zero error once the
    transient has died out; ``alpha = 1, beta = 0`` passes ``z`` through unchanged.
    """

    def __init__(self, alpha: float = FILTER_ALPHA, beta: float = FILTER_BETA):
        if not (0.0 < alpha <= 1.0 and 0.0 <= beta < 2.0 and math.isfinite(beta)):
            raise PourfeelError(f"alpha-beta filter gains must be 0 < alpha <= 1, 0 <= beta < 2; got {alpha}, {beta}")
        self.alpha, self.beta = float(alpha), float(beta)
        self.reset()

    def reset(self) -> None:
        self.x = _NAN
        self.v = 0.0

    def update(self, z: float) -> float:
        if self.alpha == 1.0 and self.beta == 0.0:  # no filtering: exactly the input
            self.x = z
            return z
        if self.x != self.x:  # first sample
            self.x, self.v = z, 0.0
            return z
        pred = self.x + self.v
        r = z - pred
        self.x = pred + self.alpha * r
        self.v += self.beta * r
        return self.x


class HybridFeedback:
    """Poured weight [N] from the hybrid estimator (a :class:`~pourfeel.control.feedback.WeightFeedback`).

    Args:
        estimator: a :class:`~pourfeel.estimators.hybrid.HybridEstimator` (anything with
            ``predict_one(x (len(FEATURES),)) -> N``).
        wrench_fn: ``(q, tau) -> (6,)`` end-effector wrench on the nominal model.
        torque_window: samples in the joint-torque mean (100 = 100 ms at 1 kHz).
        alpha, beta: the estimate's filter gains per tick (``1, 0``: no filtering).
    """

    name = "hybrid"

    def __init__(self, estimator: Any, wrench_fn: WrenchFn, torque_window: int = 100,
                 alpha: float = FILTER_ALPHA, beta: float = FILTER_BETA, source_n: float | None = None):
        needs = "source_n" in getattr(getattr(estimator, "arch", None), "input_names", ())
        if needs and not (source_n is not None and math.isfinite(source_n) and source_n > 0):
            raise PourfeelError(f"this hybrid estimator reads the pour request's source volume; got {source_n!r}")
        self.estimator = estimator
        self.filter = AlphaBetaFilter(alpha, beta)
        self._w = _TorqueWrench(wrench_fn, torque_window)
        self._x = np.zeros(len(FEATURES))
        self._x[4] = float("nan") if source_n is None else float(source_n)
        self._hist = np.zeros(RATE_ROWS)
        self.reset()

    def reset(self) -> None:
        self._w.reset()
        self._q_sum = 0.0
        self._q_n = 0
        self._q0: float | None = None
        self._k = 0
        self.filter.reset()

    def start_baseline(self) -> None:
        self._w.start_baseline()
        self._q_sum, self._q_n, self._q0 = 0.0, 0, None

    def freeze_baseline(self) -> None:
        self._w.freeze_baseline("hybrid (Analytical Fz)")
        if self._q_n == 0:
            raise PourfeelError("hybrid baseline has no wrist angle sample between start_baseline() and freeze_baseline()")
        self._q0 = self._q_sum / self._q_n
        self._k = 0
        self.filter.reset()

    @property
    def baseline_frozen(self) -> bool:
        return self._w.base is not None and self._q0 is not None

    @property
    def last_sample_t(self) -> float:
        return self._w.t

    def update(self, snapshot: SensorSnapshot) -> FeedbackReading:
        w = self._w
        ok = w.update(snapshot)
        q7 = float(snapshot.q[WRIST_JOINT])
        if w.collecting:
            self._q_sum += q7
            self._q_n += 1
        if not ok or w.base is None or self._q0 is None:
            return FeedbackReading(w.t, _NAN, False)
        x = self._x
        x[0] = afz = float(w.base[2]) - float(w.wrench[2])
        slot = self._k % RATE_ROWS
        x[3] = (afz - self._hist[slot]) * (schema.LOG_RATE_HZ / RATE_ROWS) if self._k >= RATE_ROWS else 0.0
        self._hist[slot] = afz
        self._k += 1
        x[1] = q7 - self._q0
        x[2] = float(snapshot.dq[WRIST_JOINT])
        v = float(self.estimator.predict_one(x))
        if not math.isfinite(v):
            return FeedbackReading(w.t, v, False)
        v = self.filter.update(v)
        return FeedbackReading(w.t, v, math.isfinite(v))
