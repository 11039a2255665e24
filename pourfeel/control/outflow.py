"""The controller's own model of the outflow: what is still to land after a stop, and where the
flow will start.

Two uses beyond the paper's controller (which has neither):

* the **predictive stop** (``--stop predictive``): at a tick in state PID, the volume that will
  still arrive after a stop decided now is predicted from the flow measured by the feedback and
  the return-upright motion the controller would run. The pour stops once the feedback plus the
  prediction reaches the target, instead of the feedback alone.
* the **fast approach** (``--approach fast``): the tilt at which a weighed fill reaches the lip.

The model is the cup's geometry (its inner profile, as the world file states it: a user knows
their cup) and the textbook weir law for flow over a sharp lip, ``q = c_d q_ideal(h)``, with the
head ``h`` of the liquid surface above the lip. Nothing here reads the simulator's state: the
flow comes from the feedback's slope, the tilt from the joint angles.

Prediction, for a stop at tilt ``theta0`` with measured outflow ``Q0``:

0. the outflow is the feedback's least-squares slope over ``flow_window_s``;
1. the head at the stop solves ``c_d q_ideal(h0, theta0) = Q0`` (bisection: q rises with h);
2. along the planned return ``theta(t)`` (the controller's own trapezoid), the surface stays
   level and its height over the lip falls as the cup turns back and as water leaves:
   ``h(t) = h0 - (V_ret(theta(t)) - V_ret(theta0)) / A - (outflow so far) / A``, with ``V_ret``
   the volume the cup holds at a tilt and ``A`` the free surface's area at the stop;
3. the tail is the outflow integrated until ``h`` falls to the hold-back head;
4. what the feedback has not yet seen of the water already gone adds the flow integrated over
   the source's own lag: half the 100 ms torque window for Analytical Fz; the 1.3 Hz filter's
   group delay for the F/T plate (the fall hides nothing there: a stream that falls for ``t_f``
   lands at ``g t_f`` and its impact weighs the water in flight); for the learned estimators,
   which learn the plate's signal a fall time later, the filter's delay less the fall plus half
   their 100 ms windows.

Not modelled (documented limits): slosh (the surface is taken level with the cup's tilt), the
change of the discharge coefficient with the head, and flow over the far side of the rim.
In simulation the cup's geometry tables are the same the liquid model uses (the cup is the same
object); the discharge coefficient and hold-back head are parameters a user sets for their cup
and liquid (defaults: the sharp-crested-weir value 0.6 and the same 0.7 mm wetting guess as the
world), and ``benchmarks/bench_beyond.py`` reports the stop's sensitivity to them.
"""

from __future__ import annotations

from dataclasses import dataclass

from pourfeel.config import Params, param
from pourfeel.control.profiles import Trapezoid
from pourfeel.units import GRAVITY, WATER_DENSITY

_WG = WATER_DENSITY * GRAVITY  # N per m^3 of water


@dataclass(frozen=True)
class OutflowParams(Params):
    """The controller's model of the flow over the lip (the predictive stop)."""

    discharge_coefficient: float = param(
        0.6, lo=0.2, hi=1.0, unit="1",
        doc="weir discharge coefficient the predictive stop assumes for the cup's lip",
        source="sharp-crested weir, Rehbock C_d ~ 0.60 at small heads; calibrate for a real cup",
    )
    hold_head_m: float = param(
        0.0007, lo=0.0, hi=0.003, unit="m",
        doc="head above the lip that surface tension holds back (no flow below it)",
        source="a wetted pouring lip releases at 0.5-1 mm; at most the capillary length 2.7 mm",
    )
    flow_window_s: float = param(
        0.3, lo=0.05, hi=2.0, unit="s",
        doc="window of the least-squares slope of the feedback that measures the outflow",
        source="30 readings at 100 Hz. Measured at rest (the 2 s hold of 3 pours), the slope's "
               "std is 0.05-0.08 N/s for hybrid and < 0.002 N/s for Proprioceptive, against flows "
               "of 0.15-0.8 N/s; short against the ~1 s over which the flow changes near the target",
    )
    lag_factor: float = param(
        0.6, lo=-5.0, hi=2.0, unit="1",
        doc="fraction of the feedback's lag whose flow counts as not yet seen (< 0: a source that "
            "reads ahead of the water that has left)",
        source="calibrated on 16 campaign-style F/T pours of campaign seed 777 (not the protocols): "
               "mean error +2.9 / +0.9 / -1.2 / -3.3 ml at 0.25 / 0.5 / 0.75 / 1.0. The slope of a "
               "flow slowing towards the target lags it, and a noisy prediction fires on its "
               "upward excursions: both make the full lag count too much",
    )
    step_s: float = param(
        0.005, lo=0.0005, hi=0.05, unit="s",
        doc="integration step of the predicted tail",
        source="the return reaches 0.8 rad/s; 5 ms moves the tilt by < 0.25 deg per step",
    )


