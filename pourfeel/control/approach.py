"""The fast approach to the pour onset (``--approach fast``), beyond the paper.

The paper's controller tilts from upright at a slow constant speed until the onset detector sees
the flow, which is most of a pour's duration. The fast approach takes the fill the pour request
states, then tilts quickly to a margin short of the tilt at which that fill reaches
the lip, and only from there on tilts slowly as the paper does (the onset detector runs
throughout, so a flow that starts early is still caught).

* **The fill**: the volume in the source as the pour request states it (every protocol and the
  campaign state it; a user who fills a cup knows roughly how much), with a standard deviation
  ``fill_sigma_ml``. Weighing it with the arm's torques alone was measured and is not usable:
  the joint torque sensors' offsets are unknown each trial (that is why the paper tares a
  baseline), and the absolute held weight at the pour pose came out with a spread of 162 ml
  over 12 simulated trials (``benchmarks/bench_beyond.py --weigh``). Without a stated fill the
  fast approach is not used: the paper's slow tilt runs from upright.
* **Margin**: the fast tilt stops at the onset angle of the fill *plus* ``sigma_k`` standard
  deviations (more water reaches the lip sooner), less an angle margin for slosh and servo lag.
  A fill under-stated by ``sigma_k`` deviations still reaches the slow phase before the lip.
* **Motion**: accelerate at ``accel`` up to ``speed``, brake so that the wrist arrives at the
  switch tilt at the paper's tilt speed (``v^2 = v_tilt^2 + 2 a d``): no jerk into the slow phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pourfeel.config import Params, param


@dataclass(frozen=True)
class ApproachParams(Params):
    """The fast approach to the onset."""

    speed: float = param(
        1.0, lo=0.05, hi=1.2217, unit="rad/s",
        doc="wrist speed of the fast tilt (57 deg/s)",
        source="below the Gen3 wrist's 70 deg/s limit, leaving room for its servo",
    )
    accel: float = param(
        3.0, lo=0.1, hi=9.5, unit="rad/s^2",
        doc="wrist acceleration and braking of the fast tilt",
        source="below the 9.5 rad/s^2 joint limit; gentle enough that the slosh it excites stays "
               "inside the angle margin",
    )
    margin: float = param(
        0.07, lo=0.0, hi=1.0, unit="rad",
        doc="the fast tilt ends this far (4 deg) short of the onset angle of the upper fill",
        source="for slosh after braking and the cup's servo lag. Measured on 16 campaign-style F/T "
               "pours (campaign seed 777): with no margin at all the flow still began >= 4.0 deg "
               "past the switch (the fill's 3 sigma); with 4 deg, >= 7.8 deg",
    )
    sigma_k: float = param(
        3.0, lo=0.0, hi=10.0, unit="1",
        doc="the upper fill is the weighed fill plus this many standard deviations",
        source="3 sigma: one pour in ~700 meets a fill above it",
    )
    fill_sigma_ml: float = param(
        10.0, lo=0.0, hi=500.0, unit="ml",
        doc="standard deviation of the stated fill",
        source="a measuring jug read to +-5 ml, doubled for the water left on the walls",
    )


class FastApproach:
    """The wrist command of the fast tilt: accelerate, cruise, brake into the slow tilt speed.

    Args:
        params: speed, acceleration, margin.
        switch_tilt: tilt [rad] at which the fast phase hands over to the paper's slow tilt.
        tilt_speed: the paper's slow tilt speed [rad/s].
        dt: control period [s].
    """

    def __init__(self, params: ApproachParams, switch_tilt: float, tilt_speed: float, dt: float):
        self.params = params
        self.switch_tilt = float(switch_tilt)
        self._v_slow = float(tilt_speed)
        self._dt = float(dt)
        self._cmd = 0.0

    def command(self, tilt: float) -> float:
        """Wrist velocity for this tick at ``tilt`` [rad]; the slow tilt speed once past the switch."""
        p = self.params
        d = self.switch_tilt - tilt
        if d <= 0.0:
            self._cmd = self._v_slow
            return self._v_slow
        v_brake = math.sqrt(self._v_slow * self._v_slow + 2.0 * p.accel * d)
        v = min(p.speed, v_brake, self._cmd + p.accel * self._dt)
        v = max(v, self._v_slow)
        self._cmd = v
        return v

    @property
    def done(self) -> bool:
        return self._cmd == self._v_slow and self._cmd > 0.0
