"""The ``hybrid`` feedback source: Analytical Fz with a learned, pose-independent correction.

Each tick it builds the inputs of :mod:`pourfeel.estimators.hybrid` exactly as
:func:`~pourfeel.estimators.hybrid.trial_features` builds them from a logged trial: the
Analytical Fz poured weight (100 ms mean torques, baseline of the per-tick Fz), the wrist's
rotation since its baseline mean, and the wrist velocity.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pourfeel.control.feedback import FeedbackReading, WrenchFn, _TorqueWrench
from pourfeel.errors import PourfeelError
from pourfeel.estimators.hybrid import FEATURES
from pourfeel.robot.base import WRIST_JOINT, SensorSnapshot

_NAN = float("nan")


class HybridFeedback:
    """Poured weight [N] from the hybrid estimator (a :class:`~pourfeel.control.feedback.WeightFeedback`).

    Args:
        estimator: a :class:`~pourfeel.estimators.hybrid.HybridEstimator` (anything with
            ``predict_one(x (len(FEATURES),)) -> N``).
        wrench_fn: ``(q, tau) -> (6,)`` end-effector wrench on the nominal model.
        torque_window: samples in the joint-torque mean (100 = 100 ms at 1 kHz).
    """

    name = "hybrid"

    def __init__(self, estimator: Any, wrench_fn: WrenchFn, torque_window: int = 100):
        self.estimator = estimator
        self._w = _TorqueWrench(wrench_fn, torque_window)
        self._x = np.zeros(len(FEATURES))
        self.reset()

    def reset(self) -> None:
        self._w.reset()
        self._q_sum = 0.0
        self._q_n = 0
        self._q0: float | None = None

    def start_baseline(self) -> None:
        self._w.start_baseline()
        self._q_sum, self._q_n, self._q0 = 0.0, 0, None

    def freeze_baseline(self) -> None:
        self._w.freeze_baseline("hybrid (Analytical Fz)")
        if self._q_n == 0:
            raise PourfeelError("hybrid baseline has no wrist angle sample between start_baseline() and freeze_baseline()")
        self._q0 = self._q_sum / self._q_n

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
        x[0] = float(w.base[2]) - float(w.wrench[2])
        x[1] = q7 - self._q0
        x[2] = float(snapshot.dq[WRIST_JOINT])
        v = float(self.estimator.predict_one(x))
        return FeedbackReading(w.t, v, math.isfinite(v))
