"""The fast approach to the pour onset (``--approach fast``), beyond the paper.

The paper's controller tilts from upright at a slow constant speed until the onset detector sees
the flow, which is most of a pour's duration. The fast approach takes the fill the pour request
states, then tilts quickly to a margin short of the tilt at which that fill reaches
the lip, and only from there on tilts slowly as the paper does (the onset detector runs
throughout, so a flow that starts early is still caught).

* **The fill**: weighed with the arm's own sensors during the paper's 1 s baseline at the pour
  pose (:class:`HeldWeight`: ``J^{+T}`` of the joint torques less the nominal arm's own gravity
  load, the cup and its water taken out of the model, is the held wrench; its Fz less the empty
  cup's weight is the water), with the standard deviation ``weigh_sigma_ml`` measured over
  simulated trials. That deviation is large: the joint torque sensors' offsets are unknown each
  trial (why the paper tares a baseline) and the weighed fill is off by 162 ml (std, 12 trials,
  ``benchmarks/bench_beyond.py --weigh``), so a weighed fill buys only a short fast tilt. When
  the pour request states the fill (every protocol and the campaign do; a user who fills a cup
  knows roughly how much) that is used instead, with the much smaller ``fill_sigma_ml``.
* **Margin**: the fast tilt stops at the onset angle of the fill *plus* ``sigma_k`` standard
  deviations (more water reaches the lip sooner), less an angle margin for slosh and servo lag.
  A fill under-stated by ``sigma_k`` deviations still reaches the slow phase before the lip.
* **Motion**: accelerate at ``accel`` up to ``speed``, brake so that the wrist arrives at the
  switch tilt at the paper's tilt speed (``v^2 = v_tilt^2 + 2 a d``): no jerk into the slow phase.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pourfeel.config import Params, param
from pourfeel.errors import PourfeelError
from pourfeel.units import GRAVITY, WATER_DENSITY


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
    weigh_sigma_ml: float = param(
        165.0, lo=0.0, hi=2000.0, unit="ml",
        doc="standard deviation of the fill weighed with the joint torques at the pour pose",
        source="measured: 162 ml over 12 simulated trials of the default world (bench_beyond.py --weigh), "
               "rounded up; the torque sensors' per-trial offsets dominate",
    )


class HeldWeight:
    """Weighs the held water from the joint torques at rest: Fz of ``J^{+T} (tau - g_arm(q))``
    less the empty cup's weight.

    Args:
        nominal: the nominal model of the arm holding the cup (what the robot knows of itself).
        cup_mass_kg: the empty cup's mass.
        payload_bodies: the held load's bodies, taken out of the model's gravity load.
        site: the end-effector site of the wrench.
    """

    def __init__(self, nominal: Any, cup_mass_kg: float, payload_bodies: tuple[str, ...] = ("cup", "liquid"),
                 site: str = "end_effector") -> None:
        import mujoco

        from pourfeel.kinematics import EndEffectorWrench
        from pourfeel.sim.arms import joint_names_in

        m = copy.deepcopy(nominal)
        for name in payload_bodies:
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise PourfeelError(f"payload body {name!r} is not in the nominal model")
            m.body_mass[b] = 0.0
            m.body_inertia[b] = 0.0
        self._mj = mujoco
        self._m, self._d = m, mujoco.MjData(m)
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names_in(m)]
        self._qadr, self._dadr = m.jnt_qposadr[ids].copy(), m.jnt_dofadr[ids].copy()
        self._wrench = EndEffectorWrench(nominal, site).wrench
        self.cup_mass_kg = float(cup_mass_kg)
        self.reset()

    def reset(self) -> None:
        self._s = self._s2 = 0.0
        self._n = 0

    def push(self, q: np.ndarray, tau: np.ndarray) -> None:
        """One still sample: joint angles (7,) [rad] and mean joint torques (7,) [N m]."""
        d = self._d
        d.qpos[self._qadr] = q
        self._mj.mj_forward(self._m, d)
        fz = float(self._wrench(q, np.asarray(tau, dtype=float) - d.qfrc_bias[self._dadr])[2])
        if math.isfinite(fz):
            self._s += fz
            self._s2 += fz * fz
            self._n += 1

    def fill(self, sigma_ml: float) -> FillEstimate | None:
        """The weighed water, with ``sigma_ml`` plus the readings' own spread (None before any)."""
        if not self._n:
            return None
        m = self._s / self._n
        spread = math.sqrt(max(self._s2 / self._n - m * m, 0.0)) / math.sqrt(self._n)
        v = (m / GRAVITY - self.cup_mass_kg) / WATER_DENSITY
        return FillEstimate(max(v, 0.0), math.hypot(sigma_ml * 1e-6, spread / GRAVITY / WATER_DENSITY))


@dataclass(frozen=True)
class FillEstimate:
    """A fill and its standard deviation [m^3]."""

    volume_m3: float
    sigma_m3: float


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