class CupModel:
    """The source cup as the controller sees it: geometry and the weir law.

    Args:
        container: the cup's geometry (``pourfeel.sim.container.Container`` or any object with
            ``retained_volume_fast(theta)``, ``onset_angle(volume)``, ``weir_flow(head, theta)``,
            ``lookup(volume, theta)`` and ``total_volume``); volumes [m^3], angles [rad].
        params: discharge coefficient, hold-back head, slope window, integration step.
    """

    def __init__(self, container, params: OutflowParams | None = None) -> None:
        self.container = container
        self.params = params if params is not None else OutflowParams()
        self._c = float(self.params.discharge_coefficient)
        self._hw = float(self.params.hold_head_m)
        self._step = float(self.params.step_s)

    def onset_angle(self, volume_m3: float) -> float:
        """Tilt [rad] at which ``volume_m3`` of water reaches the lip."""
        v = min(max(volume_m3, 0.0), self.container.total_volume)
        return float(self.container.onset_angle(v))

    def flow(self, head_m: float, theta: float) -> float:
        """Outflow [m^3/s] with the surface ``head_m`` above the lip at tilt ``theta``."""
        h = head_m - self._hw
        return self._c * self.container.weir_flow(h, theta) if h > 0.0 else 0.0

    def head_for_flow(self, q_m3s: float, theta: float) -> float:
        """The head [m] above the lip that gives outflow ``q_m3s`` at tilt ``theta`` (>= hold head)."""
        if not q_m3s > 0.0:
            return self._hw
        lo, hi = 0.0, 0.002
        while self._c * self.container.weir_flow(hi, theta) < q_m3s and hi < 0.2:
            hi *= 2.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if self._c * self.container.weir_flow(mid, theta) < q_m3s:
                lo = mid
            else:
                hi = mid
        return self._hw + 0.5 * (lo + hi)

    def tail_m3(self, q0_m3s: float, theta0: float, ret: Trapezoid, volume_m3: float | None = None) -> float:
        """Volume [m^3] that leaves the lip after a stop at tilt ``theta0`` with outflow ``q0_m3s``,
        while the wrist follows ``ret`` (tilt [rad] against time since the stop).

        ``volume_m3``: the water still in the cup, if known (the stated fill less the poured
        estimate); it sets the free surface's area. Without it the cup is taken to hold what it
        retains at ``theta0`` (exact only for a slow pour: a fast one carries a head above it).
        """
        if not (q0_m3s > 0.0 and theta0 > 0.0):
            return 0.0
        cup = self.container
        v_ret0 = cup.retained_volume_fast(theta0)
        v = v_ret0 if volume_m3 is None or not volume_m3 > 0.0 else min(volume_m3, cup.total_volume)
        area = cup.lookup(v, theta0)[1]
        if not area > 1e-6:
            return 0.0
        h = self.head_for_flow(q0_m3s, theta0)
        dt = self._step
        out = 0.0
        t = 0.0
        q = q0_m3s
        t_end = ret.duration + 1.0  # the return ends upright, where nothing flows
        while t < t_end:
            t += dt
            th = ret.value(t)
            h_next = h - (cup.retained_volume_fast(th) - v_ret0) / area - (out + 0.5 * q * dt) / area
            q_next = self.flow(h_next, th) if th > 0.0 else 0.0
            out += 0.5 * (q + q_next) * dt  # trapezoidal rule
            q = q_next
            if q <= 0.0:
                break
        return out

    def remaining_n(self, q_lip_nps: float, unseen_n: float, theta0: float, ret: Trapezoid,
                    source_left_n: float | None = None) -> float:
        """Weight [N] still to land after a stop now: the water the feedback has not yet seen plus
        the tail.

        Args:
            q_lip_nps: outflow over the lip now [N/s] (negative counts as 0).
            unseen_n: water gone but not yet in the feedback [N] (its lag times the flow).
            theta0: tilt at the stop [rad].
            ret: the return-upright profile a stop now would run.
            source_left_n: weight still in the cup [N], if known.
        """
        unseen = max(unseen_n, 0.0)
        if not q_lip_nps > 0.0:
            return unseen
        vol = None if source_left_n is None else (source_left_n - unseen) / _WG
        return unseen + _WG * self.tail_m3(q_lip_nps / _WG, theta0, ret, vol)
