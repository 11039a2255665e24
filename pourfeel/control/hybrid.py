"""The ``hybrid`` feedback source: Analytical Fz with a learned, pose-independent correction.

Each tick it builds the inputs of :mod:`pourfeel.estimators.hybrid` exactly as
:func:`~pourfeel.estimators.hybrid.trial_features` builds them from a logged trial: the
Analytical Fz poured weight (100 ms mean torques, baseline of the per-tick Fz), the wrist's
rotation since its baseline mean, the wrist velocity, the largest rotation so far, the source
weight of the pour request, and what the estimator's outflow model says must have left at that
rotation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pourfeel.control.feedback import FeedbackReading, WrenchFn, _TorqueWrench
from pourfeel.errors import ConfigError, PourfeelError
from pourfeel.estimators.hybrid import FEATURES, N_TO_M3, yaw_invariants
from pourfeel.estimators.outflow import RetentionModel
from pourfeel.robot.base import WRIST_JOINT, SensorSnapshot

_NAN = float("nan")


class HybridFeedback:
    """Poured weight [N] from the hybrid estimator (a :class:`~pourfeel.control.feedback.WeightFeedback`).

    Args:
        estimator: a :class:`~pourfeel.estimators.hybrid.HybridEstimator` (anything with
            ``predict_one(x (len(FEATURES),)) -> N``).
        wrench_fn: ``(q, tau) -> (6,)`` end-effector wrench on the nominal model.
        retention: the outflow model of the cup being poured from.
        source_n: weight of the water in the source, as the pour request states it [N].
        torque_window: samples in the joint-torque mean (100 = 100 ms at 1 kHz).
    """

    name = "hybrid"

    def __init__(self, estimator: Any, wrench_fn: WrenchFn, retention: RetentionModel, source_n: float,
                 torque_window: int = 100):
        if not (isinstance(source_n, (int, float)) and math.isfinite(source_n) and source_n > 0):
            raise ConfigError(f"the hybrid source needs the source weight of the pour request (> 0 N), got {source_n!r}")
        self.estimator = estimator
        self.retention = retention
        self.source_n = float(source_n)
        self._w = _TorqueWrench(wrench_fn, torque_window)
        self._x = np.zeros(len(FEATURES))
        self.reset()

    def reset(self) -> None:
        self._w.reset()
        self._q_sum = 0.0
        self._q_n = 0
        self._q0: float | None = None
        self._max_tilt = 0.0

    def start_baseline(self) -> None:
        self._w.start_baseline()
        self._q_sum, self._q_n, self._q0 = 0.0, 0, None
        self._max_tilt = 0.0

    def freeze_baseline(self) -> None:
        self._w.freeze_baseline("hybrid (Analytical Fz)")
        if self._q_n == 0:
            raise PourfeelError("hybrid baseline has no wrist angle sample between start_baseline() and freeze_baseline()")
        self._q0 = self._q_sum / self._q_n
        self._max_tilt = 0.0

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
        tilt = q7 - self._q0
        if abs(tilt) > self._max_tilt:
            self._max_tilt = abs(tilt)
        x = self._x
        d = w.wrench - w.base
        x[0] = float(w.base[2]) - float(w.wrench[2])
        x[1] = tilt
        x[2] = float(snapshot.dq[WRIST_JOINT])
        x[3] = self._max_tilt
        x[4] = self.source_n
        x[5] = float(self.retention.poured_m3(self.source_n / N_TO_M3, self._max_tilt)) * N_TO_M3
        x[6:11] = yaw_invariants(float(d[0]), float(d[1]), float(d[3]), float(d[4]), float(d[5]))
        v = float(self.estimator.predict_one(x))
        return FeedbackReading(w.t, v, math.isfinite(v))
